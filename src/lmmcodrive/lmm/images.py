"""The images a model sees: BEVs framed on what matters, PNG data URLs, and a key of what each image shows.

A whole-map BEV of a big town leaves each car a few pixels wide (Town04 at 768 px: about 0.8 px/m, a car 4 px
long). A decision's BEV is instead framed on its subjects (scheduling: the free vehicles and the pending requests;
graph evolution: every planning vehicle) with a margin. The frame is a square whose side is the next step of a
ladder (``frame_min * 1.25^k``) above the extent, centred on the extent snapped to an eighth of the side, so that
consecutive decisions mostly share a frame and its cached static layer. When the subjects spread wider than one
legible image (``image_size / min_scale`` metres), they are split into tiles: a grid of cells of that side over the
extent, each non-empty cell framed on its own subjects, at most ``max_images`` of them (the cells grow by 1.25
until they fit); each tile is one image. Where a frame would cover the whole map, the map view is used.
``frame_text`` says in words what each image covers and what lies outside all of them.

The record/replay cache is keyed by the *data* an image was drawn from (``image_key``), not its PNG bytes, which
differ between machines with other fonts or library versions.
"""

from __future__ import annotations

import base64
import hashlib
import io
import math
import struct
from dataclasses import dataclass

import numpy as np
from PIL import Image

from lmmcodrive.render.bev import BEVConfig, BEVRenderer
from lmmcodrive.snapshot import WorldSnapshot


@dataclass(frozen=True)
class Frame:
    """The square a BEV shows: ``center`` [m], ``side`` [m]; ``whole_map``: the map view was used."""

    center: tuple[float, float]
    side: float
    whole_map: bool


def _subjects(snap: WorldSnapshot, variant: str) -> np.ndarray:
    if variant != "schedule":
        return snap.centres
    free = snap.centres[snap.status == 0]
    return np.concatenate([free, snap.request_xy]) if len(snap.request_xy) else free


def _ladder_frame(xy: np.ndarray, margin: float, minimum: float, map_frame: Frame) -> Frame:
    lo, hi = xy.min(axis=0) - margin, xy.max(axis=0) + margin
    need = max(float(np.max(hi - lo)), minimum)
    k = max(0, math.ceil(math.log(need / minimum, 1.25) - 1e-9))
    side = minimum * 1.25**k
    if side >= map_frame.side:
        return map_frame
    grid = side / 8.0
    centre = 0.5 * (lo + hi)
    snapped = np.round(centre / grid) * grid
    if np.any(lo < snapped - side / 2) or np.any(hi > snapped + side / 2):  # snapping must not cut anything off
        snapped = centre
    return Frame((float(snapped[0]), float(snapped[1])), float(side), False)


def choose_frames(
    snap: WorldSnapshot,
    margin: float,
    minimum: float,
    variant: str = "schedule",
    max_side: float = np.inf,
    max_images: int = 1,
) -> list[Frame]:
    """The frames (one per image) covering the decision's subjects with ``margin`` [m]; tiles of at most
    ``max_side`` metres (growing until there are at most ``max_images``) when one frame would be wider."""
    xmin, ymin, xmax, ymax = snap.network.bounds
    whole = Frame((0.5 * (xmin + xmax), 0.5 * (ymin + ymax)), max(xmax - xmin, ymax - ymin) + 16.0, True)
    xy = _subjects(snap, variant)
    if len(xy) == 0:
        xy = snap.centres
    if len(xy) == 0:
        return [whole]
    one = _ladder_frame(xy, margin, minimum, whole)
    if one.side <= max_side or (one.whole_map and max_images <= 1):
        return [one]
    cell = max(max_side - 2 * margin, minimum)
    lo = xy.min(axis=0)
    while True:
        index = np.floor((xy - lo) / cell).astype(int)
        cells = sorted({tuple(k) for k in index.tolist()}, key=lambda k: (-k[1], k[0]))  # north-west first
        if len(cells) <= max_images:
            break
        cell *= 1.25
    frames = [_ladder_frame(xy[(index == np.array(k)).all(axis=1)], margin, minimum, whole) for k in cells]
    if any(f.whole_map for f in frames):
        return [whole]
    return frames


def choose_frame(snap: WorldSnapshot, margin: float, minimum: float, variant: str = "schedule") -> Frame:
    """The one frame covering the decision's subjects (whatever its scale)."""
    return choose_frames(snap, margin, minimum, variant)[0]


