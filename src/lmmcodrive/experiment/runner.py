"""Running the cells of a grid: one after another, in a local process pool, or as Ray tasks.

A cell works in ``episodes/.<name>.partial`` and is renamed to ``episodes/<name>`` once all its files are written
(``metrics.json`` last of the results), so an interrupted run (Ctrl-C, a killed worker, a lost Ray node) never
leaves a cell that looks finished; ``resume`` reads the finished cells back and runs the others from their start.

Executors:

* ``serial``: in this process, sharing one scenario per map and one LMM runtime (what ``compare`` always did).
* ``pool``: ``jobs`` worker processes (each keeps its scenarios and LMM runtime between cells). They are forked
  from this process where that is safe (``start_workers``: Linux, no other thread running), so they start with its
  imports and the scenarios its preflight built; else spawned, importing the project afresh. Inside a pool
  ``planner.parallel`` is ``batch``, so pools never nest. Workers write their cells' directories; an LMM
  cell's workers share the answer cache and memory (SQLite in WAL mode, several writers are safe). The spend
  guard (``lmm.max_calls``, ``lmm.max_tokens``) is divided between the workers, so the run as a whole keeps it.
* ``ray``: each cell is a Ray task (a local Ray instance, or a cluster at ``ray_address``). A task shares no file
  with the driver: it returns its cell's files, and for an LMM cell the answers, retrievals and memory records it
  added to copies of the driver's cache and memory shipped with it; the driver writes them all. Ray tasks of one
  run do not see each other's memory updates (pool workers do).
"""

from __future__ import annotations

import concurrent.futures as cf
import contextlib
import dataclasses
import logging
import multiprocessing as mp
import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Sequence
from multiprocessing.reduction import ForkingPickler
from pathlib import Path

import numpy as np

from lmmcodrive.errors import ConfigError, ExperimentError, unknown
from lmmcodrive.experiment.cells import (
    WORKER,
    Resources,
    batch_planner,
    finish_cell,
    load_cell,
    partial_cell_dir,
    run_cell,
)
from lmmcodrive.experiment.episode import EpisodeResult, Scenario
from lmmcodrive.experiment.grid import Cell
from lmmcodrive.experiment.ray_tasks import run_ray
from lmmcodrive.experiment.rundir import RunFiles
from lmmcodrive.lmm.runtime import LMMRuntime
from lmmcodrive.lmm.session import model_failed
from lmmcodrive.sim.demand import generate_requests
from lmmcodrive.sim.spawn import min_spawn_separation, spawn_points

log = logging.getLogger(__name__)
EXECUTORS = ("serial", "pool", "ray")
PROGRESS_EVERY = 10  # rounds between simulated-time reports from pool workers


# -- pool workers ----------------------------------------------------------------------------------------------


def _init_worker(queue, budget_share: int, scenarios: dict | None = None) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the driver's to handle: it cancels and stops us
    signal.signal(signal.SIGTERM, signal.SIG_DFL)  # a forked worker inherits the command's SIGTERM handler
    parent = os.getppid()

    def watch() -> None:  # a driver killed outright (SIGKILL) takes its workers with it: no orphan runs on
        while True:
            time.sleep(0.5)
            if os.getppid() != parent:
                os._exit(1)

    threading.Thread(target=watch, daemon=True).start()
    WORKER["queue"] = queue
    WORKER["resources"] = Resources(budget_share=budget_share, scenarios=scenarios)


def _started() -> None:
    """The task that makes a pool start its workers (``start_workers``)."""


@dataclasses.dataclass
class Workers:
    """A pool's worker processes, started ahead of its cells (``start_workers``), and their progress queue."""

    pool: cf.ProcessPoolExecutor
    queue: object
    forked: bool

    def close(self) -> None:
        """Stop the workers if no run took them (idempotent)."""
        self.pool.shutdown(wait=True, cancel_futures=True)


def can_fork() -> bool:
    """Whether worker processes can be forked from this one: on Linux (macOS's system frameworks are not safe to
    fork, which is why its Python spawns), with no other thread running (a fork copies the locks a thread holds)."""
    return sys.platform.startswith("linux") and "fork" in mp.get_all_start_methods() and threading.active_count() == 1


