"""Cooperative planning: uncoordinated plans collide, ADMM plans keep the constraints and bounds; the inner ADMM
solves the linearised QP exactly; the decentralized agents equal the batched form; IPOPT as the yardstick."""

from __future__ import annotations

import numpy as np
import pytest

from lmmcodrive.plan import admm, centralized, ilqr
from lmmcodrive.plan.admm_agents import make_agents, run_agents
from lmmcodrive.plan.collision import EllipseModel, pair_values
from lmmcodrive.plan.dynamics import VehicleParams, rollout
from lmmcodrive.plan.reference import nearest_on_window
from tests.plan.scenarios import SCENARIOS, boxes_touch

P = VehicleParams()
EPS = EllipseModel().eps
#: ADMM plans may end this far inside the margin eps: l >= eps - 0.1, the circles never enter the ellipse.
CONSTRAINT_TOLERANCE = 0.1
#: ADMM's cost may differ from IPOPT's on the same problem (lane bound included) by the issue's 10 %; measured:
#: crossing 0.962 (ADMM ends 0.05 inside eps), head-on 0.994, four-way 1.079.
COST_TOLERANCE = {"crossing": 0.10, "head_on": 0.10, "four_way": 0.10}


def all_pairs(n):
    return np.array([[i, j] for i in range(n) for j in range(i + 1, n)])


def min_l(X):
    return float(pair_values(X, all_pairs(len(X)))[:, 1:].min())


#: ADMM on DESIGN's problem (no braking tails): the problem IPOPT solves too.
NO_TAILS = admm.ADMMSettings(tail_time=0.0)
WITH_TAILS = admm.ADMMSettings(tail_time=2.4)


@pytest.fixture(scope="module")
def solved():
    out = {}
    for name, (x0, U0, ref) in SCENARIOS.items():
        labels = np.zeros(len(x0), int)
        out[name] = (
            ilqr.solve(x0, U0, ref, P),
            admm.solve(x0, U0, ref, labels, P, s=NO_TAILS),
            admm.solve(x0, U0, ref, labels, P, s=WITH_TAILS),
        )
    return out


@pytest.mark.parametrize("name", sorted(SCENARIOS))
def test_uncoordinated_plans_violate_the_constraint(name, solved):
    independent, _, _ = solved[name]
    assert min_l(independent.X) < 0.0
    # the boxes check sees the contact too, except head-on, where the uncoordinated plans enter the ellipse
    # (l = -0.07) but stop short of touching within the horizon
    assert boxes_touch(independent.X) == (name != "head_on")


@pytest.mark.parametrize("name", sorted(SCENARIOS))
@pytest.mark.parametrize("tails", [False, True])
def test_admm_keeps_constraints_and_bounds(name, tails, solved):
    x0, _, _ = SCENARIOS[name]
    res = solved[name][2 if tails else 1]
    assert res.status == ("converged",)
    assert min_l(res.X) >= EPS - CONSTRAINT_TOLERANCE
    assert not boxes_touch(res.X)
    assert (res.U >= P.u_lower - 1e-12).all() and (res.U <= P.u_upper + 1e-12).all()
    assert np.allclose(res.X, rollout(x0, res.U, P))  # every plan is an exact rollout of bounded inputs


def test_braking_tails_leave_every_car_a_safe_stop(solved):
    """Four cars at 8 m/s into one junction: DESIGN's problem ends its 1.5 s with all four still driving in, and
    braking from there (5 m/s^2 along their lanes) ends in a collision; with the tail rows it does not."""
    _, _, ref = SCENARIOS["four_way"]
    pairs = all_pairs(4)

    def tail_l(res):
        return float(pair_values(admm.braking_tails(res.X[:, -1], ref, WITH_TAILS)[0], pairs).min())

    _, plain, tailed = solved["four_way"]
    assert tail_l(plain) < 0.0
    assert tail_l(tailed) >= EPS - CONSTRAINT_TOLERANCE


# "following" is left out: IPOPT stops at its iteration cap there (500 per reference update; cost 68.0 against
# ADMM's 53.3), so it is no yardstick for that case.
@pytest.mark.parametrize("name", sorted(COST_TOLERANCE))
def test_admm_cost_against_ipopt(name, solved):
    x0, U0, ref = SCENARIOS[name]
    _, res, _ = solved[name]
    c = centralized.solve(x0, U0, ref, P)
    assert c.status == "Solve_Succeeded"
    assert min_l(c.X) >= EPS - 1e-6
    assert np.abs(lateral(c.X, ref)).max() <= np.abs(ref.room).min() + 1e-3  # the same lane bound (0.75 m here)
    assert abs(res.cost.sum() / c.cost.sum() - 1.0) <= COST_TOLERANCE[name]


