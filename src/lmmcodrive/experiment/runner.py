"""Running the cells of a grid: one after another, in a local process pool, or as Ray tasks.

A cell works in ``episodes/.<name>.partial`` and is renamed to ``episodes/<name>`` once all its files are written
(``metrics.json`` last of the results), so an interrupted run (Ctrl-C, a killed worker, a lost Ray node) never
leaves a cell that looks finished; ``resume`` reads the finished cells back and runs the others from their start.

Executors:

* ``serial``: in this process, sharing one scenario per map and one LMM runtime (what ``compare`` always did).
* ``pool``: ``jobs`` worker processes (spawned; each keeps its scenarios and LMM runtime between cells). Inside a
  pool ``planner.parallel`` is ``batch``, so pools never nest. Workers write their cells' directories; an LMM
  cell's workers share the answer cache and memory (SQLite in WAL mode, several writers are safe). The spend
  guard (``lmm.max_calls``, ``lmm.max_tokens``) is divided between the workers, so the run as a whole keeps it.
* ``ray``: each cell is a Ray task (a local Ray instance, or a cluster at ``ray_address``). A task shares no file
  with the driver: it returns its cell's files, and for an LMM cell the answers, retrievals and memory records it
  added to copies of the driver's cache and memory shipped with it; the driver writes them all. Ray tasks of one
  run do not see each other's memory updates (pool workers do).
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import json
import logging
import os
import platform
import shutil
import tempfile
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path

from lmmcodrive.config import ExperimentConfig, to_dict
from lmmcodrive.errors import ConfigError, ExperimentError
from lmmcodrive.experiment.episode import EpisodeResult, Scenario, run_episode
from lmmcodrive.experiment.grid import Cell
from lmmcodrive.experiment.setup import build_scenario, expected_calls, needs_model

log = logging.getLogger(__name__)
EXECUTORS = ("serial", "pool", "ray")
PROGRESS_EVERY = 10  # rounds between simulated-time reports from pool workers


def cell_dir(run_dir: Path, name: str) -> Path:
    return run_dir / "episodes" / name


def partial_cell_dir(run_dir: Path, name: str) -> Path:
    return run_dir / "episodes" / f".{name}.partial"


def _read_rows(path: Path) -> list[dict]:
    try:
        with path.open(newline="", encoding="utf-8") as f:
            return list(csv.DictReader(f)) if path.stat().st_size else []
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        raise ConfigError(f"{path}: damaged table, cannot be read ({exc})") from None


def load_cell(run_dir: Path, name: str) -> EpisodeResult | None:
    """A finished cell read back (metrics, requests, rounds; no frames), or None if it is not finished;
    ``ConfigError`` naming the file when one of them is damaged."""
    from lmmcodrive.files import read_json

    out = cell_dir(run_dir, name)
    if not (out / "metrics.json").is_file():
        return None
    metrics = read_json(out / "metrics.json", "metrics file")
    info = read_json(out / "cell.json", "cell file") if (out / "cell.json").is_file() else {}
    if not isinstance(metrics, dict) or not isinstance(info, dict):
        raise ConfigError(f"{out}: damaged cell files (metrics.json and cell.json hold JSON objects)")
    method = info.get("method") or name.rsplit("-ep", 1)[0].rsplit("-", 1)[-1]
    episode = int(info.get("episode") or name.rsplit("-ep", 1)[1])
    return EpisodeResult(method, episode, metrics, _read_rows(out / "requests.csv"), _read_rows(out / "rounds.csv"))


def _write_rows(path: Path, rows: list[dict]) -> None:
    if not rows:
        path.write_text("", encoding="utf-8")
        return
    with path.open("w", newline="", encoding="utf-8") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)


def write_cell_files(out: Path, cell: Cell, result: EpisodeResult, wall_s: float | None = None) -> None:
    """The files of a finished cell into ``out`` (metrics.json last); ``wall_s``: how long the episode ran, beside
    the host, process and its niceness (``nice``: a cell timed at a lower priority is not comparable)."""
    out.mkdir(parents=True, exist_ok=True)
    info = {"name": cell.name, "method": result.method, "episode": result.episode, "values": cell.values,
            "wall_s": wall_s, "host": platform.node(), "pid": os.getpid(), "nice": os.nice(0)}  # fmt: skip
    (out / "cell.json").write_text(json.dumps(info, indent=2, default=str) + "\n", encoding="utf-8")
    _write_rows(out / "requests.csv", result.requests)
    _write_rows(out / "rounds.csv", result.rounds)
    if result.frames is not None:
        result.frames.save(out / "frames.npz")
    (out / "metrics.json").write_text(json.dumps(result.metrics, indent=2) + "\n", encoding="utf-8")


def finish_cell(run_dir: Path, name: str) -> None:
    """Rename a cell's partial directory to its final name (replacing an older one)."""
    final = cell_dir(run_dir, name)
    if final.exists():
        shutil.rmtree(final)
    os.replace(partial_cell_dir(run_dir, name), final)


