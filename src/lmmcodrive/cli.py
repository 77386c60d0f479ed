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
one fell back) exits with status 3; Ctrl-C and SIGTERM exit with 130, keeping the finished episodes.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import os
import signal
import sys
from collections.abc import Sequence

from lmmcodrive import __version__
from lmmcodrive.errors import LMMCoDriveError

EXIT_USER_ERROR = 2
EXIT_MODEL_FAILED = 3  # the run finished, but in some cell that asks the model every decision fell back
EXIT_INTERRUPTED = 130  # Ctrl-C (SIGINT) or SIGTERM

_RUNNING: dict = {}  # the run directory being written, for the message when a run is interrupted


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


def _int_in(lo: int, hi: int | None = None):
    """An argparse type: an integer in ``lo..hi`` (no upper bound when ``hi`` is None)."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
        if value < lo or (hi is not None and value > hi):
            within = f"at least {lo}" if hi is None else f"in {lo}..{hi}"
            raise argparse.ArgumentTypeError(f"must be {within}, got {value}")
        return value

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
    if any(e < 0 for e in out):
        raise argparse.ArgumentTypeError(f"episode numbers are seeds, 0 or more; got {text!r}")
    if not out:
        raise argparse.ArgumentTypeError("name at least one episode")
    return tuple(out)


def _add_execution(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("execution")
    g.add_argument(
        "--jobs",
        type=_int_in(1),
        metavar="N",
        help="cells at once: a local process pool (default: one per core; 1: here)",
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


def _add_lmm(
    p: argparse.ArgumentParser, title: str = "LMM (used only by --methods ...,lmm or --grouping lmm...)"
) -> None:
    g = p.add_argument_group(title)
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
    "episode line names the first error); 130 interrupted (Ctrl-C or SIGTERM; finished episodes are kept)"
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
        "run",
        help="the main job: compare dispatchers (Table I) on the default map",
        description="The main job: FCFS, DF and the optimal assignment (and with --methods ...,lmm the model) "
        "dispatch the same fleet on the same episodes; prints Table I (task completion times), writes the run "
        "directory with its tables, a map picture, the paper's Fig. 4 BEV pair and report.html.",
        epilog=_EXIT_STATUS,
    )
    _add_common(run)
    _add_experiment(run)
    _add_execution(run)
    run.set_defaults(func=cmd_run)

    cmp_ = sub.add_parser(
        "compare",
        help="run methods x episodes and print the Table I layout",
        description="Every method of --methods on every episode of --episodes, on any map, fleet, planner and "
        "grouping: prints Table I and a line per episode, writes the run directory (cells.csv, summary.csv, "
        "paired.csv, table1.md/.csv/.tex, report.html). --resume finishes an interrupted one.",
        epilog=_EXIT_STATUS,
    )
    _add_common(cmp_)
    _add_experiment(cmp_)
    _add_execution(cmp_)
    cmp_.set_defaults(func=cmd_compare)

    ex = sub.add_parser(
        "experiment",
        help="run a grid of maps x fleets x methods x groupings x ... from a YAML file",
        description="The cells of an experiment file (base: overrides, grid: axes; docs/experiments.md) on a "
        "process pool or Ray; --dry-run lists them with the model calls they may make, --resume finishes an "
        "interrupted grid.",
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
    _add_lmm(ex, "LMM (over the file's base:; used only by cells whose method is lmm or grouping lmm...)")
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
    rd.add_argument("--size", type=_int_in(16, 4096), metavar="PX", help="frame side in pixels, 16..4096 (default 640)")
    rd.add_argument(
        "--fps", type=_int_in(1, 100), help="frames per second, 1..100; one frame is one MPC round (default 10)"
    )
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
    q.add_argument("--limit", type=_int_in(1), default=20, metavar="N", help="at most N records (default 20)")
    q.add_argument("--json", action="store_true", help="one JSON object per record (no image or embedding)")
    q = memory_parser("show", "print a record's text and write its BEV image")
    q.add_argument("id", type=int, metavar="ID", help="the record's id (the first column of 'memory list')")
    q.add_argument("--out", metavar="DIR", default=".", help="where record-<ID>.png goes (default .)")
    q = memory_parser("export", "write the whole memory to one file")
    q.add_argument("file", metavar="FILE", help="a memory file (.sqlite, .sqlite3, .db) or JSON lines (.jsonl)")
    q = memory_parser("import", "add the records of an exported file that the memory does not hold yet")
    q.add_argument("file", metavar="FILE", help="what 'memory export' wrote (.sqlite or .jsonl)")
    q = memory_parser("clear", "delete every record")
    q.add_argument("--yes", action="store_true", help="really delete")
    memory_parser("stats", "records by kind, origin and embedder; capacity; size")
    q = memory_parser("seed", "fill the memory with baseline decisions (Hungarian, Manhattan) on generated episodes")
    q.add_argument("--map", metavar="NAME|PATH", help="map (default gridtown)")
    q.add_argument("--episodes", type=_episode_list, metavar="101-110", help="episodes (default 101-110)")
    q.add_argument(
        "--every", type=_int_in(1), default=10, metavar="K", help="a grouping record every K rounds (default 10)"
    )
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
    from lmmcodrive.errors import ConfigError

    overrides: dict = {}
    for dest, (section, key) in _FLAGS.items():
        value = getattr(args, dest, None)
        if value is not None:
            overrides.setdefault(section, {})[key] = list(value) if isinstance(value, tuple) else value
    config = load_config(args.config)
    try:
        config = apply_overrides(config, overrides)
    except ConfigError as exc:  # a flag's value: name the flag
        dotted = str(exc).split(":", 1)[0].split("[", 1)[0]
        flag = next((f"--{d.replace('_', '-')}" for d, sk in _FLAGS.items() if ".".join(sk) == dotted), None)
        raise ConfigError(f"{exc} ({flag})" if flag else str(exc)) from None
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

    from lmmcodrive.errors import ConfigError
    from lmmcodrive.experiment.rundir import read_run_config

    run_dir = Path(args.resume)
    config = read_run_config(run_dir, "--resume")
    changing = [f"--{d.replace('_', '-')}" for d in _FLAGS if getattr(args, d, None) is not None] + (
        ["--config"] if args.config else []
    ) + (["--out"] if args.out else [])  # fmt: skip
    if changing:
        raise ConfigError(f"--resume uses the run's own config.yaml; drop {', '.join(changing)}")
    args.out = str(run_dir)
    return config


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
    from lmmcodrive.experiment.rundir import create_run_dir, discard_run_dir, write_run_metadata
    from lmmcodrive.experiment.runner import preflight
    from lmmcodrive.lmm.runtime import open_runtime

    console = Console(stderr=True, soft_wrap=True)  # a line per message: logs and scripts read them whole
    if experiment.size() > 100:  # building and checking a large grid takes a while: say what is coming
        console.print(f"{experiment.size()} cells: preparing", markup=False, highlight=False)
    cells = experiment.cells()
    executor, jobs = _executor(args, len(cells))
    model_cells = [c for c in cells if needs_model(c.config, c.method)]
    scenarios = preflight(cells)  # a bad map or a fleet that does not fit stops here, before any directory
    runtime = None
    if model_cells:  # fail here, in one line, if the model cannot be asked; describe it
        runtime = open_runtime(model_cells[0].config.lmm, memory=model_cells[0].config.memory)
    resume = bool(getattr(args, "resume", None))
    run_dir, created = None, False
    try:
        maps = sorted({Path(c.config.map.name).stem for c in cells})
        created = args.out is None or not Path(args.out).exists()
        base_made = args.out is None and not Path(args.runs_dir).exists()
        run_dir = create_run_dir(args.runs_dir, f"{label}-{'-'.join(maps[:3])}", args.out, resume=resume)
        _RUNNING["dir"] = run_dir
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
        results = _run_with_progress(args, experiment, run_dir, executor, jobs, resume, console, runtime, scenarios)
    except BaseException:
        if run_dir is not None and not resume and discard_run_dir(run_dir, created):
            _RUNNING.pop("dir", None)  # nothing finished: no run to resume, and nothing left behind
            if base_made:
                with contextlib.suppress(OSError):
                    Path(args.runs_dir).rmdir()  # the runs directory this command made, if it is empty
        raise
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


def _run_with_progress(args, experiment, run_dir, executor, jobs, resume, console, runtime, scenarios):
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
            scenario=next(iter(scenarios.values())) if len(scenarios) == 1 else None,  # built by the preflight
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


def cmd_render(args: argparse.Namespace) -> int:
    from pathlib import Path

    from rich.progress import Progress

    from lmmcodrive.errors import ConfigError
    from lmmcodrive.experiment.frames import load_frames
    from lmmcodrive.experiment.rundir import read_run_config
    from lmmcodrive.maps import load_map
    from lmmcodrive.render.animate import write_animation
    from lmmcodrive.render.bev import BEVConfig

    run_dir = Path(args.run_dir)
    config = read_run_config(run_dir)
    out = Path(args.out) if args.out else None
    if out is not None and out.suffix.lower() != f".{args.format}":
        if out.suffix.lower() in (".gif", ".mp4") and not any(a.startswith("--format") for a in args.argv):
            args.format = out.suffix.lower()[1:]
        else:
            raise ConfigError(f"--out {out}: a .{args.format} file for --format {args.format}")
    recorded = sorted(p.parent.name for p in (run_dir / "episodes").glob("*/frames.npz"))
    if not recorded:
        raise ConfigError(f"{run_dir}: no recorded episodes (run with render.record: true)")
    name = args.episode or recorded[0]
    if name not in recorded:
        raise ConfigError(f"{run_dir}: no recorded episode {name!r}; recorded: {', '.join(recorded)}")
    network = load_map(config.map.name, step=config.map.step)
    frames = load_frames(run_dir / "episodes" / name / "frames.npz", network)
    size = args.size or config.render.animation_size
    out = out or run_dir / "episodes" / name / f"bev.{args.format}"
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

    from lmmcodrive.errors import ConfigError
    from lmmcodrive.experiment.grid import experiment_from_dict, load_experiment
    from lmmcodrive.files import read_yaml

    flags = {d: getattr(args, d) for d in _LMM_FLAGS if getattr(args, d, None) is not None}
    if args.resume:
        if args.file or args.out or flags:
            dropped = ["FILE"] * bool(args.file) + ["--out"] * bool(args.out)
            dropped += [f"--{d.replace('_', '-')}" for d in flags]
            raise ConfigError(f"--resume uses the run's own experiment.yaml; drop {', '.join(dropped)}")
        source = Path(args.resume) / "experiment.yaml"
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

    print(f"{experiment.size()} cells", flush=True)  # before any work: a grid can be large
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
    import shutil
    import time
    from pathlib import Path

    from rich.console import Console
    from rich.table import Table

    from lmmcodrive.errors import ConfigError
    from lmmcodrive.experiment.preview import run_preview
    from lmmcodrive.experiment.rundir import create_run_dir, write_run_metadata
    from lmmcodrive.maps import load_map

    config = _config(args)
    if config.preview.trips < 1:
        raise ConfigError("--trips must be at least 1")
    t0 = time.perf_counter()
    network = load_map(config.map.name, step=config.map.step)  # a bad map stops here, before any directory
    load_s = time.perf_counter() - t0
    created = args.out is None or not Path(args.out).exists()
    base_made = args.out is None and not Path(args.runs_dir).exists()
    run_dir = create_run_dir(args.runs_dir, f"map-{Path(config.map.name).stem}", args.out)
    try:
        write_run_metadata(run_dir, config, " ".join(["lmmcodrive", *args.argv]))
        summary = {**run_preview(config, run_dir, network), "load_s": round(load_s, 3)}
    except BaseException:
        for name in ("config.yaml", "run.json", "map.png", "summary.json"):
            (run_dir / name).unlink(missing_ok=True)
        if created:
            shutil.rmtree(run_dir, ignore_errors=True)
        if base_made:
            with contextlib.suppress(OSError):
                Path(args.runs_dir).rmdir()
        raise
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
    return 0 if result["reachable"] and "error" not in result else 1  # 1: the question got no answer


def cmd_memory(args: argparse.Namespace) -> int:
    import json
    from pathlib import Path

    from rich.console import Console

    from lmmcodrive.config import apply_overrides
    from lmmcodrive.errors import ConfigError
    from lmmcodrive.lmm.memory import MemoryStore, default_memory_path

    config = _config(args)
    path = Path(config.memory.path) if config.memory.path else default_memory_path()
    action = args.memory_command
    if action in ("list", "show", "export", "stats") and not path.is_file():
        raise ConfigError(f"--memory {path}: no memory there (lmmcodrive memory seed makes one)")
    if action == "seed":  # the map and its request points first: a bad one must not leave a new memory behind
        from lmmcodrive.experiment.compare import build_scenario

        if args.map:
            config = apply_overrides(config, {"map": {"name": args.map}})
            args.map = None
        build_scenario(config)
    if action == "import":
        from lmmcodrive.lmm.memory import read_export

        incoming = read_export(args.file)  # a bad file stops here, before the memory is created
    if action == "export":
        from lmmcodrive.lmm.memory import export_kind

        export_kind(Path(args.file))
    store = MemoryStore(path, config.memory.capacity, readonly=action in ("list", "show", "export", "stats"))
    console = Console(soft_wrap=True)
    try:
        if action == "list":
            records = store.records(args.kind, args.limit)
            if args.json:
                for r in records:
                    print(json.dumps(r.summary()))
                return 0
            print(f"{path} ({len(store)} records{f', {len(records)} shown' if len(records) < len(store) else ''})")
            head = ("id", "kind", "origin", "pin", "episode", "t [s]", "embedder", "outcome / lesson")
            rows = [(str(r.id), r.kind, r.origin, "yes" if r.pinned else "", r.episode, f"{r.time:.0f}",
                     r.embedder or "", _outcome_text(r)) for r in records]  # fmt: skip
            for line in _fit_table(head, rows, right=(0, 5)):
                print(line)
        elif action == "show":
            from lmmcodrive.files import atomic_path

            r = store.get(args.id)
            if r is None:
                raise ConfigError(f"{path}: no record {args.id}")
            out = Path(args.out) / f"record-{r.id}.png"
            print(json.dumps(r.summary(), indent=2))
            print(f"\n[prompt]\n{r.prompt}\n\n[response]\n{r.response}\n\n[decision]\n{json.dumps(r.decision)}")
            if r.image is not None:
                with atomic_path(out, "--out") as tmp:
                    tmp.write_bytes(r.image)
                print(f"\nwrote {out}")
        elif action == "export":
            print(f"wrote {store.export(args.file)} records to {args.file}")
        elif action == "import":
            added = store.add_records(incoming)
            print(f"imported {added} new records into {path} (now {len(store)}; records it held already are skipped)")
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


def _fit_table(head, rows, right=(), width: int | None = None) -> list[str]:
    """Plain text columns, one line per row, that fit the terminal (``$COLUMNS``, else 80): every column but
    the last as wide as its widest entry, the last cut to what is left (with an ellipsis)."""
    import shutil

    width = width or shutil.get_terminal_size((80, 24)).columns
    widths = [max(len(str(r[j])) for r in [head, *rows]) for j in range(len(head) - 1)]
    room = max(10, width - sum(widths) - 2 * len(widths))
    out = []
    for row in [head, *rows]:
        pairs = enumerate(zip(row[:-1], widths, strict=True))
        cells = [str(v).rjust(w) if j in right else str(v).ljust(w) for j, (v, w) in pairs]
        last = str(row[-1])
        cells.append(last if len(last) <= room else last[: room - 1] + "\u2026")
        out.append("  ".join(cells).rstrip())
    return out


def _outcome_text(record) -> str:
    """A record's outcome in a few words (the mean pick-up wait of a schedule, a grouping's collisions and closest
    distance), then its lesson."""
    parts = []
    out = record.outcome or {}
    if "waits" in out:
        waits = [w for w in out["waits"].values() if w is not None]
        parts.append(f"{len(waits)}/{len(out['waits'])} picked up" + (f", wait {sum(waits) / len(waits):.0f} s"
                                                                       if waits else ""))  # fmt: skip
    if "collisions" in out:
        parts.append(f"{out['collisions']} collisions, closest {out.get('min_distance', float('nan')):.1f} m")
    if record.lesson:
        parts.append("lesson: " + " ".join(record.lesson.split()))
    return "; ".join(parts)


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
    from lmmcodrive.errors import MapError
    from lmmcodrive.maps import MAPS_ENV, available_maps, load_map

    directory = os.environ.get(MAPS_ENV)
    if directory and not os.path.isdir(directory):
        print(f"lmmcodrive: {MAPS_ENV}={directory}: no such directory", file=sys.stderr)
    found = available_maps()
    for name, where in found.items():  # each is loaded: a file that does not load is listed as such
        try:
            summary = load_map(name if where.startswith("built-in") else where).summary()
            state = f"{summary['component_lane_km']:g} lane-km driven, {summary['junctions']} junctions"
        except MapError as exc:
            state = f"does not load: {str(exc).removeprefix(where + ': ')}"
        print(f"{name}\t{where}\t{state}")
    if len(found) == 1:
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
    previous = _on_sigterm()
    try:
        return args.func(args)
    except LMMCoDriveError as exc:
        print(f"lmmcodrive: error: {exc}", file=sys.stderr)
        return EXIT_USER_ERROR
    except OSError as exc:  # the file system said no (a full disk, a permission) where no check above caught it
        if args.__dict__.get("verbose"):
            raise
        where = f": {exc.filename}" if exc.filename else ""
        print(f"lmmcodrive: error: {exc.strerror or exc}{where} (-v shows where)", file=sys.stderr)
        return EXIT_USER_ERROR
    except KeyboardInterrupt as exc:
        what = "terminated (SIGTERM)" if isinstance(exc, Terminated) else "interrupted"
        run_dir = _RUNNING.get("dir")
        kept = f"; finished episodes are kept: --resume {run_dir} runs the rest" if run_dir is not None else ""
        print(f"lmmcodrive: {what}{kept}", file=sys.stderr)
        return EXIT_INTERRUPTED
    finally:
        _RUNNING.clear()
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)


class Terminated(KeyboardInterrupt):
    """SIGTERM, handled as Ctrl-C is: running cells stop, finished ones are kept, one line says where."""


def _on_sigterm():
    """Turn SIGTERM into ``Terminated`` in the main thread (the previous handler, to restore; None elsewhere)."""
    import threading

    if threading.current_thread() is not threading.main_thread():
        return None

    def handler(signum, frame):
        raise Terminated()

    return signal.signal(signal.SIGTERM, handler)


if __name__ == "__main__":
    sys.exit(main())
