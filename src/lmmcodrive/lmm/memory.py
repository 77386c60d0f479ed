"""The memory of past decisions (DESIGN §8): a bounded SQLite store of records that accumulates across runs.

A record is one decision the model made (origin ``lmm``), a baseline decision put there by ``lmmcodrive memory
seed`` (``seeded``), or a reflection on a collision (``lesson``, linked to the records it reflects on, whose
``lesson`` field then carries its text). It keeps the task kind (``schedule`` or ``group``), the first BEV image
(PNG), the prompt text, the response, the parsed decision, the outcome that followed (filled when it is known: the
pick-up waits of the requests a schedule assigned; the collisions and the smallest vehicle distance in the rounds
after a grouping), the embedding with the embedder's id, run, episode and simulated time.

Capacity ``M``: after each insert the oldest records that are not pinned are evicted until at most ``M`` remain
(pinned records are never evicted and count towards ``M``). The database runs in WAL mode and every record is one
transaction, so a process killed mid-write leaves a readable store with every record it completed; several
processes may write at once (30 s busy timeout).

Retrieval (``top_k``) answers from an in-memory matrix of the unit embeddings of one (kind, embedder): this
connection's own inserts and evictions update it in place, and it is rebuilt when another connection has committed
(SQLite's ``data_version``); records embedded by another embedder are ignored, not mixed.
"""

from __future__ import annotations

import base64
import dataclasses
import hashlib
import json
import sqlite3
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from lmmcodrive.errors import ConfigError
from lmmcodrive.files import atomic_path, read_text, user_cache_dir

ORIGINS = ("lmm", "seeded", "lesson")
KINDS = ("schedule", "group")

_SCHEMA = """
CREATE TABLE IF NOT EXISTS records (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    kind TEXT NOT NULL,
    origin TEXT NOT NULL,
    pinned INTEGER NOT NULL DEFAULT 0,
    created REAL NOT NULL,
    run TEXT NOT NULL DEFAULT '',
    episode TEXT NOT NULL DEFAULT '',
    time REAL NOT NULL DEFAULT 0,
    image BLOB,
    prompt TEXT NOT NULL DEFAULT '',
    response TEXT NOT NULL DEFAULT '',
    decision TEXT,
    outcome TEXT,
    embedding BLOB,
    dim INTEGER NOT NULL DEFAULT 0,
    embedder TEXT,
    lesson TEXT,
    links TEXT
);
CREATE INDEX IF NOT EXISTS records_kind ON records (kind, embedder);
"""


def default_memory_path() -> Path:
    """``memory.sqlite`` in the user's cache directory (beside the LMM answer cache)."""
    return user_cache_dir() / "memory.sqlite"


@dataclass
class MemoryRecord:
    kind: str
    origin: str
    prompt: str = ""
    response: str = ""
    decision: Any = None
    outcome: dict | None = None
    image: bytes | None = None
    embedding: np.ndarray | None = None
    embedder: str | None = None
    run: str = ""
    episode: str = ""
    time: float = 0.0
    pinned: bool = False
    lesson: str | None = None
    links: list[int] = field(default_factory=list)
    id: int | None = None
    created: float = 0.0

    def summary(self) -> dict:
        """The record without image and embedding (for listings, logs and few-shot text)."""
        return {
            "id": self.id,
            "kind": self.kind,
            "origin": self.origin,
            "pinned": self.pinned,
            "run": self.run,
            "episode": self.episode,
            "time": self.time,
            "embedder": self.embedder,
            "outcome": self.outcome,
            "lesson": self.lesson,
            "links": self.links,
        }


_COLUMNS = (
    "id, kind, origin, pinned, created, run, episode, time, image, prompt, response, decision, outcome, "
    "embedding, dim, embedder, lesson, links"
)


