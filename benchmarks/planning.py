"""Planning benchmark (the performance anchor): ADMM against IPOPT on the same junction problems, and whole fleets
with Manhattan grouping.

Part 1: groups of N = 2, 4, 8, 16 vehicles approaching one junction from four arms (8 m/s, staggered 10 m per
vehicle on an arm; the 16-car group is the 8-car one plus followers whose rows never act), then three harder
groups of 16 whose rows do act: a crowded four-way (four cars an arm, 6.5 m apart), two adjacent junctions 40 m
apart, and a dense two-lane merge: wall time per MPC solve (median, p90) of ADMM (DESIGN defaults, no braking
tails) and of IPOPT on the same problem (up to ``--ipopt-max`` cars), their ratio, the cost ratio, the worst
constraint value and the minimum centre distance, that of the uncoordinated iLQR plans; and the ADMM's time
with the braking-tail rows (``planner.tail_time = 2.4``), which IPOPT's problem does not have.
Part 1b: where an outer iteration's time goes (linearisation, the multipliers' reset, the dual iterations with their
Riccati factorisation and LQR vector passes, the rollouts of the line search's step sizes, the scoring with its
collision penalty): each compiled piece of the outer iteration timed alone on a group's first outer iteration.
Part 2: fleets of 10, 20, 50, 100 CAVs on Town04 and Town10HD, DF dispatch, Manhattan grouping, ADMM: time per
MPC round (median, p90), group sizes, the coupled pairs per round (the interactions the ADMM works on), the wall
time per car plus coupled pair, collisions over ``--rounds`` rounds; a least-squares fit of log(time) against
log(fleet size) gives the scaling exponent.
Part 3 (on a machine with more than one core): the largest fleet again with ``planner.parallel = "process"`` (one
pool task per group, a worker per core) against the batched solve of part 2, and whether both end in the same
states.

Goals (issue: cooperative planning): a group of 4 in <= 20 ms median and a 10-CAV round in <= 50 ms on one core;
>= 20x faster than IPOPT at equal safety and cost within 10%; time per round growing no faster than linearly.

    python benchmarks/planning.py [--repeat 5] [--rounds 40] [--ipopt-max 8] [--out results.json]
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import time

import numpy as np

from _common import demand_world, median, percentile, print_table, shared_map, write_json
from lmmcodrive.config import ExperimentConfig, apply_overrides
from lmmcodrive.maps.network import LanePoint
from lmmcodrive.plan import admm, centralized, ilqr
from lmmcodrive.plan.collision import pair_values
from lmmcodrive.plan.dynamics import VehicleParams
from lmmcodrive.plan.grouping import ConditionalManhattan
from lmmcodrive.plan.planner import make_planner
from lmmcodrive.plan.reference import make_window, stack_windows
from lmmcodrive.routing import _make_route
from lmmcodrive.schedule import DistanceFirst

P = VehicleParams()
SAME = admm.ADMMSettings(tail_time=0.0)  # DESIGN's problem, the one IPOPT solves
TAILS = admm.ADMMSettings()  # the MPC's defaults: with the braking-tail rows (planner.tail_time)
ARMS = [((-1, 0), (1, 0)), ((0, -1), (0, 1)), ((1, 0), (-1, 0)), ((0, 1), (0, -1))]  # (arm side, direction)


def junction(n: int):
    """``n`` vehicles driving into one junction from four arms, right-hand lanes, 10 m apart on an arm."""
    starts, dirs = [], []
    for i in range(n):
        (sx, sy), (dx, dy) = ARMS[i % 4]
        dist = 13.0 + 10.0 * (i // 4)
        lane = 1.75
        starts.append((sx * dist + dy * lane, sy * dist - dx * lane))  # right of the direction of travel
        dirs.append((dx, dy))
    routes = []
    for s, d in zip(starts, dirs, strict=True):
        xy = np.asarray(s) + np.outer(np.arange(0.0, 120.0), d)
        p = LanePoint(0, 0.0, float(xy[0, 0]), float(xy[0, 1]), 0.0)
        routes.append(_make_route(xy, (0,), p, p))
    ref = stack_windows([make_window(r, np.full(len(r.xy), 10.0), 0, 0, 45) for r in routes])
    x0 = np.array([[*s, np.arctan2(d[1], d[0]), 8.0] for s, d in zip(starts, dirs, strict=True)])
    return x0, np.zeros((n, 15, 2)), ref


def _problem(paths, speed: float = 8.0):
    """Vehicles at the start of each polyline ``(M, 2)`` (1 m spacing), heading along it at ``speed``."""
    routes = []
    for xy in paths:
        p = LanePoint(0, 0.0, float(xy[0, 0]), float(xy[0, 1]), 0.0)
        routes.append(_make_route(xy, (0,), p, p))
    ref = stack_windows([make_window(r, np.full(len(r.xy), 10.0), 0, 0, 45) for r in routes])
    x0 = np.array([[*r.xy[0], float(r.yaw[0]), speed] for r in routes])
    return x0, np.zeros((len(paths), 15, 2)), ref


def _straight(start, direction, length=120.0):
    return np.asarray(start, float) + np.outer(np.arange(0.0, length), direction)


def crowded_four_way(n: int = 16):
    """Four cars on each arm of one junction, 6.5 m apart, the first 15 m from the centre (far enough to stop
    before the crossing lanes from 8 m/s, so that a safe plan exists)."""
    paths = []
    for i in range(n):
        (sx, sy), (dx, dy) = ARMS[i % 4]
        dist = 15.0 + 6.5 * (i // 4)
        paths.append(_straight((sx * dist + dy * 1.75, sy * dist - dx * 1.75), (dx, dy)))
    return _problem(paths)


def two_junctions(n: int = 16):
    """Two junctions 40 m apart on one east-west road, half the cars driving into each from its four arms; the
    cars between the junctions head for one of them, close to the other."""
    paths = []
    for i in range(n):
        centre = np.array([0.0, 0.0]) if i % 2 == 0 else np.array([40.0, 0.0])
        (sx, sy), (dx, dy) = ARMS[(i // 2) % 4]
        dist = 15.0 + 9.0 * (i // 8)
        start = centre + np.array([sx * dist + dy * 1.75, sy * dist - dx * 1.75])
        paths.append(_straight(start, (dx, dy)))
    return _problem(paths)


def two_lane_merge(n: int = 16):
    """Two lanes 3.5 m apart merging into one over 30 m (x from -5 to 25), cars 8 m apart in each lane and
    staggered by 4 m (x from 0 back to -60), so that the front pairs must fall 4 m further apart in the horizon."""
    paths = []
    for i in range(n):
        xs = -4.0 * i + np.arange(0.0, 160.0)
        u = np.clip((xs + 5.0) / 30.0, 0.0, 1.0)
        y = 3.5 * (i % 2) * (1.0 - u * u * (3.0 - 2.0 * u))
        paths.append(np.column_stack((xs, y)))
    return _problem(paths)


#: (name, N, builder): the junction series, then three harder groups of 16 whose rows all act.
CASES = [
    *[(f"junction, {n} cars", n, lambda n=n: junction(n)) for n in (2, 4, 8, 16)],
    ("crowded four-way, 16 cars", 16, crowded_four_way),
    ("two adjacent junctions, 16 cars", 16, two_junctions),
    ("dense 2-lane merge, 16 cars", 16, two_lane_merge),
]


def quality(X: np.ndarray) -> tuple[float, float]:
    """(worst constraint value min l, minimum centre distance [m])."""
    n = len(X)
    pairs = np.array([[i, j] for i in range(n) for j in range(i + 1, n)])
    centres = X[..., :2] + 1.2 * np.stack((np.cos(X[..., 2]), np.sin(X[..., 2])), -1)
    dist = np.linalg.norm(centres[pairs[:, 0], 1:] - centres[pairs[:, 1], 1:], axis=-1).min()
    return float(pair_values(X, pairs)[:, 1:].min()), float(dist)


def part1(repeat: int, ipopt_max: int, ipopt_runs: int = 3) -> list[dict]:
    rows = []
    for name, n, build in CASES:
        x0, U0, ref = build()
        admm.solve(x0, U0, ref, np.zeros(n, int), P, s=SAME)  # warm-up: loads the compiled kernels
        times, res = [], None
        for _ in range(repeat):
            t = time.perf_counter()
            res = admm.solve(x0, U0, ref, np.zeros(n, int), P, s=SAME)
            times.append(time.perf_counter() - t)
        tail_times, tailed = [], None
        for _ in range(repeat):
            t = time.perf_counter()
            tailed = admm.solve(x0, U0, ref, np.zeros(n, int), P, s=TAILS)
            tail_times.append(time.perf_counter() - t)
        indep = ilqr.solve(x0, U0, ref, P)
        row = {
            "case": name,
            "N": n,
            "admm_ms_median": 1000 * median(times),
            "admm_ms_p90": 1000 * percentile(times, 90),
            "admm_outer": res.outer_iterations[0],
            "admm_status": res.status[0],
            "admm_cost": float(res.cost.sum()),
            "admm_min_l": quality(res.X)[0],
            "admm_min_dist": quality(res.X)[1],
            "independent_min_l": quality(indep.X)[0],
            "tails_ms_median": 1000 * median(tail_times),
            "tails_outer": tailed.outer_iterations[0],
            "tails_status": tailed.status[0],
            "tails_min_l": quality(tailed.X)[0],
        }
        row["admm_eps_shortfall"] = max(0.0, SAME.model.eps - row["admm_min_l"])
        if n <= ipopt_max:
            centralized.solve(x0, U0, ref, P)  # warm-up, untimed
            ctimes, csolve, c = [], [], None
            for _ in range(ipopt_runs):  # every run from the same cold guess U0, never its own last solution
                c = centralized.solve(x0, U0, ref, P)
                ctimes.append(c.wall_time)
                csolve.append(c.solve_time)
            row.update(
                {
                    "ipopt_ms_median": 1000 * median(ctimes),
                    "ipopt_solve_ms_median": 1000 * median(csolve),
                    "ipopt_runs": ipopt_runs,
                    "ipopt_status": c.status,
                    "ipopt_cost": float(c.cost.sum()),
                    "ipopt_min_l": quality(c.X)[0],
                    "ipopt_min_dist": quality(c.X)[1],
                }
            )
            row["speedup"] = row["ipopt_ms_median"] / row["admm_ms_median"]
            row["speedup_solve"] = row["ipopt_solve_ms_median"] / row["admm_ms_median"]
            row["cost_ratio"] = row["admm_cost"] / row["ipopt_cost"]
        rows.append(row)
        print(
            f"  {name}: ADMM {row['admm_ms_median']:.0f} ms"
            + (f", IPOPT {row['ipopt_ms_median']:.0f} ms" if "ipopt_ms_median" in row else "")
        )
    return rows


def _first_outer_inputs(x0, U0, ref, n):
    """The arguments of the first ``kernels.outer_loop`` call of ``admm.solve`` on this group (DESIGN's problem):
    what ``kernels.solve_groups`` hands it, from the arguments ``admm.solve`` gives that kernel."""
    from lmmcodrive.plan import kernels

    seen = []
    original = kernels.solve_groups

    def spy(*args):
        seen.append(_copy(args))
        return original(*args)

    admm.kernels.solve_groups = spy
    try:
        admm.solve(x0, U0, ref, np.zeros(n, int), P, s=SAME)
    finally:
        admm.kernels.solve_groups = original
    X, U, window, pairs, labels, group_pairs, n_groups, obstacles, model, weights, settings, rule = seen[0]
    wxy, wyaw, wv, _room, steer, orient, _knot = window
    OX, OE, oorient, opairs = obstacles
    (q, r), taus = weights, settings[8]
    pair_labels = labels[group_pairs[:, 0]]
    scored = kernels.score_candidates(
        X[None], U[None], wxy, wyaw, wv, steer, q, r, taus, settings[9], labels, group_pairs, pair_labels, n_groups,
        orient, settings[1], settings[10], OX, OE, opairs, oorient, settings[11],
    )  # fmt: skip
    refs = tuple(a[0].copy() for a in scored[3:6])
    tails = tuple(a[0].copy() for a in scored[6:8])
    dual = admm.DualState.zeros(len(X), len(pairs), U.shape[1], U.shape[1] + len(taus), len(opairs)).arrays()
    state = (scored[1][0].copy(), scored[2][0].copy(), np.ones(n_groups, bool), np.zeros(n_groups, bool),
             np.zeros(n_groups, np.int64))  # fmt: skip
    groups = (labels, group_pairs, pair_labels, n_groups)
    return X, U, refs, tails, window, pairs, obstacles, dual, model, weights, settings, groups, state, rule


def _copy(value):
    if isinstance(value, tuple):
        return tuple(_copy(v) for v in value)
    return value.copy() if isinstance(value, np.ndarray) else value


def _us(fn, repeat: int) -> float:
    """Median microseconds of ``fn()`` over ``repeat`` calls (after one untimed)."""
    fn()
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return 1e6 * median(times)


def outer_stages(repeat: int = 200) -> list[dict]:
    """Where an ADMM outer iteration's time goes: each compiled piece of ``kernels.outer_iteration`` timed alone on
    the inputs of a group's first outer iteration (junction groups of 4 and 16, DESIGN's problem)."""
    chosen = ("junction, 4 cars", "junction, 16 cars", "crowded four-way, 16 cars")
    return [_stage_row(name, n, build, repeat) for name, n, build in CASES if name in chosen]


def _stage_row(name: str, n: int, build, repeat: int) -> dict:
    """``outer_stages``'s row of one case."""
    from lmmcodrive.plan import kernels
    from lmmcodrive.plan.kernels.admm import reset_multipliers

    x0, U0, ref = build()
    args = _first_outer_inputs(x0, U0, ref, n)
    X, U, refs, tails, window, pairs, obstacles, dual, model, weights, settings, groups = args[:12]
    (foot, fyaw, fv), (E, JE) = refs, tails
    wxy, wyaw, wv, room, steer, orient, knot = window
    OX, OE, oorient, opairs = obstacles
    dt, L, limits = model
    q, r = weights
    road, ellipse, sigma, rho, mu, iters, slack, alphas, taus, decel, offset, obstacle_offset = settings
    labels, group_pairs, pair_labels, n_groups = groups

    def lin():
        return kernels.linearize(
            X, U, foot, fyaw, fv, wxy, room, steer, orient, knot, pairs, E, JE, OX, OE, oorient, opairs, dt,
            L, limits, q, r, road, ellipse,
        )  # fmt: skip

    arrays = lin()
    A, B, lx, lxx, lu, luu = arrays[:6]
    fresh = lambda: _copy(dual)  # noqa: E731  (the dual state is updated in place)
    inner = kernels.admm_inner(arrays, pairs, opairs, fresh(), sigma, rho, mu, iters)
    K, k = inner[2], inner[3]
    Xn, Un = kernels.feedback_rollout(X, U, K, k, alphas, dt, L, limits[0], limits[1], limits[2])

    def scoring():
        return kernels.score_candidates(
            Xn, Un, wxy, wyaw, wv, steer, q, r, taus, decel, labels, group_pairs, pair_labels, n_groups, orient,
            ellipse, offset, OX, OE, opairs, oorient, obstacle_offset,
        )  # fmt: skip

    scored = scoring()
    factor = kernels.riccati_factor(A, B, lxx, luu, np.full(len(X), mu))
    row = {
        "case": name,
        "N": n,
        "pairs": len(pairs),
        "outer_iteration_us": _us(
            lambda: kernels.outer_iteration(
                X, U, refs, tails, window, pairs, obstacles, fresh(), model, weights, settings, groups
            ),
            repeat,
        ),
        "linearize_us": _us(lin, repeat),
        "reset_us": _us(lambda: reset_multipliers(arrays, fresh(), slack), repeat),
        "dual_iterations_us": _us(
            lambda: kernels.admm_inner(arrays, pairs, opairs, fresh(), sigma, rho, mu, iters), repeat
        ),
        "dual_iterations": int(iters),
        "riccati_factor_us": _us(lambda: kernels.riccati_factor(A, B, lxx, luu, np.full(len(X), mu)), repeat),
        "lqr_vector_pass_us": _us(
            lambda: kernels.lqr_forward(A, B, factor[0], kernels.riccati_solve(A, B, factor[1], factor[2], lx, lu)),
            repeat,
        ),
        "copy_state_us": _us(fresh, repeat),
        "rollouts_us": _us(
            lambda: kernels.feedback_rollout(X, U, K, k, alphas, dt, L, limits[0], limits[1], limits[2]), repeat
        ),
        "scoring_us": _us(scoring, repeat),
        "penalty_us": _us(
            lambda: kernels.pair_penalty(
                Xn, scored[6], group_pairs, orient, ellipse, offset, OX, OE, opairs, oorient, obstacle_offset
            ),
            repeat,
        ),
        "step_sizes": len(alphas),
    }
    return row


