"""What the commands share: exit statuses, argument types and groups, flags to config, the executor."""

from __future__ import annotations

import argparse
import os
from pathlib import Path

from lmmcodrive.config import apply_overrides, load_config, parse_episodes
from lmmcodrive.errors import ConfigError
from lmmcodrive.experiment.groupings import GROUPINGS
from lmmcodrive.experiment.rundir import read_run_config

EXIT_USER_ERROR = 2


EXIT_MODEL_FAILED = 3  # the run finished, but in some cell that asks the model every decision fell back


EXIT_INTERRUPTED = 130  # Ctrl-C (SIGINT) or SIGTERM


_RUNNING: dict = {}  # the run directory being written, for the message when a run is interrupted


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
    """argparse's type for episode numbers (``config.parse_episodes``)."""

    try:
        return parse_episodes(text)
    except ConfigError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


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


def _resumed_config(args: argparse.Namespace):
    """The config of the run being resumed (its config.yaml); other options must not change it."""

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

    if args.jobs is not None and args.jobs < 1:
        raise ConfigError("--jobs: need at least 1")
    if args.executor == "ray":
        return "ray", args.jobs or (os.cpu_count() or 1)
    jobs = min(args.jobs or (os.cpu_count() or 1), max(1, cells))
    return ("pool", jobs) if jobs > 1 else ("serial", 1)


_LMM_FLAGS = ("lmm_base_url", "lmm_model", "lmm_cache", "lmm_cache_mode", "memory", "retrieval", "top_k")


def _overrides(flags: dict) -> dict:
    out: dict = {}
    for dest, value in flags.items():
        section, key = _FLAGS[dest]
        out.setdefault(section, {})[key] = value
    return out
