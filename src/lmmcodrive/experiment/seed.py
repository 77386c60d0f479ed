"""``lmmcodrive memory seed``: fill a memory with baseline decisions, so that a first LMM run has few-shot examples.

Episodes (default 101-110, never the evaluation episodes 1-4, so no evaluated scene is in the memory) run with the
Hungarian dispatcher and the conditional Manhattan grouping. Every scheduling period with free vehicles and pending
requests becomes a ``schedule`` record (the LMM dispatcher's exact prompt and image, the Hungarian assignment as the
answer in the model's schema), and every ``every`` MPC rounds the grouping becomes a ``group`` record (the LMM
grouping's prompt, Manhattan's groups as the answer); both marked ``seeded`` (pinned per ``memory.pin_seeded``),
embedded by the configured embedder, with their outcomes filled at the end of each episode.
"""

from __future__ import annotations

import json
from collections.abc import Callable

from lmmcodrive.config import ExperimentConfig
from lmmcodrive.experiment.episode import run_episode
from lmmcodrive.experiment.setup import build_scenario
from lmmcodrive.lmm.experience import Experience
from lmmcodrive.lmm.integrator import group_prompt, schedule_prompt
from lmmcodrive.plan.grouping import ConditionalManhattan
from lmmcodrive.plan.planner import make_planner
from lmmcodrive.render.bev import BEVRenderer
from lmmcodrive.schedule import Hungarian


class _SeedingDispatcher:
    name = "hungarian"

    def __init__(self, experience: Experience, config: ExperimentConfig, label: str) -> None:
        self.inner, self.experience, self.config, self.label = Hungarian(), experience, config, label
        self.renderer = BEVRenderer()
        self.records = 0

    def assign(self, snapshot):
        out = self.inner.assign(snapshot)
        if out and snapshot.scene is not None:
            prompt = schedule_prompt(snapshot.scene(), self.config, self.renderer)
            answer = {
                "reasoning": "minimum total pick-up distance (Hungarian)",
                "assignments": [{"request": f"R{r}", "vehicle": f"V{v}"} for r, v in out.items()],
            }
            self._store(prompt, answer, {str(r): v for r, v in out.items()}, snapshot.time)
        return out

    def _store(self, prompt, answer, decision, time):
        self.experience.remember(
            prompt, json.dumps(answer), decision, time, self.label, "seeded", self.config.memory.pin_seeded
        )
        self.records += 1


class _SeedingGrouping(ConditionalManhattan):
    def __init__(self, experience: Experience, config: ExperimentConfig, label: str, every: int) -> None:
        p = config.planner
        super().__init__(config.vehicle.dt, p.horizon, p.grouping_margin)
        self.experience, self.config, self.label, self.every = experience, config, label, every
        self.records = 0
        self.renderer = BEVRenderer()
        self._round = 0

    def partition(self, snapshot):
        result = super().partition(snapshot)
        if self._round % self.every == 0 and snapshot.scene is not None:
            prompt = group_prompt(snapshot.scene(), self.config, self.renderer)
            lists = [[int(v) for v in g] for g in result.id_groups if len(g) > 1]
            answer = {"reasoning": "conditional Manhattan rule", "groups": [[f"V{v}" for v in g] for g in lists]}
            self.experience.remember(
                prompt, json.dumps(answer), lists, snapshot.time, self.label, "seeded", self.config.memory.pin_seeded
            )
            self.records += 1
        self._round += 1
        return result


def seed_memory(
    config: ExperimentConfig,
    experience: Experience,
    episodes: tuple[int, ...],
    every: int = 10,
    on_episode: Callable[[int, int], None] | None = None,
) -> int:
    """Run ``episodes`` and store their baseline decisions; the number of records written."""

    scenario = build_scenario(config)
    total = 0
    for ep in episodes:
        label = f"seed-ep{ep}"
        dispatcher = _SeedingDispatcher(experience, config, label)
        grouping = _SeedingGrouping(experience, config, label, every)
        planner = make_planner(config.planner, config.vehicle)
        try:
            run_episode(scenario, config, dispatcher, planner, ep, grouping=grouping, experience=experience)
        finally:
            planner.close()
        n = dispatcher.records + grouping.records
        total += n
        if on_episode is not None:
            on_episode(ep, n)
    return total
