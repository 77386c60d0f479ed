"""A whole run as one job, without a word of user interface: the run directory made and described, the cells run
into it, and what a run writes beside its cells (the map picture, the paper's Fig. 4 pair, the animation).

``run_job`` is what ``lmmcodrive run``, ``compare`` and ``experiment`` do between parsing their flags and printing
the outcome. The caller gives the words and the progress display: ``say`` gets each line for the user, ``created``
the run directory once it exists (for the message if the run is interrupted), and ``watch`` is a context manager
yielding the ``Progress`` callbacks while the cells run. A run that fails or is interrupted before a cell finished
leaves nothing behind (the directory it made is removed, and the runs directory too if it made that and it is
empty); one interrupted later keeps its finished cells for ``--resume``.
"""

from __future__ import annotations

import contextlib
import functools
from collections.abc import Callable
from contextlib import AbstractContextManager
from dataclasses import dataclass
from pathlib import Path

from lmmcodrive.experiment.cells import expected_cell_calls, scenario_key
from lmmcodrive.experiment.episode import EpisodeResult
from lmmcodrive.experiment.execute import run_experiment
from lmmcodrive.experiment.grid import Cell, Experiment, save_experiment
from lmmcodrive.experiment.rundir import RunFiles, create_run_dir, discard_run_dir, write_run_metadata
from lmmcodrive.experiment.runner import Aside, Execution, Feed, Helper, Progress, preflight, start_workers
from lmmcodrive.experiment.setup import build_scenario, needs_model
from lmmcodrive.lmm.runtime import LMMRuntime, open_runtime
from lmmcodrive.lmm.session import model_failed
from lmmcodrive.report import animate_as_recorded, animate_aside, first_cell_follow_up, save_fig4, warm_plots


@dataclass(frozen=True)
class JobSpec:
    """What a run is asked to do, beside its experiment.

    Attributes:
        label: the command (``run``, ``compare``) or the experiment's name, the start of the directory's name.
        runs_dir: where a new run directory is made (``runs/``).
        out: the run directory itself (None: a new one under ``runs_dir``).
        resume: finish the run in ``out``: its finished cells are kept, nothing is described again.
        command: the command line, for ``run.json``.
        executor, jobs, ray_address: how the cells run (``experiment.runner``).
        map_picture: write ``map.png`` and the paper's Fig. 4 pair (``lmmcodrive run``).
        report: the caller writes ``report.html`` after: the animation is made in the pool as soon as its cell is
            done.
    """

    label: str
    runs_dir: str
    out: str | None = None
    resume: bool = False
    command: str = ""
    executor: str = "serial"
    jobs: int = 1
    ray_address: str | None = None
    map_picture: bool = False
    report: bool = True


@dataclass
class JobResult:
    """A finished run: its directory, cells and results in cell order, the cells that ask the model and those in
    which every model decision fell back. ``report.write_report`` is the caller's next step, if it wants one."""

    run_dir: Path
    cells: list[Cell]
    results: list[EpisodeResult]
    model_cells: list[Cell]
    failed: list[str]
    animation: Aside | Feed | None = None  # the report's animation, rendering in another process (report.animate_aside)
    fig4: Aside | None = None  # the Fig. 4 pair, being drawn in another process (for the report to wait for)
    helper: Helper | None = None  # the process that draws the report's figures (``close`` it after the report)

    def close(self) -> None:
        """Stop the helper process, if any (after the report)."""
        if self.helper is not None:
            self.helper.close()


def calls_line(model_cells: list[Cell], runtime: LMMRuntime) -> str:
    """One line on the model a run asks and how often it may (before repairs)."""
    calls = [expected_cell_calls(c) for c in model_cells]
    where = runtime.describe()
    config = model_cells[0].config
    return (
        f"LMM {where['model']} at {where['endpoint_host'] or '(replay: no network)'}: {len(model_cells)} "
        f"{'cell asks' if len(model_cells) == 1 else 'cells ask'} it, at most {max(c['schedule'] for c in calls)} "
        f"scheduling and {max(c['group'] for c in calls)} grouping calls per cell, {sum(c['total'] for c in calls)} "
        "in all before repairs (cache hits are free; spend guard "
        f"lmm.max_calls {config.lmm.max_calls}); cache {where['cache'] or 'off'} ({config.lmm.cache_mode})"
    )


