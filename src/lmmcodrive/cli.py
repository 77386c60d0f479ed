"""The ``lmmcodrive`` command.

Subcommands:
  run      the main job: the dispatcher comparison (Table I) on the default map, plus a map picture
  compare  methods x episodes on any map, with every option
  experiment  a grid from a YAML file (maps x fleet sizes x methods x groupings x planners x seeds x any key)
  report   report.html of a run (also written at the end of run, compare and experiment)
  render   turn a run's recorded episode into an animated GIF or MP4 of BEV frames
  map      load a map, route random trips, write map.png and summary.json
  maps     list the maps ``--map`` can name
  lmm      ``lmm check``: is an LMM endpoint reachable, does it take images and JSON schemas, how fast
  memory   the LMM's memory of past decisions: list, show, export, import, clear, stats, seed

Errors the user can fix (bad map, bad config) print one line and exit with status 2; no traceback. A run, compare
or experiment that finished but in which some cell that asks the model got none of its decisions from it (every
one fell back) exits with status 3; Ctrl-C exits with 130.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
from collections.abc import Sequence

from lmmcodrive import __version__
from lmmcodrive.errors import LMMCoDriveError

EXIT_USER_ERROR = 2
EXIT_MODEL_FAILED = 3  # the run finished, but in some cell that asks the model every decision fell back


def _add_common(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--map",
        metavar="NAME|PATH",
        help="built-in 'gridtown' (default), a path to an .xodr file, or a map name in $LMMCODRIVE_MAPS",
    )
    p.add_argument("--config", metavar="YAML", help="YAML file of config overrides")
    p.add_argument("--out", metavar="DIR", help="run directory to write (default: runs/<time>-<command>-<map>)")
    p.add_argument("--runs-dir", default="runs", metavar="DIR", help="where new run directories go (default: runs)")
    if p.prog.split()[-1] in ("run", "compare"):
        p.add_argument(
            "--resume",
            metavar="RUN_DIR",
            help="finish an interrupted run: its own config.yaml, its finished episodes kept, the rest run again",
        )
    p.add_argument("-v", "--verbose", action="store_true", help="log progress and library messages")


def _csv(kind):
    def parse(text: str):
        try:
            return tuple(kind(x) for x in text.split(",") if x.strip())
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a comma-separated list, got {text!r}") from None

    return parse


def _episode_list(text: str) -> tuple[int, ...]:
    """Episode numbers: ``1,2,5``, ``101-110``, or both (``1-4,9``)."""
    out: list[int] = []
    try:
        for part in (p.strip() for p in text.split(",")):
            if not part:
                continue
            if "-" in part[1:]:
                lo, hi = (int(x) for x in part.split("-", 1))
                if hi < lo:
                    raise ValueError
                out.extend(range(lo, hi + 1))
            else:
                out.append(int(part))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected e.g. 1,2,3 or 1-20 or 1-4,9, got {text!r}") from None
    return tuple(out)


def _add_execution(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("execution")
    g.add_argument(
        "--jobs", type=int, metavar="N", help="cells at once: a local process pool (default: one per core; 1: here)"
    )
    g.add_argument(
        "--executor",
        choices=["pool", "ray"],
        default="pool",
        help="pool: local processes (default); ray: Ray tasks (pip install 'lmmcodrive[ray]')",
    )
    g.add_argument("--ray-address", metavar="ADDR", help="an existing Ray cluster (default: start a local one)")
    g.add_argument("--no-report", action="store_true", help="do not write report.html at the end")


def _add_experiment(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--methods",
        type=_csv(str),
        metavar="A,B",
        help="dispatchers: fcfs, df, hungarian, lmm (default fcfs,df,hungarian)",
    )
    p.add_argument(
        "--episodes", type=_episode_list, metavar="1,2|1-20", help="episode numbers = seeds (default 1,2,3,4)"
    )
    p.add_argument("--vehicles", type=int, metavar="N", help="fleet size (default 10)")
    p.add_argument("--duration", type=float, metavar="S", help="seconds during which requests arrive (default 200)")
    p.add_argument("--time-cap", type=float, metavar="S", help="longest episode in simulated seconds (default 600)")
    p.add_argument("--idle-policy", choices=["cruise", "park"], help="what free vehicles do (default cruise)")
    p.add_argument("--planner", choices=["independent", "admm", "centralized"], help="motion planner (default admm)")
    p.add_argument(
        "--grouping",
        choices=_grouping_names(),
        help="graph evolution for admm/centralized (default manhattan; lmm and lmm+manhattan ask the model)",
    )
    _add_lmm(p)


def _grouping_names() -> list[str]:
    import lmmcodrive.lmm  # noqa: F401  (registers the LMM groupings)
    from lmmcodrive.plan.grouping import GROUPINGS

    return list(GROUPINGS)


def _add_lmm(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("LMM (used only by --methods ...,lmm or --grouping lmm...)")
    g.add_argument(
        "--lmm-base-url",
        metavar="URL",
        help="OpenAI-compatible endpoint .../v1 (default $OPENAI_BASE_URL, else OpenAI)",
    )
    g.add_argument("--lmm-model", metavar="NAME", help="model name (default gpt-4o)")
    g.add_argument(
        "--lmm-cache", metavar="PATH", help="record/replay cache file (default ~/.cache/lmmcodrive/lmm.sqlite)"
    )
    g.add_argument(
        "--lmm-cache-mode",
        choices=["record", "replay", "off"],
        help="record: read through and store (default); replay: never call the network; off: no cache",
    )
    g.add_argument(
        "--memory", metavar="PATH", help="memory of past decisions (default ~/.cache/lmmcodrive/memory.sqlite)"
    )
    g.add_argument(
        "--retrieval", choices=["layout", "swin", "off"], help="few-shot examples by BEV similarity (default layout)"
    )
    g.add_argument("--top-k", type=int, metavar="K", help="few-shot examples per question (default 2)")


_EXIT_STATUS = (
    "exit status: 0 done; 2 an error you can fix (one line on stderr, nothing run); 3 finished, but in some cell "
    "that asks the model every decision fell back (no answer from the model: its row is the fallback's, the "
    "episode line names the first error); 130 interrupted"
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="lmmcodrive",
        description="Cooperative driving of an autonomous mobility-on-demand fleet with a large multimodal model.",
        epilog=_EXIT_STATUS,
    )
    parser.add_argument("--version", action="version", version=f"lmmcodrive {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)

    run = sub.add_parser(
        "run", help="the main job: compare dispatchers (Table I) on the default map", epilog=_EXIT_STATUS
    )
    _add_common(run)
    _add_experiment(run)
    _add_execution(run)
    run.set_defaults(func=cmd_run)

    cmp_ = sub.add_parser("compare", help="run methods x episodes and print the Table I layout", epilog=_EXIT_STATUS)
    _add_common(cmp_)
    _add_experiment(cmp_)
    _add_execution(cmp_)
    cmp_.set_defaults(func=cmd_compare)

    ex = sub.add_parser(
        "experiment",
        help="run a grid of maps x fleets x methods x groupings x ... from a YAML file",
        epilog=_EXIT_STATUS,
    )
    ex.add_argument(
        "file", nargs="?", metavar="FILE.yaml", help="experiment file: base: and grid: (docs/experiments.md)"
    )
    ex.add_argument("--out", metavar="DIR", help="run directory to write (default: runs/<time>-<name>-<maps>)")
    ex.add_argument("--runs-dir", default="runs", metavar="DIR", help="where new run directories go (default: runs)")
    ex.add_argument("--resume", metavar="RUN_DIR", help="finish an interrupted experiment: finished cells are kept")
    ex.add_argument(
        "--dry-run", action="store_true", help="list the cells (and the model calls of LMM cells); run none"
    )
    _add_execution(ex)
    _add_lmm(ex)
    ex.add_argument("-v", "--verbose", action="store_true", help="log progress and library messages")
    ex.set_defaults(func=cmd_experiment)

    rp = sub.add_parser("report", help="write report.html of a run: tables, plots, ablation, BEVs, LMM decisions")
    rp.add_argument("run_dir", metavar="RUN_DIR", help="a directory written by run, compare or experiment")
    rp.add_argument("--no-animation", action="store_true", help="do not render the animation (it takes a while)")
    rp.add_argument("-v", "--verbose", action="store_true", help="log progress and library messages")
    rp.set_defaults(func=cmd_report)

    rd = sub.add_parser("render", help="animate a recorded episode of a run (GIF or MP4 of BEV frames)")
    rd.add_argument("run_dir", metavar="RUN_DIR", help="a directory written by run or compare")
    rd.add_argument("--episode", metavar="NAME", help="episode folder, e.g. df-ep1 (default: the first)")
    rd.add_argument("--format", choices=["gif", "mp4"], default="gif", help="animation format (default gif)")
    rd.add_argument("--size", type=int, metavar="PX", help="frame side in pixels (default 640)")
    rd.add_argument("--fps", type=int, help="frames per second; one frame is one MPC round (default 10)")
    rd.add_argument("--view", choices=["map", "window"], default="map", help="whole map or a window (default map)")
    rd.add_argument("--out", metavar="FILE", help="output file (default RUN_DIR/episodes/NAME/bev.<format>)")
    rd.add_argument("-v", "--verbose", action="store_true", help="log progress and library messages")
    rd.set_defaults(func=cmd_render)

    mp = sub.add_parser("map", help="load a map, route random trips, write map.png and summary.json")
    _add_common(mp)
    mp.add_argument("--trips", type=int, metavar="N", help="number of random trips (default 8)")
    mp.add_argument("--seed", type=int, help="seed of the trip sampler (default 0)")
    mp.set_defaults(func=cmd_map)

    maps = sub.add_parser("maps", help="list the maps that --map can name")
    maps.set_defaults(func=cmd_maps)

    lmm = sub.add_parser("lmm", help="the LMM endpoint: 'lmm check' before spending on a comparison")
    lmm_sub = lmm.add_subparsers(dest="lmm_command", metavar="ACTION", required=True)
    check = lmm_sub.add_parser(
        "check", help="send one small BEV with a one-line question; print reachability, image and JSON support"
    )
    check.add_argument("--lmm-base-url", metavar="URL", help="endpoint .../v1 (default $OPENAI_BASE_URL, else OpenAI)")
    check.add_argument("--lmm-model", metavar="NAME", help="model name (default gpt-4o)")
    check.add_argument("--config", metavar="YAML", help="YAML file of config overrides (its lmm section)")
    check.add_argument("-v", "--verbose", action="store_true", help="log progress and library messages")
    check.set_defaults(func=cmd_lmm_check)

    mem = sub.add_parser(
        "memory", help="the LMM's memory of past decisions: list, show, export, import, clear, stats, seed"
    )
    mem_sub = mem.add_subparsers(dest="memory_command", metavar="ACTION", required=True)

    def memory_parser(name: str, help_text: str) -> argparse.ArgumentParser:
        q = mem_sub.add_parser(name, help=help_text)
        q.add_argument("--memory", metavar="PATH", help="memory file (default ~/.cache/lmmcodrive/memory.sqlite)")
        q.add_argument("--config", metavar="YAML", help="YAML file of config overrides (its memory section)")
        q.add_argument("-v", "--verbose", action="store_true", help="log progress and library messages")
        q.set_defaults(func=cmd_memory)
        return q

    q = memory_parser("list", "one line per record, newest first")
    q.add_argument("--kind", choices=["schedule", "group"], help="only records of this kind")
    q.add_argument("--limit", type=int, default=20, metavar="N", help="at most N records (default 20)")
    q = memory_parser("show", "print a record's text and write its BEV image")
    q.add_argument("id", type=int, metavar="ID")
    q.add_argument("--out", metavar="DIR", default=".", help="where record-<ID>.png goes (default .)")
    q = memory_parser("export", "write the whole memory to one file")
    q.add_argument("file", metavar="FILE")
    q = memory_parser("import", "add the records of an exported file")
    q.add_argument("file", metavar="FILE")
    q = memory_parser("clear", "delete every record")
    q.add_argument("--yes", action="store_true", help="really delete")
    memory_parser("stats", "records by kind, origin and embedder; capacity; size")
    q = memory_parser("seed", "fill the memory with baseline decisions (Hungarian, Manhattan) on generated episodes")
    q.add_argument("--map", metavar="NAME|PATH", help="map (default gridtown)")
    q.add_argument("--episodes", type=_episode_list, metavar="101-110", help="episodes (default 101-110)")
    q.add_argument("--every", type=int, default=10, metavar="K", help="a grouping record every K rounds (default 10)")
    return parser


_FLAGS = {  # argparse dest -> (config section, field)
    "map": ("map", "name"),
    "methods": ("schedule", "methods"),
    "episodes": ("episode", "episodes"),
    "vehicles": ("fleet", "vehicles"),
    "duration": ("demand", "duration"),
    "time_cap": ("episode", "time_cap"),
    "idle_policy": ("fleet", "idle_policy"),
    "planner": ("planner", "name"),
    "grouping": ("planner", "grouping"),
    "lmm_base_url": ("lmm", "base_url"),
    "lmm_model": ("lmm", "model"),
    "lmm_cache": ("lmm", "cache"),
    "lmm_cache_mode": ("lmm", "cache_mode"),
    "memory": ("memory", "path"),
    "retrieval": ("memory", "retrieval"),
    "top_k": ("memory", "top_k"),
    "trips": ("preview", "trips"),
    "seed": ("preview", "seed"),
}


def _config(args: argparse.Namespace):
    from lmmcodrive.config import apply_overrides, load_config

    overrides: dict = {}
    for dest, (section, key) in _FLAGS.items():
        value = getattr(args, dest, None)
        if value is not None:
            overrides.setdefault(section, {})[key] = list(value) if isinstance(value, tuple) else value
    config = load_config(args.config, overrides)
    # precedence of the endpoint: --lmm-base-url, then $OPENAI_BASE_URL, then the YAML, then OpenAI's
    env_url = os.environ.get("OPENAI_BASE_URL")
    if getattr(args, "lmm_base_url", None) is None and env_url:
        config = apply_overrides(config, {"lmm": {"base_url": env_url}})
    return config


def _run_comparison(args: argparse.Namespace, label: str, with_map_picture: bool) -> int:
    from lmmcodrive.experiment.compare import validate
    from lmmcodrive.experiment.grid import comparison

    if getattr(args, "resume", None):
        config = _resumed_config(args)
    else:
        config = _config(args)
    validate(config)
    return _run_grid(args, comparison(config, label), label, with_map_picture)


def _resumed_config(args: argparse.Namespace):
    """The config of the run being resumed (its config.yaml); other options must not change it."""
    from pathlib import Path

    import yaml

    from lmmcodrive.config import ExperimentConfig, apply_overrides
    from lmmcodrive.errors import ConfigError

    run_dir = Path(args.resume)
    if not (run_dir / "config.yaml").is_file():
        raise ConfigError(f"--resume {run_dir}: not a run directory (no config.yaml)")
    changing = [f"--{d.replace('_', '-')}" for d in _FLAGS if getattr(args, d, None) is not None] + (
        ["--config"] if args.config else []
    ) + (["--out"] if args.out else [])  # fmt: skip
    if changing:
        raise ConfigError(f"--resume uses the run's own config.yaml; drop {', '.join(changing)}")
    args.out = str(run_dir)
    return apply_overrides(ExperimentConfig(), yaml.safe_load((run_dir / "config.yaml").read_text(encoding="utf-8")))


def _executor(args: argparse.Namespace, cells: int) -> tuple[str, int]:
    """(executor, jobs): ``--executor ray``; else the pool with ``--jobs`` workers (default one per core), or
    this process when one job (or one cell) is left."""
    from lmmcodrive.errors import ConfigError

    if args.jobs is not None and args.jobs < 1:
        raise ConfigError("--jobs: need at least 1")
    if args.executor == "ray":
        return "ray", args.jobs or (os.cpu_count() or 1)
    jobs = min(args.jobs or (os.cpu_count() or 1), max(1, cells))
    return ("pool", jobs) if jobs > 1 else ("serial", 1)


def _run_grid(args: argparse.Namespace, experiment, label: str, with_map_picture: bool) -> int:
    """Run an experiment's cells into a run directory with a progress bar; print Table I and a summary."""
    from pathlib import Path

    from rich.console import Console

    from lmmcodrive.experiment.compare import needs_model
    from lmmcodrive.experiment.grid import save_experiment
    from lmmcodrive.experiment.rundir import create_run_dir, write_run_metadata
    from lmmcodrive.lmm.runtime import open_runtime

    cells = experiment.cells()
    executor, jobs = _executor(args, len(cells))
    console = Console(stderr=True)
    model_cells = [c for c in cells if needs_model(c.config, c.method)]
    runtime = None
    if model_cells:  # fail here, in one line, if the model cannot be asked; describe it
        runtime = open_runtime(model_cells[0].config.lmm, memory=model_cells[0].config.memory)
    try:
        resume = bool(getattr(args, "resume", None))
        maps = sorted({Path(c.config.map.name).stem for c in cells})
        run_dir = create_run_dir(args.runs_dir, f"{label}-{'-'.join(maps[:3])}", args.out, resume=resume)
        if runtime is not None and runtime.experience is not None:
            runtime.experience.run = run_dir.name
        extra = {"lmm": runtime.describe()} if runtime is not None else {}
        extra["executor"] = {"name": executor, "jobs": jobs, "ray_address": getattr(args, "ray_address", None)}
        if not resume:
            write_run_metadata(run_dir, experiment.base, " ".join(["lmmcodrive", *args.argv]), extra)
            save_experiment(experiment, run_dir / "experiment.yaml")
        if runtime is not None:
            _say_calls(console, model_cells, runtime)
        if with_map_picture:
            from lmmcodrive.experiment.compare import build_scenario
            from lmmcodrive.render.mapplot import save_network_png

            scenario = build_scenario(cells[0].config)
            save_network_png(
                run_dir / "map.png",
                scenario.network,
                title=f"{scenario.network.name}: request points",
                points=scenario.points,
            )
        if executor != "serial" and runtime is not None:
            runtime.close()  # the workers open their own
            runtime = None
        results = _run_with_progress(args, experiment, run_dir, executor, jobs, resume, console, runtime)
    finally:
        if runtime is not None:
            runtime.close()
    if with_map_picture and results:
        from lmmcodrive.report import save_fig4

        frames = results[0].frames.frames if results[0].frames is not None else None
        save_fig4(run_dir, cells[0].name, frames, cells[0].config)
    failed = _print_results(experiment, cells, results, run_dir, label, bool(model_cells))
    if not getattr(args, "no_report", False):
        from lmmcodrive.report import write_report

        report = write_report(run_dir)
        Console(soft_wrap=True).print(f"report: {report}", markup=False, highlight=False)
    if failed:
        console.print(
            f"lmmcodrive: {len(failed)} of {len(model_cells)} cells that ask the model got no answer from it "
            f"({', '.join(failed[:3])}{', ...' if len(failed) > 3 else ''}): their rows are the fallback's. "
            f"'lmmcodrive lmm check' tests the endpoint; --resume {run_dir} runs those cells again",
            markup=False,
            highlight=False,
            soft_wrap=True,
        )
        return EXIT_MODEL_FAILED
    return 0


