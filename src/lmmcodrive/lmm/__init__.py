"""The large multimodal model in the loop (DESIGN §7): client, prompts, record/replay cache, sessions, and the
LMM graph evolution, registered here into ``plan.grouping`` (the registry is filled from above; plan/ and sim/ never
import this package). The LMM dispatcher lives in ``schedule.lmm``."""

from __future__ import annotations

from lmmcodrive.lmm.grouping import LMMGrouping
from lmmcodrive.plan.grouping import register_grouping

register_grouping("lmm", lambda dt, horizon, margin, session, config: LMMGrouping(session, config), model=True)
register_grouping(
    "lmm+manhattan",
    lambda dt, horizon, margin, session, config: LMMGrouping(session, config, hybrid=True),
    model=True,
)

__all__ = ["LMMGrouping"]
