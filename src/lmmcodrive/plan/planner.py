"""The planners by name: the independent baseline (batched iLQR, here), the cooperative ADMM and the centralised
IPOPT reference (``plan.cooperative``); ``make_planner`` builds the one a config names. Their shared types (the
problem, the result, the protocol) are in ``plan.problem``.
"""

from __future__ import annotations

import time

from lmmcodrive.config import PlannerConfig, VehicleConfig
from lmmcodrive.errors import unknown
from lmmcodrive.plan import ilqr
from lmmcodrive.plan.cooperative import ADMMPlanner, CentralizedPlanner
from lmmcodrive.plan.problem import Planner, PlanningProblem, PlanResult, vehicle_params


class IndependentPlanner:
    """Each vehicle plans alone (batched iLQR): the no-cooperation baseline and ablation."""

    name = "independent"

    def __init__(self, planner: PlannerConfig, vehicle: VehicleConfig) -> None:
        self.params = vehicle_params(vehicle)
        self.weights = ilqr.TrackingWeights(tuple(planner.q), tuple(planner.r))
        self.settings = ilqr.ILQRSettings(max_iter=planner.max_iter, tol=planner.tol)

    def plan(self, problem: PlanningProblem) -> PlanResult:
        t = time.perf_counter()
        res = ilqr.solve(problem.x0, problem.U0, problem.ref, self.params, self.weights, self.settings)
        return PlanResult(
            res.X, res.U, res.iterations, time.perf_counter() - t, (1,) * len(problem.x0), {"cost": res.cost}
        )

    def close(self) -> None:
        """Nothing to release."""


#: name -> factory(planner config, vehicle config).
PLANNERS = {"independent": IndependentPlanner, "admm": ADMMPlanner, "centralized": CentralizedPlanner}


def make_planner(planner: PlannerConfig, vehicle: VehicleConfig) -> Planner:
    try:
        factory = PLANNERS[planner.name]
    except KeyError:
        raise unknown("planner.name", "planner", planner.name, PLANNERS) from None
    return factory(planner, vehicle)
