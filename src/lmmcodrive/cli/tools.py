"""``render``, ``map``, ``maps`` and ``lmm check``."""

from __future__ import annotations

import argparse
import contextlib
import os
import shutil
import sys
import time
from pathlib import Path

from rich.console import Console
from rich.progress import Progress
from rich.table import Table

from lmmcodrive.cli.common import _config
from lmmcodrive.errors import ConfigError, MapError
from lmmcodrive.experiment.frames import load_frames
from lmmcodrive.experiment.preview import run_preview
from lmmcodrive.experiment.rundir import RunFiles, create_run_dir, read_run_config, write_run_metadata
from lmmcodrive.lmm.check import check_endpoint
from lmmcodrive.maps import MAPS_ENV, available_maps, load_map
from lmmcodrive.render.animate import write_animation
from lmmcodrive.render.bev import BEVConfig
from lmmcodrive.viewer import write_viewer


def cmd_render(args: argparse.Namespace) -> int:
    run_dir = Path(args.run_dir)
    config = read_run_config(run_dir)
    out = Path(args.out) if args.out else None
    if out is not None and out.suffix.lower() != f".{args.format}":
        if out.suffix.lower() in (".gif", ".mp4") and not any(a.startswith("--format") for a in args.argv):
            args.format = out.suffix.lower()[1:]
        else:
            raise ConfigError(f"--out {out}: a .{args.format} file for --format {args.format}")
    recorded = sorted(p.parent.name for p in RunFiles(run_dir).episodes.glob("*/frames.npz"))
    if not recorded:
        raise ConfigError(f"{run_dir}: no recorded episodes (run with render.record: true)")
    name = args.episode or recorded[0]
    if name not in recorded:
        raise ConfigError(f"{run_dir}: no recorded episode {name!r}; recorded: {', '.join(recorded)}")
    network = load_map(config.map.name, step=config.map.step)
    frames = load_frames(RunFiles(run_dir).cell(name).frames, network)
    size = args.size or config.render.animation_size
    out = out or RunFiles(run_dir).cell(name).root / f"bev.{args.format}"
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


def cmd_map(args: argparse.Namespace) -> int:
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
    config = _config(args)
    result = check_endpoint(config.lmm)
    width = max(len(k) for k in result)
    for key, value in result.items():
        print(f"{key:<{width}}  {value}")
    return 0 if result["reachable"] and "error" not in result else 1  # 1: the question got no answer


def cmd_maps(args: argparse.Namespace) -> int:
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


def cmd_view(args: argparse.Namespace) -> int:
    page = write_viewer(args.run_dir, args.episode)
    print(f"wrote {page} (open it in a browser; #cell=NAME picks an episode)")
    return 0
