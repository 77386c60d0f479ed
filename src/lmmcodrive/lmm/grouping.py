"""LMM graph evolution (DESIGN §9, the paper's "LMM-Guided Graph Evolution"): ``lmm`` and ``lmm+manhattan``.

The model gets the graph-evolution BEV (no requests; each vehicle's heading and its path ahead over the horizon),
framed on the vehicles, the vehicles' states, the horizon ``T_p dt``, and answers ``{"reasoning", "groups":
[["V1", "V4"], ...]}``: lists of vehicles at collision risk. Ids that are not among the planning vehicles are
dropped and counted (``lmm_unknown_ids``) before ``partition_from_lists`` merges the lists (union-find); vehicles in
no list plan alone. When the model cannot decide (after one repair turn, or with the breaker open), the conditional
Manhattan rule decides that round.

Beyond the paper, which calls the model every MPC round (600 calls per episode):
- ``lmm.group_every = k``: a call every k rounds; in between, the last answer's lists are reused for the vehicles
  still planning.
- ``lmm+manhattan``: the union of the model's links and Manhattan's, so the model can add coupling but never remove
  the safety baseline.
- ``lmm.latency: simulated``: the answer applies after its latency in simulated time (checked every round); until
  then the previous lists stay in force. One call is in flight at a time.
"""

from __future__ import annotations

import numpy as np

from lmmcodrive.config import ExperimentConfig
from lmmcodrive.lmm.decision import decide
from lmmcodrive.lmm.integrator import group_prompt
from lmmcodrive.lmm.parse import AnswerError, extract_json, parse_id
from lmmcodrive.lmm.session import LMMSession
from lmmcodrive.plan.grouping import ConditionalManhattan, GroupingResult, from_adjacency, partition_from_lists
from lmmcodrive.render.bev import BEVRenderer
from lmmcodrive.snapshot import GroupingSnapshot


def decode_groups(text: str | None, vehicle_ids) -> tuple[list[list[int]], int]:
    """Lists of known vehicle ids from an answer, and how many unknown ids were dropped."""
    data = extract_json(text)
    groups = data.get("groups")
    if not isinstance(groups, list) or not all(isinstance(g, list) for g in groups):
        raise AnswerError("invalid", 'the answer needs "groups": a list of lists of vehicle ids')
    known = {int(v) for v in vehicle_ids}
    lists, unknown = [], 0
    for g in groups:
        members = []
        for v in g:
            vid = parse_id(v, "V")
            if vid in known:
                members.append(vid)
            else:
                unknown += 1
        if members:
            lists.append(members)
    return lists, unknown


class LMMGrouping:
    """Groups from the model (``hybrid``: united with conditional Manhattan's links)."""

    def __init__(self, session: LMMSession, config: ExperimentConfig, hybrid: bool = False) -> None:
        self.session, self.config, self.hybrid = session, config, hybrid
        self.name = "lmm+manhattan" if hybrid else "lmm"
        p = config.planner
        self.manhattan = ConditionalManhattan(config.vehicle.dt, p.horizon, p.grouping_margin)
        self.every = max(1, config.lmm.group_every)
        self.simulated = config.lmm.latency == "simulated"
        self.renderer = BEVRenderer()
        self._round = 0
        self._lists: list[list[int]] | None = None  # the partition in force (None: Manhattan decides)
        self._in_flight: tuple[float, list[list[int]]] | None = None

    def partition(self, snapshot: GroupingSnapshot) -> GroupingResult:
        t = snapshot.time
        if self._in_flight is not None and t >= self._in_flight[0] - 1e-9:
            self._lists = self._in_flight[1]
            self._in_flight = None
        if self._round % self.every == 0:
            if self._in_flight is not None:
                self.session.count("skipped_busy")
            else:
                self._ask(snapshot)
        self._round += 1
        base = self.manhattan.partition(snapshot)
        if self._lists is None:
            return base
        ids = np.asarray(snapshot.vehicle_ids, dtype=int)
        known = {int(v) for v in ids}
        lists = [[v for v in g if v in known] for g in self._lists]
        result = partition_from_lists(len(ids), [g for g in lists if g], ids)
        if not self.hybrid:
            return result
        return from_adjacency(result.adjacency | base.adjacency, ids)

    def _ask(self, snapshot: GroupingSnapshot) -> None:
        if snapshot.scene is None:
            raise ValueError("LMM grouping needs the scene (GroupingSnapshot.scene)")
        scene = snapshot.scene()
        prompt = group_prompt(scene, self.config, self.renderer)
        unknown = [0]

        def decode(text):
            lists, unknown[0] = decode_groups(text, snapshot.vehicle_ids)
            return lists

        outcome = decide(self.session, prompt, snapshot.time, decode, lambda d: [[f"V{v}" for v in g] for g in d])
        if outcome.decision is None:
            self._lists = None  # Manhattan decides until the model answers again
            return
        self.session.count("unknown_ids", unknown[0])
        if self.simulated:
            self._in_flight = (snapshot.time + outcome.latency, outcome.decision)
        else:
            self._lists = outcome.decision


#: name -> factory(dt, horizon, margin, session, config): the groupings that ask the model (``experiment.groupings``
#: puts them beside graph evolution's rules).
GROUPINGS = {
    "lmm": lambda dt, horizon, margin, session, config: LMMGrouping(session, config),
    "lmm+manhattan": lambda dt, horizon, margin, session, config: LMMGrouping(session, config, hybrid=True),
}
