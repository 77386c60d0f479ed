"""BEV golden checks: vehicle pixels, colours and orientation; labels inside; markings by type; static cache."""

from __future__ import annotations

import re

import numpy as np
import pytest

from lmmcodrive.render.bev import COLOURS, BEVConfig, BEVRenderer, render_static
from lmmcodrive.render.text import decision_message
from lmmcodrive.snapshot import WorldSnapshot


def snapshot(network, x, status, requests=(), planned=None, groups=None):
    x = np.asarray(x, dtype=float)
    n = len(x)
    req = np.asarray(requests, dtype=float).reshape(-1, 2)
    return WorldSnapshot(
        network=network,
        time=12.0,
        vehicle_ids=np.arange(n),
        x=x,
        status=np.asarray(status),
        target_xy=np.full((n, 2), np.nan),
        destination_xy=np.full((n, 2), np.nan),
        lanes=np.tile([1, 0, -1], (n, 1)),
        request_ids=np.arange(100, 100 + len(req)),
        request_xy=req,
        request_wait=np.arange(len(req), dtype=float),
        planned_xy=planned,
        groups=groups,
    )


def close(pixel, colour, tol=12):
    return np.abs(np.asarray(pixel, int) - np.asarray(colour, int)).max() <= tol


def test_vehicle_rectangle_position_colour_and_orientation(town):
    renderer = BEVRenderer()
    cfg = BEVConfig(view="window", window=40.0, width=400, height=400, center=(0.0, 0.0), legend=False)
    yaw = np.deg2rad(30.0)
    # rear axle placed so that the footprint centre (1.2 m ahead) is at the origin
    x = [[-1.2 * np.cos(yaw), -1.2 * np.sin(yaw), yaw, 0.0]]
    for status, name in ((0, "free"), (1, "assigned"), (2, "occupied")):
        img, layout = renderer.render(snapshot(town, x, [status]), cfg)
        tf = layout.transform
        along, across = np.array([np.cos(yaw), np.sin(yaw)]), np.array([-np.sin(yaw), np.cos(yaw)])
        inside = [tf.world_to_pixel(p) for p in (along * -2.0, along * 1.8 + across * 0.6, across * -0.7)]
        outside = [tf.world_to_pixel(p) for p in (along * 2.9, across * 1.4, across * -1.4, along * -2.9)]
        for u, v in inside:
            assert close(img[round(v), round(u)], COLOURS[name]), (name, u, v)
        for u, v in outside:
            assert not close(img[round(v), round(u)], COLOURS[name], tol=40), (name, u, v)
        # orientation: a 30-degree car is longer along 30 degrees than along 120 degrees
        assert close(
            img[tuple(np.round(tf.world_to_pixel(along * 2.1 + across * 0.5))[::-1].astype(int))], COLOURS[name]
        )
        assert not close(img[tuple(np.round(tf.world_to_pixel(across * 2.2))[::-1].astype(int))], COLOURS[name])


def test_world_to_pixel_puts_north_up(town):
    _, layout = BEVRenderer().render(snapshot(town, [[0, 0, 0, 0]], [0]), BEVConfig(center=(0, 0), view="window"))
    tf = layout.transform
    a, b = tf.world_to_pixel(np.array([0.0, 0.0])), tf.world_to_pixel(np.array([1.0, 1.0]))
    assert b[0] > a[0] and b[1] < a[1]
    assert np.allclose(tf.pixel_to_world(tf.world_to_pixel(np.array([3.0, -7.0]))), [3.0, -7.0])