def start_workers(jobs: int, scenarios: dict[str, Scenario] | None = None, budget_share: int | None = None) -> Workers:
    """``jobs`` pool workers, started now: forked where ``can_fork`` (they share this process's imports and the
    ``scenarios`` built, by ``Resources.key``: a spawned worker spent about 2 s importing the project and building
    its scenario before its first cell), else spawned. Start them before any thread (a progress bar's, a queue's)
    runs here. ``budget_share``: what the LMM spend guard is divided by (default ``jobs``)."""
    forked = can_fork()
    ctx = mp.get_context("fork" if forked else "spawn")
    queue = ctx.Queue()
    pool = cf.ProcessPoolExecutor(
        max_workers=jobs,
        mp_context=ctx,
        initializer=_init_worker,
        initargs=(queue, budget_share or jobs, scenarios if forked else None),
    )
    pool.submit(_started)  # a forking pool starts every worker on its first task, before its own thread
    return Workers(pool, queue, forked)


def _pool_cell(cell: Cell, run_dir: str, run: str) -> str:
    queue = WORKER["queue"]
    rounds = [0]

    def on_round(world) -> None:
        rounds[0] += 1
        if rounds[0] % PROGRESS_EVERY == 0:
            queue.put((cell.name, world.time))

    run_dir_p = Path(run_dir)
    run_cell(cell, partial_cell_dir(run_dir_p, cell.name), WORKER["resources"], run, on_round)
    finish_cell(run_dir_p, cell.name)
    queue.put((cell.name, None))
    return cell.name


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

    resources = Resources()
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


class Aside:
    """``fn(*args)`` in a forked process, started on construction beside the work that goes on here; ``wait()`` joins
    it, and runs ``fn`` here when that process failed or none was forked, so that its product is made when
    ``wait`` returns and an error it raises is raised here, with its message. A run of one cell leaves a core
    idle; the map picture and the report's animation use it."""

    def __init__(self, fn: Callable, args: tuple, label: str) -> None:
        self.fn, self.args, self.label = fn, args, label
        self.proc = None
        # fork only (``can_fork``): a spawned process would import the project again (seconds)
        if can_fork():
            self.proc = mp.get_context("fork").Process(target=_aside_child, args=(fn, args), daemon=True)
            self.proc.start()

    def wait(self) -> None:
        proc, self.proc = self.proc, None
        if proc is None or not _ended_well(proc, self.label):
            self.fn(*self.args)

    def cancel(self) -> None:
        """Stop the process, if one runs (the run it works for is being discarded)."""
        if self.proc is not None:
            _stop(self.proc)
            self.proc = None


def _ended_well(proc, label: str) -> bool:
    """Join the forked process ``proc``: whether it ended with status 0 (else a warning that its work is made here
    instead, as ``Aside.wait`` and ``Feed.wait`` then do)."""
    proc.join()
    if proc.exitcode == 0:
        return True
    log.warning("%s: its process ended with status %s; made here instead", label, proc.exitcode)
    return False


def _stop(proc) -> None:
    proc.terminate()
    proc.join()


