"""The ``lmmcodrive`` command.

Subcommands:
  run    load a map, route random trips, write a picture and a summary into a new run directory
  maps   list the maps ``--map`` can name

Errors the user can fix (bad map, bad config) print one line and exit with status 2; no traceback.
"""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Sequence

from lmmcodrive import __version__
from lmmcodrive.errors import LMMCoDriveError

EXIT_USER_ERROR = 2


def _add_common(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--map",
        metavar="NAME|PATH",
        help="built-in 'gridtown' (default), a path to an .xodr file, or a map name in $LMMCODRIVE_MAPS",
    )
    p.add_argument("--config", metavar="YAML", help="YAML file of config overrides")
    p.add_argument("--out", metavar="DIR", help="run directory to write (default: runs/<time>-<command>-<map>)")
    p.add_argument("--runs-dir", default="runs", metavar="DIR", help="where new run directories go (default: runs)")
    p.add_argument("-v", "--verbose", action="store_true", help="log progress and library messages")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="lmmcodrive",
        description="Cooperative driving of an autonomous mobility-on-demand fleet with a large multimodal model.",
    )
    parser.add_argument("--version", action="version", version=f"lmmcodrive {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)

    run = sub.add_parser("run", help="load a map, route random trips, write map.png and summary.json")
    _add_common(run)
    run.add_argument("--trips", type=int, metavar="N", help="number of random trips (default 8)")
    run.add_argument("--seed", type=int, help="seed of the trip sampler (default 0)")
    run.set_defaults(func=cmd_run)

    maps = sub.add_parser("maps", help="list the maps that --map can name")
    maps.set_defaults(func=cmd_maps)
    return parser


def _config(args: argparse.Namespace):
    from lmmcodrive.config import load_config

    overrides: dict = {}
    if getattr(args, "map", None):
        overrides.setdefault("map", {})["name"] = args.map
    if getattr(args, "trips", None) is not None:
        overrides.setdefault("preview", {})["trips"] = args.trips
    if getattr(args, "seed", None) is not None:
        overrides.setdefault("preview", {})["seed"] = args.seed
    return load_config(args.config, overrides)


def cmd_run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from rich.console import Console
    from rich.table import Table

    from lmmcodrive.experiment.preview import run_preview
    from lmmcodrive.experiment.rundir import create_run_dir, write_run_metadata

    config = _config(args)
    if config.preview.trips < 1:
        raise_user("--trips must be at least 1")
    label = f"run-{Path(config.map.name).stem}"
    run_dir = create_run_dir(args.runs_dir, label, args.out)
    write_run_metadata(run_dir, config, " ".join(["lmmcodrive", *sys.argv[1:]]))
    summary = run_preview(config, run_dir)
    console = Console()
    table = Table(title=f"lmmcodrive run: {summary['map']}", show_header=False)
    for key, value in summary.items():
        table.add_row(key, str(value))
    console.print(table)
    console.print(f"wrote {run_dir / 'map.png'} and {run_dir / 'summary.json'}")
    return 0


def cmd_maps(args: argparse.Namespace) -> int:
    from lmmcodrive.maps import MAPS_ENV, available_maps

    for name, where in available_maps().items():
        print(f"{name}\t{where}")
    if len(available_maps()) == 1:
        print(f"(set {MAPS_ENV} to a directory of .xodr files to name more maps)")
    return 0


def raise_user(message: str):
    from lmmcodrive.errors import ConfigError

    raise ConfigError(message)


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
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
