"""The paper's multimodal integrator: what a decision puts in front of the model, for every kind of decision.

A prompt is the system message (``render.text.system_message``), the BEV image(s) framed on the decision's subjects
(``lmm.images``), and the user message: the decision's template (``lmm.prompts``) filled with the frames' text and
the per-decision text (``render.text``), with the answer's schema. ``schedule_prompt`` (the LMM dispatcher,
``schedule.lmm``), ``group_prompt`` (LMM graph evolution, ``lmm.grouping``) and ``reflect_prompt`` (reflection on a
collision, ``lmm.reflection``) build theirs here; retrieval adds few-shot turns and the session sends it
(``lmm.experience``, ``lmm.session``).

Where a fleet's full text would exceed ``lmm.prompt_budget`` (estimated tokens, images included), the decision text
takes its next, shorter form: for scheduling the driving distances from the 3 nearest free vehicles per request,
then from the nearest only (``NEAREST``); for graph evolution the compact vehicle list.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence

import numpy as np

from lmmcodrive.config import ExperimentConfig
from lmmcodrive.lmm.images import choose_frames, frame_text, framed_images, image_key, png_bytes, render_frame
from lmmcodrive.lmm.prompts import GROUP_SCHEMA, SCHEDULE_SCHEMA, load_template
from lmmcodrive.lmm.session import Prompt
from lmmcodrive.render.bev import BEVRenderer
from lmmcodrive.render.text import decision_message, grouping_message, system_message
from lmmcodrive.snapshot import WorldSnapshot

#: The large-fleet forms of the scheduling text tried in turn when the full one exceeds ``lmm.prompt_budget``: the
#: driving distances from the 3 nearest free vehicles per request, then from the nearest only.
NEAREST = (3, 1)

#: The answer of a reflection: one lesson.
LESSON_SCHEMA = {
    "type": "object",
    "properties": {"lesson": {"type": "string"}},
    "required": ["lesson"],
    "additionalProperties": False,
}


@dataclasses.dataclass(frozen=True)
class DecisionKind:
    """A kind of decision: its name in logs and memory, the BEV variant it shows, its template and answer schema."""

    kind: str
    variant: str
    template: str
    schema: dict


SCHEDULE = DecisionKind("schedule", "schedule", "schedule", SCHEDULE_SCHEMA)
GROUP = DecisionKind("group", "graph", "group", GROUP_SCHEMA)
REFLECT = DecisionKind("reflect", "graph", "reflect", LESSON_SCHEMA)


def integrate(
    kind: DecisionKind,
    scene: WorldSnapshot,
    config: ExperimentConfig,
    renderer: BEVRenderer,
    decisions: Sequence[Callable[[], str]],
    **values: str,
) -> Prompt:
    """The prompt of one decision on ``scene``: the framed BEV(s), the frames' text, and the first of the decision
    texts ``decisions`` (full form first, each built only when the one before is over ``lmm.prompt_budget``; the
    last is taken whatever its size) filled into the kind's template with ``values``."""
    c = config.lmm
    frames, images = framed_images(scene, c, renderer, kind.variant)
    template = load_template(kind.template)
    frame = frame_text(frames, scene, kind.variant)
    prompt = None
    for decision in decisions:
        prompt = Prompt(
            kind=kind.kind,
            template=template,
            system=system_message(scene.network, kind.variant),
            user=template.render(frame=frame, decision=decision(), **values),
            schema=kind.schema,
            images=images,
            detail=c.detail,
            scene=scene,
            frames=frames,
        )
        if prompt.estimated_tokens() <= c.prompt_budget:
            break
    return prompt


def schedule_prompt(scene: WorldSnapshot, config: ExperimentConfig, renderer: BEVRenderer) -> Prompt:
    """The question of one scheduling decision (``scene`` with its free-vehicle distances): the full text
    (``render.text.decision_message``) when the prompt fits ``lmm.prompt_budget``, else the first large-fleet form
    that does (or the last, ``NEAREST``)."""
    forms = [lambda n=n: decision_message(scene, n) for n in (None, *NEAREST)]
    return integrate(SCHEDULE, scene, config, renderer, forms, period=f"{config.schedule.period:g}")


def group_prompt(scene: WorldSnapshot, config: ExperimentConfig, renderer: BEVRenderer) -> Prompt:
    """The question of one graph-evolution decision: the full text when it fits ``lmm.prompt_budget``, else the
    large-fleet form (``render.text.grouping_message(compact=True)``)."""
    horizon = config.planner.horizon * config.vehicle.dt
    forms = [lambda compact=compact: grouping_message(scene, horizon, compact) for compact in (False, True)]
    return integrate(GROUP, scene, config, renderer, forms, horizon=f"{horizon:g}")


def reflect_prompt(
    picks: Sequence[tuple[float, WorldSnapshot]],
    pair: tuple[int, int],
    decisions: Sequence[dict],
    when: float,
    config: ExperimentConfig,
    renderer: BEVRenderer,
) -> Prompt:
    """The question of a reflection on the collision of ``pair`` at ``when`` [s]: one graph-evolution BEV per
    picked scene ``(time, scene)``, each framed on the pair, and the decisions in force (``time``, ``kind`` and
    ``shown`` of each) in the reflection template."""
    c = config.lmm
    a, b = pair
    images, frames = [], []
    for _, scene in picks:
        both = np.isin(scene.vehicle_ids, [a, b])
        focus = scene
        if both.sum() == 2:  # frame the pair
            fields = {"x": scene.x[both], "vehicle_ids": scene.vehicle_ids[both], "status": scene.status[both]}
            focus = dataclasses.replace(scene, **fields)
        frame = choose_frames(focus, c.frame_margin, c.frame_min, REFLECT.variant)[0]
        images.append(
            (
                png_bytes(render_frame(renderer, scene, frame, c.image_size, REFLECT.variant)),
                image_key(scene, frame, c.image_size, REFLECT.variant),
            )
        )
        frames.append(frame)
    template = load_template(REFLECT.template)
    lines = [f"- t = {d['time']:.1f} s, {d['kind']}: {d['shown']}" for d in decisions]
    user = template.render(
        time=f"{when:.1f}",
        pair=f"V{a} and V{b}",
        times=", ".join(f"{t:.1f}" for t, _ in picks),
        decisions="\n".join(lines),
    )
    return Prompt(
        kind=REFLECT.kind,
        template=template,
        system=system_message(picks[-1][1].network, REFLECT.variant),
        user=user,
        schema=REFLECT.schema,
        images=images,
        detail=c.detail,
        frames=frames,
    )
