"""Run directories: one folder per run holding its resolved config, code revision and outputs."""

from __future__ import annotations

import datetime as dt
import json
import re
import shutil
import subprocess
from pathlib import Path
from typing import Any

import yaml

from lmmcodrive import __version__
from lmmcodrive.config import ExperimentConfig, apply_overrides, apply_values, to_dict
from lmmcodrive.errors import ConfigError
from lmmcodrive.files import read_json, read_yaml
from lmmcodrive.lmm.client import redact_url


def git_revision(path: Path | None = None) -> str | None:
    """The git commit of the code, with ``-dirty`` when the tree has changes; ``None`` outside a checkout."""
    where = path or Path(__file__).resolve().parent
    try:
        rev = subprocess.run(
            ["git", "describe", "--always", "--dirty", "--abbrev=12"],
            cwd=where,
            capture_output=True,
            text=True,
            timeout=5,
            check=True,
        ).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return None
    return rev or None


class CellFiles:
    """The files of one cell's directory (``episodes/<cell>``, or ``episodes/.<cell>.partial`` while it runs)."""

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)

    metrics = property(lambda self: self.root / "metrics.json", doc="the episode's metrics, written last")
    info = property(lambda self: self.root / "cell.json", doc="the cell's axis values, seed, wall time")
    requests = property(lambda self: self.root / "requests.csv", doc="one row per request")
    rounds = property(lambda self: self.root / "rounds.csv", doc="one row per MPC round")
    frames = property(lambda self: self.root / "frames.npz", doc="the recorded frames (render.record)")
    lmm_log = property(lambda self: self.root / "lmm.jsonl", doc="one line per call to the model")
    images = property(lambda self: self.root / "images", doc="the images sent to the model")
    view = property(lambda self: self.root / "view.js", doc="the cell's data for viewer.html")


class RunFiles:
    """Every path of a run directory, in one place (``docs/experiments.md`` says what each file holds)."""

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)

    config = property(lambda self: self.root / "config.yaml", doc="the resolved config")
    run = property(lambda self: self.root / "run.json", doc="command, version, revision, model, executor")
    experiment = property(lambda self: self.root / "experiment.yaml", doc="the grid as given, to resume it")
    map = property(lambda self: self.root / "map.png", doc="the map picture")
    episodes = property(lambda self: self.root / "episodes", doc="the cells' directories")
    cells_csv = property(lambda self: self.root / "cells.csv", doc="a row per cell: axes, then every metric")
    cells_parquet = property(lambda self: self.root / "cells.parquet")
    summary = property(lambda self: self.root / "summary.csv", doc="mean and 95 % CI per setting and method")
    paired = property(lambda self: self.root / "paired.csv", doc="differences between methods, paired by episode")
    report = property(lambda self: self.root / "report.html")
    viewer = property(lambda self: self.root / "viewer.html", doc="the episode viewer (lmmcodrive view)")
    plots = property(lambda self: self.root / "plots")
    animation = property(lambda self: self.root / "animation.gif")
    animation_note = property(lambda self: self.root / "plots" / "animation.json", doc="its cell and stride")
    bev_initial = property(lambda self: self.root / "bev_initial.png", doc="Fig. 4's BEV")

    def table1(self, ext: str) -> Path:
        """Table I as ``md``, ``tex`` or ``csv``."""
        return self.root / f"table1.{ext}"

    def cell(self, name: str) -> CellFiles:
        """The files of finished cell ``name``."""
        return CellFiles(self.episodes / name)

    def partial(self, name: str) -> CellFiles:
        """The files of cell ``name`` while it runs."""
        return CellFiles(self.episodes / f".{name}.partial")


# what a run directory holds before its first episode finishes (and nothing else)
SKELETON = ("config.yaml", "run.json", "experiment.yaml", "episodes", "map.png")


def finished_episodes(path: str | Path) -> int:
    """How many finished episodes (cells) the run directory ``path`` holds."""
    return sum(1 for _ in Path(path).glob("episodes/*/metrics.json"))


def is_skeleton(path: Path) -> bool:
    """True where ``path`` holds nothing but what a run writes before its first episode finishes: not a run."""
    return all(p.name in SKELETON for p in path.iterdir()) and finished_episodes(path) == 0