def run_job(
    experiment: Experiment,
    spec: JobSpec,
    say: Callable[[str], None] = lambda line: None,
    created: Callable[[Path | None], None] = lambda run_dir: None,
    watch: Callable[[Path, list[Cell]], AbstractContextManager[Progress]] | None = None,
) -> JobResult:
    """Run ``experiment`` as ``spec`` says (see the module docstring); ``created(None)`` when a run that failed
    has left nothing behind."""
    cells = experiment.cells()
    model_cells = [c for c in cells if needs_model(c.config, c.method)]
    scenarios = preflight(cells)  # a bad map or a fleet that does not fit stops here, before any directory
    runtime = None
    if model_cells:  # fail here, in one line, if the model cannot be asked
        runtime = open_runtime(model_cells[0].config.lmm, memory=model_cells[0].config.memory)
    run_dir, made, helper, workers, feed = None, False, None, None, None
    try:
        maps = sorted({Path(c.config.map.name).stem for c in cells})
        made = spec.out is None or not Path(spec.out).exists()
        base_made = spec.out is None and not Path(spec.runs_dir).exists()
        run_dir = create_run_dir(spec.runs_dir, f"{spec.label}-{'-'.join(maps[:3])}", spec.out, resume=spec.resume)
        created(run_dir)
        if runtime is not None and runtime.experience is not None:
            runtime.experience.run = run_dir.name
        extra = {"lmm": runtime.describe()} if runtime is not None else {}
        extra["executor"] = {"name": spec.executor, "jobs": spec.jobs, "ray_address": spec.ray_address}
        if not spec.resume:
            write_run_metadata(run_dir, experiment.base, spec.command, extra)
            save_experiment(experiment, RunFiles(run_dir).experiment)
        if runtime is not None:
            say(calls_line(model_cells, runtime))
        picture, args = None, ()
        if spec.map_picture:
            scenario = scenarios.get(scenario_key(cells[0].config)) or build_scenario(cells[0].config)
            title = f"{scenario.network.name}: request points"
            picture = functools.partial(_map_picture, title=title, points=scenario.points)
            args = (RunFiles(run_dir).map, scenario.network)
        if spec.report:  # the map picture, then matplotlib warmed for the report's figures, beside the cells
            helper = Helper(warm_plots, (picture, args), "the pictures")
        elif picture is not None:
            helper = Helper(picture, args, "the map picture")
        if spec.report and spec.executor == "serial" and cells[0].config.render.record:
            # the first cell's frames are rendered on the idle core as its episode records them
            scenario = scenarios.get(scenario_key(cells[0].config)) or build_scenario(cells[0].config)
            feed = animate_as_recorded(run_dir, cells[0].name, scenario.network, cells[0].config)
        if spec.executor != "serial" and runtime is not None:
            runtime.close()  # the workers open their own
            runtime = None
        if spec.executor == "pool":  # before the progress bar's thread runs: forked where that is safe
            workers = start_workers(min(spec.jobs, len(cells)), scenarios, budget_share=spec.jobs)
        with watch(run_dir, cells) if watch is not None else contextlib.nullcontext(Progress()) as progress:
            how = Execution(
                spec.executor,
                spec.jobs,
                spec.resume,
                progress,
                runtime,
                scenario=next(iter(scenarios.values())) if len(scenarios) == 1 else None,  # built by the preflight
                ray_address=spec.ray_address,
                follow_up=first_cell_follow_up(run_dir, cells, fig4=spec.map_picture, animation=spec.report),
                workers=workers,
                feed=(cells[0].name, feed) if feed is not None else None,
            )
            results = run_experiment(experiment, run_dir, how)
    except BaseException:
        if helper is not None:
            helper.close()
        if feed is not None:
            feed.close()
        if run_dir is not None and not spec.resume and discard_run_dir(run_dir, made):
            created(None)  # nothing finished: no run to resume, and nothing left behind
            if base_made:
                with contextlib.suppress(OSError):
                    Path(spec.runs_dir).rmdir()  # the runs directory this run made, if it is empty
        raise
    finally:
        if runtime is not None:
            runtime.close()
        if workers is not None:
            workers.close()  # shut down by the run already, unless it stopped before taking them
    try:
        if feed is not None and feed.fargs is None:  # its cell was finished already (resumed): nothing was sent
            feed.close()
            feed = None
        animation = feed or (animate_aside(run_dir, [c.name for c in cells]) if spec.report else None)  # beside Fig. 4
        if helper is not None:
            helper.result(0)  # the map picture (and the warm-up): made when this returns
            if not spec.report:
                helper.close()
                helper = None
        fig4 = None
        drawn = feed is not None or RunFiles(run_dir).bev_initial.is_file()  # by the feed, or in the pool
        if spec.map_picture and results and not drawn:
            frames = results[0].frames.frames if results[0].frames is not None else None
            args = (run_dir, cells[0].name, frames, cells[0].config)
            if spec.report:
                fig4 = Aside(save_fig4, args, "Fig. 4")  # beside the report's figures, which wait for it
            else:
                save_fig4(*args)
    except BaseException:  # the pictures failed (a full disk, Ctrl-C): no helper is left behind
        if helper is not None:
            helper.close()
        raise
    failed = [c.name for c, r in zip(cells, results, strict=True) if model_failed(r.metrics) is not None]
    return JobResult(run_dir, cells, results, model_cells, failed, animation, fig4, helper)


def _map_picture(path: Path, network, title: str, points) -> None:
    """``map.png`` (``render.mapplot.save_network_png``; matplotlib is loaded by the process that draws it)."""
    from lmmcodrive.render.mapplot import save_network_png

    save_network_png(path, network, title=title, points=points)
