"""Dispatchers behind one protocol, chosen by name from an explicit registry."""

from __future__ import annotations

from collections.abc import Callable

from lmmcodrive.errors import ConfigError, unknown
from lmmcodrive.schedule.base import AssignmentError, Dispatcher, validate_assignment
from lmmcodrive.schedule.baselines import FCFS, DistanceFirst, Hungarian
from lmmcodrive.schedule.lmm import LMMDispatcher
from lmmcodrive.snapshot import DispatchSnapshot

__all__ = [
    "DISPATCHERS",
    "FCFS",
    "MODEL_METHODS",
    "AssignmentError",
    "DispatchSnapshot",
    "Dispatcher",
    "DistanceFirst",
    "Hungarian",
    "LMMDispatcher",
    "make_dispatcher",
    "validate_assignment",
]

#: name -> factory. Dispatchers that ask a model (``MODEL_METHODS``) take the keyword context of
#: ``make_dispatcher`` (``session``, ``config``).
DISPATCHERS: dict[str, Callable[..., Dispatcher]] = {
    "fcfs": FCFS,
    "df": DistanceFirst,
    "hungarian": Hungarian,
    "lmm": LMMDispatcher,
}
MODEL_METHODS = {"lmm"}


def make_dispatcher(name: str, **context) -> Dispatcher:
    """A dispatcher by registry name; ``ConfigError`` listing the known names otherwise. Model dispatchers get
    ``context`` (``session``, ``config``)."""
    try:
        factory = DISPATCHERS[name]
    except KeyError:
        raise unknown("schedule.methods", "method", name, DISPATCHERS) from None
    if name in MODEL_METHODS:
        if context.get("session") is None:
            raise ConfigError(f"method {name!r} asks a model, and no LMM session was given")
        return factory(**context)
    return factory()
