"""Animations of BEV frames (imageio): GIF, or MP4 through the ffmpeg that imageio-ffmpeg ships."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path

import imageio.v2 as imageio

from lmmcodrive.errors import ConfigError
from lmmcodrive.files import atomic_path
from lmmcodrive.render.bev import FLAT_COLOURS, BEVConfig, BEVRenderer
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
        # Pillow writes the GIF, every frame mapped onto one palette (``_gif_palette``): imageio's writer let
        # Pillow's median cut take 13 ms of a 360 px frame's 28, and a palette of each frame's own (the fast
        # octree) 1.4 ms of it, where mapping onto a palette made once takes 0.3 ms; one palette also keeps a
        # colour from shifting between frames. Frames are kept as palette images, a third of their RGB size.
        from PIL import Image

        palette, paletted = None, []
        for k, frame in enumerate(frames):
            rgb = renderer.render(frame, config)[0]
            if palette is None:
                picks = palette_picks(len(frames)) if isinstance(frames, Sequence) else [0]
                palette = gif_palette([rgb] + [renderer.render(frames[j], config)[0] for j in picks if j > 0])
            paletted.append(Image.fromarray(rgb).quantize(palette=palette, dither=Image.Dither.NONE))
            if on_frame is not None:
                on_frame(k)
        save_gif(paletted, path, fps)
        return path
    with atomic_path(path) as tmp, imageio.get_writer(tmp, fps=fps, macro_block_size=1) as writer:
        for k, frame in enumerate(frames):
            writer.append_data(renderer.render(frame, config)[0])
            if on_frame is not None:
                on_frame(k)
    return path


#: How far [RGB levels] a blended colour of the palette keeps from every flat one (``_gif_palette``).
_FLAT_APART = 16.0


def save_gif(paletted: list, path: Path, fps: int) -> None:
    """Write Pillow palette images (one palette, ``gif_palette``) as the GIF ``path``, atomically."""
    if not paletted:
        raise ConfigError(f"{path}: no frames to animate")
    with atomic_path(path) as tmp:
        paletted[0].save(tmp, format="GIF", save_all=True, append_images=paletted[1:],
                         duration=round(1000.0 / fps), loop=0)  # fmt: skip


def palette_picks(n: int, samples: int = 12) -> list[int]:
    """The frames, of ``n``, whose colours make an animation's palette (``gif_palette``): the first and up to
    ``samples`` spread over the rest, side by side (what labels and anti-aliased edges blend)."""
    import numpy as np

    if n <= 1:
        return [0]
    return [int(k) for k in np.unique(np.linspace(0, n - 1, min(samples, n)).round().astype(int))]


def gif_palette(tiles: list):
    """One palette (a Pillow ``P`` image) for every frame of an animation, of rendered frames ``tiles``
    (``palette_picks``, the first one first): the colours the renderer paints flat, exactly (``bev.COLOURS``), then
    the fast octree's colours of the tiles."""
    import numpy as np
    from PIL import Image

    flat: list[tuple[int, int, int]] = []
    for c in FLAT_COLOURS:  # the BEV's named colours first; a group's colour that close to one is left to it
        if all(np.linalg.norm(np.subtract(c, f)) >= _FLAT_APART for f in flat):
            flat.append(c)
    octree = Image.fromarray(np.concatenate(tiles, axis=1)).quantize(256 - len(flat), method=Image.Quantize.FASTOCTREE)
    colours = np.asarray(octree.getpalette()[: 3 * (256 - len(flat))]).reshape(-1, 3)
    # Pillow maps a pixel to its palette through a cache of colour boxes, which can pick an entry a few levels
    # off over an exact one: blends that close to a flat colour are left to it, so that it comes out exact
    apart = np.linalg.norm(colours[:, None, :] - np.asarray(flat)[None], axis=-1).min(axis=1) >= _FLAT_APART
    for c in map(tuple, colours[apart].tolist()):
        if c not in flat:
            flat.append(c)
    palette = Image.new("P", (1, 1))
    palette.putpalette([v for c in flat[:256] for v in c])
    return palette
