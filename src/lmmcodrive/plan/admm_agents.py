"""The ADMM iteration of ``plan.admm`` written as one agent per vehicle with explicit messages.

Each ``VehicleAgent`` holds only its own linearisation (dynamics, cost model, own rows, the rows against fixed
obstacles it keeps clear of), its copies of the rows of the pairs it belongs to, and the multipliers of those
rows. The only messages are the agent's ``y`` copies of
shared pair rows, sent to the pair partner before each iteration. ``run_agents`` drives a set of agents for a
number of iterations, exchanging messages through a dictionary as a network would; the result is the same as the
batched, compiled ``admm.admm_iterations`` (a test checks this), so the batched form is a faithful, faster
simulation of a decentralized deployment in which every vehicle runs its own process. Written in numpy, this is
also the reference implementation of the compiled dual iterations.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from lmmcodrive.plan import ilqr, kernels
from lmmcodrive.plan.admm import ADMMSettings, Linearization

_GU = np.array([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]])  # input rows: +delta, -delta, +a, -a


def lqr_step(lin: Linearization, index, aug, factor: ilqr.RiccatiFactor | None = None, mu: float = 1e-6):
    """Primal step for the vehicles ``index``: LQR on the cost model plus the augmented row terms
    ``aug = (lx_add, lxx_add, lu_add, luu_add)``; returns ``dX: (n, T+1, 4)``, ``dU: (n, T, 2)``, ``K``, ``k``
    and the Riccati factor. The Hessians do not change between the ADMM iterations of one linearisation (only
    ``r`` does), so a ``factor`` from the first iteration can be passed back in."""
    lx, lu = lin.lx[index] + aug[0], lin.lu[index] + aug[2]
    if factor is None:
        factor = ilqr.riccati_factor(lin.A[index], lin.B[index], lin.lxx[index] + aug[1], lin.luu[index] + aug[3], mu)
    K, k = factor.K, ilqr.riccati_solve(factor, lx, lu)
    dX, dU = kernels.lqr_forward(factor.A, factor.B, K, k)
    return dX, dU, K, k, factor


def own_terms(lin: Linearization, index, ru: np.ndarray, rr: np.ndarray, sigma: float):
    """Augmented terms of a vehicle's own rows (c = 1 / sigma): contributions to lx, lxx, lu, luu."""
    c = 1.0 / sigma
    n, T = ru.shape[:2]
    ou = lin.ou[index]
    lu = c * np.einsum("ri,ntr->nti", _GU, ou * ru)
    luu = c * np.einsum("ri,ntr,rj->ntij", _GU, ou, _GU)
    Gr = lin.Gr[index]
    lx = np.zeros((n, T + 1, 4))
    lxx = np.zeros((n, T + 1, 4, 4))
    lx[:, 1:] = c * np.einsum("ntri,ntr->nti", Gr, rr)
    lxx[:, 1:] = c * np.einsum("ntri,ntrj->ntij", Gr, Gr)
    return lx, lxx, lu, luu


def pair_terms(G: np.ndarray, r: np.ndarray, c: float, row_state: np.ndarray, T: int):
    """Augmented terms of one side of a pair block, ``G: (R, 4, 4)``, ``r: (R, 4)``, on the states
    ``row_state: (R,)`` they constrain -> lx ``(T+1, 4)``, lxx ``(T+1, 4, 4)``."""
    lx, lxx = np.zeros((T + 1, 4)), np.zeros((T + 1, 4, 4))
    np.add.at(lx, row_state, c * np.einsum("tri,tr->ti", G, r))
    np.add.at(lxx, row_state, c * np.einsum("tri,trj->tij", G, G))
    return lx, lxx


@dataclass
class PairSide:
    """An agent's side of one pair block: its Jacobian rows, its share of ``k``, and its copies."""

    pair: int
    partner: int
    G: np.ndarray  # (R, 4, 4): steps 1..T, then the braking-tail rows (on state T)
    k_share: np.ndarray  # (R, 4)
    y: np.ndarray
    z: np.ndarray
    p: np.ndarray
    s: np.ndarray


@dataclass
class ObstacleRows:
    """An agent's rows against one fixed trajectory (``admm.Obstacles``): held by the agent alone, like its own."""

    G: np.ndarray  # (R, 4, 4)
    k: np.ndarray  # (R, 4)
    y: np.ndarray
    z: np.ndarray
    s: np.ndarray


