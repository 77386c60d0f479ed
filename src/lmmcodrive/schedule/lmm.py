"""The LMM dispatcher (DESIGN §5, the paper's "LMM-Based Scheduling"): registry name ``lmm``.

Every scheduling period with free vehicles and pending requests, the model gets the system message, the scheduling
BEV framed on the vehicles and requests (``lmm.images``), and the per-decision text (``render.text``: every vehicle,
every request, the route-distance table from free vehicles to requests; for a fleet whose full text would exceed
``lmm.prompt_budget``, a line per vehicle and the distances from each request's nearest free vehicles) with the
task; it answers
``{"reasoning", "assignments": [{"request", "vehicle"}]}``. The answer is validated like any dispatcher's
(``validate_assignment``) and also refuses a request twice; a partial answer is fine, an empty one while vehicles
and requests both wait is a fallback of its own (``empty``). An unusable answer gets one repair turn, then DF
decides that period, and the reason is counted (``lmm.session``).

Time while the model thinks (``lmm.latency``): ``wait`` (the paper's setting) applies the answer at once;
``simulated`` lets the fleet drive on and applies it once its latency (measured, or recorded when replayed) has
passed in simulated time, checked every MPC round. One call is in flight at a time: a period whose call has not
returned skips its own call (counted ``lmm_skipped_busy``). When the answer applies, the parts that no longer fit
(the vehicle is no longer free, the request no longer pending) are dropped and counted (``lmm_dropped``).
"""

from __future__ import annotations

import re

from lmmcodrive.config import ExperimentConfig
from lmmcodrive.lmm.decision import decide
from lmmcodrive.lmm.integrator import schedule_prompt
from lmmcodrive.lmm.parse import AnswerError, extract_json, parse_id
from lmmcodrive.lmm.session import LMMSession, Prompt
from lmmcodrive.render.bev import BEVRenderer
from lmmcodrive.schedule.base import AssignmentError, validate_assignment
from lmmcodrive.schedule.baselines import DistanceFirst
from lmmcodrive.snapshot import DispatchSnapshot


def decode_assignment(text: str | None, snapshot: DispatchSnapshot) -> dict[int, int]:
    """``{request: vehicle}`` from an answer, checked against ``snapshot``; ``AnswerError`` otherwise."""
    data = extract_json(text)
    items = data.get("assignments")
    if isinstance(items, dict):  # {"R1": "V2"}, a form models sometimes choose
        items = [{"request": r, "vehicle": v} for r, v in items.items()]
    if not isinstance(items, list):
        raise AnswerError("invalid", 'the answer has no "assignments" list')
    out: dict[int, int] = {}
    for item in items:
        if not isinstance(item, dict) or "request" not in item or "vehicle" not in item:
            raise AnswerError("invalid", f'each assignment needs "request" and "vehicle", got {item!r}'[:200])
        r, v = parse_id(item["request"], "R"), parse_id(item["vehicle"], "V")
        if r in out:
            raise AnswerError("invalid", f"request R{r} is assigned twice")
        out[r] = v
    try:
        clean = validate_assignment(snapshot, out)
    except AssignmentError as exc:  # say it with the ids as the image shows them
        raise AnswerError("invalid", _with_labels(str(exc))) from None
    if not clean and len(snapshot.vehicle_ids) and len(snapshot.request_ids):
        raise AnswerError("empty", "nothing was assigned although free vehicles and pending requests wait")
    return clean


def _with_labels(message: str) -> str:
    return re.sub(r"\b(request|vehicle) (\d+)", lambda m: f"{m[1]} {'R' if m[1] == 'request' else 'V'}{m[2]}", message)


class LMMDispatcher:
    """Assignments by the model, DF where it cannot decide (see the module docstring)."""

    name = "lmm"

    def __init__(self, session: LMMSession, config: ExperimentConfig, renderer: BEVRenderer | None = None) -> None:
        self.session, self.config = session, config
        self.renderer = renderer or BEVRenderer()
        self.fallback = DistanceFirst()
        self.simulated = config.lmm.latency == "simulated"
        self._in_flight: tuple[float, dict[int, int]] | None = None  # (apply at, decision)
        self.last_prompt: Prompt | None = None

    def assign(self, snapshot: DispatchSnapshot) -> dict[int, int]:
        if len(snapshot.vehicle_ids) == 0 or len(snapshot.request_ids) == 0:
            return {}
        if self._in_flight is not None:
            self.session.count("skipped_busy")
            return {}
        if snapshot.scene is None:
            raise ValueError("the lmm dispatcher needs the scene (DispatchSnapshot.scene)")
        prompt = schedule_prompt(snapshot.scene(), self.config, self.renderer)
        self.last_prompt = prompt
        outcome = decide(
            self.session,
            prompt,
            snapshot.time,
            lambda text: decode_assignment(text, snapshot),
            lambda d: [{"request": f"R{r}", "vehicle": f"V{v}"} for r, v in d.items()],
        )
        if outcome.decision is None:
            return self.fallback.assign(snapshot)
        if self.simulated:
            self._in_flight = (snapshot.time + outcome.latency, outcome.decision)
            return {}
        return outcome.decision

    def due(self, time: float) -> bool:
        """Whether an answer in flight is ready to apply at ``time`` (``latency: simulated``)."""
        return self._in_flight is not None and time >= self._in_flight[0] - 1e-9

    def collect(self, snapshot: DispatchSnapshot) -> dict[int, int]:
        """The answer in flight, without the parts that no longer fit ``snapshot`` (counted as dropped)."""
        assert self._in_flight is not None
        _, decision = self._in_flight
        self._in_flight = None
        free = {int(v) for v in snapshot.vehicle_ids}
        pending = {int(r) for r in snapshot.request_ids}
        keep = {r: v for r, v in decision.items() if r in pending and v in free}
        self.session.count("dropped", len(decision) - len(keep))
        return keep
