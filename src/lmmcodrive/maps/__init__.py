"""Road networks: OpenDRIVE loading (through carla), the built-in town, and map lookup by name or path.

``load_map("gridtown")`` is the built-in town; ``load_map("path/to/Town.xodr")`` loads a file; ``load_map("Town10HD")``
looks for ``Town10HD.xodr`` in the directory named by the ``LMMCODRIVE_MAPS`` environment variable.
"""

from __future__ import annotations

import os
from pathlib import Path

from lmmcodrive.errors import MapError
from lmmcodrive.maps.network import LaneId, LanePoint, LaneSegment, Marking, RoadNetwork, sample_lane_points
from lmmcodrive.maps.opendrive import network_from_xodr, read_xodr
from lmmcodrive.maps.town import BUILTIN_TOWN, TownSpec, town_text

__all__ = [
    "BUILTIN_TOWN",
    "MAPS_ENV",
    "LaneId",
    "LanePoint",
    "LaneSegment",
    "Marking",
    "RoadNetwork",
    "TownSpec",
    "available_maps",
    "load_map",
    "resolve_map",
    "sample_lane_points",
]

#: Environment variable naming a directory of ``.xodr`` files, so that ``--map NAME`` finds ``NAME.xodr``.
MAPS_ENV = "LMMCODRIVE_MAPS"


def _maps_dir() -> Path | None:
    value = os.environ.get(MAPS_ENV)
    return Path(value) if value else None


def available_maps() -> dict[str, str]:
    """Map names usable with ``--map``: the built-in town and every ``.xodr`` in ``$LMMCODRIVE_MAPS``."""
    found = {BUILTIN_TOWN: "built-in (generated)"}
    directory = _maps_dir()
    if directory is not None and directory.is_dir():
        found.update({p.stem: str(p) for p in sorted(directory.glob("*.xodr"))})
    return found


def resolve_map(spec: str | os.PathLike | None) -> Path | str:
    """Turn a ``--map`` value into a file path, or ``BUILTIN_TOWN`` for the built-in town."""
    if spec is None or str(spec) == BUILTIN_TOWN:
        return BUILTIN_TOWN
    text = str(spec)
    if not text.strip():
        raise MapError("--map: empty; name a map file, a map in $LMMCODRIVE_MAPS, or the built-in 'gridtown'")
    path = Path(text)
    if path.suffix.lower() == ".xodr" or os.sep in text or path.is_file():
        return path
    directory = _maps_dir()
    named = (
        directory is not None
        and directory.is_dir()
        and any(c.stem.lower() == text.lower() for c in directory.glob("*.xodr"))
    )
    if path.is_dir() and not named:
        return path  # read_xodr says it is a directory
    if directory is not None and not directory.is_dir():
        raise MapError(f"{text}: not a map file, and {MAPS_ENV}={directory} is no such directory")
    if directory is None:
        raise MapError(
            f"{text}: not a map file and not the built-in '{BUILTIN_TOWN}'; "
            f"pass a path to an .xodr file or set {MAPS_ENV} to a directory of maps"
        )
    for candidate in sorted(directory.glob("*.xodr")):
        if candidate.stem.lower() == text.lower():
            return candidate
    names = ", ".join(n for n in available_maps() if n != BUILTIN_TOWN) or "none"
    raise MapError(f"{text}: no {text}.xodr in {MAPS_ENV}={directory} (maps there: {names})")


_LOADED: dict[tuple, RoadNetwork] = {}  # the last few networks this process loaded, by file and version
_KEEP = 4


def load_map(spec: str | os.PathLike | None = None, *, step: float = 1.0) -> RoadNetwork:
    """Load a road network by name or path (``None``: the built-in town). Raises ``MapError``.

    A process loads a map once: a network is never changed after loading, so a second call for the same file
    (same path, size and modification time) and ``step`` returns the same network (the run's preflight, Fig. 4,
    the report and the viewer each ask for it)."""
    target = resolve_map(spec)
    if target == BUILTIN_TOWN:
        key: tuple = (BUILTIN_TOWN, step)
    else:
        try:
            st = os.stat(target)
        except OSError:
            st = None  # read_xodr words the error
        key = (str(target), step, st.st_size, st.st_mtime_ns) if st is not None else ()
    if key and key in _LOADED:
        return _LOADED[key]
    if target == BUILTIN_TOWN:
        network = network_from_xodr(town_text(TownSpec()), BUILTIN_TOWN, f"builtin:{BUILTIN_TOWN}", step=step)
    else:
        network = network_from_xodr(read_xodr(target), Path(target).stem, str(target), step=step)
    if key:
        if len(_LOADED) >= _KEEP:
            _LOADED.pop(next(iter(_LOADED)))
        _LOADED[key] = network
    return network
