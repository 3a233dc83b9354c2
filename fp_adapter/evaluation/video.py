"""Per-trial videos of an evaluation: annotated frames and an atomic mp4 writer (OpenCV)."""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from fp_adapter.atomic_io import atomic_write_with

__all__ = ["annotate", "write_video"]


def annotate(rgb: np.ndarray, line1: str, line2: str = "") -> np.ndarray:
    """A copy of the uint8 RGB frame ``rgb`` (H, W, 3) with two lines of status text on a dark
    band at the top."""
    import cv2

    img = np.ascontiguousarray(rgb[..., :3], dtype=np.uint8).copy()
    h = 30 if line2 else 16
    img[:h] = (0.35 * img[:h]).astype(np.uint8)
    for i, text in enumerate((line1, line2)):
        if text:
            cv2.putText(img, text, (4, 12 + 14 * i), cv2.FONT_HERSHEY_SIMPLEX, 0.38,
                        (255, 255, 255), 1, cv2.LINE_AA)
    return img


def write_video(path: str | os.PathLike, frames: Sequence[np.ndarray] | np.ndarray,
                fps: float = 15.0) -> Path:
    """Write uint8 RGB ``frames`` (N, H, W, 3) as an mp4 (codec mp4v) at ``fps``, atomically
    (a temporary file renamed into place); raises ``ValueError`` for no frames or mixed sizes and
    ``RuntimeError`` when OpenCV cannot encode."""
    import cv2

    frames = np.asarray(frames)
    if frames.ndim != 4 or frames.shape[0] == 0 or frames.shape[-1] != 3:
        raise ValueError(f"{path}: frames must be (N>0, H, W, 3) uint8, got {frames.shape}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    h, w = frames.shape[1:3]

    def encode(tmp: Path) -> None:
        vw = cv2.VideoWriter(str(tmp), cv2.VideoWriter_fourcc(*"mp4v"), float(fps), (w, h))
        if not vw.isOpened():
            raise RuntimeError(f"{path}: OpenCV cannot open an mp4v writer")
        try:
            for fr in frames:
                vw.write(cv2.cvtColor(fr.astype(np.uint8), cv2.COLOR_RGB2BGR))
        finally:
            vw.release()
        if not tmp.is_file() or tmp.stat().st_size == 0:
            raise RuntimeError(f"{path}: OpenCV wrote an empty video")

    return atomic_write_with(path, encode, suffix=".mp4")  # OpenCV picks the container by suffix
