"""The Ray executor: each cell a Ray task that shares no file with the driver. A task returns its cell's files,
and for an LMM cell the answers, retrievals and memory records it added to copies of the driver's cache and memory
shipped with it; the driver writes them all (``experiment.runner`` describes the executors)."""

from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
import os
import shutil
import sqlite3
import tempfile
from pathlib import Path

from lmmcodrive.config import ExperimentConfig, to_dict
from lmmcodrive.errors import ConfigError
from lmmcodrive.experiment.cells import (
    WORKER,
    Resources,
    batch_planner,
    finish_cell,
    load_cell,
    partial_cell_dir,
    run_cell,
)
from lmmcodrive.experiment.grid import Cell
from lmmcodrive.experiment.setup import needs_model
from lmmcodrive.lmm.cache import AnswerCache, default_cache_path
from lmmcodrive.lmm.memory import MemoryStore, default_memory_path

log = logging.getLogger(__name__)
EXECUTORS = ("serial", "pool", "ray")
PROGRESS_EVERY = 10  # rounds between simulated-time reports from pool workers


# -- Ray tasks -----------------------------------------------------------------------------------------------


def _ray_cell(cell: Cell, run: str, shipped: dict | None) -> dict:
    """A cell run in a Ray worker: its files (bytes) and, for an LMM cell, what it added to the cache and memory."""
    with tempfile.TemporaryDirectory(prefix="lmmcodrive-cell-") as tmp:
        tmp_p = Path(tmp)
        config = cell.config
        base_memory = 0
        if shipped is not None:
            cache_path, memory_path = tmp_p / "lmm.sqlite", tmp_p / "memory.sqlite"
            if shipped.get("cache") is not None:
                cache_path.write_bytes(shipped["cache"])
            if shipped.get("memory") is not None:
                memory_path.write_bytes(shipped["memory"])
            base_memory = shipped.get("memory_max_id", 0)
            config = dataclasses.replace(
                config,
                lmm=dataclasses.replace(config.lmm, cache=str(cache_path)),
                memory=dataclasses.replace(config.memory, path=str(memory_path)),
            )
        resources = WORKER.setdefault("resources", Resources())  # a Ray worker runs many tasks: keep its
        work = tmp_p / "cell"  # scenarios and warm kernels; its LMM runtimes are the task's own (its copies)
        try:
            run_cell(dataclasses.replace(cell, config=config), work, resources, run)
        finally:
            resources.close()
        files = {str(p.relative_to(work)): p.read_bytes() for p in sorted(work.rglob("*")) if p.is_file()}
        out: dict = {"name": cell.name, "files": files}
        if shipped is not None:
            out["cache_rows"] = _cache_rows(tmp_p / "lmm.sqlite") if (tmp_p / "lmm.sqlite").is_file() else None
            out["memory_records"] = _new_memory(tmp_p / "memory.sqlite", base_memory)
        return out


def _cache_rows(path: Path) -> dict:
    db = sqlite3.connect(str(path))
    try:
        return {
            table: db.execute(f"SELECT * FROM {table}").fetchall()
            for table in ("answers", "retrievals", "memory_snapshot")
        }
    finally:
        db.close()


def _new_memory(path: Path, base_max_id: int) -> list:
    if not path.is_file():
        return []

    store = MemoryStore(path, capacity=10**9, readonly=True)
    try:
        return [r for r in store.records(newest_first=False) if r.id > base_max_id]
    finally:
        store.close()


def _merge_cache(path: Path, rows: dict) -> None:
    """Answers keep the first writer (as in the cache itself); retrievals the last recording."""

    AnswerCache(path).close()  # creates the file and its tables if needed
    db = sqlite3.connect(str(path), timeout=30.0)
    try:
        with db:
            db.executemany("INSERT OR IGNORE INTO answers VALUES (?, ?, ?, ?, ?)", rows.get("answers", []))
            db.executemany("INSERT OR IGNORE INTO memory_snapshot VALUES (?, ?, ?)", rows.get("memory_snapshot", []))
            db.executemany("INSERT OR REPLACE INTO retrievals VALUES (?, ?)", rows.get("retrievals", []))
    finally:
        db.close()


def _ship(config: ExperimentConfig) -> dict:
    """Copies of the driver's cache and memory for Ray tasks (the memory's largest id, to tell its new records)."""

    out: dict = {"cache": None, "memory": None, "memory_max_id": 0}
    cache = Path(config.lmm.cache) if config.lmm.cache else default_cache_path()
    if config.lmm.cache_mode != "off" and cache.is_file():
        out["cache"] = _sqlite_bytes(cache)
    memory = Path(config.memory.path) if config.memory.path else default_memory_path()
    if config.memory.retrieval != "off" and memory.is_file():
        out["memory"] = _sqlite_bytes(memory)
        store = MemoryStore(memory, capacity=10**9, readonly=True)
        try:
            ids = [r.id for r in store.records(limit=1)]
        finally:
            store.close()
        out["memory_max_id"] = ids[0] if ids else 0
    return out


