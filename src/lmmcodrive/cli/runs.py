"""``run``, ``compare``, ``experiment`` and ``report``: cells into a run directory, their progress and tables."""

from __future__ import annotations

import argparse
import contextlib
import json
import time
from pathlib import Path

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

from lmmcodrive.cli.common import (
    _LMM_FLAGS,
    _RUNNING,
    EXIT_MODEL_FAILED,
    _config,
    _executor,
    _overrides,
    _resumed_config,
)
from lmmcodrive.errors import ConfigError
from lmmcodrive.experiment.cells import expected_cell_calls
from lmmcodrive.experiment.grid import comparison, experiment_from_dict, load_experiment
from lmmcodrive.experiment.rundir import RunFiles
from lmmcodrive.experiment.runner import Progress as RunProgress
from lmmcodrive.experiment.setup import needs_model, validate
from lmmcodrive.files import read_yaml
from lmmcodrive.job import JobSpec, run_job
from lmmcodrive.lmm.client import endpoint_host
from lmmcodrive.lmm.runtime import resolve_base_url
from lmmcodrive.lmm.session import model_failed
from lmmcodrive.report import write_report


def _run_comparison(args: argparse.Namespace, label: str, with_map_picture: bool) -> int:
    if getattr(args, "resume", None):
        config = _resumed_config(args)
    else:
        config = _config(args)
    validate(config)
    return _run_grid(args, comparison(config, label), label, with_map_picture)


def _run_grid(args: argparse.Namespace, experiment, label: str, with_map_picture: bool) -> int:
    """Run an experiment's cells into a run directory (``experiment.job``) with a progress bar; print Table I
    and a line per cell."""
    console = Console(stderr=True, soft_wrap=True)  # a line per message: logs and scripts read them whole
    if experiment.size() > 100:  # building and checking a large grid takes a while: say what is coming
        console.print(f"{experiment.size()} cells: preparing", markup=False, highlight=False)
    executor, jobs = _executor(args, experiment.size())
    spec = JobSpec(
        label,
        args.runs_dir,
        args.out,
        resume=bool(getattr(args, "resume", None)),
        command=" ".join(["lmmcodrive", *args.argv]),
        executor=executor,
        jobs=jobs,
        ray_address=getattr(args, "ray_address", None),
        map_picture=with_map_picture,
        report=not getattr(args, "no_report", False),
    )

    def created(run_dir):
        if run_dir is None:
            _RUNNING.pop("dir", None)
        else:
            _RUNNING["dir"] = run_dir

    def say(line: str) -> None:
        console.print(line, markup=False, highlight=False, soft_wrap=True)

    job = run_job(experiment, spec, say, created, lambda run_dir, cells: _progress(console, run_dir, cells, spec))
    failed = _print_results(job.cells, job.results, job.run_dir, label, bool(job.model_cells))
    if spec.report:
        try:
            report = write_report(job.run_dir, animator=job.animation, fig4=job.fig4, helper=job.helper)
        finally:
            job.close()
        Console(soft_wrap=True).print(f"report: {report}", markup=False, highlight=False)
    if failed:
        console.print(
            f"lmmcodrive: {len(failed)} of {len(job.model_cells)} cells that ask the model got no answer from it "
            f"({', '.join(failed[:3])}{', ...' if len(failed) > 3 else ''}): their rows are the fallback's. "
            f"'lmmcodrive lmm check' tests the endpoint; --resume {job.run_dir} runs those cells again",
            markup=False,
            highlight=False,
            soft_wrap=True,
        )
        return EXIT_MODEL_FAILED
    return 0


def _cell_line(run_dir, cell, result, k: int, n: int) -> str:
    """One plain line for a finished cell (logs without a terminal): name, served, collisions, wall time."""

    m = result.metrics
    info = RunFiles(run_dir).cell(cell.name).info
    wall = json.loads(info.read_text(encoding="utf-8")).get("wall_s") if info.is_file() else None
    line = f"[{k}/{n}] {cell.name}: served {m['served']}/{m['requests']}, collisions {m['collisions']}"
    line += f", {wall:.1f} s" if isinstance(wall, (int, float)) else ""
    why = model_failed(m)
    return line + (f"; failed: {why}" if why else "")


@contextlib.contextmanager
def _progress(console: Console, run_dir: Path, cells: list, spec: JobSpec):
    """Bars for the run and its running cells on a terminal; a line per finished cell elsewhere."""
    cap = max(c.config.episode.time_cap for c in cells)
    plain = not console.is_terminal  # CI logs, | tee: a line per finished cell instead of bars
    finished = [0]
    started = time.perf_counter()
    jobs = f"{spec.jobs} job{'s' if spec.jobs > 1 else ''}"
    columns = [TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn()]
    columns.append(TimeRemainingColumn())
    with Progress(*columns, console=console, transient=True, disable=plain) as bar:
        overall = bar.add_task(f"cells ({spec.executor}, {jobs})", total=len(cells))
        running: dict[str, int] = {}

        def sim_time(name, t):
            if t is None:
                if name in running:
                    bar.remove_task(running.pop(name))
                return
            if name not in running:
                running[name] = bar.add_task(f"{name} simulated s", total=cap)
            bar.update(running[name], completed=t)

        def cell_done(cell, result):
            bar.advance(overall)
            sim_time(cell.name, None)
            finished[0] += 1
            if plain:
                console.print(_cell_line(run_dir, cell, result, finished[0], len(cells)), markup=False, highlight=False)

        if plain:
            console.print(f"{len(cells)} cells ({spec.executor}, {jobs}) into {run_dir}", markup=False, highlight=False)
        yield RunProgress(cell_done, sim_time)
    if plain:
        console.print(
            f"{len(cells)} cells done in {time.perf_counter() - started:.0f} s", markup=False, highlight=False
        )