def _row_to_record(row) -> MemoryRecord:
    (rid, kind, origin, pinned, created, run, episode, t, image, prompt, response, decision, outcome, emb, _,
     embedder, lesson, links) = row  # fmt: skip
    return MemoryRecord(
        kind=kind,
        origin=origin,
        prompt=prompt,
        response=response,
        decision=json.loads(decision) if decision else None,
        outcome=json.loads(outcome) if outcome else None,
        image=image,
        embedding=np.frombuffer(emb, dtype="<f4").copy() if emb else None,
        embedder=embedder,
        run=run,
        episode=episode,
        time=t,
        pinned=bool(pinned),
        lesson=lesson,
        links=json.loads(links) if links else [],
        id=rid,
        created=created,
    )


class MemoryStore:
    """Records in one SQLite file (created with its directory on first use; ``readonly`` opens an existing one
    without writing)."""

    def __init__(self, path: str | Path, capacity: int = 1000, readonly: bool = False) -> None:
        if capacity < 1:
            raise ConfigError("memory.capacity: must be at least 1")
        self.path, self.capacity, self.readonly = Path(path), capacity, readonly
        try:
            if readonly:
                if not self.path.is_file():
                    raise ConfigError(f"--memory {self.path}: no memory there")
                self._db = sqlite3.connect(f"file:{self.path}?mode=ro", uri=True, timeout=30.0, isolation_level=None)
            else:
                self.path.parent.mkdir(parents=True, exist_ok=True)
                self._db = sqlite3.connect(str(self.path), timeout=30.0, isolation_level=None)
                self._db.execute("PRAGMA journal_mode=WAL")
                self._db.execute("PRAGMA synchronous=NORMAL")  # WAL: safe against a killed process
                self._db.executescript(_SCHEMA)
            self._db.execute("PRAGMA busy_timeout=30000")
            self._db.execute("SELECT COUNT(*) FROM records").fetchone()
        except sqlite3.Error as exc:
            raise ConfigError(f"--memory {self.path}: not a readable memory ({exc})") from None
        self._matrices: dict[tuple[str, str], tuple[int, np.ndarray, np.ndarray]] = {}

    # -- writing -----------------------------------------------------------------------------------------------

    def add(self, record: MemoryRecord) -> int:
        """Insert ``record`` and evict beyond capacity, in one transaction; its new id."""
        with self._tx() as db:
            rid, evicted = self._insert(db, record)
        self._track(record, rid, evicted)
        return rid

    def add_many(self, records: list[MemoryRecord]) -> list[int]:
        """Insert ``records`` in one transaction (bulk import); their ids."""
        with self._tx() as db:
            done = [self._insert(db, r) for r in records]
        for r, (rid, evicted) in zip(records, done, strict=True):
            self._track(r, rid, evicted)
        return [rid for rid, _ in done]

    def _track(self, record: MemoryRecord, rid: int, evicted: list[int]) -> None:
        """Keep the cached matrices in step with this connection's own writes (others' show in data_version)."""
        for key, (version, ids, m) in list(self._matrices.items()):
            if evicted:
                keep = ~np.isin(ids, evicted)
                ids, m = ids[keep], m[keep]
            if (
                key == (record.kind, record.embedder)
                and record.embedding is not None
                and record.origin != "lesson"
                and (m.size == 0 or m.shape[1] == len(record.embedding))
            ):
                row = np.asarray(record.embedding, dtype=np.float32)[None, :]
                row = row / max(float(np.linalg.norm(row)), 1e-12)
                ids, m = np.append(ids, rid), (row if m.size == 0 else np.vstack([m, row]))
            self._matrices[key] = (version, ids, m)

    def _insert(self, db, record: MemoryRecord) -> tuple[int, list[int]]:
        if record.kind not in KINDS or record.origin not in ORIGINS:
            raise ValueError(f"a memory record needs a kind in {KINDS} and an origin in {ORIGINS}")
        emb = None if record.embedding is None else np.asarray(record.embedding, dtype="<f4")
        cur = db.execute(
            "INSERT INTO records (kind, origin, pinned, created, run, episode, time, image, prompt, response, "
            "decision, outcome, embedding, dim, embedder, lesson, links) "
            "VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
            (
                record.kind,
                record.origin,
                int(record.pinned),
                record.created or time.time(),
                record.run,
                record.episode,
                float(record.time),
                record.image,
                record.prompt,
                record.response,
                json.dumps(record.decision) if record.decision is not None else None,
                json.dumps(record.outcome) if record.outcome is not None else None,
                emb.tobytes() if emb is not None else None,
                0 if emb is None else len(emb),
                record.embedder,
                record.lesson,
                json.dumps(record.links) if record.links else None,
            ),
        )
        rid = int(cur.lastrowid)
        evicted: list[int] = []
        excess = db.execute("SELECT COUNT(*) FROM records").fetchone()[0] - self.capacity
        if excess > 0:
            evicted = [
                r[0] for r in db.execute("SELECT id FROM records WHERE pinned = 0 ORDER BY id LIMIT ?", (excess,))
            ]
            db.executemany("DELETE FROM records WHERE id = ?", [(i,) for i in evicted])
        return rid, evicted

    def set_outcome(self, rid: int, outcome: dict) -> None:
        with self._tx() as db:
            db.execute("UPDATE records SET outcome = ? WHERE id = ?", (json.dumps(outcome), rid))

    def add_lesson(self, lesson: MemoryRecord, pin: bool = True) -> int:
        """Store a reflection (``origin: lesson``) and attach its text to the records it links."""
        lesson.origin, lesson.pinned = "lesson", pin
        rid = self.add(lesson)
        with self._tx() as db:
            for linked in lesson.links:
                row = db.execute("SELECT lesson FROM records WHERE id = ?", (linked,)).fetchone()
                if row is not None:
                    text = (row[0] + "\n" if row[0] else "") + str(lesson.response)
                    db.execute("UPDATE records SET lesson = ? WHERE id = ?", (text, linked))
        return rid

    def clear(self) -> int:
        with self._tx() as db:
            n = db.execute("SELECT COUNT(*) FROM records").fetchone()[0]
            db.execute("DELETE FROM records")
        self._matrices.clear()
        return int(n)

    def _tx(self):
        if self.readonly:
            raise ConfigError(f"{self.path}: the memory is open read-only")
        return _Transaction(self._db)

    # -- reading -----------------------------------------------------------------------------------------------

    def get(self, rid: int) -> MemoryRecord | None:
        row = self._db.execute(f"SELECT {_COLUMNS} FROM records WHERE id = ?", (rid,)).fetchone()
        return _row_to_record(row) if row else None

    def records(self, kind: str | None = None, limit: int | None = None, newest_first: bool = True):
        query = f"SELECT {_COLUMNS} FROM records" + (" WHERE kind = ?" if kind else "")
        query += " ORDER BY id " + ("DESC" if newest_first else "ASC") + (f" LIMIT {int(limit)}" if limit else "")
        return [_row_to_record(r) for r in self._db.execute(query, (kind,) if kind else ())]

    def __len__(self) -> int:
        return int(self._db.execute("SELECT COUNT(*) FROM records").fetchone()[0])

    def stats(self) -> dict:
        rows = self._db.execute(
            "SELECT kind, origin, COALESCE(embedder, '-'), COUNT(*), SUM(pinned), SUM(lesson IS NOT NULL) "
            "FROM records GROUP BY kind, origin, embedder"
        ).fetchall()
        return {
            "path": str(self.path),
            "records": len(self),
            "capacity": self.capacity,
            "bytes": self.path.stat().st_size if self.path.exists() else 0,
            "groups": [
                {"kind": k, "origin": o, "embedder": e, "records": n, "pinned": int(p or 0), "with_lesson": int(w)}
                for k, o, e, n, p, w in rows
            ],
        }

    def _version(self) -> int:
        # changes when another connection commits; this connection's own writes are applied by _track
        return int(self._db.execute("PRAGMA data_version").fetchone()[0])

    def matrix(self, kind: str, embedder: str) -> tuple[np.ndarray, np.ndarray]:
        """Ids ``(R,)`` and unit embeddings ``(R, D)`` of the records of ``kind`` embedded by ``embedder``."""
        key = (kind, embedder)
        version = self._version()
        cached = self._matrices.get(key)
        if cached is not None and cached[0] == version:
            return cached[1], cached[2]
        rows = self._db.execute(
            "SELECT id, embedding FROM records WHERE kind = ? AND embedder = ? AND embedding IS NOT NULL "
            "AND origin != 'lesson' ORDER BY id",
            key,
        ).fetchall()
        ids = np.array([r[0] for r in rows], dtype=np.int64)
        if rows:
            m = np.stack([np.frombuffer(r[1], dtype="<f4") for r in rows]).astype(np.float32)
            m /= np.maximum(np.linalg.norm(m, axis=1, keepdims=True), 1e-12)
        else:
            m = np.zeros((0, 0), dtype=np.float32)
        self._matrices[key] = (version, ids, m)
        return ids, m

    def top_k(self, query: np.ndarray, kind: str, embedder: str, k: int) -> list[tuple[int, float]]:
        """The ``k`` most cosine-similar records of ``kind`` by ``embedder``: ``[(id, similarity)]``, best first;
        empty for an empty memory."""
        ids, m = self.matrix(kind, embedder)
        if len(ids) == 0 or k <= 0:
            return []
        q = np.asarray(query, dtype=np.float32)
        if q.shape != (m.shape[1],):
            return []  # another embedding size under the same id: never mixed
        q = q / max(float(np.linalg.norm(q)), 1e-12)
        sim = m @ q
        k = min(k, len(ids))
        best = np.argpartition(-sim, k - 1)[:k]
        best = best[np.lexsort((ids[best], -sim[best]))]  # by similarity, ties by age
        return [(int(ids[j]), float(sim[j])) for j in best]

    # -- moving memories ---------------------------------------------------------------------------------------

    def export(self, path: str | Path) -> int:
        """Write every record to ``path``: a memory file (``.sqlite``, ``.sqlite3``, ``.db``) or JSON lines
        (``.jsonl``: one record per line, image and embedding included); the number written. The file appears
        whole or not at all; ``ConfigError`` for another extension."""

        path = Path(path)
        kind = export_kind(path)
        with atomic_path(path, "memory export") as tmp:
            if kind == "jsonl":
                with tmp.open("w", encoding="utf-8") as f:
                    for rec in self.records(newest_first=False):
                        f.write(json.dumps(record_to_json(rec)) + "\n")
            else:
                out = sqlite3.connect(str(tmp))
                try:
                    self._db.backup(out)
                finally:
                    out.close()
        return len(self)

    def import_from(self, path: str | Path) -> int:
        """Add the records of an exported file (a memory file or JSON lines, told apart by content) that this
        memory does not hold yet; the number added. Records are keyed by their content, so importing the same
        file twice, or a memory into itself, adds nothing the second time."""
        return self.add_records(read_export(path))

    def add_records(self, records) -> int:
        """Add records read from another store, oldest first, except those this store holds already (same
        ``content_key``): new ids; links among them are kept (to a record held already: to that one), links to
        records not among them dropped. The number added."""
        held = {content_key(r): r.id for r in self.records(newest_first=False)}
        mapping: dict[int, int] = {}
        n = 0
        with self._tx() as db:
            for rec in records:
                old, key = rec.id, content_key(rec)
                if key in held:
                    mapping[old] = held[key]
                    continue
                rec = dataclasses.replace(rec, id=None, links=[mapping[i] for i in rec.links if i in mapping])
                mapping[old] = held[key] = self._insert(db, rec)[0]
                n += 1
        self._matrices.clear()
        return n

    def close(self) -> None:
        self._db.close()


