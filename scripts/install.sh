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
# With the optional SAPIEN backend ([sapien]) and the openpi protocol ([serve]) so that CI runs
# their tests too.
extras="test,sapien,serve"
# [lerobot] (LeRobot's dataset library) imports torchvision, whose build must match the CPU torch:
# PyPI's torchvision links against CUDA torch and fails to import beside the CPU build. Only
# with the CPU build from PyTorch's index is [lerobot] installed; without that index (offline
# mirrors) the export test skips, and this says so.
if "${pip[@]}" install "torchvision==0.28.0+cpu" --index-url https://download.pytorch.org/whl/cpu \
    --no-deps --timeout 10 --retries 0 >/dev/null 2>&1; then
  extras="$extras,lerobot"
else
  echo "install.sh: warning: no CPU torchvision 0.28.0 (download.pytorch.org unreachable):" \
       "skipping the [lerobot] extra; \`fp-adapter export lerobot\` and its test need it" >&2
fi
"${pip[@]}" install -e ".[$extras]"
# sapien depends on opencv-python (GUI build); we use opencv-python-headless. Both write cv2/,
# so remove the GUI distribution and rewrite the headless files it may have overwritten.
headless=$("$venv/bin/python" -c "import importlib.metadata as m; print(m.version('opencv-python-headless'))")
if "$venv/bin/python" -c "import importlib.metadata as m; m.version('opencv-python')" 2>/dev/null; then
  "${pip[@]}" uninstall -y opencv-python
fi
"${pip[@]}" install --force-reinstall --no-deps "opencv-python-headless==$headless"
"$venv/bin/fp-adapter" doctor