def lateral(X, ref):
    """Offset of every state from its nearest reference point [m], positive to the left."""
    foot, yaw, _ = nearest_on_window(X[..., :2], ref)
    return np.sum(np.stack((-np.sin(yaw), np.cos(yaw)), -1) * (X[..., :2] - foot), -1)


def _linearised(name):
    x0, U0, ref = SCENARIOS[name]
    X = rollout(x0, U0, P)
    s = WITH_TAILS
    E = admm.braking_tails(X[:, -1], ref, s)[0]
    pairs = admm.coupled_pairs(X, np.zeros(len(x0), int), s.couple_distance, E)
    return admm.linearize(X, U0, ref, pairs, P, ilqr.TrackingWeights(), s), pairs


def _qp_reference(lin, pairs):
    """The linearised problem solved centrally by IPOPT (a convex QP)."""
    import casadi as ca

    n, T = lin.ku.shape[:2]
    opti = ca.Opti()
    dX = [opti.variable(4, T + 1) for _ in range(n)]
    dU = [opti.variable(2, T) for _ in range(n)]
    cost = 0
    gu = ca.DM(np.array([[1, 0], [-1, 0], [0, 1], [0, -1]]))
    for i in range(n):
        opti.subject_to(dX[i][:, 0] == 0)
        for t in range(T):
            opti.subject_to(
                dX[i][:, t + 1] == ca.mtimes(lin.A[i, t], dX[i][:, t]) + ca.mtimes(lin.B[i, t], dU[i][:, t])
            )
            u = dU[i][:, t]
            cost += ca.dot(lin.lu[i, t], u) + 0.5 * ca.mtimes([u.T, lin.luu[i, t], u])
            on = np.flatnonzero(lin.ou[i, t])  # input rows active near their bounds only
            if len(on):
                opti.subject_to(ca.mtimes(gu[on.tolist(), :], u) + lin.ku[i, t, on] <= 0)
            if np.abs(lin.Gr[i, t]).sum() > 0:
                opti.subject_to(ca.mtimes(lin.Gr[i, t], dX[i][:, t + 1]) + lin.kr[i, t] <= 0)
        for t in range(T + 1):
            x = dX[i][:, t]
            cost += ca.dot(lin.lx[i, t], x) + 0.5 * ca.mtimes([x.T, lin.lxx[i, t], x])
    for k, (a, b) in enumerate(pairs):
        for t, x in enumerate(lin.row_state()):  # steps 1..T, then the braking-tail rows on state T
            if np.abs(lin.Ga[k, t]).sum() > 0:
                opti.subject_to(
                    ca.mtimes(lin.Ga[k, t], dX[a][:, x]) + ca.mtimes(lin.Gb[k, t], dX[b][:, x]) + lin.kp[k, t] <= 0
                )
    opti.minimize(cost)
    opti.solver("ipopt", {"print_time": False}, {"print_level": 0, "sb": "yes", "tol": 1e-10})
    sol = opti.solve()
    return np.stack([np.asarray(sol.value(dU[i])).reshape(2, T).T for i in range(n)])


def test_inner_admm_converges_to_the_qp_solution():
    lin, pairs = _linearised("crossing")
    assert np.abs(lin.kp[:, lin.ku.shape[1] :]).sum() > 0  # braking-tail rows take part
    qp = _qp_reference(lin, pairs)
    s = admm.ADMMSettings(rho=0.05)
    st = admm.DualState.zeros(len(lin.A), len(pairs), lin.ku.shape[1], lin.kp.shape[1])
    _, dU, _, _, residual, _ = admm.admm_iterations(lin, st, pairs, s, 3000)
    assert np.abs(dU - qp).max() < 1e-3
    assert residual[-1] < 1e-3 * residual[0]  # the consensus residual shrinks


def test_decentralized_agents_equal_the_batched_form():
    lin, pairs = _linearised("four_way")
    assert len(pairs) == 6
    s = admm.ADMMSettings()
    st = admm.DualState.zeros(4, len(pairs), lin.ku.shape[1], lin.kp.shape[1])
    dX, dU, _, _, _, _ = admm.admm_iterations(lin, st, pairs, s, 25)
    aX, aU = run_agents(make_agents(lin, pairs), 25, s)
    assert np.allclose(aU, dU, atol=1e-12) and np.allclose(aX, dX, atol=1e-12)


