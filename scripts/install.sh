#!/usr/bin/env bash
# Install fp_adapter and everything it needs into a virtual environment (default .venv).
# Used by `make` (README quick start) and by CI; safe to rerun.
set -euo pipefail
cd "$(dirname "$0")/.."
venv="${1:-.venv}"
py="${PYTHON:-python3}"
[ -x "$venv/bin/python" ] || "$py" -m venv "$venv"
pip=("$venv/bin/python" -m pip)
"${pip[@]}" install --upgrade pip >/dev/null
# CPU torch first: the project's range admits it, so nothing later pulls a CUDA build.
"${pip[@]}" install "torch==2.13.0"
# With the optional SAPIEN backend ([sapien]) so that CI runs its tests too.
"${pip[@]}" install -e ".[test,sapien]"
# sapien depends on opencv-python (GUI build); we use opencv-python-headless. Both write cv2/,
# so remove the GUI distribution and rewrite the headless files it may have overwritten.
headless=$("$venv/bin/python" -c "import importlib.metadata as m; print(m.version('opencv-python-headless'))")
if "$venv/bin/python" -c "import importlib.metadata as m; m.version('opencv-python')" 2>/dev/null; then
  "${pip[@]}" uninstall -y opencv-python
fi
"${pip[@]}" install --force-reinstall --no-deps "opencv-python-headless==$headless"
"$venv/bin/fp-adapter" doctor
