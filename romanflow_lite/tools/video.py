"""Rollout videos: frames (T, H, W, 3) uint8 -> an h264 mp4, written atomically.

There is no system ffmpeg here; the imageio-ffmpeg wheel ships a static binary and mediapy
has to be pointed at it. Reading back uses imageio-ffmpeg too: mediapy.read_video passes an
option ('-vsync') that this ffmpeg no longer accepts.

Notebook 07's rollout videos: `record_episode` plays one held-out layout through the evaluation
harness (`sim/rollout.py`) with frames, `write_comparison` writes the stages of one task side by
side, each panel titled with its stage and outcome.
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..base.files import atomic_path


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


# ----------------------------------------------------------------------------- labelled clips

OK_COLOUR, FAIL_COLOUR, TEXT_COLOUR = (90, 220, 90), (240, 90, 80), (255, 255, 255)


def text_bar(width: int, lines, colours=None, line_px: int | None = None) -> np.ndarray:
    """A black (h, width, 3) uint8 strip with one line of text per entry of `lines` (h even,
    so the stacked frame stays h264-sized). The font scales with the panel width."""
    from PIL import Image, ImageDraw, ImageFont

    lines = [str(s) for s in lines]
    colours = list(colours or [TEXT_COLOUR] * len(lines))
    if len(colours) != len(lines):
        raise ValueError(f"text_bar: {len(lines)} lines but {len(colours)} colours")
    size = line_px or max(9, width // 16)
    height = 2 * ((len(lines) * (size + 3) + 4 + 1) // 2)
    img = Image.new("RGB", (width, height))
    draw = ImageDraw.Draw(img)
    font = ImageFont.load_default(size=size)
    for k, (text, colour) in enumerate(zip(lines, colours)):
        draw.text((4, 2 + k * (size + 3)), text, fill=tuple(colour), font=font)
    return np.asarray(img, dtype=np.uint8)


def annotate(frames, lines, colours=None, line_px: int | None = None) -> np.ndarray:
    """The clip with a text strip stacked above every frame (the picture itself is untouched)."""
    f = check_frames(frames, "annotate")
    bar = text_bar(f.shape[2], lines, colours, line_px)
    return np.concatenate([np.broadcast_to(bar, (len(f),) + bar.shape), f], axis=1)


def side_by_side(clips) -> np.ndarray:
    """Clips in one row, left to right, each held on its last frame until the longest ends."""
    clips = list(clips)
    return tile(clips, cols=len(clips))


# ----------------------------------------------------------------------------- rollout videos

@dataclass
class Episode:
    """One recorded episode: frames (steps + 1, H, W, 3), from the reset to the last step."""

    task: str
    layout: int
    frames: np.ndarray
    success: bool
    steps: int

    def outcome(self) -> str:
        return f"success at step {self.steps}" if self.success else f"no success in {self.steps} steps"


def record_episode(policy, task: str, layout: int, chunk: int, env, seed: int = 0,
                   max_steps: int | None = None) -> Episode:
    """Play one episode of `task` on held-out layout `layout` with the evaluation harness (the
    same chunk execution and success rule as every results table) and keep its frames.

    env: a TaskEnv of `task` built with render=True (reused across policies, so every stage
    plays the same layout in the same simulator)."""
    from ..sim import rollout

    if not getattr(env, "render_enabled", False):
        raise ValueError(f"record_episode: the {task} env was built with render=False")
    run = rollout.evaluate(policy, [task], 1, goal_ids=[layout], seed=seed, chunk=chunk, render=True,
                           envs={task: [env]}, progress=False, max_steps=max_steps)
    (ep,) = run.episodes
    return Episode(task=ep["task"], layout=int(layout), frames=run.frames[(ep["task"], 0)],
                   success=ep["success"], steps=ep["steps"])


def one_episode_expert(record, task: str, seed: int = 0):
    """A scripted expert as a rollout policy for a single episode in a single env: chunk 1.
    robosuite's experts keep a phase, so each needs a fresh reset per episode (which the
    memoryless `record.expert_policy` of MetaWorld does not)."""
    if record.expert_policy is not None:
        return record.expert_policy([task])
    expert = record.make_expert(task)
    expert.reset(seed)

    def policy(obs, task_ids):
        if len(obs) != 1:
            raise ValueError(f"one_episode_expert: plays one env, got {len(obs)} observations")
        return expert.act(obs[0])[None, None]
    return policy


def comparison_frames(episodes, title: str | None = None) -> np.ndarray:
    """{stage label: Episode} of one task and layout -> one clip, stages side by side, each
    panel titled with its stage and its outcome (green: success, red: none), and `title`
    (task, layout) across the top."""
    episodes = dict(episodes)
    if not episodes:
        raise ValueError("comparison_frames: no episodes")
    layouts = {(e.task, e.layout) for e in episodes.values()}
    if len(layouts) != 1:
        raise ValueError(f"comparison_frames: the stages played different tasks or layouts {sorted(layouts)}")
    panels = [annotate(e.frames, [label, e.outcome()], [TEXT_COLOUR, OK_COLOUR if e.success else FAIL_COLOUR])
              for label, e in episodes.items()]
    frames = side_by_side(panels)
    if title is None:
        return frames
    return annotate(frames, [title], line_px=max(9, frames.shape[2] // (16 * len(panels))))


def write_comparison(path: str | os.PathLike, episodes, fps: float = 30, title: str | None = None) -> dict:
    """Write the side-by-side clip of `episodes` as an mp4; return what a table row needs."""
    frames = comparison_frames(episodes, title)
    write_video(path, frames, fps=fps)
    first = next(iter(episodes.values()))
    return dict(path=str(path), task=first.task, layout=first.layout, frames=len(frames),
                height=frames.shape[1], width=frames.shape[2], fps=fps,
                success={label: e.success for label, e in episodes.items()},
                steps={label: e.steps for label, e in episodes.items()})
