"""Rollout videos: frames (T, H, W, 3) uint8 -> an h264 mp4, written atomically.

There is no system ffmpeg here; the imageio-ffmpeg wheel ships a static binary and mediapy
has to be pointed at it. Reading back uses imageio-ffmpeg too: mediapy.read_video passes an
option ('-vsync') that this ffmpeg no longer accepts.
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from .files import atomic_path


def _mediapy():
    import imageio_ffmpeg
    import mediapy
    mediapy.set_ffmpeg(imageio_ffmpeg.get_ffmpeg_exe())
    return mediapy


def check_frames(frames, where: str = "frames") -> np.ndarray:
    """A (T, H, W, 3) uint8 array with T >= 1 and even H, W (h264 needs even sizes)."""
    f = np.asarray(frames)
    if f.ndim != 4 or f.shape[-1] != 3 or f.shape[0] < 1:
        raise ValueError(f"{where}: expected shape (T>=1, H, W, 3), got {f.shape}")
    if f.dtype != np.uint8:
        raise ValueError(f"{where}: expected dtype uint8, got {f.dtype}")
    if f.shape[1] % 2 or f.shape[2] % 2:
        raise ValueError(f"{where}: h264 needs even height and width, got {f.shape[1]}x{f.shape[2]}")
    return f


def write_video(path: str | os.PathLike, frames, fps: float = 30) -> Path:
    """Write `frames` as an mp4 at `path` (atomically: a crash never leaves half a file)."""
    path = Path(path)
    frames = check_frames(frames, str(path))
    if not fps > 0:
        raise ValueError(f"{path}: fps must be positive, got {fps}")
    if path.suffix.lower() != ".mp4":
        raise ValueError(f"{path}: write_video writes .mp4 files")
    mediapy = _mediapy()
    with atomic_path(path) as tmp:
        tmp_mp4 = tmp.with_suffix(".mp4")  # ffmpeg picks the container from the file name
        try:
            mediapy.write_video(tmp_mp4, frames, fps=fps)
            os.replace(tmp_mp4, tmp)
        finally:
            if tmp_mp4.exists():
                tmp_mp4.unlink()
    return path


def read_video(path: str | os.PathLike) -> np.ndarray:
    """(T, H, W, 3) uint8 frames of an mp4 (for tests and notebooks)."""
    import imageio_ffmpeg
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: video not found")
    reader = imageio_ffmpeg.read_frames(str(path))
    meta = next(reader)
    w, h = meta["size"]
    frames = [np.frombuffer(b, np.uint8).reshape(h, w, 3) for b in reader]
    if not frames:
        raise ValueError(f"{path}: no frames")
    return np.stack(frames)


def tile(frames_list, cols: int | None = None) -> np.ndarray:
    """Several episodes side by side in one video: pad each to the longest by repeating its
    last frame (an episode that ended at success holds its final pose), then grid them."""
    clips = [check_frames(f, f"clip {i}") for i, f in enumerate(frames_list)]
    if not clips:
        raise ValueError("tile: no clips")
    if len({c.shape[1:] for c in clips}) != 1:
        raise ValueError(f"tile: clips differ in frame size: {[c.shape[1:] for c in clips]}")
    T = max(len(c) for c in clips)
    clips = [np.concatenate([c, np.repeat(c[-1:], T - len(c), 0)]) for c in clips]
    cols = cols or int(np.ceil(np.sqrt(len(clips))))
    rows = int(np.ceil(len(clips) / cols))
    blank = np.zeros_like(clips[0])
    clips += [blank] * (rows * cols - len(clips))
    grid = [np.concatenate(clips[r * cols:(r + 1) * cols], axis=2) for r in range(rows)]
    return np.concatenate(grid, axis=1)