class Helper:
    """A forked process beside this one that runs calls for it, in order: first ``fn(*args)`` (inherited by the
    fork, so nothing is pickled: a map's network, say), then each ``submit(fn, args)`` sent through a pipe, whose
    return value comes back by ``result``. The run's pictures use it: it draws the map picture and loads and warms
    matplotlib while the cells run, and draws the report's figures while this process writes the rest of the report
    and another draws the animation (``report.write_report``).

    Where no process was forked (``can_fork``), or it ended, or a call raised there, the call runs here instead (as
    ``Aside.wait`` does): its result is the same, and an error it raises is raised here, with its message."""

    def __init__(self, fn: Callable, args: tuple, label: str) -> None:
        self.label = label
        self.calls: list[tuple[Callable, tuple]] = [(fn, args)]
        self.results: list = []  # of the calls answered so far, in order
        self.proc, self.conn = None, None
        if can_fork():
            ctx = mp.get_context("fork")
            self.conn, theirs = ctx.Pipe()
            self.proc = ctx.Process(target=_helper_child, args=(theirs, self.conn, fn, args), daemon=True)
            self.proc.start()
            theirs.close()

    def submit(self, fn: Callable, args: tuple) -> int:
        """Send ``fn(*args)`` (picklable); returns its ticket for ``result``."""
        self.calls.append((fn, args))
        if self.conn is not None:
            try:
                self.conn.send((fn, args))
            except (OSError, ValueError) as exc:  # the process is gone (a broken pipe): the rest runs here
                self._lost(f"it stopped taking calls ({exc})")
        return len(self.calls) - 1

    def result(self, ticket: int):
        """The return value of call ``ticket`` (0: the first), waiting for it."""
        while len(self.results) <= ticket:
            k = len(self.results)
            answer = None
            if self.conn is not None:
                try:
                    answer = self.conn.recv()
                except (EOFError, OSError) as exc:
                    self._lost(f"it ended ({exc or 'no answer'})")
            if answer is not None and answer[0]:
                self.results.append(answer[1])
                continue
            if answer is not None:  # it raised there: run it here, where the error is raised and shown
                log.warning(
                    "%s: %s raised in its process (%s); run here instead", self.label, _name(self.calls[k]), answer[1]
                )
            fn, args = self.calls[k]
            self.results.append(fn(*args))
        return self.results[ticket]

    def close(self) -> None:
        """Stop the process (idempotent); calls not yet answered are dropped."""
        if self.conn is not None:
            with contextlib.suppress(OSError, ValueError):
                self.conn.send(None)
            self.conn.close()
            self.conn = None
        if self.proc is not None:
            self.proc.join(timeout=5)
            if self.proc.is_alive():
                self.proc.terminate()
                self.proc.join()
            self.proc = None

    def _lost(self, why: str) -> None:
        log.warning("%s: %s; the rest is done here", self.label, why)
        if self.conn is not None:
            self.conn.close()
            self.conn = None


def _name(call: tuple[Callable, tuple]) -> str:
    return getattr(call[0], "__name__", repr(call[0]))


#: The largest answer a helper sends back [bytes]. An answer must fit the pipe's buffer: the parent may be sending
#: its next call while the helper answers, and two full pipes would wait on each other. Bigger products go to files.
HELPER_ANSWER_BYTES = 16_384


def _helper_child(conn, parents, fn: Callable, args: tuple) -> None:
    parents.close()  # the fork's copy of the parent's end: without it, the pipe would never tell us it ended
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's: it closes the pipe, and we end
    signal.signal(signal.SIGTERM, signal.SIG_DFL)  # a forked helper inherits the command's SIGTERM handler
    call = (fn, args)
    while call is not None:
        try:
            answer = (True, call[0](*call[1]))
            data = ForkingPickler.dumps(answer)
            if len(data) > HELPER_ANSWER_BYTES:
                raise ValueError(
                    f"an answer of {len(data)} bytes (more than {HELPER_ANSWER_BYTES}; write it to a file)"
                )
        except BaseException as exc:  # the parent runs the call again, where the error is raised and shown
            data = ForkingPickler.dumps((False, f"{type(exc).__name__}: {exc}"[:2000]))
        try:
            conn.send_bytes(data)
            call = conn.recv()
        except (EOFError, OSError):  # the parent closed the pipe or is gone
            break
    conn.close()


def _aside_child(fn: Callable, args: tuple) -> None:
    try:
        fn(*args)
    except BaseException:  # Aside.wait does the work again in the parent, where an error is raised and shown (a
        sys.exit(1)  # Ctrl-C reaches the parent as well): no second traceback from here


