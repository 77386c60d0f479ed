"""Animations of BEV frames (imageio): GIF, or MP4 through the ffmpeg that imageio-ffmpeg ships."""

from __future__ import annotations

import struct
from collections.abc import Callable, Sequence
from pathlib import Path

import imageio.v2 as imageio
import numpy as np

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
        # Every frame is mapped onto one palette (``gif_palette``, of the first frame) and written as the box of
        # pixels that changed since the frame before (``GifFrames``): imageio's writer let Pillow's median cut
        # take 13 ms of a 360 px frame's 28, and a palette of each frame's own (the fast octree) 1.4 ms of it,
        # where mapping onto a palette made once takes 0.3 ms; one palette also keeps a colour from shifting
        # between frames. Frames are kept as palette indices, a third of their RGB size.
        gif = None
        for k, frame in enumerate(frames):
            rgb = renderer.render(frame, config)[0]
            if gif is None:
                gif = GifFrames(gif_palette(rgb), fps)
            gif.add(k, gif.indices(rgb), k - 1 if k else None)
            if on_frame is not None:
                on_frame(k)
        if gif is None:
            raise ConfigError(f"{path}: no frames to animate")
        gif.save(path, range(len(gif.frames)))
        return path
    with atomic_path(path) as tmp, imageio.get_writer(tmp, fps=fps, macro_block_size=1) as writer:
        for k, frame in enumerate(frames):
            writer.append_data(renderer.render(frame, config)[0])
            if on_frame is not None:
                on_frame(k)
    return path


#: How far [RGB levels] a blended colour of the palette keeps from every flat one (``gif_palette``).
_FLAT_APART = 16.0
#: The palette index that no frame's pixel takes: a delta frame's pixels that did not change (transparent, so that
#: the frame before shows through; long runs of it compress well).
TRANSPARENT = 255


def gif_palette(first: np.ndarray):
    """One palette (a Pillow ``P`` image of at most ``TRANSPARENT`` colours) for every frame of an animation, from
    its first rendered frame ``first: (H, W, 3)``: the colours the renderer paints flat, exactly
    (``bev.FLAT_COLOURS``, whichever frame shows them), then the fast octree's colours of the first frame (the
    blends of labels and anti-aliased edges; a later frame's blend takes the nearest). Known from the first frame,
    the palette lets each frame be written as it comes (``GifFrames``)."""
    from PIL import Image

    flat: list[tuple[int, int, int]] = []
    for c in FLAT_COLOURS:  # the BEV's named colours first; a group's colour that close to one is left to it
        if all(np.linalg.norm(np.subtract(c, f)) >= _FLAT_APART for f in flat):
            flat.append(c)
    octree = Image.fromarray(first).quantize(TRANSPARENT - len(flat), method=Image.Quantize.FASTOCTREE)
    colours = np.asarray(octree.getpalette()[: 3 * (TRANSPARENT - len(flat))]).reshape(-1, 3)
    # Pillow maps a pixel to its palette through a cache of colour boxes, which can pick an entry a few levels
    # off over an exact one: blends that close to a flat colour are left to it, so that it comes out exact
    apart = np.linalg.norm(colours[:, None, :] - np.asarray(flat)[None], axis=-1).min(axis=1) >= _FLAT_APART
    for c in map(tuple, colours[apart].tolist()):
        if c not in flat:
            flat.append(c)
    palette = Image.new("P", (1, 1))
    palette.putpalette([v for c in flat[:TRANSPARENT] for v in c])
    return palette


class GifFrames:
    """An animated GIF built frame by frame: each frame's palette indices (``indices``) are encoded as soon as it
    comes, against the frame that will be shown before it (``add``), and ``save`` writes the header, the frames
    asked for and the trailer. A frame is the box of pixels that differ from the frame before, the unchanged ones
    inside it ``TRANSPARENT`` (what Pillow's own writer does with ``optimize``); a frame equal to the one before
    is one transparent pixel, so that the animation keeps one frame per round. A frame encoded against another
    predecessor than the one it ends up after is encoded again (``chain``, and ``save``)."""

    def __init__(self, palette, fps: int) -> None:
        self.palette = palette
        self.delay = round(1000.0 / fps)  # ms (the file keeps hundredths of a second)
        self.frames: dict[int, np.ndarray] = {}  # frame number -> palette indices (H, W)
        self.encoded: dict[int, tuple[int | None, bytes]] = {}  # frame number -> (its predecessor, its bytes)

    def indices(self, rgb: np.ndarray) -> np.ndarray:
        """A rendered frame ``(H, W, 3)`` mapped onto the palette: ``(H, W)`` uint8 indices."""
        from PIL import Image

        out = np.asarray(Image.fromarray(rgb).quantize(palette=self.palette, dither=Image.Dither.NONE))
        if out.max(initial=0) >= TRANSPARENT:  # the palette has fewer colours: Pillow never maps beyond them
            raise ValueError("a frame mapped onto the transparent index")
        return out

    def add(self, k: int, frame: np.ndarray, before: int | None) -> None:
        """Keep frame ``k`` and encode it after frame ``before`` (None: it is the first)."""
        self.frames[k] = frame
        self.encoded[k] = (before, self._encode(k, before))

    def chain(self, shown) -> None:
        """Encode again each of the frames ``shown`` (in order; each kept) that was encoded after another frame
        than the one before it there."""
        for j, k in enumerate(shown):
            before = shown[j - 1] if j else None
            if self.encoded.get(k, (-1,))[0] != before:
                self.encoded[k] = (before, self._encode(k, before))

    def save(self, path: Path, shown) -> None:
        """Write the frames ``shown`` (frame numbers, in order; each kept) as the GIF ``path``, atomically."""
        shown = list(shown)
        if not shown:
            raise ConfigError(f"{path}: no frames to animate")
        first = self.frames[shown[0]]
        rgb = self.palette.getpalette()[: 3 * TRANSPARENT]
        chunks = [
            b"GIF89a",
            struct.pack("<HHBBB", first.shape[1], first.shape[0], 0xF7, 0, 0),  # a global table of 256 colours
            bytes(rgb) + bytes(768 - len(rgb)),
            b"!\xff\x0bNETSCAPE2.0\x03\x01\x00\x00\x00",  # loop for ever
        ]
        self.chain(shown)
        chunks += [self.encoded[k][1] for k in shown]
        chunks.append(b";")
        with atomic_path(path) as tmp:
            Path(tmp).write_bytes(b"".join(chunks))

    def _encode(self, k: int, before: int | None) -> bytes:
        from PIL import GifImagePlugin, Image

        frame = self.frames[k]
        params = {"duration": self.delay, "disposal": 1}  # 1: the frame stays, the next is drawn over it
        if before is None:
            box, crop = (0, 0), frame
        else:
            changed = frame != self.frames[before]
            rows, cols = np.flatnonzero(changed.any(axis=1)), np.flatnonzero(changed.any(axis=0))
            params["transparency"] = TRANSPARENT
            if not len(rows):  # the same picture: one transparent pixel
                box, crop = (0, 0), np.full((1, 1), TRANSPARENT, dtype=np.uint8)
            else:
                window = (slice(rows[0], rows[-1] + 1), slice(cols[0], cols[-1] + 1))
                crop = np.where(changed[window], frame[window], np.uint8(TRANSPARENT))
                box = (int(cols[0]), int(rows[0]))
        return b"".join(GifImagePlugin.getdata(Image.fromarray(np.ascontiguousarray(crop)), offset=box, **params))
