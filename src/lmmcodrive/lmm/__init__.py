"""The large multimodal model in the loop (DESIGN §7): client, prompts, the multimodal integrator, record/replay
cache, sessions, memory, reflection and the LMM graph evolution (``lmm.grouping``; ``experiment.groupings`` puts it
in the registry beside graph evolution's rules). The LMM dispatcher lives in ``schedule.lmm``."""

from __future__ import annotations

from lmmcodrive.lmm.grouping import LMMGrouping

__all__ = ["LMMGrouping"]
