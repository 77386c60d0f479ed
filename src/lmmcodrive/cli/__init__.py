"""The ``lmmcodrive`` command.

Subcommands:
  run      the main job: the dispatcher comparison (Table I) on the default map, plus a map picture
  compare  methods x episodes on any map, with every option
  experiment  a grid from a YAML file (maps x fleet sizes x methods x groupings x planners x seeds x any key)
  report   report.html of a run (also written at the end of run, compare and experiment)
  view     viewer.html of a run: its recorded episodes in an interactive page, offline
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
import gc
import importlib
import logging
import signal
import sys
from collections.abc import Sequence
from typing import NoReturn

from lmmcodrive import __version__
from lmmcodrive.cli.common import (
    _EXIT_STATUS,
    _RUNNING,
    EXIT_INTERRUPTED,
    EXIT_USER_ERROR,
    _add_common,
    _add_execution,
    _add_experiment,
    _add_lmm,
    _episode_list,
    _int_in,
)
from lmmcodrive.errors import LMMCoDriveError


def _command(module: str, name: str):
    """The function of a command, imported from ``lmmcodrive.cli.<module>`` when the command runs (so that
    ``--help`` and a bad flag answer without loading the simulator)."""

    def run(args: argparse.Namespace) -> int:
        command = getattr(importlib.import_module(f"lmmcodrive.cli.{module}"), name)
        if _PROCESS["own"]:  # see ``entry``
            gc.freeze()
            gc.enable()
        return command(args)

    run.__name__ = name
    return run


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
    run.set_defaults(func=_command("runs", "cmd_run"))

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
    cmp_.set_defaults(func=_command("runs", "cmd_compare"))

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
    ex.set_defaults(func=_command("runs", "cmd_experiment"))

    rp = sub.add_parser("report", help="write report.html of a run: tables, plots, ablation, BEVs, LMM decisions")
    rp.add_argument("run_dir", metavar="RUN_DIR", help="a directory written by run, compare or experiment")
    rp.add_argument("--no-animation", action="store_true", help="do not render the animation (it takes a while)")
    rp.add_argument("-v", "--verbose", action="store_true", help="log progress and library messages")
    rp.set_defaults(func=_command("runs", "cmd_report"))

    vw = sub.add_parser(
        "view",
        help="write viewer.html of a run: the recorded episodes in an interactive page (offline, any browser)",
        description="Write viewer.html into the run directory: every recorded episode (render.record) on its map, "
        "with pan and zoom, a timeline, layers (plans, groups, coupled pairs, gate holds, knots, collisions), a "
        "click inspector, charts and the model's decisions. Open it from the file; it loads nothing remote.",
    )
    vw.add_argument("run_dir", metavar="RUN_DIR", help="a directory written by run, compare or experiment")
    vw.add_argument("--episode", metavar="CELL", help="only this cell, e.g. df-ep1 (default: every recorded one)")
    vw.add_argument("-v", "--verbose", action="store_true", help="log progress and library messages")
    vw.set_defaults(func=_command("tools", "cmd_view"))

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
    rd.set_defaults(func=_command("tools", "cmd_render"))

    mp = sub.add_parser("map", help="load a map, route random trips, write map.png and summary.json")
    _add_common(mp)
    mp.add_argument("--trips", type=int, metavar="N", help="number of random trips (default 8)")
    mp.add_argument("--seed", type=int, help="seed of the trip sampler (default 0)")
    mp.set_defaults(func=_command("tools", "cmd_map"))

    maps = sub.add_parser("maps", help="list the maps that --map can name")
    maps.set_defaults(func=_command("tools", "cmd_maps"))

    lmm = sub.add_parser("lmm", help="the LMM endpoint: 'lmm check' before spending on a comparison")
    lmm_sub = lmm.add_subparsers(dest="lmm_command", metavar="ACTION", required=True)
    check = lmm_sub.add_parser(
        "check", help="send one small BEV with a one-line question; print reachability, image and JSON support"
    )
    check.add_argument("--lmm-base-url", metavar="URL", help="endpoint .../v1 (default $OPENAI_BASE_URL, else OpenAI)")
    check.add_argument("--lmm-model", metavar="NAME", help="model name (default gpt-4o)")
    check.add_argument("--config", metavar="YAML", help="YAML file of config overrides (its lmm section)")
    check.add_argument("-v", "--verbose", action="store_true", help="log progress and library messages")
    check.set_defaults(func=_command("tools", "cmd_lmm_check"))

    mem = sub.add_parser(
        "memory", help="the LMM's memory of past decisions: list, show, export, import, clear, stats, seed"
    )
    mem_sub = mem.add_subparsers(dest="memory_command", metavar="ACTION", required=True)

    def memory_parser(name: str, help_text: str) -> argparse.ArgumentParser:
        q = mem_sub.add_parser(name, help=help_text)
        q.add_argument("--memory", metavar="PATH", help="memory file (default ~/.cache/lmmcodrive/memory.sqlite)")
        q.add_argument("--config", metavar="YAML", help="YAML file of config overrides (its memory section)")
        q.add_argument("-v", "--verbose", action="store_true", help="log progress and library messages")
        q.set_defaults(func=_command("memory", "cmd_memory"))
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


#: ``own``: this process runs only the command (``entry``), not a caller's program (a test calling ``main``).
_PROCESS = {"own": False}


def entry() -> NoReturn:
    """The ``lmmcodrive`` console command and ``python -m lmmcodrive``: ``main`` in a process of its own.

    The command's modules load with the garbage collector off, and the objects they made (numba's type system,
    matplotlib, networkx: a few hundred thousand, alive until the process ends) are then moved out of its
    generations (``gc.freeze``), so that no full collection walks them, neither while they load nor during the
    run: about 0.3 s each in the README's 20-second taste on a 2-core machine. At the end the process skips the
    interpreter's teardown, which frees all of them one by one for nothing (``_leave``). Only here: a program
    that calls ``main`` keeps its collector as it was."""
    _PROCESS["own"] = True
    gc.disable()  # on again once the command's modules are loaded (``_command``)
    _leave(main())


def _leave(code: int) -> NoReturn:
    """Exit with status ``code`` as the interpreter would, less its teardown (0.15-0.3 s after a run on a 2-core
    machine): once no thread but daemons is left, the ``atexit`` handlers run (logging's, multiprocessing's, which
    ends its child processes) and the standard streams are flushed, then ``os._exit``. Where a thread still runs,
    a stream cannot be flushed or this Python has no ``atexit._run_exitfuncs``, the usual exit does it all."""
    import atexit
    import os
    import threading

    run_exitfuncs = getattr(atexit, "_run_exitfuncs", None)
    alive = [t for t in threading.enumerate() if t is not threading.main_thread() and not t.daemon and t.is_alive()]
    if alive or run_exitfuncs is None:
        sys.exit(code)
    run_exitfuncs()
    try:
        sys.stdout.flush()
        sys.stderr.flush()
    except (OSError, ValueError):  # a closed pipe, say: the interpreter's own exit reports it as it always does
        sys.exit(code)
    os._exit(code)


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
    entry()
