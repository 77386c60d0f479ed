"""Reading the files a user names or a run left behind, and writing outputs whole or not at all.

Every reader turns what can go wrong with a file (missing, a directory, not UTF-8 text, not valid YAML or JSON,
a damaged array archive) into one ``ConfigError`` line that names the file; every writer writes under a temporary
name beside the target and renames it into place when complete, so that a failed or interrupted write never
replaces a good file with a broken one.
"""

from __future__ import annotations

import contextlib
import csv
import json
import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import yaml

from lmmcodrive.errors import ConfigError


def read_text(path: str | Path, what: str = "file") -> str:
    """The UTF-8 text of ``path``; ``ConfigError`` naming it when it is missing, a directory, unreadable or binary."""
    path = Path(path)
    if path.is_dir():
        raise ConfigError(f"{path}: a directory, not a {what}")
    if not path.exists():
        raise ConfigError(f"{path}: no such {what}")
    try:
        return path.read_text(encoding="utf-8")
    except UnicodeDecodeError:
        article = "an" if what[:1] in "aeiou" else "a"
        raise ConfigError(f"{path}: not a text file ({article} {what} is UTF-8 text)") from None
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read the {what} ({exc.strerror or exc})") from None


#: libyaml's safe loader where PyYAML was built with it (a run's config.yaml in 3 ms, not 30), else PyYAML's own.
_SAFE_LOADER = getattr(yaml, "CSafeLoader", yaml.SafeLoader)


def read_yaml(path: str | Path, what: str = "YAML file") -> Any:
    """The YAML document in ``path`` (see ``read_text`` for the errors; invalid YAML names its first problem)."""
    text = read_text(path, what)
    try:
        return yaml.load(text, Loader=_SAFE_LOADER)
    except yaml.YAMLError as exc:
        raise ConfigError(f"{path}: not valid YAML ({str(exc).splitlines()[0]})") from None


def read_json(path: str | Path, what: str = "JSON file") -> Any:
    """The JSON document in ``path`` (see ``read_text``); a damaged one is named with where it breaks."""
    text = read_text(path, what)
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise ConfigError(f"{path}: damaged {what}, not valid JSON ({exc.msg} at line {exc.lineno})") from None


def read_rows(path: str | Path, missing_ok: bool = False) -> list[dict]:
    """The rows of a CSV table written by a run (a dict per row; an empty file has none); ``ConfigError`` naming
    the file when it is damaged, or missing unless ``missing_ok``."""
    path = Path(path)
    if missing_ok and not path.is_file():
        return []
    try:
        with path.open(newline="", encoding="utf-8") as f:
            return list(csv.DictReader(f)) if path.stat().st_size else []
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        raise ConfigError(f"{path}: damaged table, cannot be read ({exc})") from None


def read_jsonl(path: str | Path) -> list[dict]:
    """The records of a JSON-lines log (none when it is missing); a line cut by an interrupted write becomes a
    record saying so (``fallback: unreadable``), not a silent gap."""
    path = Path(path)
    if not path.is_file():
        return []
    out = []
    for line in path.read_text(encoding="utf-8", errors="replace").splitlines():
        line = line.strip()
        if line:
            try:
                out.append(json.loads(line))
            except json.JSONDecodeError:
                out.append({"kind": "?", "errors": ["unreadable log line"], "fallback": "unreadable"})
    return out


def user_cache_dir() -> Path:
    """The project's directory in the user's cache (``$XDG_CACHE_HOME/lmmcodrive``, else ``~/.cache/lmmcodrive``):
    the LMM's answers, the memory store, the generated town's OpenDRIVE text."""
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "lmmcodrive"


def make_parent(path: str | Path, flag: str | None = None) -> Path:
    """Create the directory ``path`` goes into; ``ConfigError`` naming ``flag`` (or the path) when it cannot be."""
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        where = f"{flag} {path}" if flag else str(path)
        raise ConfigError(f"{where}: cannot create {path.parent} ({exc.strerror or exc})") from None
    return path


@contextlib.contextmanager
def atomic_path(path: str | Path, flag: str | None = None) -> Iterator[Path]:
    """A temporary path beside ``path`` (same suffix, so writers that go by the extension still work) to write
    to; renamed to ``path`` when the block completes, removed when it raises. The parent is created
    (``make_parent``)."""
    path = make_parent(path, flag)
    tmp = path.with_name(f".{path.stem}.{os.getpid()}.partial{path.suffix}")
    try:
        yield tmp
        os.replace(tmp, path)
    except PermissionError as exc:
        raise ConfigError(f"{flag + ' ' if flag else ''}{path}: cannot write ({exc.strerror or exc})") from None
    finally:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()


def write_text(path: str | Path, text: str, flag: str | None = None) -> Path:
    """Write ``text`` to ``path`` whole (``atomic_path``)."""
    path = Path(path)
    with atomic_path(path, flag) as tmp:
        tmp.write_text(text, encoding="utf-8")
    return path