# -- one cell, in whatever process runs it -----------------------------------------------------------------------


def scenario_key(config: ExperimentConfig) -> str:
    """What a scenario depends on (map, routing, demand): cells with the same key share one."""
    return json.dumps([to_dict(config.map), to_dict(config.routing), to_dict(config.demand)], sort_keys=True)


class _Resources:
    """Scenarios (one per map, routing and demand) and LMM runtimes (one per lmm and memory config) of a process."""

    def __init__(self, runtime=None, scenario: Scenario | None = None, budget_share: int = 1) -> None:
        self._scenarios: dict[str, Scenario] = {}
        self._runtimes: dict[str, object] = {}
        self._given_runtime = runtime
        self._given_scenario = scenario
        self.budget_share = budget_share
        self._warm: set[str] = set()

    @staticmethod
    def key(config: ExperimentConfig) -> str:
        return scenario_key(config)

    def scenario(self, config: ExperimentConfig) -> Scenario:
        key = self.key(config)
        if self._given_scenario is not None and not self._scenarios:
            self._scenarios[key] = self._given_scenario
        if key not in self._scenarios:
            self._scenarios[key] = build_scenario(config)
        return self._scenarios[key]

    def warm_up(self, config: ExperimentConfig) -> None:
        """Once per process and planner: plan one round of a throwaway world, all its vehicles in one group, so
        that loading the compiled kernels (about half a second in a new process) is not timed as a cell's first
        MPC round. The cell's own world, planner and random numbers are untouched."""
        import numpy as np

        from lmmcodrive.plan.planner import make_planner
        from lmmcodrive.sim.demand import generate_requests
        from lmmcodrive.sim.world import World

        if config.planner.name in self._warm:
            return
        self._warm.add(config.planner.name)
        scenario = self.scenario(config)
        rng = np.random.default_rng(0)
        requests = generate_requests(scenario.points, scenario.distances, rng, config.demand, config.episode.time_cap)
        world = World(scenario.network, scenario.router, config, requests, rng, scenario.points)
        problem = world.planning_problem()
        if config.planner.name != "independent" and len(problem.x0) > 1:
            problem = dataclasses.replace(problem, groups=(np.arange(len(problem.x0)),))
        planner = make_planner(config.planner, config.vehicle)
        try:
            planner.plan(problem)
        finally:
            close = getattr(planner, "close", None)
            if close is not None:
                close()

    def runtime(self, config: ExperimentConfig, run: str):
        if self._given_runtime is not None:
            return self._given_runtime
        from lmmcodrive.lmm.runtime import open_runtime

        key = json.dumps([to_dict(config.lmm), to_dict(config.memory)], sort_keys=True, default=str)
        if key not in self._runtimes:
            lmm = config.lmm
            if self.budget_share > 1:
                lmm = dataclasses.replace(
                    lmm,
                    max_calls=max(1, lmm.max_calls // self.budget_share),
                    max_tokens=max(1, lmm.max_tokens // self.budget_share),
                )
            self._runtimes[key] = open_runtime(lmm, memory=config.memory, run=run)
        return self._runtimes[key]

    def close(self) -> None:
        for rt in self._runtimes.values():
            rt.close()
        self._runtimes.clear()


def run_cell(
    cell: Cell,
    work: Path,
    resources: _Resources,
    run: str,
    on_round: Callable[[object], None] | None = None,
) -> EpisodeResult:
    """Run one cell, writing its files into ``work`` (its ``lmm.jsonl`` as it goes)."""
    from lmmcodrive.plan.planner import make_planner
    from lmmcodrive.schedule import make_dispatcher

    config = cell.config
    resources.warm_up(config)
    if work.exists():  # left by an interrupted run: the cell starts again
        shutil.rmtree(work)
    work.mkdir(parents=True)
    session = None
    if needs_model(config, cell.method):
        session = resources.runtime(config, run).session(cell.name, work / "lmm.jsonl")
        session.image_dir = work / "images"
    planner = make_planner(config.planner, config.vehicle)
    started = time.perf_counter()
    try:
        dispatcher = make_dispatcher(cell.method, session=session, config=config)
        result = run_episode(
            resources.scenario(config),
            config,
            dispatcher,
            planner,
            cell.episode,
            on_round,
            record=config.render.record,
            lmm=session,
        )
    finally:
        close = getattr(planner, "close", None)
        if close is not None:
            close()
        if session is not None:
            session.close()
    write_cell_files(work, cell, result, round(time.perf_counter() - started, 3))
    return result


# -- pool workers ----------------------------------------------------------------------------------------------

_WORKER: dict = {}


def _init_worker(queue, budget_share: int) -> None:
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the driver's to handle: it cancels and stops us
    parent = os.getppid()

    def watch() -> None:  # a driver killed outright (SIGKILL) takes its workers with it: no orphan runs on
        while True:
            time.sleep(0.5)
            if os.getppid() != parent:
                os._exit(1)

    threading.Thread(target=watch, daemon=True).start()
    _WORKER["queue"] = queue
    _WORKER["resources"] = _Resources(budget_share=budget_share)


def _pool_cell(cell: Cell, run_dir: str, run: str) -> str:
    queue = _WORKER["queue"]
    rounds = [0]

    def on_round(world) -> None:
        rounds[0] += 1
        if rounds[0] % PROGRESS_EVERY == 0:
            queue.put((cell.name, world.time))

    run_dir_p = Path(run_dir)
    run_cell(cell, partial_cell_dir(run_dir_p, cell.name), _WORKER["resources"], run, on_round)
    finish_cell(run_dir_p, cell.name)
    queue.put((cell.name, None))
    return cell.name


def _batch_planner(cell: Cell) -> Cell:
    if cell.config.planner.parallel == "batch":
        return cell
    config = dataclasses.replace(cell.config, planner=dataclasses.replace(cell.config.planner, parallel="batch"))
    return dataclasses.replace(cell, config=config)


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
        resources = _WORKER.setdefault("resources", _Resources())  # a Ray worker runs many tasks: keep its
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
    import sqlite3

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
    from lmmcodrive.lmm.memory import MemoryStore

    store = MemoryStore(path, capacity=10**9, readonly=True)
    try:
        return [r for r in store.records(newest_first=False) if r.id > base_max_id]
    finally:
        store.close()


def _merge_cache(path: Path, rows: dict) -> None:
    """Answers keep the first writer (as in the cache itself); retrievals the last recording."""
    import sqlite3

    from lmmcodrive.lmm.cache import AnswerCache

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
    from lmmcodrive.lmm.cache import default_cache_path
    from lmmcodrive.lmm.memory import MemoryStore, default_memory_path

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
    import sqlite3

    with tempfile.TemporaryDirectory() as tmp:
        copy = Path(tmp) / "copy.sqlite"
        src, dst = sqlite3.connect(str(path), timeout=30.0), sqlite3.connect(str(copy))
        try:
            src.backup(dst)
        finally:
            dst.close()
            src.close()
        return copy.read_bytes()


# -- the driver ----------------------------------------------------------------------------------------------


@dataclasses.dataclass
class Progress:
    """Callbacks of a run: ``cell_done(cell, result)`` after each cell, ``sim_time(cell_name, t)`` as cells run
    (t None: that cell finished)."""

    cell_done: Callable[[Cell, EpisodeResult], None] | None = None
    sim_time: Callable[[str, float | None], None] | None = None


def preflight(cells: Sequence[Cell]) -> dict[str, Scenario]:
    """What would stop the cells at their start, found before any run directory exists: each distinct map is
    loaded with its request points (a bad map, no two points a trip apart), and the largest fleet asked of it is
    placed (too many vehicles). The scenarios built, by their key, for reuse."""
    import numpy as np

    from lmmcodrive.sim.demand import generate_requests
    from lmmcodrive.sim.spawn import min_spawn_separation, spawn_points

    resources = _Resources()
    largest: dict[str, Cell] = {}
    for cell in cells:
        key = resources.key(cell.config)
        resources.scenario(cell.config)
        if key not in largest or cell.config.fleet.vehicles > largest[key].config.fleet.vehicles:
            largest[key] = cell
    for cell in largest.values():
        config, scenario = cell.config, resources.scenario(cell.config)
        rng = np.random.default_rng(cell.episode)
        generate_requests(scenario.points, scenario.distances, rng, config.demand, config.episode.time_cap)
        starts = scenario.router.routable_intervals(arrive=False)
        spawn_points(scenario.network, rng, config.fleet.vehicles, config.fleet.spawn_separation,
                     min_spawn_separation(config.vehicle), starts)  # fmt: skip
    return dict(resources._scenarios)


@dataclasses.dataclass(frozen=True)
class FollowUp:
    """Work that can run in the pool once cell ``cell`` has finished: ``fn(*args)`` (picklable), named ``label``
    in messages."""

    cell: str
    fn: Callable
    args: tuple
    label: str


def run_cells(
    cells: Sequence[Cell],
    run_dir: Path,
    executor: str = "serial",
    jobs: int = 1,
    resume: bool = False,
    progress: Progress | None = None,
    runtime=None,
    scenario: Scenario | None = None,
    ray_address: str | None = None,
    follow_up: FollowUp | None = None,
) -> list[EpisodeResult]:
    """Run every cell not yet finished in ``run_dir`` (all, unless ``resume``; resuming, a cell in which the
    model made none of the decisions is run again too); the results in cell order. With a process pool,
    ``follow_up`` runs in the pool once its cell has finished here (behind the cells still queued, so on a worker
    that the last cells leave idle)."""
    if executor not in EXECUTORS:
        raise ConfigError(f"--executor: unknown executor {executor!r}; known: {', '.join(EXECUTORS)}")
    progress = progress or Progress()
    results: dict[str, EpisodeResult] = {}
    todo = []
    from lmmcodrive.lmm.session import model_failed

    for cell in cells:
        try:
            done = load_cell(run_dir, cell.name) if resume else None
        except ConfigError as exc:
            log.warning("%s; running the cell again", exc)
            done = None
        if done is not None and model_failed(done.metrics):
            done = None  # the model answered none of its questions: run it again (the server may be up now)
        if done is None:
            todo.append(cell)
        else:
            results[cell.name] = done
            if progress.cell_done:
                progress.cell_done(cell, done)
    (run_dir / "episodes").mkdir(parents=True, exist_ok=True)
    if todo and executor == "serial":
        _run_serial(todo, run_dir, results, progress, runtime, scenario)
    elif todo and executor == "pool":
        _run_pool(todo, run_dir, results, progress, max(1, jobs), follow_up)
    elif todo:
        _run_ray(todo, run_dir, results, progress, ray_address)
    return [results[c.name] for c in cells]


def _run_serial(todo, run_dir, results, progress, runtime, scenario) -> None:
    resources = _Resources(runtime=runtime, scenario=scenario)
    try:
        for cell in todo:

            def on_round(world, name=cell.name):
                if progress.sim_time:
                    progress.sim_time(name, world.time)

            result = run_cell(cell, partial_cell_dir(run_dir, cell.name), resources, run_dir.name, on_round)
            finish_cell(run_dir, cell.name)
            results[cell.name] = result
            if progress.cell_done:
                progress.cell_done(cell, result)
    finally:
        resources.close()


def _run_pool(todo, run_dir, results, progress, jobs, follow_up: FollowUp | None = None) -> None:
    import concurrent.futures as cf
    import multiprocessing as mp

    ctx = mp.get_context("spawn")
    queue = ctx.Queue()
    stop = threading.Event()

    def pump() -> None:  # simulated-time reports from the workers
        while not stop.is_set():
            try:
                name, t = queue.get(timeout=0.2)
            except Exception:  # queue.Empty, or the queue closed under us at the end
                continue
            if progress.sim_time:
                progress.sim_time(name, t)

    reader = threading.Thread(target=pump, daemon=True)
    reader.start()
    by_name = {c.name: c for c in todo}
    pool = cf.ProcessPoolExecutor(
        max_workers=min(jobs, len(todo)), mp_context=ctx, initializer=_init_worker, initargs=(queue, jobs)
    )
    try:
        futures = [pool.submit(_pool_cell, _batch_planner(c), str(run_dir), run_dir.name) for c in todo]
        extra = None
        for fut in cf.as_completed(futures):
            try:
                name = fut.result()
            except cf.process.BrokenProcessPool:
                raise ExperimentError(
                    f"a worker process died (killed, or out of memory) while running cells of {run_dir}; the finished "
                    f"cells are kept: --resume {run_dir} runs the others"
                ) from None
            results[name] = load_cell(run_dir, name)
            if progress.cell_done:
                progress.cell_done(by_name[name], results[name])
            if follow_up is not None and name == follow_up.cell:
                extra = pool.submit(follow_up.fn, *follow_up.args)
        if extra is not None:
            try:
                extra.result()
            except Exception as exc:  # its product is made again where it is needed (the report)
                log.warning("%s after %s failed (%s); done later instead", follow_up.label, follow_up.cell, exc)
    except BaseException:
        workers = list((getattr(pool, "_processes", None) or {}).values())
        pool.shutdown(wait=False, cancel_futures=True)
        for proc in workers:  # a running cell is left as .partial
            with contextlib.suppress(Exception):
                proc.terminate()
        for proc in workers:
            with contextlib.suppress(Exception):
                proc.join(timeout=5)
        raise
    else:
        pool.shutdown(wait=True)
    finally:
        stop.set()
        reader.join(timeout=1.0)


def _run_ray(todo, run_dir, results, progress, address) -> None:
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
            cell = _batch_planner(cell)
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
        from lmmcodrive.lmm.cache import default_cache_path

        _merge_cache(Path(config.lmm.cache) if config.lmm.cache else default_cache_path(), out["cache_rows"])
    if out.get("memory_records"):
        from lmmcodrive.lmm.memory import MemoryStore, default_memory_path

        store = MemoryStore(config.memory.path or default_memory_path(), config.memory.capacity)
        try:
            store.add_records(out["memory_records"])
        finally:
            store.close()
    finish_cell(run_dir, cell.name)


def expected_cell_calls(cell: Cell) -> dict:
    """Upper bounds on a cell's model calls, before repairs (0 for a cell that asks no model)."""
    calls = expected_calls(cell.config)
    return {"schedule": calls["schedule_per_episode"], "group": calls["group_per_episode"], "total": calls["total"]}
