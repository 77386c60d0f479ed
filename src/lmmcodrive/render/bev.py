"""Bird's-eye-view (BEV) raster images of a ``WorldSnapshot`` (DESIGN §6), headless with Pillow.

Static layer (once per map and scale, cached): road surface, lane markings drawn by type and colour from the map
(solid, broken 3 m / 3 m, double), lane centrelines. Dynamic layer (every frame): each CAV as an oriented rectangle
with a nose line and an id label ``V<id>`` (green free, blue assigned, yellow occupied); in the scheduling variant
each pending request as a red square labelled ``R<id>``, pick-up targets of assigned cars as blue outlines, and the
destination of each occupied car as a yellow diamond labelled ``D<id>``; in the graph-evolution variant headings and
planned paths instead of requests, optionally coloured by group. Labels are placed where they overlap no earlier
label and are kept inside the image. A legend sits in the lower-left corner.

Views: ``map`` fits the whole map; ``window`` shows a ``window`` x ``window`` metre square around the vehicles at a
fixed scale, cut out of one static layer of the whole map (for animations: one layer serves every frame);
``frame`` shows the ``window`` x ``window`` metre square centred on ``center`` (for LMM prompts, whose frames move
with the fleet): its static layer is assembled from 512 px tiles on a fixed grid per scale, each drawn once (only
the lanes that reach it) and cached, so a big map at a fine scale never needs one huge layer.
"""

from __future__ import annotations

import functools
import math
import weakref
from dataclasses import dataclass

import numba as nb
import numpy as np
from PIL import Image, ImageDraw, ImageFont

from lmmcodrive.geometry import arc_length, box_corners
from lmmcodrive.jit import JIT
from lmmcodrive.maps.network import RoadNetwork
from lmmcodrive.snapshot import WorldSnapshot

#: Colours (RGB) of the image; the same words are used in the supplementary text.
COLOURS = {
    "background": (34, 38, 34),
    "road": (92, 92, 92),
    "junction": (104, 104, 104),
    "white": (235, 235, 235),
    "yellow": (240, 190, 0),
    "centreline": (120, 160, 200),
    "free": (40, 200, 60),
    "assigned": (40, 130, 255),
    "occupied": (250, 220, 0),
    "request": (230, 30, 30),
    "destination": (250, 220, 0),
    "label_bg": (255, 255, 255),
    "label_fg": (0, 0, 0),
    "path": (255, 255, 255),
}
_STATUS_COLOUR = ("free", "assigned", "occupied")
_GROUP_PALETTE = [
    (228, 26, 28),
    (55, 126, 184),
    (77, 175, 74),
    (152, 78, 163),
    (255, 127, 0),
    (166, 86, 40),
    (247, 129, 191),
    (0, 200, 200),
    (200, 200, 0),
    (120, 120, 255),
]
#: Every colour the renderer paints flat (an animation's palette keeps them exact, ``render.animate``).
FLAT_COLOURS = tuple(dict.fromkeys([*COLOURS.values(), *_GROUP_PALETTE, (0, 0, 0)]))
_DASH = (3.0, 3.0)  # broken markings: 3 m painted, 3 m gap
#: Side of a static tile of the ``frame`` view [px], and how many tiles a renderer keeps per network.
TILE = 512
TILES_KEPT = 256


@dataclass(frozen=True)
class BEVConfig:
    """Drawing parameters.

    Attributes:
        width, height: image size [px].
        view: ``map`` (whole map), ``window`` (a square around the vehicles) or ``frame`` (a given square).
        window: side of the window and frame views [m]; center: their centre [m] (window view: None for the middle
            of the vehicles' extent; frame view: required);
            margin: border around the map in the map view [m]. Only what falls inside the frame is labelled.
        variant: ``schedule`` (requests shown) or ``graph`` (headings and planned paths, no requests).
        group_colours: in the graph variant, fill vehicles by group instead of by state.
        legend: draw the colour legend; font_size: label size [px]; supersample: static-layer anti-aliasing.
    """

    width: int = 1024
    height: int = 1024
    view: str = "map"
    window: float = 120.0
    center: tuple[float, float] | None = None
    margin: float = 8.0
    variant: str = "schedule"
    group_colours: bool = False
    legend: bool = True
    font_size: int = 14
    supersample: int = 2