def test_obstacle_rows_of_the_agents_equal_the_batched_form():
    """With cars keeping clear of fixed trajectories too (their own rows, no partner), the agents still equal the
    batched, compiled iterations; and the obstacle rows change the step."""
    lin, pairs, obstacles = _linearised_with_obstacles("four_way")
    assert lin.ko.any()
    s = admm.ADMMSettings()
    st = admm.DualState.zeros(4, len(pairs), lin.ku.shape[1], lin.kp.shape[1], len(obstacles.pairs))
    dX, dU, _, _, _, _ = admm.admm_iterations(lin, st, pairs, s, 25, obstacles.pairs)
    aX, aU = run_agents(make_agents(lin, pairs, obstacles.pairs), 25, s)
    assert np.allclose(aU, dU, atol=1e-12) and np.allclose(aX, dX, atol=1e-12)
    lin0, _ = _linearised("four_way")
    st0 = admm.DualState.zeros(4, len(pairs), lin.ku.shape[1], lin.kp.shape[1])
    _, dU0, _, _, _, _ = admm.admm_iterations(lin0, st0, pairs, s, 25)
    assert np.abs(dU0 - dU).max() > 1e-3


def _linearised_with_obstacles(name):
    """A scenario linearised with two fixed trajectories: each of the first two cars keeps clear of a copy of
    the other's initial rollout, 2 m closer."""
    x0, U, ref = SCENARIOS[name]
    s = WITH_TAILS
    X = rollout(x0, U, P)
    E, _ = admm.braking_tails(X[:, -1], ref, s)
    pairs = admm.coupled_pairs(X, np.zeros(len(X), int), s.couple_distance, E)
    shift = np.array([2.0, 0.0, 0.0, 0.0])
    fixed = np.stack([X[1] - shift, X[0] + shift])
    obstacles = admm.Obstacles(fixed, np.stack([E[1], E[0]]), np.ones(2), np.array([[0, 0], [1, 1]]))
    return admm.linearize(X, U, ref, pairs, P, ilqr.TrackingWeights(), s, obstacles=obstacles), pairs, obstacles


def test_an_agent_touches_only_its_rows():
    lin, pairs = _linearised("four_way")
    agents = make_agents(lin, pairs)
    for agent in agents:
        assert sorted(side.partner for side in agent.sides) == sorted(set(range(4)) - {agent.index})
    agents_following = make_agents(*_linearised("following"))
    assert [len(a.sides) for a in agents_following] == [1, 1]


def test_a_batch_of_groups_equals_solving_each_alone():
    xa, Ua, ra = SCENARIOS["crossing"]
    xb, Ub, rb = SCENARIOS["following"]
    xb = xb + np.array([500.0, 0, 0, 0])  # far away: a separate group
    from lmmcodrive.plan.reference import RefWindow

    rb = RefWindow(rb.xy + np.array([500.0, 0.0]), rb.yaw, rb.v)
    ref = RefWindow(np.concatenate([ra.xy, rb.xy]), np.concatenate([ra.yaw, rb.yaw]), np.concatenate([ra.v, rb.v]))
    both = admm.solve(np.concatenate([xa, xb]), np.concatenate([Ua, Ub]), ref, np.array([0, 0, 1, 1]), P)
    alone_a = admm.solve(xa, Ua, ra, np.zeros(2, int), P)
    alone_b = admm.solve(xb, Ub, rb, np.zeros(2, int), P)
    assert np.allclose(both.X[:2], alone_a.X) and np.allclose(both.X[2:], alone_b.X)
    assert both.outer_iterations == (alone_a.outer_iterations[0], alone_b.outer_iterations[0])