EXPORT_SUFFIXES = {".sqlite": "sqlite", ".sqlite3": "sqlite", ".db": "sqlite", ".jsonl": "jsonl"}


def export_kind(path: Path) -> str:
    """``sqlite`` or ``jsonl`` by the file's extension; ``ConfigError`` for one ``export`` does not write."""
    kind = EXPORT_SUFFIXES.get(path.suffix.lower())
    if kind is None:
        raise ConfigError(
            f"memory export {path}: write a memory file (.sqlite, .sqlite3, .db) or JSON lines (.jsonl), "
            f"not {path.suffix or 'a file without extension'}"
        )
    return kind


def content_key(record: MemoryRecord) -> str:
    """What makes a record the same record wherever it was copied: everything but its id and the fields filled
    in later (outcome, lesson text, links, pinning)."""

    h = hashlib.sha256()
    for part in (record.kind, record.origin, repr(float(record.created)), record.run, record.episode,
                 repr(float(record.time)), record.prompt, record.response, json.dumps(record.decision),
                 record.embedder or ""):  # fmt: skip
        h.update(str(part).encode("utf-8") + b"\x00")
    h.update(record.image or b"")
    return h.hexdigest()


def record_to_json(record: MemoryRecord) -> dict:
    """A record as one JSON object (image base64, embedding a list of floats)."""

    data = dataclasses.asdict(record)
    data["image"] = base64.b64encode(record.image).decode("ascii") if record.image is not None else None
    data["embedding"] = None if record.embedding is None else [float(v) for v in record.embedding]
    return data