@dataclass(frozen=True)
class ViewTransform:
    """World [m] to pixel: pixel (0, 0) is the top-left corner at world ``(x0, y0)``; ``scale`` [px/m]."""

    x0: float
    y0: float
    scale: float

    def world_to_pixel(self, xy: np.ndarray) -> np.ndarray:
        """``(..., 2)`` world points [m] -> ``(..., 2)`` pixel coordinates (u right, v down)."""
        xy = np.asarray(xy, dtype=float)
        return np.stack(((xy[..., 0] - self.x0) * self.scale, (self.y0 - xy[..., 1]) * self.scale), axis=-1)

    def pixel_to_world(self, uv: np.ndarray) -> np.ndarray:
        uv = np.asarray(uv, dtype=float)
        return np.stack((self.x0 + uv[..., 0] / self.scale, self.y0 - uv[..., 1] / self.scale), axis=-1)


@dataclass(frozen=True)
class BEVLayout:
    """Where things were drawn: label boxes ``{text: (u0, v0, u1, v1)}`` and the frame's transform."""

    labels: dict[str, tuple[int, int, int, int]]
    transform: ViewTransform


@functools.lru_cache(maxsize=16)
def _font(size: int) -> ImageFont.FreeTypeFont:
    return ImageFont.load_default(size=size)


@functools.lru_cache(maxsize=4096)
def _text_box(font: ImageFont.FreeTypeFont, text: str) -> tuple[int, int, int, int]:
    """``ImageDraw.textbbox((0, 0), text, font)``, laid out once per label text."""
    return ImageDraw.Draw(Image.new("RGB", (1, 1))).textbbox((0, 0), text, font=font)


@functools.lru_cache(maxsize=4096)
def _label_sprite(font: ImageFont.FreeTypeFont, text: str, mode: str) -> Image.Image:
    """A label as ``_Painter._label`` draws it (its box, outlined, with the text inside), drawn once per text and
    pasted after: the box is opaque and holds all of the text, so pasting gives the same pixels as drawing."""
    left, top, right, bottom = _text_box(font, text)
    w, h = right - left + 4, bottom - top + 2
    sprite = Image.new(mode, (w + 1, h + 1))
    draw = ImageDraw.Draw(sprite)
    draw.rectangle((0, 0, w, h), fill=COLOURS["label_bg"], outline=(0, 0, 0))
    draw.text((2 - left, 1 - top), text, fill=COLOURS["label_fg"], font=font)
    return sprite


#: Where ``_Painter._label`` tries a label, in order: (du, dv) directions at growing radii [px].
_LABEL_TRIES = tuple(
    (float(du), float(dv), float(radius))
    for radius in (10, 18, 28, 40, 56, 80)
    for du, dv in ((1, -1), (1, 1), (-1, -1), (-1, 1), (0, -1.4), (0, 1.4), (1.4, 0), (-1.4, 0))
)
#: The tries as arrays: offsets ``du * radius`` and ``dv * radius`` [px] and the box's share of its width and height
#: to the left of and above the offset point (1 left or above, 0 right or below, 1/2 centred).
_TRY_DU = np.array([du * r for du, _, r in _LABEL_TRIES])
_TRY_DV = np.array([dv * r for _, dv, r in _LABEL_TRIES])
_TRY_LEFT = np.array([1.0 if du < 0 else 0.0 if du > 0 else 0.5 for du, _, _ in _LABEL_TRIES])
_TRY_UP = np.array([1.0 if dv < 0 else 0.0 if dv > 0 else 0.5 for _, dv, _ in _LABEL_TRIES])


# -- static layer ---------------------------------------------------------------------------------------------


def _dashes(pts: np.ndarray, on: float, off: float) -> list[np.ndarray]:
    """Pieces of polyline ``pts: (K, 2)`` [m] that are painted in a broken marking."""
    s = arc_length(pts)
    if len(pts) < 2 or s[-1] <= 0:
        return []
    out = []
    start = 0.0
    while start < s[-1]:
        end = min(start + on, s[-1])
        grid = np.concatenate(([start], s[(s > start) & (s < end)], [end]))
        out.append(np.column_stack((np.interp(grid, s, pts[:, 0]), np.interp(grid, s, pts[:, 1]))))
        start += on + off
    return out


def _offset(pts: np.ndarray, d: float) -> np.ndarray:
    """Polyline shifted ``d`` [m] to its left."""
    t = np.gradient(pts, axis=0)
    n = np.column_stack((-t[:, 1], t[:, 0])) / np.maximum(np.linalg.norm(t, axis=1), 1e-9)[:, None]
    return pts + d * n


