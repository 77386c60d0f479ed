"""Animations of BEV frames (imageio): GIF, or MP4 through the ffmpeg that imageio-ffmpeg ships."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path

import imageio.v2 as imageio

from lmmcodrive.render.bev import BEVConfig, BEVRenderer
from lmmcodrive.sim.snapshot import WorldSnapshot


def write_animation(
    frames: Sequence[WorldSnapshot],
    path: str | Path,
    config: BEVConfig | None = None,
    fps: int = 10,
    on_frame: Callable[[int], None] | None = None,
) -> Path:
    """Render ``frames`` and write them to ``path`` (``.gif`` or ``.mp4``); returns the path. ``config`` defaults
    to 640 x 640 frames of the whole map."""
    config = config or BEVConfig(width=640, height=640)
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in (".gif", ".mp4"):
        raise ValueError(f"animation format must be .gif or .mp4, not {suffix or 'none'}")
    renderer = BEVRenderer()
    kwargs = {"duration": 1000.0 / fps, "loop": 0} if suffix == ".gif" else {"fps": fps, "macro_block_size": 1}
    with imageio.get_writer(path, **kwargs) as writer:
        for k, frame in enumerate(frames):
            writer.append_data(renderer.render(frame, config)[0])
            if on_frame is not None:
                on_frame(k)
    return path
