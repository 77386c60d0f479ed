"""Run an experiment (a grid of cells) into a run directory and write its tables.

Beside each cell's own files (``episodes/<name>/``) a run has ``cells.csv`` and ``cells.parquet`` (one row per
cell: its axes, then every metric), ``summary.csv`` (mean and 95 % confidence interval over episodes of the main
metrics, per setting and method), ``paired.csv`` (differences between methods on the same episodes) and Table I in
Markdown, CSV and LaTeX (one table per setting of the axes other than method and episode).
"""

from __future__ import annotations

import csv
import io
import math
from collections.abc import Sequence
from pathlib import Path

from lmmcodrive.experiment.episode import EpisodeResult
from lmmcodrive.experiment.grid import Cell, Experiment, axis_columns
from lmmcodrive.experiment.rundir import RunFiles
from lmmcodrive.experiment.runner import Execution, run_cells
from lmmcodrive.experiment.stats import paired_rows, summary_rows
from lmmcodrive.experiment.tables import table1_csv, table1_latex, table1_markdown
from lmmcodrive.files import write_text

#: cells.csv columns taken from each cell's config, whether or not the grid varies them
CONFIG_COLUMNS = {
    "map": lambda c: Path(c.map.name).stem,
    "vehicles": lambda c: c.fleet.vehicles,
    "planner": lambda c: c.planner.name,
    "grouping": lambda c: c.planner.grouping if c.planner.name != "independent" else "",
    "method": lambda c: c.schedule.methods[0],
    "episode": lambda c: c.episode.episodes[0],
}
SETTING = ("map", "vehicles", "planner", "grouping")


def run_experiment(experiment: Experiment, run_dir: Path, how: Execution | None = None) -> list[EpisodeResult]:
    """Run the experiment's cells as ``how`` says (``run_cells``) and write the run's tables."""
    cells = experiment.cells()
    results = run_cells(cells, run_dir, how)
    write_tables(run_dir, experiment, cells, results)
    return results


def cell_rows(experiment: Experiment, cells: Sequence[Cell], results: Sequence[EpisodeResult]) -> list[dict]:
    """One row per cell: its name, the config columns, the grid's other dotted keys, then every metric."""

    named = {"map.name", "fleet.vehicles", "planner.name", "planner.grouping", "schedule.methods", "episode.episodes"}
    extra = [k for k in axis_columns(experiment) if k not in named]
    rows = []
    for cell, result in zip(cells, results, strict=True):
        row = {"cell": cell.name}
        row.update({col: get(cell.config) for col, get in CONFIG_COLUMNS.items()})
        row.update({k: cell.values.get(k, _config_value(cell.config, k)) for k in extra})
        row.update(result.metrics)
        rows.append(row)
    return rows


def _config_value(config, dotted: str):
    value = config
    for part in dotted.split("."):
        value = getattr(value, part)
    return value


def settings(rows: Sequence[dict]) -> list[tuple]:
    """The distinct settings (map, vehicles, planner, grouping and any other axis) in the rows' order."""
    keys = setting_keys(rows)
    return list(dict.fromkeys(tuple(r[k] for k in keys) for r in rows))


def setting_keys(rows: Sequence[dict]) -> list[str]:
    """The columns that name a setting: map, vehicles, planner, grouping and the grid's dotted keys."""
    return [k for k in rows[0] if k in SETTING or "." in k] if rows else list(SETTING)


def write_rows_csv(path: Path, rows: Sequence[dict], header: Sequence[str] = ()) -> None:
    """``rows`` as CSV, written whole (``files.write_text``); with no rows, the ``header`` alone."""

    out = io.StringIO()
    writer = csv.DictWriter(out, fieldnames=list(rows[0]) if rows else list(header))
    if rows or header:
        writer.writeheader()
    writer.writerows(rows)
    write_text(path, out.getvalue())


def write_parquet(path: Path, rows: Sequence[dict]) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    clean = [{k: (None if isinstance(v, float) and math.isnan(v) else v) for k, v in r.items()} for r in rows]
    pq.write_table(pa.Table.from_pylist(clean), path)


def write_tables(run_dir: Path, experiment: Experiment, cells: Sequence[Cell], results: Sequence[EpisodeResult]):
    """cells.csv/.parquet, summary.csv, paired.csv and Table I (one section per setting), each written whole."""

    rows = cell_rows(experiment, cells, results)
    write_rows_csv(RunFiles(run_dir).cells_csv, rows)
    write_parquet(RunFiles(run_dir).cells_parquet, rows)
    write_rows_csv(RunFiles(run_dir).summary, summary_rows(rows, setting_keys(rows)))
    keys = setting_keys(rows)
    paired_header = [*keys, "metric", "a", "b", "diff", "ci_low", "ci_high", "n", "p"]  # a one-method run: no pairs
    write_rows_csv(RunFiles(run_dir).paired, paired_rows(rows, keys), paired_header)
    groups = settings(rows)
    md, tex = [], []
    for setting in groups:
        members = [res for row, res in zip(rows, results, strict=True) if tuple(row[k] for k in keys) == setting]
        if len(groups) > 1:
            title = ", ".join(f"{k} {v}" for k, v in zip(keys, setting, strict=True) if v != "")
            md.append(f"### {title}\n")
            tex.append(f"% {title}")
        md.append(table1_markdown(members) + "\n")
        tex.append(table1_latex(members))
    write_text(RunFiles(run_dir).table1("md"), "\n".join(md))
    write_text(RunFiles(run_dir).table1("tex"), "\n".join(tex))
    if len(groups) == 1:
        write_text(RunFiles(run_dir).table1("csv"), table1_csv(results))
    else:  # the long table, setting columns first
        write_rows_csv(RunFiles(run_dir).table1("csv"), rows)
    return rows