def _draw_marking(draw: ImageDraw.ImageDraw, tf: ViewTransform, edge: np.ndarray, kind: str, colour, ss: int):
    """Draw one lane edge as marking ``kind`` (Solid, Broken, or a double such as SolidSolid / SolidBroken)."""
    width = max(ss, round(0.15 * tf.scale))
    if kind in ("SolidSolid", "BrokenBroken", "SolidBroken", "BrokenSolid"):
        gap = max(0.2, 2.0 * ss / tf.scale)  # world offset of each line of a double marking [m]
        first = "Solid" if kind.startswith("Solid") else "Broken"
        second = "Solid" if kind.endswith("Solid") else "Broken"
        lines = [(_offset(edge, gap), first), (_offset(edge, -gap), second)]
    elif kind in ("Solid", "Broken"):
        lines = [(edge, kind)]
    else:
        return
    for pts, k in lines:
        for piece in [pts] if k == "Solid" else _dashes(pts, *_DASH):
            if len(piece) >= 2:
                draw.line([tuple(p) for p in tf.world_to_pixel(piece)], fill=colour, width=width)


def render_static(
    network: RoadNetwork, tf: ViewTransform, size: tuple[int, int], ss: int = 2, segments=None
) -> Image.Image:
    """The static layer of ``network`` for transform ``tf`` and image ``size`` (w, h), anti-aliased by ``ss``;
    ``segments``: only these (default all)."""
    big = ViewTransform(tf.x0, tf.y0, tf.scale * ss)
    img = Image.new("RGB", (size[0] * ss, size[1] * ss), COLOURS["background"])
    draw = ImageDraw.Draw(img)
    segments = network.segments if segments is None else segments
    for seg in segments:
        left, right = seg.boundaries()
        poly = big.world_to_pixel(np.concatenate([left, right[::-1]]))
        draw.polygon([tuple(p) for p in poly], fill=COLOURS["junction" if seg.is_junction else "road"])
    for seg in segments:
        if seg.is_junction:
            continue
        left, right = seg.boundaries()
        for edge, mark in ((left, seg.left), (right, seg.right)):
            colour = COLOURS["yellow"] if mark.color == "Yellow" else COLOURS["white"]
            _draw_marking(draw, big, edge, mark.type, colour, ss)
    for seg in segments:
        draw.line([tuple(p) for p in big.world_to_pixel(seg.xy)], fill=COLOURS["centreline"], width=max(1, ss // 2))
    return img.resize(size, Image.Resampling.LANCZOS) if ss > 1 else img


# -- renderer ---------------------------------------------------------------------------------------------------


class BEVRenderer:
    """Renders snapshots, keeping one static layer per (network, scale, size) alive as long as the network."""

    def __init__(self) -> None:
        self._static: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()
        self._tiles: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()
        self._boxes: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()
        self.static_renders = 0

    def _map_transform(self, network: RoadNetwork, config: BEVConfig) -> tuple[ViewTransform, tuple[int, int]]:
        xmin, ymin, xmax, ymax = network.bounds
        m = config.margin
        if config.view == "map":
            scale = min(config.width / (xmax - xmin + 2 * m), config.height / (ymax - ymin + 2 * m))
            cx, cy = 0.5 * (xmin + xmax), 0.5 * (ymin + ymax)
            tf = ViewTransform(cx - 0.5 * config.width / scale, cy + 0.5 * config.height / scale, scale)
            return tf, (config.width, config.height)
        if config.view == "frame":
            if config.center is None:
                raise ValueError("the frame view needs a center")
            scale = min(config.width, config.height) / config.window
            cx, cy = config.center
            # on the pixel grid of this scale, so that cached tiles paste without resampling
            x0 = round((cx - 0.5 * config.width / scale) * scale) / scale
            y0 = round((cy + 0.5 * config.height / scale) * scale) / scale
            return ViewTransform(x0, y0, scale), (config.width, config.height)
        if config.view != "window":
            raise ValueError(f"view must be 'map', 'window' or 'frame', not {config.view!r}")
        scale = min(config.width, config.height) / config.window
        pad = 0.5 * max(config.width, config.height) / scale
        tf = ViewTransform(xmin - pad, ymax + pad, scale)
        size = (math.ceil((xmax - xmin + 2 * pad) * scale), math.ceil((ymax - ymin + 2 * pad) * scale))
        return tf, size

    def static_layer(self, network: RoadNetwork, config: BEVConfig) -> tuple[Image.Image, ViewTransform]:
        """The cached static layer for this network and config, and its transform."""
        tf, size = self._map_transform(network, config)
        if config.view == "frame":
            return self._frame_layer(network, tf, size, config.supersample), tf
        per_net = self._static.setdefault(network, {})
        key = (round(tf.scale, 6), size, config.supersample)
        if key not in per_net:
            per_net[key] = render_static(network, tf, size, config.supersample)
            self.static_renders += 1
        return per_net[key], tf

    def _frame_layer(self, network: RoadNetwork, tf: ViewTransform, size: tuple[int, int], ss: int) -> Image.Image:
        """The static layer of a frame, pasted together from cached tiles of ``TILE`` px on this scale's grid."""
        tiles = self._tiles.setdefault(network, {})
        side = TILE / tf.scale  # [m]
        i0, i1 = math.floor(tf.x0 / side), math.floor((tf.x0 + size[0] / tf.scale) / side)
        j0, j1 = math.floor((tf.y0 - size[1] / tf.scale) / side), math.floor(tf.y0 / side)
        img = Image.new("RGB", size, COLOURS["background"])
        for i in range(i0, i1 + 1):
            for j in range(j0, j1 + 1):
                key = (round(tf.scale, 6), ss, i, j)
                tile = tiles.pop(key, None)
                if tile is None:
                    tile = self._render_tile(network, ViewTransform(i * side, (j + 1) * side, tf.scale), ss)
                tiles[key] = tile  # most recently used last
                u, v = tf.world_to_pixel(np.array([i * side, (j + 1) * side]))
                img.paste(tile, (round(u), round(v)))
        for old in list(tiles)[: max(0, len(tiles) - TILES_KEPT)]:
            del tiles[old]
        return img

    def _render_tile(self, network: RoadNetwork, tf: ViewTransform, ss: int) -> Image.Image:
        if network not in self._boxes:
            boxes = []
            for seg in network.segments:
                left, right = seg.boundaries()
                pts = np.concatenate([left, right])
                boxes.append((*pts.min(axis=0), *pts.max(axis=0)))
            self._boxes[network] = np.array(boxes).reshape(-1, 4)
        b = self._boxes[network]
        pad = 2.0  # [m], markings drawn on the boundaries
        x1, y0 = tf.x0 + TILE / tf.scale, tf.y0 - TILE / tf.scale
        hit = (b[:, 2] >= tf.x0 - pad) & (b[:, 0] <= x1 + pad) & (b[:, 3] >= y0 - pad) & (b[:, 1] <= tf.y0 + pad)
        self.static_renders += 1
        return render_static(network, tf, (TILE, TILE), ss, [network.segments[k] for k in np.flatnonzero(hit)])

    def render(self, snapshot: WorldSnapshot, config: BEVConfig = BEVConfig()) -> tuple[np.ndarray, BEVLayout]:
        """Image ``(H, W, 3)`` uint8 and where its labels went."""
        static, tf = self.static_layer(snapshot.network, config)
        if config.view == "window":
            if config.center is not None:
                centre = np.asarray(config.center, dtype=float)
            elif len(snapshot.x):
                centre = 0.5 * (snapshot.centres.min(axis=0) + snapshot.centres.max(axis=0))
            else:
                centre = np.zeros(2)
            uv = tf.world_to_pixel(centre)
            u0, v0 = round(uv[0] - config.width / 2), round(uv[1] - config.height / 2)
            img = static.crop((u0, v0, u0 + config.width, v0 + config.height))
            tf = ViewTransform(tf.x0 + u0 / tf.scale, tf.y0 - v0 / tf.scale, tf.scale)
        else:
            img = static.copy()
        layout = _Painter(img, tf, config).paint(snapshot)
        return np.asarray(img, dtype=np.uint8), layout


class _Painter:
    """Draws the dynamic layer of one frame."""

    def __init__(self, img: Image.Image, tf: ViewTransform, config: BEVConfig) -> None:
        self.img, self.tf, self.config = img, tf, config
        self.draw = ImageDraw.Draw(img)
        self.font = _font(config.font_size)
        self.boxes = _Boxes()
        self.labels: dict[str, tuple[int, int, int, int]] = {}

    def paint(self, snap: WorldSnapshot) -> BEVLayout:
        cfg = self.config
        reserved = []
        if cfg.legend:
            reserved.append(self._legend())
        self.boxes.extend(reserved)
        if cfg.variant == "graph" and snap.planned_xy is not None:
            for path in snap.planned_xy:
                self.draw.line([tuple(p) for p in self.tf.world_to_pixel(path)], fill=COLOURS["path"], width=2)
        if cfg.variant == "schedule":
            self._requests(snap)
            self._targets(snap)
        self._vehicles(snap)
        return BEVLayout(dict(self.labels), self.tf)

    def _fill(self, snap: WorldSnapshot, i: int):
        if self.config.group_colours and snap.groups is not None:
            return _GROUP_PALETTE[int(snap.groups[i]) % len(_GROUP_PALETTE)]
        return COLOURS[_STATUS_COLOUR[int(snap.status[i])]]

    def _vehicles(self, snap: WorldSnapshot) -> None:
        corners = box_corners(snap.centres, snap.x[:, 2], snap.vehicle_length, snap.vehicle_width)
        px = self.tf.world_to_pixel(corners)
        lo, hi = np.floor(px.min(axis=1)).astype(int).tolist(), np.ceil(px.max(axis=1)).astype(int).tolist()
        self.boxes.extend((a[0], a[1], b[0], b[1]) for a, b in zip(lo, hi, strict=True))
        centres = snap.centres
        head = np.column_stack((np.cos(snap.x[:, 2]), np.sin(snap.x[:, 2])))
        noses = self.tf.world_to_pixel(np.stack((centres, centres + 0.5 * snap.vehicle_length * head), axis=1))
        tips = self.tf.world_to_pixel(centres + (0.5 * snap.vehicle_length + 3.0) * head)
        for i in range(len(snap.x)):
            self.draw.polygon([tuple(p) for p in px[i]], fill=self._fill(snap, i), outline=(0, 0, 0))
            self.draw.line([tuple(p) for p in noses[i]], fill=(0, 0, 0), width=2)
            if self.config.variant == "graph":
                self.draw.line([tuple(noses[i, 1]), tuple(tips[i])], fill=(255, 255, 255), width=2)
        anchors = self.tf.world_to_pixel(centres)
        for i in range(len(snap.x)):
            self._label(f"V{int(snap.vehicle_ids[i])}", anchors[i])

    def _requests(self, snap: WorldSnapshot) -> None:
        half = max(4.0, 1.75 * self.tf.scale)
        pixels = self.tf.world_to_pixel(np.asarray(snap.request_xy, dtype=float).reshape(-1, 2))
        for u, v in pixels:
            self.draw.rectangle((u - half, v - half, u + half, v + half), fill=COLOURS["request"], outline=(0, 0, 0))
            self.boxes.append((math.floor(u - half), math.floor(v - half), math.ceil(u + half), math.ceil(v + half)))
        for rid, uv in zip(snap.request_ids, pixels, strict=True):
            self._label(f"R{int(rid)}", uv)

    def _targets(self, snap: WorldSnapshot) -> None:
        half = max(4.0, 1.75 * self.tf.scale)
        targets, destinations = self.tf.world_to_pixel(snap.target_xy), self.tf.world_to_pixel(snap.destination_xy)
        for i in range(len(snap.x)):
            if np.isfinite(snap.target_xy[i]).all():
                u, v = targets[i]
                self.draw.rectangle((u - half, v - half, u + half, v + half), outline=COLOURS["assigned"], width=3)
            if np.isfinite(snap.destination_xy[i]).all():
                u, v = destinations[i]
                diamond = [(u, v - half * 1.3), (u + half * 1.3, v), (u, v + half * 1.3), (u - half * 1.3, v)]
                self.draw.polygon(diamond, outline=COLOURS["destination"], width=3)
                self._label(f"D{int(snap.vehicle_ids[i])}", destinations[i])

    def _label(self, text: str, anchor: np.ndarray) -> None:
        """Place ``text`` near ``anchor`` (pixels) where it overlaps no earlier label; keep it in the image.
        Anchors outside the frame get no label."""
        W, H = self.img.size
        u, v = float(anchor[0]), float(anchor[1])
        if not (0 <= u < W and 0 <= v < H):
            return
        left, top, right, bottom = _text_box(self.font, text)
        w, h = right - left + 4, bottom - top + 2
        placed = None
        k, x0, y0 = _first_free(self.boxes.array, u, v, w, h, W, H, _TRY_DU, _TRY_DV, _TRY_LEFT, _TRY_UP)
        if k >= 0:  # the first try whose box overlaps no earlier one
            placed = (x0, y0, x0 + w, y0 + h)
        if placed is None:  # crowded: accept an overlap rather than drop the id
            u0 = int(min(max(u + 10, 0), W - w))
            v0 = int(min(max(v - 10 - h, 0), H - h))
            placed = (u0, v0, u0 + w, v0 + h)
        cu, cv = 0.5 * (placed[0] + placed[2]), 0.5 * (placed[1] + placed[3])
        if math.hypot(cu - u, cv - v) > 14:
            self.draw.line([(u, v), (cu, cv)], fill=COLOURS["label_bg"], width=1)
        self.img.paste(_label_sprite(self.font, text, self.img.mode), placed[:2])
        self.boxes.append(placed)
        self.labels[text] = placed

    def _legend(self) -> tuple[int, int, int, int]:
        sprite = _legend_sprite(self.config.variant, self.config.font_size, self.img.mode)
        width, height = sprite.width - 1, sprite.height - 1
        x0, y1 = 6, self.img.size[1] - 6
        self.img.paste(sprite, (x0, y1 - height))
        return (x0, y1 - height, x0 + width, y1)


@nb.njit(**JIT)
def _first_free(boxes, u, v, w, h, W, H, du, dv, left, up):
    """The first label try (``_LABEL_TRIES``) whose box of ``w x h`` px at anchor ``(u, v)``, kept in the ``W x H``
    image, overlaps none of ``boxes: (K, 4)``, and its top-left corner ``(x0, y0)`` [px]; ``(-1, 0, 0)``: none."""
    for k in range(len(du)):
        x0 = int(min(max(u + du[k] - w * left[k], 0.0), W - w))
        y0 = int(min(max(v + dv[k] - h * up[k], 0.0), H - h))
        x1, y1 = x0 + w, y0 + h
        free = True
        for b in range(boxes.shape[0]):
            if x0 < boxes[b, 2] and boxes[b, 0] < x1 and y0 < boxes[b, 3] and boxes[b, 1] < y1:
                free = False
                break
        if free:
            return k, x0, y0
    return -1, 0, 0


class _Boxes:
    """The pixel boxes ``(x0, y0, x1, y1)`` a frame's labels keep clear of, in a growing array."""

    def __init__(self) -> None:
        self._rows = np.zeros((64, 4))
        self._n = 0

    def append(self, box) -> None:
        self._room(1)
        self._rows[self._n] = box
        self._n += 1

    def extend(self, boxes) -> None:
        rows = np.asarray(list(boxes), dtype=float).reshape(-1, 4)
        self._room(len(rows))
        self._rows[self._n : self._n + len(rows)] = rows
        self._n += len(rows)

    def _room(self, more: int) -> None:
        if self._n + more > len(self._rows):
            grown = np.zeros((max(2 * len(self._rows), self._n + more), 4))
            grown[: self._n] = self._rows[: self._n]
            self._rows = grown

    @property
    def array(self) -> np.ndarray:
        return self._rows[: self._n]


@functools.lru_cache(maxsize=16)
def _legend_sprite(variant: str, font_size: int, mode: str) -> Image.Image:
    """The colour legend, boxed (drawn once per variant and size, then pasted: its box is opaque)."""
    entries = [("free", "free CAV"), ("assigned", "assigned CAV"), ("occupied", "occupied CAV")]
    if variant == "schedule":
        entries += [("request", "request R<id>"), ("destination", "destination D<id>")]
    font = _font(max(10, font_size - 2))
    line = font.size + 6
    draw = ImageDraw.Draw(Image.new(mode, (1, 1)))
    width = 10 + 18 + max(int(draw.textlength(t, font=font)) for _, t in entries) + 10
    height = 8 + line * len(entries)
    sprite = Image.new(mode, (width + 1, height + 1))
    draw = ImageDraw.Draw(sprite)
    draw.rectangle((0, 0, width, height), fill=(255, 255, 255), outline=(0, 0, 0))
    for k, (colour, text) in enumerate(entries):
        y = 6 + k * line
        draw.rectangle((8, y + 2, 22, y + line - 6), fill=COLOURS[colour], outline=(0, 0, 0))
        draw.text((28, y), text, fill=(0, 0, 0), font=font)
    return sprite


_DEFAULT = BEVRenderer()


def render_bev(snapshot: WorldSnapshot, config: BEVConfig = BEVConfig()) -> np.ndarray:
    """BEV image ``(H, W, 3)`` uint8 of ``snapshot`` (static layers cached per map in a shared renderer)."""
    return _DEFAULT.render(snapshot, config)[0]
