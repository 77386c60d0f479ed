"""A static picture of a road network with routed trips (matplotlib, headless Agg canvas)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.collections import LineCollection, PolyCollection
from matplotlib.figure import Figure

from lmmcodrive.maps.network import LanePoint, RoadNetwork
from lmmcodrive.routing import Route

_MARK_STYLE = {  # marking type -> (linestyle, linewidth)
    "Solid": ("-", 1.0),
    "SolidSolid": ("-", 2.0),
    "Broken": ((0, (4, 4)), 0.8),
    "BrokenBroken": ((0, (4, 4)), 1.6),
    "SolidBroken": ("-", 1.0),
    "BrokenSolid": ((0, (4, 4)), 1.0),
}
_MARK_COLOR = {"Yellow": "#e0b000", "White": "white", "Standard": "white"}


def draw_network(
    network: RoadNetwork,
    routes: Sequence[Route] = (),
    *,
    title: str | None = None,
    points: Sequence[LanePoint] = (),
) -> Figure:
    """Figure of lanes (brown: outside the strongly connected component), markings, ``routes`` (circle = start,
    square = end) and request ``points`` (red squares, numbered)."""
    fig = Figure(figsize=(9, 9), dpi=110)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    ax.set_facecolor("#3f6e3f")
    surfaces, colours = [], []
    for seg in network.segments:
        left, right = seg.boundaries()
        surfaces.append(np.concatenate([left, right[::-1]]))
        colours.append("#5a5a5a" if seg.index in network.component else "#8a7a6a")
    ax.add_collection(PolyCollection(surfaces, facecolors=colours, edgecolors="none"))
    for seg in network.segments:
        if seg.is_junction:
            continue
        left, right = seg.boundaries()
        for edge, mark in ((left, seg.left), (right, seg.right)):
            style, width = _MARK_STYLE.get(mark.type, (None, 0))
            if style is not None:
                ax.plot(*edge.T, linestyle=style, lw=width, color=_MARK_COLOR.get(mark.color, "white"))
    ax.add_collection(LineCollection([s.xy for s in network.segments], colors="#9ab0c8", lw=0.3))
    palette = [f"C{i % 10}" for i in range(len(routes))]
    for route, colour in zip(routes, palette, strict=True):
        ax.plot(*route.xy.T, color=colour, lw=2.2, alpha=0.9)
        ax.plot(*route.xy[0], "o", color=colour, ms=7, mec="black")
        ax.plot(*route.xy[-1], "s", color=colour, ms=7, mec="black")
    for k, p in enumerate(points):
        ax.plot(p.x, p.y, "s", color="#d62728", ms=6, mec="white")
        ax.annotate(str(k), (p.x, p.y), xytext=(4, 4), textcoords="offset points", color="white", fontsize=7)
    xmin, ymin, xmax, ymax = network.bounds
    pad = 10.0
    ax.set_xlim(xmin - pad, xmax + pad)
    ax.set_ylim(ymin - pad, ymax + pad)
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(title or network.name)
    fig.tight_layout()
    return fig


def save_network_png(path: str | Path, network: RoadNetwork, routes: Sequence[Route] = (), **kwargs) -> Path:
    """Draw with ``draw_network`` and write a PNG; returns the path."""
    path = Path(path)
    draw_network(network, routes, **kwargs).savefig(path)
    return path
