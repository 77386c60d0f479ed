"""Animations of BEV frames (imageio): GIF, or MP4 through the ffmpeg that imageio-ffmpeg ships."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path

import imageio.v2 as imageio

from lmmcodrive.errors import ConfigError
from lmmcodrive.files import atomic_path
from lmmcodrive.render.bev import BEVConfig, BEVRenderer
from lmmcodrive.snapshot import WorldSnapshot


def write_animation(
    frames: Sequence[WorldSnapshot],
    path: str | Path,
    config: BEVConfig | None = None,
    fps: int = 10,
    on_frame: Callable[[int], None] | None = None,
) -> Path:
    """Render ``frames`` and write them to ``path`` (``.gif`` or ``.mp4``); returns the path. ``config`` defaults
    to 640 x 640 frames of the whole map. The file is written under a temporary name and renamed when complete,
    so a failed render never replaces a good animation."""
    config = config or BEVConfig(width=640, height=640)
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in (".gif", ".mp4"):
        raise ConfigError(f"{path}: an animation is a .gif or .mp4 file, not {suffix or 'one without extension'}")
    if not 1 <= fps <= 100:
        raise ConfigError(f"fps: must be in 1..100, got {fps}")
    renderer = BEVRenderer()
    if suffix == ".gif":
        # Pillow writes the GIF from frames quantised by its fast octree: imageio's writer let Pillow's median cut
        # take 13 ms of a 360 px frame's 28 (for no difference one sees in a BEV's flat colours), and it held every
        # frame as RGB until the end (a third of that as palette images here)
        from PIL import Image

        paletted = []
        for k, frame in enumerate(frames):
            rgb = Image.fromarray(renderer.render(frame, config)[0])
            paletted.append(rgb.quantize(256, method=Image.Quantize.FASTOCTREE))
            if on_frame is not None:
                on_frame(k)
        if not paletted:
            raise ConfigError(f"{path}: no frames to animate")
        with atomic_path(path) as tmp:
            paletted[0].save(tmp, format="GIF", save_all=True, append_images=paletted[1:],
                             duration=round(1000.0 / fps), loop=0)  # fmt: skip
        return path
    with atomic_path(path) as tmp, imageio.get_writer(tmp, fps=fps, macro_block_size=1) as writer:
        for k, frame in enumerate(frames):
            writer.append_data(renderer.render(frame, config)[0])
            if on_frame is not None:
                on_frame(k)
    return path