def record_from_json(data: Any) -> MemoryRecord:
    """The inverse of ``record_to_json``; ``ValueError`` for what is not such an object."""

    if not isinstance(data, dict):
        raise ValueError("not a JSON object")
    names = {f.name for f in dataclasses.fields(MemoryRecord)}
    unknown = set(data) - names
    if unknown:
        raise ValueError(f"unknown field(s) {', '.join(sorted(unknown))}")
    data = dict(data)
    if data.get("image") is not None:
        data["image"] = base64.b64decode(data["image"], validate=True)
    if data.get("embedding") is not None:
        data["embedding"] = np.asarray(data["embedding"], dtype=np.float32)
    record = MemoryRecord(**data)
    if record.kind not in KINDS or record.origin not in ORIGINS:
        raise ValueError(f"kind must be one of {', '.join(KINDS)} and origin one of {', '.join(ORIGINS)}")
    return record


def read_export(path: str | Path) -> list[MemoryRecord]:
    """The records of a file ``MemoryStore.export`` wrote (a memory file or JSON lines, told apart by content),
    oldest first; ``ConfigError`` naming the file for anything else."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"memory import {path}: {'a directory' if path.is_dir() else 'no such file'}")
    with path.open("rb") as f:
        is_sqlite = f.read(16) == b"SQLite format 3\x00"
    if not is_sqlite:
        return _read_jsonl(path)
    try:
        other = MemoryStore(path, capacity=10**9, readonly=True)
    except ConfigError as exc:
        raise ConfigError(f"memory import {path}: {str(exc).split(': ', 1)[-1]}") from None
    try:
        return other.records(newest_first=False)
    except sqlite3.Error as exc:
        raise ConfigError(f"memory import {path}: not a readable memory ({exc})") from None
    finally:
        other.close()


def _read_jsonl(path: Path) -> list[MemoryRecord]:
    records = []
    try:
        text = read_text(path, "memory export")
    except ConfigError as exc:
        raise ConfigError(f"memory import {exc}; import takes what 'lmmcodrive memory export' writes") from None
    for n, line in enumerate(text.splitlines(), 1):
        if not line.strip():
            continue
        try:
            records.append(record_from_json(json.loads(line)))
        except (ValueError, TypeError) as exc:  # json.JSONDecodeError and binascii.Error are ValueErrors
            raise ConfigError(
                f"memory import {path}: line {n} is not a memory record ({exc}); import takes what "
                "'lmmcodrive memory export' writes (.sqlite or .jsonl)"
            ) from None
    return records


class _Transaction:
    def __init__(self, db: sqlite3.Connection) -> None:
        self.db = db

    def __enter__(self) -> sqlite3.Connection:
        self.db.execute("BEGIN IMMEDIATE")
        return self.db

    def __exit__(self, exc_type, exc, tb) -> None:
        self.db.execute("COMMIT" if exc_type is None else "ROLLBACK")