def bev_config(frame: Frame, size: int, variant: str) -> BEVConfig:
    """The renderer settings for ``frame`` at ``size`` px."""
    font = max(11, size // 56)
    if frame.whole_map:
        return BEVConfig(width=size, height=size, view="map", variant=variant, font_size=font)
    return BEVConfig(
        width=size, height=size, view="frame", window=frame.side, center=frame.center, variant=variant, font_size=font
    )


def frame_text(frames: list[Frame], snap: WorldSnapshot, variant: str = "schedule") -> str:
    """What each image covers, and which vehicles or requests fall outside all of them."""
    if len(frames) == 1 and frames[0].whole_map:
        return "The image shows the whole map."

    def inside(p) -> bool:
        return any(abs(p[0] - f.center[0]) <= f.side / 2 and abs(p[1] - f.center[1]) <= f.side / 2 for f in frames)

    parts = []
    for k, f in enumerate(frames):
        cx, cy, h = f.center[0], f.center[1], f.side / 2
        name = "The image" if len(frames) == 1 else f"Image {k + 1}"
        parts.append(
            f"{name} shows a {f.side:.0f} m square of the map, x from {cx - h:.0f} to {cx + h:.0f} m and y from "
            f"{cy - h:.0f} to {cy + h:.0f} m."
        )
    outside = [f"V{int(v)}" for v, c in zip(snap.vehicle_ids, snap.centres, strict=True) if not inside(c)]
    if variant == "schedule":
        outside += [f"R{int(r)}" for r, p in zip(snap.request_ids, snap.request_xy, strict=True) if not inside(p)]
    where = "it" if len(frames) == 1 else "every image"
    parts.append(
        f"{', '.join(outside)} lie outside {where} (see the text)." if outside else "Everything listed is in view."
    )
    return " ".join(parts)


def render_frame(renderer: BEVRenderer, snap: WorldSnapshot, frame: Frame, size: int, variant: str) -> np.ndarray:
    return renderer.render(snap, bev_config(frame, size, variant))[0]


def framed_images(snap: WorldSnapshot, lmm, renderer: BEVRenderer, variant: str):
    """The frames of a decision (``lmm``: the ``LMMConfig``) and its images as (PNG bytes, image key) pairs."""
    frames = choose_frames(
        snap, lmm.frame_margin, lmm.frame_min, variant, lmm.image_size / lmm.min_scale, lmm.max_images
    )
    images = [
        (
            png_bytes(render_frame(renderer, snap, f, lmm.image_size, variant)),
            image_key(snap, f, lmm.image_size, variant),
        )
        for f in frames
    ]
    return frames, images


#: Colours of the palette PNGs sent to the model. A BEV has a handful of flat colours and their anti-aliased
#: edges: a 128-colour palette (fast octree) looks the same, encodes in a third of the time of RGB and is about a
#: quarter of the size (docs/performance.md).
PALETTE = 128


def image_tokens(png: bytes, detail: str = "auto") -> int:
    """What an image costs in prompt tokens by OpenAI's documented rule: 85 with ``detail: low``, else 85 plus 170
    per 512 px tile once scaled to fit 2048 px and its shorter side to 768 px (other servers count their own way;
    this is the estimate the prompt budget, ``lmm.prompt_budget``, is kept by)."""
    if detail == "low":
        return 85
    width, height = struct.unpack(">II", png[16:24])  # the PNG header's IHDR chunk
    scale = min(1.0, 2048 / max(width, height))
    width, height = width * scale, height * scale
    scale = min(1.0, 768 / min(width, height))
    width, height = width * scale, height * scale
    return 85 + 170 * math.ceil(width / 512) * math.ceil(height / 512)


def png_bytes(image: np.ndarray) -> bytes:
    """``(H, W, 3)`` uint8 -> PNG bytes with a ``PALETTE``-colour palette."""
    buf = io.BytesIO()
    Image.fromarray(image).quantize(colors=PALETTE, method=Image.Quantize.FASTOCTREE).save(
        buf, format="PNG", compress_level=1
    )
    return buf.getvalue()


def data_url(png: bytes) -> str:
    return "data:image/png;base64," + base64.b64encode(png).decode("ascii")


def _digest(h, array, decimals: int = 3) -> None:
    a = np.asarray(array, dtype=float)
    h.update(str(a.shape).encode())
    h.update(np.round(np.nan_to_num(a, nan=1e18), decimals).astype("<f8").tobytes())


def image_key(snap: WorldSnapshot, frame: Frame, size: int, variant: str) -> str:
    """Hex digest of everything the image is drawn from (map identity, frame, size, variant, vehicles, requests,
    targets, planned paths, groups), with positions rounded to a millimetre."""
    h = hashlib.sha256()
    net = snap.network
    h.update(f"{net.name}|{len(net.segments)}|{variant}|{size}|{frame.whole_map}".encode())
    _digest(h, net.bounds)
    _digest(h, [*frame.center, frame.side])
    _digest(h, snap.vehicle_ids, 0)
    _digest(h, snap.x)
    _digest(h, snap.status, 0)
    _digest(h, [snap.vehicle_length, snap.vehicle_width, snap.center_offset])
    if variant == "schedule":
        _digest(h, snap.target_xy)
        _digest(h, snap.destination_xy)
        _digest(h, snap.request_ids, 0)
        _digest(h, snap.request_xy)
    else:
        _digest(h, snap.planned_xy if snap.planned_xy is not None else np.zeros(0))
        _digest(h, snap.groups if snap.groups is not None else np.zeros(0), 0)
    return h.hexdigest()