def _sqlite_bytes(path: Path) -> bytes:
    """A consistent copy of a SQLite database (WAL included) as bytes."""

    with tempfile.TemporaryDirectory() as tmp:
        copy = Path(tmp) / "copy.sqlite"
        src, dst = sqlite3.connect(str(path), timeout=30.0), sqlite3.connect(str(copy))
        try:
            src.backup(dst)
        finally:
            dst.close()
            src.close()
        return copy.read_bytes()


def run_ray(todo, run_dir, results, progress, address) -> None:
    try:
        import ray
    except ImportError:
        raise ConfigError('--executor ray needs Ray: pip install "lmmcodrive[ray]"') from None
    started = False
    if not ray.is_initialized():
        kwargs = {"address": address} if address else {"num_cpus": os.cpu_count() or 1}
        try:
            with _local_ray_environ(address):
                ray.init(
                    ignore_reinit_error=True,
                    log_to_driver=False,
                    include_dashboard=False,
                    runtime_env={"env_vars": _ray_env(address)},
                    **kwargs,
                )
        except Exception as exc:  # ConnectionError and Ray's own errors: say where, in one line
            raise ConfigError(f"--executor ray: cannot start or reach Ray ({address or 'local'}): {exc}") from None
        started = True
    try:
        task = ray.remote(num_cpus=1, max_retries=0)(_ray_cell)
        shipped_by_config: dict[str, object] = {}
        pending = {}
        for cell in todo:
            cell = batch_planner(cell)
            shipped = None
            if needs_model(cell.config, cell.method):
                key = json.dumps([to_dict(cell.config.lmm), to_dict(cell.config.memory)], sort_keys=True, default=str)
                if key not in shipped_by_config:
                    shipped_by_config[key] = ray.put(_ship(cell.config))
                shipped = shipped_by_config[key]
            pending[task.remote(cell, run_dir.name, shipped)] = cell
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1)
            cell = pending.pop(ready[0])
            out = ray.get(ready[0])
            _write_returned(run_dir, cell, out)
            results[cell.name] = load_cell(run_dir, cell.name)
            if progress.cell_done:
                progress.cell_done(cell, results[cell.name])
    except BaseException:
        for ref in list(locals().get("pending", {})):
            with contextlib.suppress(Exception):
                ray.cancel(ref, force=True)
        raise
    finally:
        if started:
            ray.shutdown()


@contextlib.contextmanager
def _local_ray_environ(address: str | None):
    """While a local Ray instance starts: its workers at the driver's priority (``RAY_worker_niceness=0``, unless
    the user set it). Ray starts workers at nice 15 to keep its own daemons responsive on a shared node; on an
    instance started for this run the cells are the work, and at nice 15 they ran 25 % slower beside the daemons
    (docs/performance.md). A cluster's raylets keep their own setting."""
    if address or "RAY_worker_niceness" in os.environ:
        yield
        return
    os.environ["RAY_worker_niceness"] = "0"
    try:
        yield
    finally:
        os.environ.pop("RAY_worker_niceness", None)


def _ray_env(address: str | None) -> dict:
    """Variables a cluster's workers get from the driver: where maps are and the endpoint (never the API key,
    which Ray would keep in its session files; a cluster's nodes need OPENAI_API_KEY set themselves). A local
    instance's workers inherit the driver's environment."""
    if not address:
        return {}
    keep = ("OPENAI_BASE_URL", "LMMCODRIVE_MAPS", "OPENBLAS_CORETYPE")
    return {k: os.environ[k] for k in keep if k in os.environ}


def _write_returned(run_dir: Path, cell: Cell, out: dict) -> None:
    """What a Ray task returned: the cell's files (renamed into place when all are written) and, for an LMM cell,
    its cache rows and memory records, written by the driver into its own files."""
    work = partial_cell_dir(run_dir, cell.name)
    if work.exists():
        shutil.rmtree(work)
    names = sorted(out["files"], key=lambda n: n == "metrics.json")  # metrics.json last
    for name in names:
        path = work / name
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(out["files"][name])
    config = cell.config
    if out.get("cache_rows") and config.lmm.cache_mode == "record":
        _merge_cache(Path(config.lmm.cache) if config.lmm.cache else default_cache_path(), out["cache_rows"])
    if out.get("memory_records"):
        store = MemoryStore(config.memory.path or default_memory_path(), config.memory.capacity)
        try:
            store.add_records(out["memory_records"])
        finally:
            store.close()
    finish_cell(run_dir, cell.name)
