"""Run directories: one folder per run holding its resolved config, code revision and outputs."""

from __future__ import annotations

import datetime as dt
import json
import re
import subprocess
from pathlib import Path
from typing import Any

import yaml

from lmmcodrive import __version__
from lmmcodrive.config import to_dict
from lmmcodrive.errors import ConfigError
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


def create_run_dir(base: str | Path, label: str, out: str | Path | None = None, resume: bool = False) -> Path:
    """Make ``out`` if given, else ``base/<UTC time>-<label>`` (a suffix keeps names unique). An ``out`` that holds
    files already is refused unless ``resume`` (finishing that run)."""
    if out is not None:
        path = Path(out)
        if path.is_dir() and any(path.iterdir()) and not resume:
            raise ConfigError(
                f"--out {path}: already holds a run; finish it with --resume {path}, or choose another directory"
            )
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
