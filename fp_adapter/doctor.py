"""Environment checks: versions, the ``cv2`` distribution, SAPIEN's render device.

``sapien`` declares a dependency on ``opencv-python`` (the GUI build) while fp_adapter wants
``opencv-python-headless``; both install a ``cv2`` package into the same folder, so whichever was
written last wins file by file. SAPIEN is therefore the optional extra ``[sapien]``: a plain
``pip install`` of fp_adapter (or of a plug-in package that depends on it) never pulls
``opencv-python``. ``scripts/install.sh`` installs the extra, then removes ``opencv-python`` and
reinstalls the headless build; :func:`cv2_status` verifies the result (``pip check`` will list
sapien's unmet ``opencv-python`` requirement: that is the deliberate choice).
"""

from __future__ import annotations

import importlib.metadata as md
import sys

__all__ = ["cv2_status", "sapien_render_device", "report"]


def _version(dist: str) -> str | None:
    try:
        return md.version(dist)
    except md.PackageNotFoundError:
        return None


def cv2_status() -> dict:
    """Which OpenCV distribution owns ``cv2``, and whether it imports and has no GUI backend."""
    out: dict = {"opencv-python-headless": _version("opencv-python-headless"),
                 "opencv-python": _version("opencv-python")}
    try:
        import cv2

        info = cv2.getBuildInformation()
        gui = next((ln.split(":", 1)[1].strip() for ln in info.splitlines()
                    if ln.strip().startswith("GUI:")), "unknown")
        out.update(imported=True, version=cv2.__version__, gui=gui, path=cv2.__file__)
    except Exception as exc:  # noqa: BLE001 - reported, not raised
        out.update(imported=False, error=f"{type(exc).__name__}: {exc}")
    out["ok"] = bool(out.get("imported") and out["opencv-python-headless"]
                     and out["opencv-python"] is None)
    return out


def sapien_render_device() -> dict:
    """Whether SAPIEN can create its own (Vulkan) renderer here; the mirror path is used if not.
    SAPIEN is the optional extra ``[sapien]``: without it only the PyBullet backend runs (not a
    failure of the installation)."""
    if _version("sapien") is None:
        return {"available": False, "installed": False,
                "reason": "sapien not installed (optional: bash scripts/install.sh)"}
    try:
        import sapien

        sapien.render.RenderSystem()
        return {"available": True}
    except Exception as exc:  # noqa: BLE001
        return {"available": False, "reason": f"{type(exc).__name__}: {str(exc)[:160]}"}


def report() -> dict:
    """Everything ``fp-adapter doctor`` prints."""
    dists = ["fp-adapter", "numpy", "torch", "pybullet", "sapien", "pin", "toppra", "ruckig",
             "pluggy", "numba", "click"]
    return {"python": sys.version.split()[0], "versions": {d: _version(d) for d in dists},
            "cv2": cv2_status(), "sapien_render": sapien_render_device()}
