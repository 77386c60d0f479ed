"""Reflection on collisions (DESIGN §8, the paper's memory and reflection module).

While an episode with the model runs, ``Reflector.on_round`` keeps the graph-evolution scenes of the last
``memory.reflect_window`` seconds. When the world records a new collision, the LMM decisions in force in that window
are gathered: the grouping decisions made in the window (and the one in force at its start), and the latest
schedule decision that assigned either vehicle. With none there is nothing to reflect on. Otherwise up to
``reflect_frames`` BEVs of the window (framed on the pair) and those decisions go to the model with the reflection
template (kind ``reflect``: the same client, log, cache and fallback counters as decisions); the answer
``{"lesson"}`` is stored as a lesson record linked to the decisions' memory records, whose later few-shot turns
show it. A failed reflection is logged and counted and never stops the run.
"""

from __future__ import annotations

import logging
from collections import deque
from collections.abc import Sequence

import numpy as np

from lmmcodrive.config import ExperimentConfig
from lmmcodrive.lmm.integrator import reflect_prompt
from lmmcodrive.lmm.memory import MemoryRecord
from lmmcodrive.lmm.parse import AnswerError, extract_json
from lmmcodrive.lmm.session import LMMSession
from lmmcodrive.render.bev import BEVRenderer
from lmmcodrive.snapshot import WorldSnapshot

log = logging.getLogger(__name__)


def decode_lesson(text: str | None) -> str:
    lesson = extract_json(text).get("lesson")
    if not isinstance(lesson, str) or not lesson.strip():
        raise AnswerError("invalid", 'the answer needs "lesson": a non-empty string')
    return lesson.strip()[:2000]


class Reflector:
    """Watches an episode for collisions and asks the model to reflect on the decisions behind them."""

    def __init__(self, session: LMMSession, config: ExperimentConfig) -> None:
        self.session, self.config = session, config
        self.window = config.memory.reflect_window
        self.frames: deque = deque()
        self.seen = 0
        self.renderer = BEVRenderer()
        self.lessons: list[int] = []

    def on_round(self, t: float, scene: WorldSnapshot, collisions: Sequence[tuple[float, int, int]]) -> None:
        """After the round that ended at ``t`` [s] with ``scene``: keep the scene, and reflect on each collision of
        ``collisions`` (every ``(time, a, b)`` of the episode so far, oldest first) not seen before."""
        self.frames.append((t, scene))
        while self.frames and self.frames[0][0] < t - self.window - 1e-9:
            self.frames.popleft()
        events = collisions
        for when, a, b in events[self.seen :]:
            self._reflect(float(when), int(a), int(b))
        self.seen = len(events)

    def _decisions(self, when: float, a: int, b: int) -> list:
        decisions = self.session.decisions
        groups = [d for d in decisions if d["kind"] == "group" and when - self.window <= d["time"] <= when]
        before = [d for d in decisions if d["kind"] == "group" and d["time"] < when - self.window]
        if before:
            groups.insert(0, before[-1])
        sends = [
            d
            for d in decisions
            if d["kind"] == "schedule" and d["time"] <= when and any(int(v) in (a, b) for v in d["decision"].values())
        ]
        return groups + sends[-1:]

    def _reflect(self, when: float, a: int, b: int) -> None:
        decisions = self._decisions(when, a, b)
        if not decisions or not self.frames:
            return
        k = max(1, self.config.memory.reflect_frames)
        picks = [self.frames[int(j)] for j in np.unique(np.linspace(0, len(self.frames) - 1, k).round().astype(int))]
        prompt = reflect_prompt(picks, (a, b), decisions, when, self.config, self.renderer)
        images, user = prompt.images, prompt.user
        outcome = self.session.ask(prompt, when, decode_lesson)
        if outcome.decision is None:
            log.info("reflection on the collision at t = %.1f s: no lesson (%s)", when, outcome.fallback)
            return
        experience = self.session.experience
        links = [d["memory_id"] for d in decisions if d.get("memory_id") is not None]
        if experience is None or experience.store is None or not links:
            return
        lesson = MemoryRecord(
            kind="group" if any(d["kind"] == "group" for d in decisions) else "schedule",
            origin="lesson",
            prompt=user,
            response=outcome.decision,
            image=images[-1][0],
            run=experience.run,
            episode=self.session.episode,
            time=when,
            links=links,
        )
        self.lessons.append(experience.store.add_lesson(lesson, pin=self.config.memory.pin_lessons))