def discard_run_dir(path: Path, created: bool) -> bool:
    """Remove what a command that stopped before its first finished episode wrote into ``path`` (the directory
    too, where the command ``created`` it); True if it did. A directory with a finished episode is kept."""
    if not path.is_dir() or finished_episodes(path) or not is_skeleton(path):
        return False
    if created:
        shutil.rmtree(path, ignore_errors=True)
    else:
        for name in SKELETON:
            target = path / name
            if target.is_dir():
                shutil.rmtree(target, ignore_errors=True)
            elif target.exists():
                target.unlink()
    return True


def create_run_dir(base: str | Path, label: str, out: str | Path | None = None, resume: bool = False) -> Path:
    """Make ``out`` if given, else ``base/<UTC time>-<label>`` (a suffix keeps names unique). An ``out`` that holds
    a run already (a finished episode) is refused unless ``resume`` (finishing that run), as is one that holds
    files that are not a run; one that holds only what a run writes before its first episode (a run that failed
    at its start) is reused."""
    if out is not None:
        path = Path(out)
        if path.exists() and not path.is_dir():
            raise ConfigError(f"--out {path}: a file, not a directory")
        if path.is_dir() and any(path.iterdir()) and not resume:
            if finished_episodes(path):
                raise ConfigError(
                    f"--out {path}: already holds a run; finish it with --resume {path}, or choose another directory"
                )
            if not is_skeleton(path):
                raise ConfigError(f"--out {path}: holds files that are not a run; choose an empty or new directory")
            discard_run_dir(path, created=False)  # what a failed start left: not a run
        try:
            path.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise ConfigError(f"--out {path}: cannot create the run directory ({exc.strerror or exc})") from exc
        return path
    stamp = dt.datetime.now(dt.timezone.utc).strftime("%Y%m%d-%H%M%S")
    slug = re.sub(r"[^A-Za-z0-9_.-]+", "-", label).strip("-") or "run"
    path = Path(base) / f"{stamp}-{slug}"
    n = 1
    while path.exists():
        n += 1
        path = Path(base) / f"{stamp}-{slug}-{n}"
    try:
        path.mkdir(parents=True)
    except OSError as exc:
        raise ConfigError(f"{path}: cannot create the run directory ({exc.strerror or exc})") from exc
    return path


def read_run_config(run_dir: str | Path, flag: str | None = None):
    """The resolved config a run saved (``config.yaml``), read back; ``ConfigError`` naming the file when it is
    missing or damaged."""
    run_dir = Path(run_dir)
    where = f"{flag} {run_dir}" if flag else str(run_dir)
    if not run_dir.is_dir():
        raise ConfigError(f"{where}: {'a file, not a run directory' if run_dir.exists() else 'no such directory'}")
    path = run_dir / "config.yaml"
    if not path.is_file():
        raise ConfigError(f"{where}: not a run directory (no config.yaml)")
    data = read_yaml(path, "run config")
    try:
        return apply_overrides(ExperimentConfig(), data or {})
    except ConfigError as exc:
        raise ConfigError(f"{path}: damaged, or written by another version ({exc})") from None


def read_cell_config(run_dir: str | Path, cell: str) -> ExperimentConfig:
    """The config cell ``cell`` of a run ran with: the run's ``config.yaml`` and the cell's axis values (its
    ``cell.json``)."""
    run_dir = Path(run_dir)
    config = read_run_config(run_dir)
    info_path = run_dir / "episodes" / cell / "cell.json"
    if info_path.is_file():
        config = apply_values(config, (read_json(info_path, "cell file") or {}).get("values", {}))
    return config


def _redact_word(word: str) -> str:
    if "://" not in word:
        return word
    key, eq, value = word.rpartition("=") if "=" in word.split("://")[0] else ("", "", word)
    return key + eq + (redact_url(value) or "")


def write_run_metadata(run_dir: Path, config: Any, command: str, extra: dict | None = None) -> None:
    """Save ``config.yaml`` (the resolved config) and ``run.json`` (command, version, revision, time, and
    ``extra``, e.g. the model and endpoint host). URLs lose their credentials and queries on the way."""
    data = to_dict(config)
    if isinstance(data.get("lmm"), dict):
        data["lmm"]["base_url"] = redact_url(data["lmm"].get("base_url"))
    (run_dir / "config.yaml").write_text(yaml.safe_dump(data, sort_keys=False), encoding="utf-8")
    command = " ".join(_redact_word(w) for w in command.split(" "))
    meta = {
        "command": command,
        "lmmcodrive_version": __version__,
        "git_revision": git_revision(),
        "started_utc": dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"),
        **(extra or {}),
    }
    (run_dir / "run.json").write_text(json.dumps(meta, indent=2) + "\n", encoding="utf-8")
