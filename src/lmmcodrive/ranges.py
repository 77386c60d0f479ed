"""The valid values of every numeric setting (``RANGES``, by dotted path) and the check of one value against them;
``config`` applies it to every value it reads. Relations between settings are ``experiment.setup.validate``'s."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from lmmcodrive.errors import ConfigError


@dataclass(frozen=True)
class Range:
    """A closed, open or half-open interval of valid values; ``None`` ends are unbounded."""

    lo: float | None = None
    hi: float | None = None
    lo_open: bool = False
    hi_open: bool = False

    def __contains__(self, value: float) -> bool:
        if self.lo is not None and (value <= self.lo if self.lo_open else value < self.lo):
            return False
        return not (self.hi is not None and (value >= self.hi if self.hi_open else value > self.hi))

    def __str__(self) -> str:
        if self.hi is None:
            return f"{'more than' if self.lo_open else 'at least'} {self.lo:g}"
        if self.lo is None:
            return f"{'less than' if self.hi_open else 'at most'} {self.hi:g}"
        return f"in {'(' if self.lo_open else '['}{self.lo:g}, {self.hi:g}{')' if self.hi_open else ']'}"


def _at_least(lo: float) -> Range:
    return Range(lo)


def _positive() -> Range:
    return Range(0.0, lo_open=True)


def _within(lo: float, hi: float, lo_open: bool = False, hi_open: bool = False) -> Range:
    return Range(lo, hi, lo_open, hi_open)


_ANY = Range()

# The valid values of every numeric setting (a list's entries each); relations between settings (execute <=
# horizon, the spawn separation against the car's length) are checked by ``experiment.setup.validate``.
RANGES: dict[str, Range] = {
    "map.step": _within(0.0, 10.0, lo_open=True),
    "routing.spacing": _within(0.0, 10.0, lo_open=True),
    "routing.smooth_window": _positive(),
    "routing.smooth_order": _within(1, 5),
    "routing.recover_offset": _positive(),
    "routing.recover_heading": _within(0.0, math.pi, lo_open=True),
    "routing.rejoin_distance": _at_least(0.0),
    "routing.lane_change_length": _positive(),
    "routing.lane_change_cost": _at_least(3.5),
    "routing.congestion_cost": _at_least(0.0),
    "routing.congestion_speed": _at_least(0.0),
    "routing.curvature_ratio": _within(0.0, 1.0, lo_open=True),
    "routing.edge_clearance": _at_least(0.0),
    "preview.trips": _within(1, 1000),
    "preview.seed": _at_least(0),
    "preview.min_trip": _at_least(0.0),
    "vehicle.dt": _within(0.0, 1.0, lo_open=True),
    "vehicle.wheelbase": _positive(),
    "vehicle.steer_max": _within(0.0, math.pi / 2, lo_open=True, hi_open=True),
    "vehicle.accel_min": Range(hi=0.0, hi_open=True),
    "vehicle.accel_max": _positive(),
    "vehicle.length": _positive(),
    "vehicle.width": _positive(),
    "vehicle.center_offset": _ANY,
    "planner.horizon": _at_least(1),
    "planner.execute": _at_least(1),
    "planner.v_ref": _positive(),
    "planner.v_cruise": _positive(),
    "planner.a_lat": _positive(),
    "planner.a_dec": _positive(),
    "planner.q": _at_least(0.0),
    "planner.r": _at_least(0.0),
    "planner.max_iter": _at_least(1),
    "planner.tol": _positive(),
    "planner.window_back": _at_least(0),
    "planner.window_size": _at_least(2),
    "planner.grouping_margin": _at_least(0.0),
    "planner.sigma": _positive(),
    "planner.rho": _positive(),
    "planner.admm_iters": _at_least(1),
    "planner.min_outer": _at_least(1),
    "planner.max_outer": _at_least(1),
    "planner.admm_tol": _positive(),
    "planner.collision_margin": _at_least(0.0),
    "planner.tail_time": _at_least(0.0),
    "planner.tail_decel": _positive(),
    "planner.penalty_per_vehicle": _at_least(0.0),
    "planner.penalty_offset": _at_least(0.0),
    "planner.retry_offset": _at_least(0.0),
    "planner.retry_work": _at_least(1),
    "planner.stopping_room_joint_speed": _at_least(0.0),
    "planner.workers": _at_least(0),
    "fleet.vehicles": _at_least(1),
    "fleet.spawn_separation": _positive(),
    "fleet.lane_change_give_up": _at_least(0.0),
    "fleet.junction_close": _at_least(0.0),
    "demand.request_points": _at_least(2),
    "demand.points_seed": _at_least(0),
    "demand.initial_requests": _at_least(0),
    "demand.wave_interval": _positive(),
    "demand.wave_max": _at_least(0),
    "demand.duration": _at_least(0.0),
    "demand.min_trip": _at_least(0.0),
    "demand.point_separation": _at_least(0.0),
    "schedule.period": _positive(),
    "schedule.pickup_radius": _positive(),
    "episode.episodes": _at_least(0),
    "episode.time_cap": _positive(),
    "render.fig4_round": _at_least(0),
    "render.animation_size": _within(16, 4096),
    "render.fps": _within(1, 100),
    "lmm.temperature": _within(0.0, 2.0),
    "lmm.max_completion_tokens": _at_least(1),
    "lmm.timeout": _positive(),
    "lmm.retries": _at_least(0),
    "lmm.backoff": _at_least(0.0),
    "lmm.backoff_max": _at_least(0.0),
    "lmm.image_size": _within(64, 4096),
    "lmm.frame_margin": _at_least(0.0),
    "lmm.frame_min": _positive(),
    "lmm.min_scale": _positive(),
    "lmm.max_images": _at_least(1),
    "lmm.max_failures": _at_least(1),
    "lmm.cooldown": _at_least(0.0),
    "lmm.max_calls": _at_least(0),
    "lmm.max_tokens": _at_least(0),
    "lmm.prompt_budget": _at_least(1),
    "lmm.group_every": _at_least(1),
    "memory.capacity": _at_least(1),
    "memory.top_k": _at_least(0),
    "memory.outcome_window": _at_least(0.0),
    "memory.reflect_window": _at_least(0.0),
    "memory.reflect_frames": _at_least(1),
}


def check_range(path: str, value: Any) -> None:
    """``ConfigError`` where the setting at dotted ``path`` is outside its ``RANGES`` entry (each entry of a list)."""
    valid = RANGES.get(path)
    if valid is None:
        return
    for item in value if isinstance(value, (tuple, list)) else (value,):
        if isinstance(item, (int, float)) and not isinstance(item, bool) and item not in valid:
            raise ConfigError(f"{path}: must be {valid}, got {item!r}")
