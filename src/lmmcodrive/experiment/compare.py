"""Methods x episodes on one map: the comparison behind ``lmmcodrive compare`` and ``lmmcodrive run``, the
common case of an experiment grid (``experiment.grid``; the checks every cell's config passes are in
``experiment.setup``).

Everything an episode produced is written as soon as it finishes, so an interrupted comparison keeps what it
completed: ``episodes/<method>-ep<k>/{cell.json,metrics.json,requests.csv,rounds.csv,frames.npz}``; at the end
``table1.md`` and ``table1.tex`` (the paper's layout), ``table1.csv`` (every metric, one row per method and
episode) and the experiment's long tables (``experiment.execute``). An episode works in
``episodes/.<method>-ep<k>.partial`` (its ``lmm.jsonl`` grows there) and is renamed when all its files are
written, so an interrupted episode is never taken as finished; ``resume`` skips the finished ones, reading their
results back, and runs the rest again (a partial one from its start).
"""

from __future__ import annotations

from pathlib import Path

from lmmcodrive.config import ExperimentConfig
from lmmcodrive.experiment.episode import EpisodeResult
from lmmcodrive.experiment.execute import run_experiment
from lmmcodrive.experiment.grid import comparison
from lmmcodrive.experiment.runner import Execution
from lmmcodrive.experiment.setup import validate


def compare(config: ExperimentConfig, run_dir: Path, how: Execution | None = None) -> list[EpisodeResult]:
    """Every method on every episode: the grid of ``grid.comparison(config)``. Each episode's files are written
    as it finishes (``episodes/<method>-ep<k>``), then the tables. A run that asks the model uses ``how.runtime``
    in the serial executor (default: one opened from ``config.lmm`` and closed at the end); each of its episodes
    that asks writes ``lmm.jsonl`` (and the images it sent) as it goes."""
    validate(config)
    return run_experiment(comparison(config), run_dir, how)