def part2(map_path: str, fleet: int, rounds: int, parallel: str = "batch") -> dict:
    config = apply_overrides(
        ExperimentConfig(),
        {
            "map": {"name": map_path},
            "planner": {"name": "admm", "parallel": parallel},
            "fleet": {"vehicles": fleet, "spawn_separation": 6.0},
            "demand": {"initial_requests": max(10, fleet // 2)},
        },
    )
    sc, world = demand_world(config)
    planner = make_planner(config.planner, config.vehicle)
    grouping = ConditionalManhattan(config.vehicle.dt, config.planner.horizon)
    times, sizes, n_pairs = [], [], []
    for k in range(rounds):
        world.release_requests()
        if k % 10 == 0:
            world.apply_assignment(DistanceFirst().assign(world.dispatch_snapshot()))
        problem = world.planning_problem()
        t = time.perf_counter()
        groups = grouping.partition(world.grouping_snapshot()).groups
        result = planner.plan(dataclasses.replace(problem, groups=groups))
        times.append(time.perf_counter() - t)
        sizes += [len(g) for g in groups]
        n_pairs.append(result.info["coupled_pairs"])
        world.execute(result)
    planner.close()
    sizes = np.array(sizes)
    return {
        "map": sc.network.name,
        "fleet": fleet,
        "parallel": parallel,
        "workers": os.cpu_count() if parallel == "process" else 1,
        "X_checksum": float(np.sum(world.x)),
        "round_ms_median": 1000 * median(times),
        "round_ms_p90": 1000 * percentile(times, 90),
        "mean_group": float(sizes.mean()),
        "max_group": int(sizes.max()),
        "share_in_groups": float((sizes[sizes > 1]).sum() / sizes.sum()),
        "coupled_pairs_mean": float(np.mean(n_pairs)),
        "us_per_pair_car": 1e6 * float(np.sum(times)) / float(np.sum(n_pairs) + rounds * fleet),
        "collisions": len(world.collisions.events),
        "rounds": rounds,
    }


def _fleet_sizes(text: str) -> list[int]:
    """``--fleets``: comma-separated fleet sizes, or ``none``."""
    if text.strip().lower() in ("", "none"):
        return []
    try:
        sizes = [int(f) for f in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"whole numbers separated by commas, or none: {text!r}") from None
    if any(n < 1 for n in sizes):
        raise argparse.ArgumentTypeError(f"a fleet has at least one car: {text!r}")
    return sizes


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--rounds", type=int, default=40)
    parser.add_argument("--ipopt-max", type=int, default=8, help="largest group also solved by IPOPT")
    parser.add_argument("--ipopt-runs", type=int, default=3, help="timed IPOPT runs per group, after a warm-up")
    parser.add_argument(
        "--fleets", type=_fleet_sizes, default="10,20,50,100", help="fleet sizes of part 2 (none: skip it)"
    )
    parser.add_argument("--out", help="JSON output path (default benchmarks/results/planning.json)")
    args = parser.parse_args()
    print("part 1: junction groups")
    p1 = part1(args.repeat, args.ipopt_max, args.ipopt_runs)
    t1 = print_table(
        "Group solves: ADMM vs IPOPT on the same junction problem (DESIGN's, no braking tails); ADMM with tails",
        [
            "case",
            "ADMM ms median",
            "p90",
            "outer",
            "IPOPT ms (with build)",
            "IPOPT solve ms",
            "speedup (with build)",
            "speedup (solve)",
            "cost ratio",
            "ADMM min l",
            "ADMM short of eps",
            "IPOPT min l",
            "uncoordinated min l",
            "ADMM min dist m",
            "tails ms",
            "tails outer",
            "tails min l",
        ],
        [
            [
                r["case"],
                r["admm_ms_median"],
                r["admm_ms_p90"],
                r["admm_outer"],
                r.get("ipopt_ms_median", "-"),
                r.get("ipopt_solve_ms_median", "-"),
                r.get("speedup", "-"),
                r.get("speedup_solve", "-"),
                r.get("cost_ratio", "-"),
                r["admm_min_l"],
                r["admm_eps_shortfall"],
                r.get("ipopt_min_l", "-"),
                r["independent_min_l"],
                r["admm_min_dist"],
                r["tails_ms_median"],
                r["tails_outer"],
                r["tails_min_l"],
            ]
            for r in p1
        ],
    )
    print("part 1b: where an outer iteration's time goes")
    stages = outer_stages()
    t1b = print_table(
        "Where an ADMM outer iteration's time goes: each compiled piece alone on a group's first outer iteration "
        "(us, median of 200; the dual state copy each call needs is timed apart and included in its piece)",
        [
            "case",
            "pairs",
            "outer iteration",
            "linearisation",
            "multipliers' reset",
            "dual iterations",
            "of which Riccati factor (once)",
            "of which LQR vector pass (each)",
            "rollouts (step sizes)",
            "scoring",
            "of which collision penalty",
            "state copy",
        ],
        [
            [
                r["case"],
                r["pairs"],
                r["outer_iteration_us"],
                r["linearize_us"],
                r["reset_us"],
                f"{r['dual_iterations_us']:.1f} ({r['dual_iterations']})",
                r["riccati_factor_us"],
                r["lqr_vector_pass_us"],
                f"{r['rollouts_us']:.1f} ({r['step_sizes']})",
                r["scoring_us"],
                r["penalty_us"],
                r["copy_state_us"],
            ]
            for r in stages
        ],
    )
    fleets = args.fleets
    p2, p3 = [], []
    for name in ("Town10HD", "Town04") if fleets else ():
        path = shared_map(name)
        if path is None:
            print(f"skip {name}: not found in ../shared/maps (set LMMCODRIVE_TEST_MAPS)")
            continue
        for fleet in fleets:
            print(f"part 2: {name}, {fleet} CAVs")
            p2.append(part2(str(path), fleet, args.rounds))
        if (os.cpu_count() or 1) > 1:
            print(f"part 3: {name}, {max(fleets)} CAVs, process pool")
            p3.append(part2(str(path), max(fleets), args.rounds, "process"))
    fits = {}
    for name in {r["map"] for r in p2}:
        rs = sorted((r for r in p2 if r["map"] == name), key=lambda r: r["fleet"])
        if len(rs) >= 2:
            cars = np.log([r["fleet"] for r in rs])
            fits[name] = {
                "all": float(np.polyfit(cars, np.log([r["round_ms_median"] for r in rs]), 1)[0]),
                "largest_two": float(
                    np.log(rs[-1]["round_ms_median"] / rs[-2]["round_ms_median"]) / (cars[-1] - cars[-2])
                ),
                "p90_all": float(np.polyfit(cars, np.log([r["round_ms_p90"] for r in rs]), 1)[0]),
                "coupled_pairs": float(
                    np.polyfit(cars, np.log([max(r["coupled_pairs_mean"], 1e-3) for r in rs]), 1)[0]
                ),
            }
    t2 = print_table(
        "Fleets: ADMM with Manhattan grouping, time per MPC round",
        [
            "map",
            "CAVs",
            "round ms median",
            "p90",
            "mean group",
            "max group",
            "share in groups",
            "coupled pairs",
            "us per (car + pair)",
            "collisions",
            "rounds",
        ],
        [
            [
                r["map"],
                r["fleet"],
                r["round_ms_median"],
                r["round_ms_p90"],
                r["mean_group"],
                r["max_group"],
                r["share_in_groups"],
                r["coupled_pairs_mean"],
                r["us_per_pair_car"],
                r["collisions"],
                r["rounds"],
            ]
            for r in p2
        ],
    )
    for name, f in fits.items():
        print(
            f"scaling exponent on {name}: time per round ~ CAVs^{f['all']:.2f} (fit over all sizes), "
            f"^{f['largest_two']:.2f} (two largest), p90 ^{f['p90_all']:.2f}; coupled pairs ~ CAVs^"
            f"{f['coupled_pairs']:.2f}"
        )
    rows3 = []
    for r in p3:
        base = next(b for b in p2 if b["map"] == r["map"] and b["fleet"] == r["fleet"])
        same = "yes" if base["X_checksum"] == r["X_checksum"] and base["collisions"] == r["collisions"] else "no"
        ratio = base["round_ms_median"] / r["round_ms_median"]
        rows3.append([r["map"], r["fleet"], r["workers"], base["round_ms_median"], r["round_ms_median"], ratio, same])
    t3 = print_table(
        "Groups in one batched solve (one core) vs a process pool (a batched solve per worker)",
        ["map", "CAVs", "workers", "batch ms median", "pool ms median", "speedup", "same final states"],
        rows3,
    )
    tables = [t1, t1b, t2, t3]
    write_json(
        "planning",
        {"groups": p1, "outer_iteration": stages, "fleets": p2, "pool": p3, "scaling_exponent": fits, "tables": tables},
        args.out,
    )


if __name__ == "__main__":
    main()