def _print_results(cells, results, run_dir, label, asked_model) -> list[str]:
    """Print Table I and a line per cell; the names of the cells whose every model decision fell back."""

    out = Console(soft_wrap=True)
    config = cells[0].config
    if len({(c.config.map.name, c.config.fleet.vehicles, c.config.planner.name, c.config.planner.grouping)
            for c in cells}) == 1:  # fmt: skip
        grouping = f", grouping: {config.planner.grouping}" if config.planner.name != "independent" else ""
        out.print(
            f"Task completion time [s] on {Path(config.map.name).stem}, {config.fleet.vehicles} CAVs "
            f"(planner: {config.planner.name}{grouping})",
            markup=False,
            highlight=False,
        )
    else:
        out.print("Task completion time [s] per setting", markup=False, highlight=False)
    print(RunFiles(run_dir).table1("md").read_text(encoding="utf-8").rstrip(), flush=True)  # a table must not wrap
    failed = []
    for cell, r in zip(cells, results, strict=True):
        m = r.metrics
        why = model_failed(m)
        if why is not None:
            failed.append(cell.name)
            out.print(f"{cell.name}: failed: {why}", markup=False, highlight=False)
        out.print(
            f"{cell.name}: served {m['served']}/{m['requests']}, collisions {m['collisions']}, "
            f"deadlocks {m['deadlocks']} (longest {m['deadlock_max_s']:.0f} s), "
            f"planner {m['planner_ms_median']:.1f} ms/round (median)"
            + (f", back-offs {m['backoffs']}" if m.get("backoffs") else "")
            + (f", plans retried {m['retries']}" if m.get("retries") else "")
            + (f", routes rejoined {m['rejoins']}" if m.get("rejoins") else "")
            + (f", lane changes given up {m['changes_given_up']}" if m.get("changes_given_up") else "")
            + (f", unroutable {m['unroutable']}" if m.get("unroutable") else "")
            + (f", requests given up {m['unreachable']}" if m.get("unreachable") else "")
            + (
                f", LMM calls {m['lmm_calls']} ({m['lmm_replayed']} replayed), fallbacks {m['lmm_fallbacks']}"
                if m["lmm_calls"] or m["lmm_fallbacks"]
                else ""
            ),
            markup=False,
            highlight=False,
        )
    out.print(f"wrote {run_dir}", markup=False, highlight=False)
    if not asked_model and label == "run":
        out.print(
            "add the paper's LMM rows with --methods fcfs,df,hungarian,lmm and an endpoint (--lmm-base-url URL or "
            "OPENAI_API_KEY); 'lmmcodrive lmm check' tests it first",
            markup=False,
            highlight=False,
        )
    return failed


def cmd_run(args: argparse.Namespace) -> int:
    return _run_comparison(args, "run", with_map_picture=True)


def cmd_compare(args: argparse.Namespace) -> int:
    return _run_comparison(args, "compare", with_map_picture=False)


def cmd_experiment(args: argparse.Namespace) -> int:
    flags = {d: getattr(args, d) for d in _LMM_FLAGS if getattr(args, d, None) is not None}
    if args.resume:
        if args.file or args.out or flags:
            dropped = ["FILE"] * bool(args.file) + ["--out"] * bool(args.out)
            dropped += [f"--{d.replace('_', '-')}" for d in flags]
            raise ConfigError(f"--resume uses the run's own experiment.yaml; drop {', '.join(dropped)}")
        source = RunFiles(args.resume).experiment
        if not Path(args.resume).is_dir():
            raise ConfigError(f"--resume {args.resume}: no such directory")
        if not source.is_file():
            raise ConfigError(f"--resume {args.resume}: not an experiment run directory (no experiment.yaml)")
        try:
            experiment = experiment_from_dict(read_yaml(source, "experiment file"))
        except ConfigError as exc:
            raise ConfigError(f"--resume {args.resume}: {exc}") from None
        args.out = args.resume
    elif args.file:
        experiment = load_experiment(args.file, _overrides(flags))
    else:
        raise ConfigError("experiment: name an experiment file (FILE.yaml) or --resume RUN_DIR")
    if args.dry_run:
        return _dry_run(experiment, args)
    return _run_grid(args, experiment, experiment.name, with_map_picture=False)


def _dry_run(experiment, args) -> int:
    size = experiment.size()
    print(f"{size} cells", flush=True)  # before any work: a grid can be large
    executor, jobs = _executor(args, size)
    total, asking = 0, []
    for cell in experiment.iter_cells():  # printed as they are built
        line = f"{cell.name}\t" + " ".join(f"{k}={v}" for k, v in cell.values.items())
        if needs_model(cell.config, cell.method):
            calls = expected_cell_calls(cell)
            total += calls["total"]
            line += f"\tLMM: <= {calls['schedule']} scheduling + {calls['group']} grouping calls"
            asking = asking or [cell]
        print(line)
    if asking:
        lmm = asking[0].config.lmm
        where = endpoint_host(resolve_base_url(lmm)) or "OpenAI"
        print(f"LMM {lmm.model} at {where}, cache {lmm.cache or 'default'} ({lmm.cache_mode})")
    print(f"{size} cells, {executor} with {jobs} job{'s' if jobs > 1 else ''}; "
          f"model calls at most {total} before repairs (cache hits are free)")  # fmt: skip
    return 0


def cmd_report(args: argparse.Namespace) -> int:
    print(f"wrote {write_report(args.run_dir, animation=not args.no_animation)}")
    return 0
