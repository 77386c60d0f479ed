"""Helpers shared by the benchmark scripts: map lookup, timing, table printing, JSON output."""

from __future__ import annotations

import json
import os
import platform
import statistics
import time
from collections.abc import Callable
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
SHARED_MAPS = Path(os.environ.get("LMMCODRIVE_TEST_MAPS", REPO.parent / "shared" / "maps"))
SHARED_SCENARIOS = Path(os.environ.get("LMMCODRIVE_TEST_SCENARIOS", SHARED_MAPS.parent / "scenarios"))
RESULTS = REPO / "benchmarks" / "results"


def shared_map(name: str) -> Path | None:
    """Path of a CARLA map in ../shared/maps, or None (the caller prints why it skips)."""
    path = SHARED_MAPS / f"{name}.xodr"
    return path if path.is_file() else None


def shared_scenario(name: str) -> Path | None:
    """Path of a scenario file in ../shared/scenarios (the dense fleets' demand), or None."""
    path = SHARED_SCENARIOS / name
    return path if path.is_file() else None


def builtin_and(*names: str) -> list[str]:
    """``["gridtown", <path of each named CARLA map that is present>]``, saying which are skipped and why."""
    maps = ["gridtown"]
    for name in names:
        path = shared_map(name)
        if path is None:
            print(f"skip {name}: not found in ../shared/maps (set LMMCODRIVE_TEST_MAPS)")
        else:
            maps.append(str(path))
    return maps


def best_of(fn: Callable[[], object], repeat: int = 5) -> float:
    """Smallest wall time of ``repeat`` calls [s]."""
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return min(times)


def percentile(values, q: float) -> float:
    values = sorted(values)
    if not values:
        return float("nan")
    k = min(len(values) - 1, max(0, round(q / 100.0 * (len(values) - 1))))
    return values[k]


def median(values) -> float:
    return statistics.median(values) if values else float("nan")


def print_table(title: str, header: list[str], rows: list[list[object]]) -> str:
    """Print a Markdown table and return it."""
    lines = [f"### {title}", "", "| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(_fmt(v) for v in row) + " |" for row in rows]
    text = "\n".join(lines)
    print(text + "\n")
    return text


def _fmt(v: object) -> str:
    if isinstance(v, float):
        return f"{v:.3g}" if abs(v) < 1000 else f"{v:.0f}"
    return str(v)


def write_json(name: str, payload: dict, out: str | None = None) -> Path:
    path = Path(out) if out else RESULTS / f"{name}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {
        "machine": {
            "python": platform.python_version(),
            "processor": platform.processor(),
            "cpu_count": os.cpu_count(),
        },
        **payload,
    }
    path.write_text(json.dumps(payload, indent=2) + "\n", encoding="utf-8")
    print(f"wrote {path}")
    return path


def demand_world(config, seed: int = 1):
    """The scenario of ``config``'s map and a ``World`` on it with the demand of ``seed`` (nothing released yet)."""
    import numpy as np

    from lmmcodrive.config import WorldConfig
    from lmmcodrive.experiment.setup import build_scenario
    from lmmcodrive.sim.demand import generate_requests
    from lmmcodrive.sim.world import World

    sc = build_scenario(config)
    rng = np.random.default_rng(seed)
    requests = generate_requests(sc.points, sc.distances, rng, config.demand)
    return sc, World(sc.network, sc.router, WorldConfig.of(config), requests, rng, sc.points)