@dataclass
class VehicleAgent:
    """One vehicle's local ADMM state (own rows and its sides of pair rows)."""

    index: int
    lin: Linearization  # only entries [index] and the agent's own pair rows are read
    yu: np.ndarray
    zu: np.ndarray
    su: np.ndarray
    yr: np.ndarray
    zr: np.ndarray
    sr: np.ndarray
    sides: list[PairSide] = field(default_factory=list)
    obstacles: list[ObstacleRows] = field(default_factory=list)
    factor: object = None

    def outbox(self) -> dict[int, np.ndarray]:
        """Messages: ``{pair: y}`` for every shared block, addressed to the partner."""
        return {side.pair: side.y.copy() for side in self.sides}

    def iterate(self, inbox: dict[int, np.ndarray], s: ADMMSettings) -> tuple[np.ndarray, np.ndarray]:
        """Steps 2-5 with the partner copies in ``inbox``; returns the primal step ``(dX, dU)`` (T+1, 4), (T, 2)."""
        i = np.array([self.index])
        rows, T = self.lin.row_state(), self.lin.ku.shape[1]
        cp = 1.0 / (s.sigma + 2.0 * s.rho)
        self.su += s.sigma * (self.yu - self.zu)
        self.sr += s.sigma * (self.yr - self.zr)
        ru = s.sigma * self.zu - self.su + self.lin.ku[self.index]
        rr = s.sigma * self.zr - self.sr + self.lin.kr[self.index]
        lx, lxx, lu, luu = own_terms(self.lin, i, ru[None], rr[None], s.sigma)
        rps = []
        for side in self.sides:
            other = inbox[side.pair]
            side.p += s.rho * (side.y - other)
            side.s += s.sigma * (side.y - side.z)
            r = s.sigma * side.z + s.rho * (side.y + other) - side.p - side.s + side.k_share
            plx, plxx = pair_terms(side.G, r, cp, rows, T)
            lx[0] += plx
            lxx[0] += plxx
            rps.append(r)
        ros = []
        for ob in self.obstacles:
            ob.s += s.sigma * (ob.y - ob.z)
            r = s.sigma * ob.z - ob.s + ob.k
            olx, olxx = pair_terms(ob.G, r, 1.0 / s.sigma, rows, T)
            lx[0] += olx
            lxx[0] += olxx
            ros.append(r)
        dX, dU, _, _, self.factor = lqr_step(self.lin, i, (lx, lxx, lu, luu), self.factor, s.mu)
        self.yu = (1.0 / s.sigma) * (ru + self.lin.ou[self.index] * np.einsum("ri,ti->tr", _GU, dU[0]))
        self.yr = (1.0 / s.sigma) * (rr + np.einsum("tri,ti->tr", self.lin.Gr[self.index], dX[0, 1:]))
        self.zu = np.maximum(0.0, self.yu + self.su / s.sigma)
        self.zr = np.maximum(0.0, self.yr + self.sr / s.sigma)
        for side, r in zip(self.sides, rps, strict=True):
            side.y = cp * (r + np.einsum("tri,ti->tr", side.G, dX[0, rows]))
            side.z = np.maximum(0.0, side.y + side.s / s.sigma)
        for ob, r in zip(self.obstacles, ros, strict=True):
            ob.y = (1.0 / s.sigma) * (r + np.einsum("tri,ti->tr", ob.G, dX[0, rows]))
            ob.z = np.maximum(0.0, ob.y + ob.s / s.sigma)
        return dX[0], dU[0]


def make_agents(lin: Linearization, pairs: np.ndarray, obstacle_pairs: np.ndarray | None = None) -> list[VehicleAgent]:
    """Agents for every vehicle of a linearisation (with its ``obstacle_pairs``, ``admm.Obstacles.pairs``), all
    copies and multipliers zero."""
    n, T = lin.ku.shape[:2]
    R = lin.kp.shape[1]
    agents = [
        VehicleAgent(i, lin, *(np.zeros((T, 4)) for _ in range(3)), *(np.zeros((T, kernels.NR)) for _ in range(3)))
        for i in range(n)
    ]
    for k, (a, b) in enumerate(pairs):
        for me, partner, G in ((a, b, lin.Ga[k]), (b, a, lin.Gb[k])):
            agents[me].sides.append(
                PairSide(k, int(partner), G, 0.5 * lin.kp[k], *(np.zeros((R, 4)) for _ in range(4)))
            )
    for o, (a, _) in enumerate(np.zeros((0, 2), dtype=int) if obstacle_pairs is None else obstacle_pairs):
        agents[a].obstacles.append(ObstacleRows(lin.Go[o], lin.ko[o], *(np.zeros((R, 4)) for _ in range(3))))
    return agents


def run_agents(agents: list[VehicleAgent], iterations: int, s: ADMMSettings):
    """Run the agents with message exchange; returns the last primal steps ``dX: (N, T+1, 4)``, ``dU: (N, T, 2)``."""
    steps = []
    for _ in range(iterations):
        mail: dict[tuple[int, int], np.ndarray] = {}
        for agent in agents:  # 1. every agent sends its copies of shared rows to the partner
            for side in agent.sides:
                mail[(side.partner, side.pair)] = agent.outbox()[side.pair]
        steps = [
            agent.iterate({side.pair: mail[(agent.index, side.pair)] for side in agent.sides}, s) for agent in agents
        ]
    return np.stack([d[0] for d in steps]), np.stack([d[1] for d in steps])