def _say_calls(console, model_cells, runtime) -> None:
    from lmmcodrive.experiment.runner import expected_cell_calls

    calls = [expected_cell_calls(c) for c in model_cells]
    where = runtime.describe()
    config = model_cells[0].config
    console.print(
        f"LMM {where['model']} at {where['endpoint_host'] or '(replay: no network)'}: {len(model_cells)} "
        f"{'cell asks' if len(model_cells) == 1 else 'cells ask'} it, at most {max(c['schedule'] for c in calls)} "
        f"scheduling and {max(c['group'] for c in calls)} grouping calls per cell, {sum(c['total'] for c in calls)} "
        "in all before repairs (cache hits are free; spend guard "
        f"lmm.max_calls {config.lmm.max_calls}); cache {where['cache'] or 'off'} ({config.lmm.cache_mode})",
        markup=False,
        highlight=False,
        soft_wrap=True,
    )


def _cell_line(run_dir, cell, result, k: int, n: int) -> str:
    """One plain line for a finished cell (logs without a terminal): name, served, collisions, wall time."""
    import json

    from lmmcodrive.lmm.session import model_failed

    m = result.metrics
    info = run_dir / "episodes" / cell.name / "cell.json"
    wall = json.loads(info.read_text(encoding="utf-8")).get("wall_s") if info.is_file() else None
    line = f"[{k}/{n}] {cell.name}: served {m['served']}/{m['requests']}, collisions {m['collisions']}"
    line += f", {wall:.1f} s" if isinstance(wall, (int, float)) else ""
    why = model_failed(m)
    return line + (f"; failed: {why}" if why else "")


