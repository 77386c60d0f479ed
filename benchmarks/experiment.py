"""Experiment benchmark: wall time of the paper's baseline grid (Town10HD, 10 CAVs, episodes 1-4 x FCFS / DF /
Hungarian, ADMM with Manhattan groups; 12 cells) run serially, in the local process pool and on a local Ray
instance, in one run, as ratios to the serial run. Each executor starts cold (the pool spawns its workers, Ray
starts its instance): start-up is part of the time. The three must give the same cells (checked on every metric
but wall times) or the script fails.

Goals (issue: experiments): the pool >= 1.8x serial on 2 cores, Ray within 15 % of the pool; the grid's wall time
beside them (the aim: 60 s or less). Beside each wall time: the sum of the cells' own wall times (``cell.json``), the
longest cell, and what is neither (wall time minus the cells' sum over the jobs: start-up, shutdown and workers
idle at the end of the grid).

    python benchmarks/experiment.py [--map Town10HD] [--episodes 1-4] [--jobs N] [--executors serial,pool,ray]
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import tempfile
import time
from pathlib import Path

from _common import print_table, shared_map, write_json
from lmmcodrive.experiment.execute import run_experiment
from lmmcodrive.experiment.grid import experiment_from_dict
from lmmcodrive.experiment.runner import Execution

WALL = ("planner_ms", "_s")


def _untimed(path: Path) -> list[dict]:
    with path.open(newline="") as f:
        return [{k: v for k, v in r.items() if not any(w in k for w in WALL)} for r in csv.DictReader(f)]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--map", default="Town10HD", help="a CARLA map in ../shared/maps, or gridtown")
    ap.add_argument("--episodes", default="1-4")
    ap.add_argument("--jobs", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--executors", default="serial,pool,ray")
    ap.add_argument("--time-cap", type=float, default=None, help="shorter episodes (a quick check)")
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    if args.map == "gridtown":
        map_name = "gridtown"
    else:
        path = shared_map(args.map)
        if path is None:
            print(f"skip: {args.map} not found in ../shared/maps (set LMMCODRIVE_TEST_MAPS)")
            return
        map_name = str(path)
    grid = {
        "name": "paper-baselines",
        "base": {"map": {"name": map_name}, "render": {"record": False}}
        | ({"episode": {"time_cap": args.time_cap}} if args.time_cap else {}),
        "grid": {"methods": ["fcfs", "df", "hungarian"], "episodes": args.episodes},
    }
    experiment = experiment_from_dict(grid)
    cells = len(experiment.cells())
    results, tables = [], {}
    with tempfile.TemporaryDirectory() as tmp:
        for executor in args.executors.split(","):
            if executor == "ray":
                try:
                    import ray  # noqa: F401
                except ImportError:
                    print('skip ray: not installed (pip install "lmmcodrive[ray]")')
                    continue
            out = Path(tmp) / executor
            jobs = 1 if executor == "serial" else args.jobs
            t = time.perf_counter()
            run_experiment(experiment, out, Execution(executor=executor, jobs=jobs))
            wall = time.perf_counter() - t
            tables[executor] = _untimed(out / "cells.csv")
            cell_s = [json.loads(p.read_text())["wall_s"] for p in sorted(out.glob("episodes/*/cell.json"))]
            results.append(
                {
                    "executor": executor,
                    "jobs": jobs,
                    "cells": cells,
                    "wall_s": wall,
                    "cells_s": sum(cell_s),
                    "longest_cell_s": max(cell_s),
                    "overhead_s": wall - sum(cell_s) / jobs,
                }
            )
            print(f"{executor}: {wall:.1f} s", flush=True)
    first = next(iter(tables.values()))
    for name, table in tables.items():
        if table != first:
            raise SystemExit(f"{name} gave other cells than {next(iter(tables))}: not comparable")
    serial = next((r["wall_s"] for r in results if r["executor"] == "serial"), None)
    pool = next((r["wall_s"] for r in results if r["executor"] == "pool"), None)
    for r in results:
        r["speedup_vs_serial"] = serial / r["wall_s"] if serial else None
        r["ratio_to_pool"] = r["wall_s"] / pool if pool else None
    rows = [[r["executor"], r["jobs"], r["cells"], f"{r['wall_s']:.1f}", f"{r['cells_s']:.1f}",
             f"{r['longest_cell_s']:.1f}", f"{r['overhead_s']:.1f}",
             f"{r['speedup_vs_serial']:.2f}" if r["speedup_vs_serial"] else "",
             f"{r['ratio_to_pool']:.2f}" if r["ratio_to_pool"] else ""] for r in results]  # fmt: skip
    print_table(
        f"Paper baseline grid on {Path(map_name).stem} ({cells} cells, {os.cpu_count()} cores)",
        [
            "executor",
            "jobs",
            "cells",
            "wall s",
            "sum of cells s",
            "longest cell s",
            "wall - cells / jobs s",
            "speed-up vs serial",
            "time / pool",
        ],
        rows,
    )
    write_json("experiment", {"map": Path(map_name).stem, "results": results}, args.out)


if __name__ == "__main__":
    main()
