"""Every grouping by name, filled here explicitly: graph evolution's rules (``plan.grouping``: conditional
Manhattan, all, none) and the groupings that ask the model (``lmm.grouping``: ``lmm``, ``lmm+manhattan``)."""

from __future__ import annotations

from lmmcodrive.config import PlannerConfig
from lmmcodrive.errors import ConfigError, unknown
from lmmcodrive.lmm import grouping as model_groupings
from lmmcodrive.plan import grouping as rules
from lmmcodrive.plan.grouping import Grouping

#: name -> factory; those of ``MODEL_GROUPINGS`` also take ``session`` and ``config``.
GROUPINGS = {**rules.GROUPINGS, **model_groupings.GROUPINGS}
#: The groupings that need an LMM session.
MODEL_GROUPINGS = frozenset(model_groupings.GROUPINGS)


def make_grouping(
    name: str, dt: float, horizon: int, margin: float = PlannerConfig().grouping_margin, **context
) -> Grouping:
    """A grouping by name; the groupings that ask a model get ``context`` (``session``, ``config``)."""
    try:
        factory = GROUPINGS[name]
    except KeyError:
        raise unknown("planner.grouping", "grouping", name, GROUPINGS) from None
    if name in MODEL_GROUPINGS:
        if context.get("session") is None:
            raise ConfigError(f"planner.grouping: {name!r} asks a model, and no LMM session was given")
        return factory(dt, horizon, margin, **context)
    return factory(dt, horizon, margin)