def _run_with_progress(args, experiment, run_dir, executor, jobs, resume, console, runtime):
    import time

    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    from lmmcodrive.experiment.execute import run_experiment
    from lmmcodrive.experiment.runner import Progress as RunProgress

    cells = experiment.cells()
    cap = max(c.config.episode.time_cap for c in cells)
    plain = not console.is_terminal  # CI logs, | tee: a line per finished cell instead of bars
    finished = [0]
    started = time.perf_counter()
    columns = [TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn()]
    columns.append(TimeRemainingColumn())
    with Progress(*columns, console=console, transient=True, disable=plain) as bar:
        overall = bar.add_task(f"cells ({executor}, {jobs} job{'s' if jobs > 1 else ''})", total=len(cells))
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
            console.print(
                f"{len(cells)} cells ({executor}, {jobs} job{'s' if jobs > 1 else ''}) into {run_dir}",
                markup=False,
                highlight=False,
            )
        results = run_experiment(
            experiment,
            run_dir,
            executor,
            jobs,
            resume,
            RunProgress(cell_done, sim_time),
            runtime,
            ray_address=getattr(args, "ray_address", None),
        )
    if plain:
        console.print(
            f"{len(cells)} cells done in {time.perf_counter() - started:.0f} s", markup=False, highlight=False
        )
    return results


