"""The record/replay cache of model answers, in SQLite (DESIGN §7).

A key is the SHA-256 of the model name, its parameters, the prompt template and version, the messages' text, and
the key of each image (``lmm.images.image_key``: the data it was drawn from, not its PNG bytes). The value is what
the model answered: text, token usage, latency, answer format. ``record`` reads through (a hit costs no call) and
stores new answers; ``replay`` never calls the network and treats a miss as an error; ``off`` neither reads nor
writes. Several processes may write at once (experiment cells run in parallel): the database runs in WAL mode with
a busy timeout, and an answer is stored with ``INSERT OR IGNORE`` (the first writer of a key wins; both wrote the
same question). Nothing secret is stored: the key never enters the messages.

With memory retrieval on, the cache also keeps which memory records each question retrieved and a snapshot of
those records as they were, so that a replay builds the same few-shot turns (and so the same keys) without the
live memory, which may have grown since, here or on another machine.
"""

from __future__ import annotations

import hashlib
import json
import sqlite3
import time
from pathlib import Path

from lmmcodrive.errors import ConfigError
from lmmcodrive.files import user_cache_dir

MODES = ("record", "replay", "off")

_SCHEMA = """
CREATE TABLE IF NOT EXISTS answers (
    key TEXT PRIMARY KEY,
    created REAL NOT NULL,
    model TEXT NOT NULL,
    kind TEXT NOT NULL,
    answer TEXT NOT NULL
);
CREATE TABLE IF NOT EXISTS retrievals (
    query TEXT PRIMARY KEY,
    keys TEXT NOT NULL
);
CREATE TABLE IF NOT EXISTS memory_snapshot (
    key TEXT PRIMARY KEY,
    record TEXT NOT NULL,
    image BLOB
)
"""


def default_cache_path() -> Path:
    """``lmm.sqlite`` in the user's cache directory (``files.user_cache_dir``)."""
    return user_cache_dir() / "lmm.sqlite"


def cache_key(model: str, parameters: dict, template: str, messages: list[dict]) -> str:
    """The key of a question; ``messages`` with image parts already replaced by their image keys."""
    blob = json.dumps(
        {"model": model, "parameters": parameters, "template": template, "messages": messages},
        sort_keys=True,
        ensure_ascii=True,
        separators=(",", ":"),
    )
    return hashlib.sha256(blob.encode("ascii")).hexdigest()


class AnswerCache:
    """Answers by key in one SQLite file (created with its directory on first use)."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._db = sqlite3.connect(str(self.path), timeout=30.0, isolation_level=None)
            self._db.execute("PRAGMA busy_timeout=30000")
            self._open_shared()
        except (OSError, sqlite3.Error) as exc:
            raise ConfigError(f"--lmm-cache {self.path}: cannot open the cache ({exc})") from None

    def _open_shared(self, wait: float = 30.0) -> None:
        """Write-ahead logging and the tables, retried while another process holds the file: four processes
        opening one new cache at once under load (the full test suite on two cores) saw "database is locked" from
        these statements although the connection waits up to 30 s for a lock elsewhere."""
        deadline = time.monotonic() + wait
        pause = 0.01
        while True:
            try:
                self._db.execute("PRAGMA journal_mode=WAL")
                self._db.executescript(_SCHEMA)
                return
            except sqlite3.OperationalError as exc:
                if "locked" not in str(exc) or time.monotonic() > deadline:
                    raise
                time.sleep(pause)
                pause = min(2 * pause, 0.5)

    def get(self, key: str) -> dict | None:
        row = self._db.execute("SELECT answer FROM answers WHERE key = ?", (key,)).fetchone()
        return json.loads(row[0]) if row else None

    def put(self, key: str, model: str, kind: str, answer: dict) -> None:
        self._db.execute(
            "INSERT OR IGNORE INTO answers (key, created, model, kind, answer) VALUES (?, ?, ?, ?, ?)",
            (key, time.time(), model, kind, json.dumps(answer, sort_keys=True)),
        )

    # which memory records a question retrieved, as they were then (so replay needs no live memory)

    def get_retrieval(self, query: str) -> list[tuple[dict, bytes | None]] | None:
        """The records (JSON form and image) retrieved for ``query`` when it was recorded, or None."""
        row = self._db.execute("SELECT keys FROM retrievals WHERE query = ?", (query,)).fetchone()
        if row is None:
            return None
        out = []
        for key in json.loads(row[0]):
            rec = self._db.execute("SELECT record, image FROM memory_snapshot WHERE key = ?", (key,)).fetchone()
            if rec is None:
                return None
            out.append((json.loads(rec[0]), rec[1]))
        return out

    def put_retrieval(self, query: str, records: list[tuple[dict, bytes | None]]) -> None:
        """Store what ``query`` retrieved: each record's JSON form and image, under a hash of both."""
        keys = []
        self._db.execute("BEGIN IMMEDIATE")
        try:
            for record, image in records:
                text = json.dumps(record, sort_keys=True)
                key = hashlib.sha256(text.encode() + (image or b"")).hexdigest()
                keys.append(key)
                self._db.execute(
                    "INSERT OR IGNORE INTO memory_snapshot (key, record, image) VALUES (?, ?, ?)", (key, text, image)
                )
            self._db.execute("INSERT OR REPLACE INTO retrievals (query, keys) VALUES (?, ?)", (query, json.dumps(keys)))
            self._db.execute("COMMIT")
        except BaseException:
            self._db.execute("ROLLBACK")
            raise

    def __len__(self) -> int:
        return int(self._db.execute("SELECT COUNT(*) FROM answers").fetchone()[0])  # answers only

    def close(self) -> None:
        self._db.close()