class Feed:
    """A forked process that is handed objects one at a time while this one works, and makes something of them
    when told: ``make(*args)`` there (inherited by the fork, so nothing of it is pickled: a map's network, say)
    takes each object of ``send`` by its ``add``, then ``finish(*fargs)`` by its ``finish``, and the process
    ends. The report's animation uses it: a serial run's first episode sends it each frame it records,
    and the frames are rendered on the idle core as they come.

    ``send`` never waits for that process: what the pipe cannot take yet is kept here and written by later calls
    (so a slow consumer never slows the episode down). ``wait`` joins the process; where none was forked
    (``can_fork``), or it ended early, or it failed, ``fallback(*fargs)`` runs here instead, so that its product
    is made when ``wait`` returns and an error it raises is raised here, with its message (as ``Aside.wait``)."""

    def __init__(self, make: Callable, args: tuple, fallback: Callable, label: str) -> None:
        self.fallback, self.label = fallback, label
        self.fargs: tuple | None = None
        self.proc, self.fd, self.out = None, None, bytearray()
        if can_fork():
            theirs, ours = os.pipe()
            self.proc = mp.get_context("fork").Process(target=_feed_child, args=(theirs, ours, make, args), daemon=True)
            self.proc.start()
            os.close(theirs)
            os.set_blocking(ours, False)
            self.fd = ours

    @property
    def open(self) -> bool:
        """Whether objects sent still reach the process."""
        return self.fd is not None

    def send(self, obj) -> None:
        """Hand ``obj`` (picklable) to the process; a no-op once it is gone."""
        if self.fd is None:
            return
        data = ForkingPickler.dumps(obj)
        self.out += len(data).to_bytes(8, "little") + data
        self._flush()

    def finish(self, *fargs) -> Feed:
        """Tell the process to make its product of what it was sent (its consumer's ``finish(*fargs)``, the arguments
        ``fallback`` takes too); returns self, for ``wait``."""
        self.fargs = fargs
        if self.fd is not None:
            self.send((_FINISH, fargs))
            if self.fd is not None:
                os.set_blocking(self.fd, True)
                self._flush()
            if self.fd is not None:
                os.close(self.fd)
                self.fd = None
        return self

    def wait(self) -> None:
        """Wait for the product (made here if the process did not make it; ``finish`` first)."""
        if self.fargs is None:
            raise RuntimeError(f"{self.label}: wait() before finish()")
        proc, self.proc = self.proc, None
        if proc is None or not _ended_well(proc, self.label):
            self.fallback(*self.fargs)

    def close(self) -> None:
        """Stop the process, if one runs (the run it works for failed); idempotent."""
        if self.fd is not None:
            os.close(self.fd)
            self.fd = None
        if self.proc is not None:
            _stop(self.proc)
            self.proc = None

    def _flush(self) -> None:
        while self.out and self.fd is not None:
            try:
                n = os.write(self.fd, self.out)
            except BlockingIOError:  # the pipe is full: the rest goes with a later call
                return
            except OSError as exc:  # the process is gone (a broken pipe): wait() makes the product here
                log.warning("%s: it stopped taking objects (%s); made here at the end instead", self.label, exc)
                os.close(self.fd)
                self.fd = None
                self.out.clear()
                return
            del self.out[:n]


FEED_NICE = 10
_FINISH = "lmmcodrive.feed.finish"  # the last object a Feed's process reads: make the product now


def _feed_child(theirs: int, ours: int, make: Callable, args: tuple) -> None:
    os.close(ours)  # the fork's copy of the parent's end: without it, a read would never see the parent gone
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's: it stops us (Feed.close)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    with contextlib.suppress(OSError):
        os.nice(FEED_NICE)
    try:
        consumer = make(*args)
        with os.fdopen(theirs, "rb") as pipe:
            while True:
                head = pipe.read(8)
                if len(head) < 8:  # the parent closed its end before finish: nothing to make
                    sys.exit(3)
                obj = ForkingPickler.loads(pipe.read(int.from_bytes(head, "little")))
                if isinstance(obj, tuple) and len(obj) == 2 and obj[0] == _FINISH:
                    break
                consumer.add(obj)
        consumer.finish(*obj[1])
    except SystemExit:
        raise
    except BaseException:  # Feed.wait does the work again in the parent, where an error is raised and shown
        sys.exit(1)


@dataclasses.dataclass(frozen=True)
class FollowUp:
    """Work that can run in the pool once cell ``cell`` has finished: ``fn(*args)`` (picklable), named ``label``
    in messages."""

    cell: str
    fn: Callable
    args: tuple
    label: str