def test_a_batch_with_obstacle_pairs_out_of_row_order_equals_each_group_alone():
    """Obstacle pairs need not be listed by vehicle (a pair repair appends the nearby plans' pairs after the
    followers'): when one group stops first, the others keep each obstacle row's dual state with its pair. Each
    car keeps clear of a car standing 12 m ahead; the crossing pair stops after 16 outer iterations, the
    following pair runs on to the cap."""
    from lmmcodrive.plan.reference import RefWindow

    xa, Ua, ra = SCENARIOS["crossing"]
    xb, Ub, rb = SCENARIOS["following"]
    xb = xb + np.array([500.0, 0, 0, 0])
    rb = RefWindow(rb.xy + np.array([500.0, 0.0]), rb.yaw, rb.v)
    none = admm.Obstacles.none(Ua.shape[1], len(admm.ADMMSettings().tail_taus))

    def standing_ahead(x):  # the obstacles of rows 1, 0: out of row order
        ahead = x[::-1, :2] + 12.0 * np.column_stack((np.cos(x[::-1, 2]), np.sin(x[::-1, 2])))
        return none.with_standing(np.column_stack((ahead, x[::-1, 2], np.zeros(2))), np.array([1, 0]))

    oa, ob = standing_ahead(xa), standing_ahead(xb)
    both = admm.Obstacles(
        np.concatenate([oa.X, ob.X]), np.concatenate([oa.E, ob.E]), np.concatenate([oa.orient, ob.orient]),
        np.concatenate([ob.pairs + np.array([2, len(oa.X)]), oa.pairs]),
    )  # fmt: skip
    ref = RefWindow(np.concatenate([ra.xy, rb.xy]), np.concatenate([ra.yaw, rb.yaw]), np.concatenate([ra.v, rb.v]))
    batch = admm.solve(np.concatenate([xa, xb]), np.concatenate([Ua, Ub]), ref, np.array([0, 0, 1, 1]), P,
                       obstacles=both)  # fmt: skip
    alone_a = admm.solve(xa, Ua, ra, np.zeros(2, int), P, obstacles=oa)
    alone_b = admm.solve(xb, Ub, rb, np.zeros(2, int), P, obstacles=ob)
    assert batch.outer_iterations == (alone_a.outer_iterations[0], alone_b.outer_iterations[0])
    assert batch.outer_iterations[0] < batch.outer_iterations[1]  # the crossing pair stops first
    assert np.array_equal(batch.X[:2], alone_a.X) and np.array_equal(batch.X[2:], alone_b.X)


def test_uncoupled_parts_of_one_group_are_solved_as_separate_problems():
    """Two pairs far apart in one group share no row: the group's plan is each pair's plan alone, and its record
    gathers both (converged when both are, the larger iteration count)."""
    xa, Ua, ra = SCENARIOS["crossing"]
    xb, Ub, rb = SCENARIOS["following"]
    from lmmcodrive.plan.reference import RefWindow

    xb = xb + np.array([500.0, 0, 0, 0])
    rb = RefWindow(rb.xy + np.array([500.0, 0.0]), rb.yaw, rb.v)
    ref = RefWindow(np.concatenate([ra.xy, rb.xy]), np.concatenate([ra.yaw, rb.yaw]), np.concatenate([ra.v, rb.v]))
    one = admm.solve(np.concatenate([xa, xb]), np.concatenate([Ua, Ub]), ref, np.zeros(4, int), P)
    alone_a = admm.solve(xa, Ua, ra, np.zeros(2, int), P)
    alone_b = admm.solve(xb, Ub, rb, np.zeros(2, int), P)
    assert np.allclose(one.X[:2], alone_a.X) and np.allclose(one.X[2:], alone_b.X)
    assert one.outer_iterations == (max(alone_a.outer_iterations[0], alone_b.outer_iterations[0]),)
    assert one.status == ("converged",) and one.pairs.tolist() == [[0, 1], [2, 3]]


def test_result_record():
    x0, U0, ref = SCENARIOS["crossing"]
    res = admm.solve(x0, U0, ref, np.zeros(2, int), P)
    assert res.outer_iterations[0] >= admm.ADMMSettings().min_outer
    assert res.admm_iterations == 2 * res.outer_iterations[0]
    assert len(res.consensus_residual) == len(res.dual_residual) == res.admm_iterations
    assert res.collision_penalty[0] < 0.05 * 2 and res.wall_time > 0 and res.pairs.tolist() == [[0, 1]]


@pytest.mark.parametrize("name", ["crossing", "four_way"])
def test_a_group_stops_only_once_its_penalty_is_small(name):
    """With a cost tolerance every iteration meets (tol 1.0) the stopping rule's penalty clause alone decides: the
    group iterates until ``sum min(l - offset, 0)^2 < penalty_per_vehicle * n`` and reports that penalty."""
    x0, U0, ref = SCENARIOS[name]
    s = admm.ADMMSettings(tail_time=0.0, tol=1.0, min_outer=1, penalty_per_vehicle=1e-4, max_outer=200)
    first = admm.solve(x0, U0, ref, np.zeros(len(x0), int), P, s=admm.ADMMSettings(tail_time=0.0, max_outer=1))
    assert first.collision_penalty[0] >= s.penalty_per_vehicle * len(x0)  # the first iterate would not pass the clause
    res = admm.solve(x0, U0, ref, np.zeros(len(x0), int), P, s=s)
    assert res.status == ("converged",) and res.outer_iterations[0] > 1
    assert res.collision_penalty[0] < s.penalty_per_vehicle * len(x0)
    assert min_l(res.X) >= 0.0