def _print_results(experiment, cells, results, run_dir, label, asked_model) -> list[str]:
    """Print Table I and a line per cell; the names of the cells whose every model decision fell back."""
    from pathlib import Path

    from rich.console import Console

    from lmmcodrive.lmm.session import model_failed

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
    print((run_dir / "table1.md").read_text(encoding="utf-8").rstrip(), flush=True)  # a table must not wrap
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


def cmd_render(args: argparse.Namespace) -> int:
    from pathlib import Path

    import yaml
    from rich.progress import Progress

    from lmmcodrive.config import ExperimentConfig, apply_overrides
    from lmmcodrive.errors import ConfigError
    from lmmcodrive.experiment.frames import load_frames
    from lmmcodrive.maps import load_map
    from lmmcodrive.render.animate import write_animation
    from lmmcodrive.render.bev import BEVConfig

    run_dir = Path(args.run_dir)
    if not (run_dir / "config.yaml").is_file():
        raise ConfigError(f"{run_dir}: not a run directory (no config.yaml)")
    config = apply_overrides(ExperimentConfig(), yaml.safe_load((run_dir / "config.yaml").read_text()))
    recorded = sorted(p.parent.name for p in (run_dir / "episodes").glob("*/frames.npz"))
    if not recorded:
        raise ConfigError(f"{run_dir}: no recorded episodes (run with render.record: true)")
    name = args.episode or recorded[0]
    if name not in recorded:
        raise ConfigError(f"{run_dir}: no recorded episode {name!r}; recorded: {', '.join(recorded)}")
    network = load_map(config.map.name, step=config.map.step)
    frames = load_frames(run_dir / "episodes" / name / "frames.npz", network)
    size = args.size or config.render.animation_size
    out = Path(args.out) if args.out else run_dir / "episodes" / name / f"bev.{args.format}"
    bev = BEVConfig(width=size, height=size, view=args.view, font_size=max(10, size // 64))
    with Progress(transient=True) as progress:
        task = progress.add_task(f"rendering {name}", total=len(frames))
        write_animation(
            frames,
            out,
            bev,
            fps=args.fps or config.render.fps,
            on_frame=lambda k: progress.update(task, completed=k + 1),
        )
    print(f"wrote {out} ({len(frames)} frames)")
    return 0


def cmd_run(args: argparse.Namespace) -> int:
    return _run_comparison(args, "run", with_map_picture=True)


def cmd_compare(args: argparse.Namespace) -> int:
    return _run_comparison(args, "compare", with_map_picture=False)


def cmd_experiment(args: argparse.Namespace) -> int:
    from pathlib import Path

    import yaml

    from lmmcodrive.errors import ConfigError
    from lmmcodrive.experiment.grid import experiment_from_dict, load_experiment

    flags = {d: getattr(args, d) for d in _LMM_FLAGS if getattr(args, d, None) is not None}
    if args.resume:
        if args.file or args.out or flags:
            dropped = ["FILE"] * bool(args.file) + ["--out"] * bool(args.out)
            dropped += [f"--{d.replace('_', '-')}" for d in flags]
            raise ConfigError(f"--resume uses the run's own experiment.yaml; drop {', '.join(dropped)}")
        source = Path(args.resume) / "experiment.yaml"
        if not source.is_file():
            raise ConfigError(f"--resume {args.resume}: not an experiment run directory (no experiment.yaml)")
        experiment = experiment_from_dict(yaml.safe_load(source.read_text(encoding="utf-8")))
        args.out = args.resume
    elif args.file:
        experiment = load_experiment(args.file, _overrides(flags))
    else:
        raise ConfigError("experiment: name an experiment file (FILE.yaml) or --resume RUN_DIR")
    if args.dry_run:
        return _dry_run(experiment, args)
    return _run_grid(args, experiment, experiment.name, with_map_picture=False)


#: the LMM and memory options an experiment takes from the command line (over its base: section)
_LMM_FLAGS = ("lmm_base_url", "lmm_model", "lmm_cache", "lmm_cache_mode", "memory", "retrieval", "top_k")


def _overrides(flags: dict) -> dict:
    out: dict = {}
    for dest, value in flags.items():
        section, key = _FLAGS[dest]
        out.setdefault(section, {})[key] = value
    return out


def _dry_run(experiment, args) -> int:
    from lmmcodrive.experiment.compare import needs_model
    from lmmcodrive.experiment.runner import expected_cell_calls

    cells = experiment.cells()
    executor, jobs = _executor(args, len(cells))
    total = 0
    for cell in cells:
        line = f"{cell.name}\t" + " ".join(f"{k}={v}" for k, v in cell.values.items())
        if needs_model(cell.config, cell.method):
            calls = expected_cell_calls(cell)
            total += calls["total"]
            line += f"\tLMM: <= {calls['schedule']} scheduling + {calls['group']} grouping calls"
        print(line)
    asking = [c for c in cells if needs_model(c.config, c.method)]
    if asking:
        from lmmcodrive.lmm.client import endpoint_host
        from lmmcodrive.lmm.runtime import resolve_base_url

        lmm = asking[0].config.lmm
        where = endpoint_host(resolve_base_url(lmm)) or "OpenAI"
        print(f"LMM {lmm.model} at {where}, cache {lmm.cache or 'default'} ({lmm.cache_mode})")
    print(f"{len(cells)} cells, {executor} with {jobs} job{'s' if jobs > 1 else ''}; "
          f"model calls at most {total} before repairs (cache hits are free)")  # fmt: skip
    return 0


def cmd_report(args: argparse.Namespace) -> int:
    from lmmcodrive.report import write_report

    print(f"wrote {write_report(args.run_dir, animation=not args.no_animation)}")
    return 0


def cmd_map(args: argparse.Namespace) -> int:
    from pathlib import Path

    from rich.console import Console
    from rich.table import Table

    from lmmcodrive.errors import ConfigError
    from lmmcodrive.experiment.preview import run_preview
    from lmmcodrive.experiment.rundir import create_run_dir, write_run_metadata

    config = _config(args)
    if config.preview.trips < 1:
        raise ConfigError("--trips must be at least 1")
    run_dir = create_run_dir(args.runs_dir, f"map-{Path(config.map.name).stem}", args.out)
    write_run_metadata(run_dir, config, " ".join(["lmmcodrive", *args.argv]))
    summary = run_preview(config, run_dir)
    table = Table(title=f"lmmcodrive map: {summary['map']}", show_header=False)
    table.add_column("key", no_wrap=True)  # keys stay whole: scripts and users grep for them
    table.add_column("value", overflow="fold")
    for key, value in summary.items():
        table.add_row(key, str(value))
    console = Console()
    console.print(table)
    console.print(f"wrote {run_dir / 'map.png'} and {run_dir / 'summary.json'}")
    return 0


def cmd_lmm_check(args: argparse.Namespace) -> int:
    from lmmcodrive.lmm.check import check_endpoint

    config = _config(args)
    result = check_endpoint(config.lmm)
    width = max(len(k) for k in result)
    for key, value in result.items():
        print(f"{key:<{width}}  {value}")
    return 0 if result["reachable"] else 1


def cmd_memory(args: argparse.Namespace) -> int:
    import json
    from pathlib import Path

    from rich.console import Console
    from rich.table import Table

    from lmmcodrive.errors import ConfigError
    from lmmcodrive.lmm.memory import MemoryStore, default_memory_path

    config = _config(args)
    path = Path(config.memory.path) if config.memory.path else default_memory_path()
    action = args.memory_command
    if action in ("list", "show", "export", "stats") and not path.is_file():
        raise ConfigError(f"--memory {path}: no memory there (lmmcodrive memory seed makes one)")
    store = MemoryStore(path, config.memory.capacity, readonly=action in ("list", "show", "export", "stats"))
    console = Console(soft_wrap=True)
    try:
        if action == "list":
            table = Table(title=f"{path} ({len(store)} records)")
            for col in ("id", "kind", "origin", "pinned", "episode", "time", "embedder", "outcome", "lesson"):
                table.add_column(col)
            for r in store.records(args.kind, args.limit):
                outcome = "" if r.outcome is None else json.dumps(r.outcome)[:40]
                table.add_row(str(r.id), r.kind, r.origin, "yes" if r.pinned else "", r.episode, f"{r.time:.1f}",
                              r.embedder or "", outcome, (r.lesson or "")[:40])  # fmt: skip
            console.print(table)
        elif action == "show":
            r = store.get(args.id)
            if r is None:
                raise ConfigError(f"{path}: no record {args.id}")
            print(json.dumps(r.summary(), indent=2))
            print(f"\n[prompt]\n{r.prompt}\n\n[response]\n{r.response}\n\n[decision]\n{json.dumps(r.decision)}")
            if r.image is not None:
                out = Path(args.out) / f"record-{r.id}.png"
                out.parent.mkdir(parents=True, exist_ok=True)
                out.write_bytes(r.image)
                print(f"\nwrote {out}")
        elif action == "export":
            print(f"wrote {store.export(args.file)} records to {args.file}")
        elif action == "import":
            print(f"imported {store.import_from(args.file)} records into {path} (now {len(store)})")
        elif action == "clear":
            if not args.yes:
                raise ConfigError(f"memory clear deletes all {len(store)} records of {path}: add --yes")
            print(f"deleted {store.clear()} records from {path}")
        elif action == "stats":
            console.print_json(json.dumps(store.stats()))
        elif action == "seed":
            return _seed(args, config, store)
    finally:
        store.close()
    return 0


def _seed(args, config, store) -> int:
    import dataclasses

    from rich.progress import Progress

    from lmmcodrive.config import apply_overrides
    from lmmcodrive.lmm.embed import make_embedder
    from lmmcodrive.lmm.experience import Experience

    if args.map:
        config = apply_overrides(config, {"map": {"name": args.map}})
    config = dataclasses.replace(config, render=dataclasses.replace(config.render, record=False))
    embedder = make_embedder(config.memory.retrieval if config.memory.retrieval != "off" else "layout",
                             config.memory.swin_model)  # fmt: skip
    episodes = args.episodes or tuple(range(101, 111))
    experience = Experience(config.memory, store, embedder, None, False, run="seed")
    from lmmcodrive.lmm.seed import seed_memory

    with Progress(transient=True) as progress:
        task = progress.add_task("seeding episodes", total=len(episodes))
        total = seed_memory(config, experience, episodes, max(1, args.every), lambda ep, n: progress.advance(task))
    print(f"seeded {total} records from episodes {episodes[0]}-{episodes[-1]} into {store.path} (now {len(store)})")
    return 0


def cmd_maps(args: argparse.Namespace) -> int:
    from lmmcodrive.maps import MAPS_ENV, available_maps

    for name, where in available_maps().items():
        print(f"{name}\t{where}")
    if len(available_maps()) == 1:
        print(f"(set {MAPS_ENV} to a directory of .xodr files to name more maps)")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    args = build_parser().parse_args(argv)
    args.argv = argv  # the command as given, for run.json
    logging.basicConfig(
        level=logging.INFO if args.__dict__.get("verbose") else logging.WARNING,
        format="%(levelname)s %(name)s: %(message)s",
    )
    try:
        return args.func(args)
    except LMMCoDriveError as exc:
        print(f"lmmcodrive: error: {exc}", file=sys.stderr)
        return EXIT_USER_ERROR
    except KeyboardInterrupt:
        print("lmmcodrive: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