@dataclasses.dataclass
class Execution:
    """How a run's cells are executed (see the module docstring).

    Attributes:
        executor: ``serial``, ``pool`` or ``ray``.
        jobs: worker processes of a pool.
        resume: keep the cells already finished in the run directory.
        progress: the run's callbacks.
        runtime: the LMM runtime the serial executor shares between its cells (None: each opens its own).
        scenario: a scenario built already, for a serial run on one map.
        ray_address: the Ray cluster (None: a local Ray instance).
        follow_up: work run in the pool once its cell has finished (``FollowUp``).
        workers: the pool's workers, started already (``start_workers``; None: the pool starts its own).
        feed: ``(cell, Feed)``: a serial run sends that cell's frames, as its episode records them, to the
            ``Feed`` (the report's animation, ``report.animate_as_recorded``), and finishes it with ``(run
            directory, cell)`` once the cell has finished.
    """

    executor: str = "serial"
    jobs: int = 1
    resume: bool = False
    progress: Progress | None = None
    runtime: LMMRuntime | None = None
    scenario: Scenario | None = None
    ray_address: str | None = None
    follow_up: FollowUp | None = None
    workers: Workers | None = None
    feed: tuple[str, Feed] | None = None


def run_cells(cells: Sequence[Cell], run_dir: Path, how: Execution | None = None) -> list[EpisodeResult]:
    """Run every cell not yet finished in ``run_dir`` (all, unless ``resume``; resuming, a cell in which the
    model made none of the decisions is run again too); the results in cell order. With a process pool,
    ``follow_up`` runs in the pool once its cell has finished here (behind the cells still queued, so on a worker
    that the last cells leave idle)."""
    how = how or Execution()
    if how.executor not in EXECUTORS:
        raise unknown("--executor", "executor", how.executor, EXECUTORS)
    progress = how.progress or Progress()
    results: dict[str, EpisodeResult] = {}
    todo = []

    for cell in cells:
        try:
            done = load_cell(run_dir, cell.name) if how.resume else None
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
    RunFiles(run_dir).episodes.mkdir(parents=True, exist_ok=True)
    if todo and how.executor == "serial":
        _run_serial(todo, run_dir, results, progress, how.runtime, how.scenario, how.feed)
    elif todo and how.executor == "pool":
        _run_pool(todo, run_dir, results, progress, max(1, how.jobs), how.follow_up, how.workers)
    elif todo:
        run_ray(todo, run_dir, results, progress, how.ray_address)
    return [results[c.name] for c in cells]


def _run_serial(todo, run_dir, results, progress, runtime, scenario, feed: tuple[str, Feed] | None = None) -> None:
    resources = Resources(runtime=runtime, scenario=scenario)
    try:
        for cell in todo:

            def on_round(world, name=cell.name):
                if progress.sim_time:
                    progress.sim_time(name, world.time)

            fed = feed is not None and feed[0] == cell.name
            on_frame = _frame_sender(feed[1]) if fed else None
            result = run_cell(cell, partial_cell_dir(run_dir, cell.name), resources, run_dir.name, on_round, on_frame)
            finish_cell(run_dir, cell.name)
            if fed:
                feed[1].finish(str(run_dir), cell.name)
            results[cell.name] = result
            if progress.cell_done:
                progress.cell_done(cell, result)
    finally:
        resources.close()


def _frame_sender(feed: Feed) -> Callable:
    """An episode's ``on_frame`` that sends each frame to ``feed`` without its network (the process has the map);
    the frames of the Fig. 4 pair keep their prompts' distance tables (``FrameLog.distance_frames``)."""

    def send(snapshot) -> None:
        if feed.open:
            feed.send(dataclasses.replace(snapshot, network=None))

    return send


def _run_pool(todo, run_dir, results, progress, jobs, follow_up: FollowUp | None = None, workers=None) -> None:
    if workers is None:
        workers = start_workers(min(jobs, len(todo)), budget_share=jobs)
    pool, queue = workers.pool, workers.queue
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
    try:
        futures = [pool.submit(_pool_cell, batch_planner(c), str(run_dir), run_dir.name) for c in todo]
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
