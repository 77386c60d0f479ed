"""Compiled inner loops (numba), one module per concept: ``lqr`` (the LQR matrix and vector recursions, the forward
pass, iLQR's backward pass), ``model`` (the bicycle model's step, Jacobians and clipped closed-loop rollouts),
``windows`` (nearest points on reference windows, positions along a route, braking tails), ``paths`` (where the
cars' path pieces meet: the coupling's neighbour search), ``ellipse`` (the
collision rows and their penalty) and ``admm`` (the ADMM outer iteration: linearisation, dual iterations, scoring).

These are the per-step loops of the iLQR and ADMM solvers. Written with numpy, each step of each loop is a handful
of calls on arrays of 4 x 4 matrices, and Python's call overhead, not arithmetic, set the solvers' speed. The
functions here take the same stacked arrays (vehicles first, then time) and return the same results as the numpy
versions kept in ``tests/plan/test_kernels.py`` (and, for the dual iterations, ``plan.admm_agents``). Compiled on
first use and cached on disk (``JIT``).
"""

from lmmcodrive.plan.kernels.admm import (
    NR,
    admm_inner,
    linearize,
    outer_iteration,
    outer_loop,
    score_candidates,
    solve_groups,
)
from lmmcodrive.plan.kernels.ellipse import (
    close_at_a_step,
    closest_approach,
    ellipse_rows,
    near_at_steps,
    nearest_at_a_step,
    pair_penalty,
)
from lmmcodrive.plan.kernels.lqr import backward_pass, lqr_forward, riccati_factor, riccati_solve
from lmmcodrive.plan.kernels.model import feedback_rollout
from lmmcodrive.plan.kernels.paths import path_contacts, path_pieces
from lmmcodrive.plan.kernels.windows import (
    brake_back,
    nearest_on_polylines,
    nearest_vertex,
    steer_into,
    steer_positions,
    tail_states,
    window_into,
)

__all__ = [
    "NR",
    "admm_inner",
    "backward_pass",
    "brake_back",
    "close_at_a_step",
    "closest_approach",
    "ellipse_rows",
    "feedback_rollout",
    "linearize",
    "lqr_forward",
    "near_at_steps",
    "nearest_at_a_step",
    "nearest_on_polylines",
    "nearest_vertex",
    "outer_iteration",
    "outer_loop",
    "pair_penalty",
    "path_contacts",
    "path_pieces",
    "riccati_factor",
    "riccati_solve",
    "score_candidates",
    "solve_groups",
    "steer_into",
    "steer_positions",
    "tail_states",
    "window_into",
]