def test_every_label_is_inside_the_image_and_in_the_text(town, rng):
    pts = np.concatenate([s.xy for s in town.segments])
    xy = pts[rng.choice(len(pts), 14, replace=False)]
    x = np.column_stack((xy[:10], rng.uniform(-3, 3, 10), np.zeros(10)))
    snap = snapshot(town, x, rng.integers(0, 3, 10), requests=xy[10:])
    img, layout = BEVRenderer().render(snap, BEVConfig(width=640, height=480))
    h, w, _ = img.shape
    expected = {f"V{i}" for i in range(10)} | {f"R{r}" for r in range(100, 104)}
    assert expected <= set(layout.labels)
    for u0, v0, u1, v1 in layout.labels.values():
        assert 0 <= u0 < u1 <= w and 0 <= v0 < v1 <= h
    text_ids = set(re.findall(r"\b[VR]\d+\b", decision_message(snap)))
    assert expected == text_ids


def test_labels_of_coincident_objects_do_not_overlap(town):
    seg = next(s for s in town.segments if not s.is_junction and s.length > 60)
    p = seg.xy[len(seg.xy) // 2]
    snap = snapshot(town, [[*p, 0, 0]] * 3, [0, 1, 2], requests=[p, p, p])
    _, layout = BEVRenderer().render(snap, BEVConfig(view="window", center=tuple(p), window=60, width=512, height=512))
    boxes = list(layout.labels.values())
    assert len(boxes) == 6
    for i, a in enumerate(boxes):
        for b in boxes[i + 1 :]:
            assert not (a[0] < b[2] and b[0] < a[2] and a[1] < b[3] and b[1] < a[3])


def _marking_coverage(town, seg, side):
    """Fraction of sample points along a lane edge that are painted in the marking's colour."""
    from lmmcodrive.render.bev import ViewTransform

    tf = ViewTransform(seg.xy[:, 0].min() - 5, seg.xy[:, 1].max() + 5, 8.0)
    img = np.asarray(
        render_static(
            town, tf, (int((np.ptp(seg.xy[:, 0]) + 10) * 8) + 1, int((np.ptp(seg.xy[:, 1]) + 10) * 8) + 1), ss=1
        )
    )
    left, right = seg.boundaries()
    edge = left if side == "left" else right
    mark = seg.left if side == "left" else seg.right
    colour = COLOURS["yellow"] if mark.color == "Yellow" else COLOURS["white"]
    uv = np.round(tf.world_to_pixel(edge[5:-5])).astype(int)
    return np.mean([close(img[v, u], colour, tol=30) for u, v in uv])


def test_solid_and_broken_markings_differ(town):
    wide = next(s for s in town.segments if not s.is_junction and abs(s.lane_id.lane) == 2 and s.length > 60)
    assert wide.left.type == "Broken" and wide.right.type == "Solid"
    broken, solid = _marking_coverage(town, wide, "left"), _marking_coverage(town, wide, "right")
    assert solid > 0.9 and 0.3 < broken < 0.7


def test_static_layer_is_rendered_once_per_map_and_scale(town):
    renderer = BEVRenderer()
    snap = snapshot(town, [[0, 0, 0, 0]], [0])
    for _ in range(3):
        renderer.render(snap)
    assert renderer.static_renders == 1
    renderer.render(snap, BEVConfig(width=512, height=512))
    assert renderer.static_renders == 2
    for c in ((0, 0), (50, 50)):  # a moving window reuses the same whole-map layer
        renderer.render(snap, BEVConfig(view="window", center=c))
    assert renderer.static_renders == 3


def test_graph_variant_draws_paths_and_groups_without_requests(town):
    x = [[0.0, 0.0, 0.0, 5.0], [30.0, 0.0, np.pi, 5.0]]
    planned = np.stack(
        [
            np.column_stack((np.linspace(0, 15, 16), np.zeros(16))),
            np.column_stack((np.linspace(30, 15, 16), np.zeros(16))),
        ]
    )
    snap = snapshot(town, x, [0, 2], requests=[[10.0, 10.0]], planned=planned, groups=np.array([3, 3]))
    cfg = BEVConfig(
        variant="graph",
        group_colours=True,
        view="window",
        center=(15, 0),
        window=60,
        width=600,
        height=600,
        legend=False,
    )
    img, layout = BEVRenderer().render(snap, cfg)
    assert "R100" not in layout.labels and {"V0", "V1"} <= set(layout.labels)
    u, v = np.round(layout.transform.world_to_pixel(np.array([15.0, 0.0]))).astype(int)
    assert close(img[v, u], COLOURS["path"], tol=30)  # the planned paths meet at x = 15
    from lmmcodrive.render.bev import _GROUP_PALETTE

    c = np.round(layout.transform.world_to_pixel(snap.centres[0] + [-1.5, 0.5])).astype(int)
    assert close(img[c[1], c[0]], _GROUP_PALETTE[3])


def test_unknown_view_is_an_error(town):
    with pytest.raises(ValueError, match="view"):
        BEVRenderer().render(snapshot(town, [[0, 0, 0, 0]], [0]), BEVConfig(view="orbit"))


@pytest.mark.parametrize("text", ["V0", "R123", "D47", "V9999"])
def test_a_pasted_label_has_the_pixels_of_one_drawn_in_place(text):
    """Labels and the legend are drawn once and pasted: their box is opaque and must hold all of their text."""
    from PIL import Image, ImageDraw

    from lmmcodrive.render.bev import _font, _label_sprite, _text_box

    font = _font(14)
    left, top, right, bottom = _text_box(font, text)
    w, h = right - left + 4, bottom - top + 2
    drawn = Image.new("RGB", (80, 60), COLOURS["road"])
    draw = ImageDraw.Draw(drawn)
    draw.rectangle((17, 9, 17 + w, 9 + h), fill=COLOURS["label_bg"], outline=(0, 0, 0))
    draw.text((17 + 2 - left, 9 + 1 - top), text, fill=COLOURS["label_fg"], font=font)
    pasted = Image.new("RGB", (80, 60), COLOURS["road"])
    pasted.paste(_label_sprite(font, text, "RGB"), (17, 9))
    assert np.array_equal(np.asarray(drawn), np.asarray(pasted))
    assert (np.asarray(drawn) != COLOURS["road"]).any(axis=-1).sum() == (w + 1) * (h + 1)  # all inside the box


def _first_free_python(boxes, u, v, w, h, W, H):
    """The label search ``_Painter._label`` ran before its compiled one: the first try clear of every box and its
    corner."""
    from lmmcodrive.render.bev import _LABEL_TRIES

    for k, (du, dv, radius) in enumerate(_LABEL_TRIES):
        x0 = int(min(max(u + du * radius - (w if du < 0 else 0 if du > 0 else w / 2), 0), W - w))
        y0 = int(min(max(v + dv * radius - (h if dv < 0 else 0 if dv > 0 else h / 2), 0), H - h))
        x1, y1 = x0 + w, y0 + h
        if not any(x0 < b2 and b0 < x1 and y0 < b3 and b1 < y1 for b0, b1, b2, b3 in boxes):
            return k, x0, y0
    return -1, 0, 0


def test_the_label_search_is_the_python_search_on_random_scenes(rng):
    from lmmcodrive.render.bev import _TRY_DU, _TRY_DV, _TRY_LEFT, _TRY_UP, _first_free

    found = set()
    for _ in range(400):
        W, H = (int(s) for s in rng.integers(20, 400, size=2))
        k = int(rng.integers(0, 120))
        corner = rng.uniform(-20, max(W, H), size=(k, 2)).round()
        boxes = np.column_stack((corner, corner + rng.integers(2, 40, size=(k, 2))))
        u, v = rng.uniform(0, W), rng.uniform(0, H)
        w, h = (int(s) for s in rng.integers(8, 60, size=2))
        got = _first_free(boxes.astype(float), u, v, w, h, W, H, _TRY_DU, _TRY_DV, _TRY_LEFT, _TRY_UP)
        assert got == _first_free_python(boxes.tolist(), u, v, w, h, W, H)
        found.add(got[0])
    assert -1 in found and 0 in found and len(found) > 5  # crowded, clear and in-between scenes were drawn
