"""Dispatchers behind one protocol, chosen by name from an explicit registry."""

from __future__ import annotations

from collections.abc import Callable

from lmmcodrive.errors import ConfigError
from lmmcodrive.schedule.base import AssignmentError, Dispatcher, validate_assignment
from lmmcodrive.schedule.baselines import FCFS, DistanceFirst, Hungarian
from lmmcodrive.sim.snapshot import DispatchSnapshot

__all__ = [
    "DISPATCHERS",
    "FCFS",
    "AssignmentError",
    "DispatchSnapshot",
    "Dispatcher",
    "DistanceFirst",
    "Hungarian",
    "make_dispatcher",
    "validate_assignment",
]

#: name -> factory. An LMM dispatcher registers here under "lmm".
DISPATCHERS: dict[str, Callable[[], Dispatcher]] = {"fcfs": FCFS, "df": DistanceFirst, "hungarian": Hungarian}


def make_dispatcher(name: str) -> Dispatcher:
    """A dispatcher by registry name; ``ConfigError`` listing the known names otherwise."""
    try:
        return DISPATCHERS[name]()
    except KeyError:
        raise ConfigError(f"unknown dispatcher {name!r}; known: {', '.join(DISPATCHERS)}") from None
