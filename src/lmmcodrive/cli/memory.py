"""``memory``: list, show, export, import, clear, stats and seed the LMM's memory of past decisions."""

from __future__ import annotations

import argparse
import dataclasses
import json
import shutil
from pathlib import Path

from rich.console import Console
from rich.progress import Progress

from lmmcodrive.cli.common import _config
from lmmcodrive.config import apply_overrides
from lmmcodrive.errors import ConfigError
from lmmcodrive.experiment.seed import seed_memory
from lmmcodrive.experiment.setup import build_scenario
from lmmcodrive.files import atomic_path
from lmmcodrive.lmm.embed import make_embedder
from lmmcodrive.lmm.experience import Experience
from lmmcodrive.lmm.memory import MemoryStore, default_memory_path, export_kind, read_export


def cmd_memory(args: argparse.Namespace) -> int:
    config = _config(args)
    path = Path(config.memory.path) if config.memory.path else default_memory_path()
    action = args.memory_command
    if action in ("list", "show", "export", "stats") and not path.is_file():
        raise ConfigError(f"--memory {path}: no memory there (lmmcodrive memory seed makes one)")
    if action == "seed":  # the map and its request points first: a bad one must not leave a new memory behind
        if args.map:
            config = apply_overrides(config, {"map": {"name": args.map}})
            args.map = None
        build_scenario(config)
    if action == "import":
        incoming = read_export(args.file)  # a bad file stops here, before the memory is created
    if action == "export":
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
    if args.map:
        config = apply_overrides(config, {"map": {"name": args.map}})
    config = dataclasses.replace(config, render=dataclasses.replace(config.render, record=False))
    embedder = make_embedder(config.memory.retrieval if config.memory.retrieval != "off" else "layout",
                             config.memory.swin_model)  # fmt: skip
    episodes = args.episodes or tuple(range(101, 111))
    experience = Experience(config.memory, store, embedder, None, False, run="seed")

    with Progress(transient=True) as progress:
        task = progress.add_task("seeding episodes", total=len(episodes))
        total = seed_memory(config, experience, episodes, max(1, args.every), lambda ep, n: progress.advance(task))
    print(f"seeded {total} records from episodes {episodes[0]}-{episodes[-1]} into {store.path} (now {len(store)})")
    return 0
