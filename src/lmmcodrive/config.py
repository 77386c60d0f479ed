"""Configuration: frozen dataclasses with documented defaults, one per subsystem, nested in ``ExperimentConfig``.

YAML files hold overrides only. Unknown keys, values of the wrong type, numbers that are not finite and numbers
outside their valid range (``RANGES``, one entry per numeric setting) are ``ConfigError`` naming the dotted path
(``routing.spacng: unknown key; known: smooth_order, smooth_window, spacing``; ``planner.v_ref: must be more than
0, got -8``). ``to_dict`` gives the resolved config that is saved with each run.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

from lmmcodrive.errors import ConfigError
from lmmcodrive.files import read_yaml
from lmmcodrive.ranges import check_range

T = TypeVar("T")


@dataclass(frozen=True)
class MapConfig:
    """Road network.

    Attributes:
        name: built-in town name, a name in ``$LMMCODRIVE_MAPS``, or a path to an ``.xodr`` file.
        step: centreline sampling step when loading [m].
    """

    name: str = "gridtown"
    step: float = 1.0


@dataclass(frozen=True)
class RoutingConfig:
    """Route polylines.

    Attributes:
        spacing: spacing of route points [m].
        smooth_window: Savitzky-Golay window [m].
        smooth_order: Savitzky-Golay polynomial order.
        recover_offset, recover_heading: a vehicle slower than 1 m/s that stands farther than ``recover_offset``
            [m] from its path or points more than ``recover_heading`` [rad] away from it gets a connector from its
            pose into its route (``lmmcodrive.sim.recovery``), at most once every 10 MPC rounds. From rest off its
            path a tracking MPC without a heading target can find standing still cheaper than turning back, and
            such a car stands for minutes.
        rejoin_distance: such a vehicle that no connector brings back and stands farther than this from its route
            [m] is routed again from where it stands and the way it points; 0 turns that off.
        lane_changes: route with lane changes where the map permits them (false: topology links only, the lane
            graph of DESIGN §3's component sizes; multi-lane towns then lose their kerb lanes).
        lane_change_length: length of a lane-change transition [m] (CARLA's agent: about 25 m).
        lane_change_cost: what a lane change adds to a route's length when routes are searched [m] (prefers
            staying in lane; at least the lane width).
        congestion_cost: what each other car queued in a lane segment (slower than ``congestion_speed`` [m/s]) adds
            to entering it when the world routes a car [m]: routes go round queues (0, the default: shortest
            routes only; the dispatchers' distance tables never count it). 20 m helped 150-s episodes at 100 CAVs
            and not the full 600-s ones (docs/architecture.md, "Lane graph and routing").
        curvature_ratio: where a route turns tighter than this fraction of the car's full-lock curvature
            ``tan(vehicle.steer_max) / vehicle.wheelbase``, it is re-fitted inside its lane (``lmmcodrive.pathfit``).
        edge_clearance: a re-fitted path keeps the car's sides at least this far inside the lane edges [m].
    """

    spacing: float = 1.0
    smooth_window: float = 7.0
    smooth_order: int = 3
    recover_offset: float = 0.5
    recover_heading: float = 0.3
    rejoin_distance: float = 2.0
    lane_changes: bool = True
    lane_change_length: float = 25.0
    lane_change_cost: float = 15.0
    congestion_cost: float = 0.0
    congestion_speed: float = 2.0
    curvature_ratio: float = 0.8
    edge_clearance: float = 0.1


@dataclass(frozen=True)
class PreviewConfig:
    """The map preview of ``lmmcodrive map``.

    Attributes:
        trips: number of random trips routed and drawn.
        seed: seed of the trip sampler.
        min_trip: shortest straight-line distance between trip end points [m].
    """

    trips: int = 8
    seed: int = 0
    min_trip: float = 80.0


@dataclass(frozen=True)
class VehicleConfig:
    """Vehicle model (DESIGN §10) and footprint.

    Attributes:
        dt: simulation and planning step [s].
        wheelbase: L [m].
        steer_max: steering bound |delta| [rad].
        accel_min, accel_max: acceleration bounds [m/s^2].
        length, width: footprint for the collision check [m].
        center_offset: footprint centre ahead of the state's reference point (rear axle) [m].
    """

    dt: float = 0.1
    wheelbase: float = 2.4
    steer_max: float = 0.6
    accel_min: float = -5.0
    accel_max: float = 3.0
    length: float = 4.8
    width: float = 2.0
    center_offset: float = 1.2


@dataclass(frozen=True)
class PlannerConfig:
    """Motion planning (MPC).

    Attributes:
        name: ``admm`` (groups at collision risk plan together with consensus ADMM, singletons with iLQR),
            ``independent`` (each vehicle plans alone with iLQR) or ``centralized`` (IPOPT per group, slow).
        horizon: planning horizon T_p [steps]; execute: executed steps T_e per MPC round.
        v_ref: target speed of vehicles with a task [m/s]; v_cruise: of free cruising vehicles [m/s].
        a_lat: lateral acceleration allowed in curves [m/s^2]; a_dec: braking used by the speed profile [m/s^2].
        q: state weights (p_x, p_y, theta, v) on the error to the nearest reference point (distance to the path,
            the path's heading, the target speed; the two position weights must be equal); r: input weights
            (delta, a). DESIGN: (1, 1, 0, 0.1) and (10, 0.1).
        steer_reference: the steering part of ``u_ref`` follows the path's curvature along the horizon (true; the
            input cost penalises steering beyond what the path needs) or is 0 (false, DESIGN). With 0, a slow car in
            a tight turn finds going straight and stopping cheaper than steering (10 x 0.4 rad^2 per step against
            a lateral error that grows slowly at low speed) and stands in the junction.
        max_iter, tol: iLQR iteration cap and relative cost tolerance.
        window_back, window_size: reference window around the vehicle's route progress [route points].
        grouping: graph evolution each round for cooperative planners: manhattan, all, none.
        grouping_margin: added to the Manhattan reach [m] (0: the paper's rule; see plan/grouping.py).
        coupling: what a pair that the grouping links needs (``admm`` only): ``typed`` (a car queued behind another
            keeps clear of its worst case alone, cars whose paths stay apart need nothing, the rest plan jointly;
            ``plan.coupling``) or ``joint`` (every linked pair plans jointly, as in the paper).
        sigma, rho, admm_iters, min_outer, max_outer, admm_tol: consensus ADMM parameters (DESIGN §10).
        slack_start: each ADMM outer iteration starts ``s`` at the rows' slack (true) or at 0 (DESIGN).
        collision_margin: eps of the collision constraint ``l >= eps`` (DESIGN §10), for ADMM and IPOPT alike.
        tail_time, tail_decel: ADMM braking tails: the collision rows also hold, every 0.3 s for ``tail_time``
            seconds after the horizon, for the states every vehicle of a group would reach braking at
            ``tail_decel`` [m/s^2] along its route (0 s: no tails, DESIGN). See docs/architecture.md.
        penalty_per_vehicle, penalty_offset: a group stops once ``sum min(l - offset, 0)^2 < penalty_per_vehicle * n``
            (DESIGN §10: offset 0, 0.05 per vehicle).
        retry_offset: a group whose accepted plan has two footprints (``VehicleConfig``'s boxes) touching at a
            planned step is solved again with this ``penalty_offset`` (its stopping rule and line search count
            ``l`` below it as a violation; boxes can touch up to ``l = 0.160``), and the retry is kept where its
            closest pair is farther apart (0: no retry). See docs/architecture.md.
        retry_work: a round's retry runs at most this many vehicle-iterations (outer iterations times the cars it
            solves, three warm starts each), and never fewer iterations than the first solve took: a group of
            four gets all 200, a group of a hundred 8, so a retry cannot make a round of a large group explode.
        start_room_beside: a standing car outside its lane's room gets room to drive back into it where its way
            ahead is free (``sim.problem.START_ROOM_FREE``); with this, a car beside it (its box centre at most half a
            car's length ahead of the car's) does not count. Off by default: at 100 CAVs more is delivered and
            there are more collisions (docs/architecture.md, "Dense fleets").
        stopping_room: a car behind another on its path has its acceleration capped where its plan would leave it,
            at the next round's start, unable to stop behind wherever the car ahead could stop braking at full force
            (``plan.cooperative.keep_stopping_room``: Gipps' safe speed, the round as the reaction time; ``admm``
            only; a car in a joint group keeps its group's plan). Fewer collisions in most dense runs measured;
            false: as before (docs/architecture.md, "Dense fleets").
        stopping_room_joint, stopping_room_joint_speed: with ``stopping_room``, a car of a joint group whose
            leader is not in its group, moving at least that fast [m/s] at the round's start, is capped too, and
            the rest of its group is planned again against its capped plan (obstacle rows), from the round's
            ``retry_work``; a group whose new plans touch more keeps its first plans. Off by default: on the
            200-CAV generated town far more delivered and fewer collisions, on Town10HD at 100 CAVs about the same,
            on Town02 at 30 a 47-s knot where none lasted 30 s (docs/architecture.md, "Dense fleets").
        safe_stop: after every other repair, the fleet's plans are checked over the steps the world executes and a
            stop at full force from there, each car steering along its path; of two cars whose footprints would
            overlap, one brakes at full force now, or both, where that parts them
            (``plan.cooperative.ADMMPlanner._safe_stop``; ``admm``).
        parallel: ``batch`` (all groups in one batched solve) or ``process`` (a process pool: for ADMM one batched
            solve per worker over a share of the groups, for IPOPT one task per group; same plans either way);
            workers: pool size (0: the number of cores).
    """

    name: str = "admm"
    horizon: int = 15
    execute: int = 10
    v_ref: float = 10.0
    v_cruise: float = 5.0
    a_lat: float = 3.0
    a_dec: float = 2.0
    q: tuple[float, ...] = (1.0, 1.0, 0.0, 0.1)
    r: tuple[float, ...] = (10.0, 0.1)
    steer_reference: bool = True
    max_iter: int = 4
    tol: float = 1e-3
    window_back: int = 5
    window_size: int = 45
    grouping: str = "manhattan"
    grouping_margin: float = 19.5
    coupling: str = "typed"
    sigma: float = 0.05
    rho: float = 0.002
    admm_iters: int = 2
    min_outer: int = 5
    max_outer: int = 200
    slack_start: bool = True
    admm_tol: float = 1e-3
    collision_margin: float = 0.2
    tail_time: float = 2.4
    tail_decel: float = 5.0
    penalty_per_vehicle: float = 0.05
    penalty_offset: float = 0.0
    retry_offset: float = 0.16
    retry_work: int = 2400
    start_room_beside: bool = False
    stopping_room: bool = True
    stopping_room_joint: bool = False
    stopping_room_joint_speed: float = 3.0
    safe_stop: bool = False
    parallel: str = "batch"
    workers: int = 0


@dataclass(frozen=True)
class FleetConfig:
    """The fleet.

    Attributes:
        vehicles: number of CAVs.
        idle_policy: ``cruise`` (free vehicles drive random routes at ``v_cruise``) or ``park`` (they wait at the
            kerb, off the lane, until assigned).
        spawn_separation: distance between initial vehicle positions on the kerb lanes [m]; where the fleet does
            not fit that far apart it starts closer, down to a car length and a metre (on every driving lane at
            that), and past that one line says how many fit.
        junction_gate: a vehicle does not enter a junction where its path would cross that of a vehicle that is
            inside or arrived before it, or whose exit is blocked (``lmmcodrive.sim.junctions``); false: no gate.
        junction_pass: with the junction gate, a vehicle may cross the path of one granted before it where it would
            get to their conflict only 1.5 s after that one (at its speed now) has left it: a reservation of the
            conflict in time, not of the whole path through the junction (``lmmcodrive.sim.junctions``).
        junction_close: with the junction gate, two paths through a junction also conflict where two cars on them,
            heading along them, would be at a collision value ``l`` (the planner's, ``plan.collision``) below this
            anywhere: 0.4 is closer than two cars side by side in adjacent 3.5-m lanes (``l`` 0.47). None (the
            default): paths conflict only where they come within 3 m (docs/architecture.md, "Dense fleets").
        lane_change_gate: a vehicle starts a lane change only into a gap in the target lane, else it waits in its
            own lane at the change's start (``lmmcodrive.sim.lanechange``); false: changes start where routed.
        lane_change_give_up: a vehicle that has waited so long [s] before the same lane change, standing, is routed
            again another way if one is not much longer (``World._give_up_changes``); 0 (the default): it waits.
            20 s delivered more at 100 CAVs on Town10HD with more collisions (docs/architecture.md, "Dense fleets").
        backoff: once a knot of stalled cars has lasted 10 s, one of its cars that stands in another's way and
            has room behind it reverses a few metres and yields (``lmmcodrive.sim.backoff``); false: knots stay.
    """

    vehicles: int = 10
    idle_policy: str = "cruise"
    spawn_separation: float = 20.0
    junction_gate: bool = True
    junction_pass: bool = False
    junction_close: float | None = None
    lane_change_gate: bool = True
    lane_change_give_up: float = 0.0
    backoff: bool = True


@dataclass(frozen=True)
class DemandConfig:
    """Passenger demand (DESIGN §4).

    Attributes:
        request_points: number of roadside request points; points_seed: their seed (fixed per map).
        initial_requests: size of the first wave at t = 0.
        wave_interval: time between later waves [s]; wave_max: each wave has 0..wave_max requests.
        duration: no new requests after this time [s].
        min_trip: shortest route distance from origin to destination [m].
        point_separation: smallest distance between request points [m].
    """

    request_points: int = 40
    points_seed: int = 0
    initial_requests: int = 10
    wave_interval: float = 10.0
    wave_max: int = 5
    duration: float = 200.0
    min_trip: float = 100.0
    point_separation: float = 15.0


@dataclass(frozen=True)
class ScheduleConfig:
    """Scheduling.

    Attributes:
        period: T_s, time between dispatch decisions [s].
        pickup_radius: pick-up and drop-off happen within this distance of the point [m].
        methods: dispatchers compared by ``lmmcodrive compare`` (fcfs, df, hungarian).
    """

    period: float = 10.0
    pickup_radius: float = 5.0
    methods: tuple[str, ...] = ("fcfs", "df", "hungarian")


@dataclass(frozen=True)
class EpisodeConfig:
    """Episodes.

    Attributes:
        episodes: episode numbers; episode k uses seed k for demand and spawn positions.
        time_cap: an episode stops here even if requests are undelivered [s]; one shorter than
            ``DemandConfig.duration`` generates no demand past it, and is then another episode than the uncapped
            one of the same seed, not its first part (``sim.demand.generate_requests``).
    """

    episodes: tuple[int, ...] = (1, 2, 3, 4)
    time_cap: float = 600.0


@dataclass(frozen=True)
class RenderConfig:
    """Pictures of a run.

    Attributes:
        record: keep one frame per MPC round of every episode (``frames.npz``), for ``lmmcodrive render``.
        fig4_round: the second BEV of the paper's Fig. 4 pair shows the scene after this many MPC rounds.
        animation_size: side of animation frames [px]; fps: animation frames per second (one frame per round).
    """

    record: bool = True
    fig4_round: int = 20
    animation_size: int = 640
    fps: int = 10


@dataclass(frozen=True)
class LMMConfig:
    """The large multimodal model (``lmmcodrive.lmm``), called only by the ``lmm`` method and groupings.

    Attributes:
        base_url: an OpenAI-compatible endpoint (``.../v1``); None: ``$OPENAI_BASE_URL``, else OpenAI's.
        model: model name sent with each call.
        temperature, max_completion_tokens: sampling temperature and the answer's token cap per call.
        timeout: seconds per HTTP call; retries: further tries of a call that failed (timeouts, 429, 5xx,
            connection errors), after ``backoff * 2^k`` seconds with jitter, or the server's ``Retry-After``
            (at most ``backoff_max`` seconds).
        response_format: ``auto`` (a JSON schema, falling back to ``json_object`` and then plain text where the
            server refuses it), ``json_schema``, ``json_object`` or ``text``.
        image_size: side of the BEV sent [px]; detail: the image ``detail`` (``auto``, ``low``, ``high``).
        frame_margin, frame_min: each BEV is framed on the decision's subjects with this margin [m], and is at
            least ``frame_min`` metres wide; min_scale: subjects spread wider than ``image_size / min_scale``
            metres are split into tiles, one image each, at most ``max_images`` (``lmm.images``).
        max_failures: consecutive failed calls (retries spent) that open the circuit breaker; cooldown:
            simulated seconds it stays open (the fallback decides meanwhile).
        max_calls, max_tokens: spend guard per run (calls and total tokens; beyond them the fallback decides).
        prompt_budget: the most prompt tokens a question should take, images and few-shot examples included, as
            OpenAI counts them (4 characters of text a token, images by their tiles): a decision whose full text
            is longer takes the large-fleet form (``render.text``: a line per vehicle, the nearest free vehicles
            per request), and few-shot examples that would not fit are left out, the least similar first.
        group_every: MPC rounds between LMM grouping calls (the last partition is reused in between).
        latency: ``wait`` (the world waits for the answer, as in the paper) or ``simulated`` (the fleet drives on
            and the answer applies after its measured latency in simulated time).
        cache: record/replay cache file (None: ``lmm.sqlite`` in the user's cache directory);
            cache_mode: ``record`` (read through, store new answers), ``replay`` (never call the network) or
            ``off``.
    The API key is read from ``$OPENAI_API_KEY`` only, never from a config file.
    """

    base_url: str | None = None
    model: str = "gpt-4o"
    temperature: float = 0.0
    max_completion_tokens: int = 1024
    timeout: float = 60.0
    retries: int = 3
    backoff: float = 1.0
    backoff_max: float = 30.0
    response_format: str = "auto"
    image_size: int = 768
    detail: str = "auto"
    frame_margin: float = 25.0
    frame_min: float = 120.0
    min_scale: float = 1.6
    max_images: int = 6
    max_failures: int = 3
    cooldown: float = 60.0
    max_calls: int = 5000
    max_tokens: int = 20_000_000
    prompt_budget: int = 8000
    group_every: int = 1
    latency: str = "wait"
    cache: str | None = None
    cache_mode: str = "record"


@dataclass(frozen=True)
class MemoryConfig:
    """Memory, reflection and retrieval of the LMM (``lmmcodrive.lmm.memory``, DESIGN §8); used only where a
    model is asked.

    Attributes:
        path: the memory file (None: ``memory.sqlite`` in the user's cache directory); capacity: records kept
            (oldest unpinned evicted first).
        retrieval: embedder of the BEV for retrieval: ``layout`` (no weights), ``swin`` (``swin_model``, local only)
            or ``off`` (no few-shot turns, nothing remembered); top_k: examples per question.
        outcome_window: a grouping's outcome counts collisions and the smallest distance this many seconds after.
        reflect: ask the model to reflect on each collision; reflect_window: seconds of BEV frames before it, at
            most ``reflect_frames`` of them; pin_lessons, pin_seeded: such records are never evicted.
    """

    path: str | None = None
    capacity: int = 1000
    retrieval: str = "layout"
    top_k: int = 2
    swin_model: str | None = None
    outcome_window: float = 5.0
    reflect: bool = True
    reflect_window: float = 5.0
    reflect_frames: int = 4
    pin_lessons: bool = True
    pin_seeded: bool = True


@dataclass(frozen=True)
class ExperimentConfig:
    """Everything a run needs; each field is one subsystem."""

    map: MapConfig = field(default_factory=MapConfig)
    routing: RoutingConfig = field(default_factory=RoutingConfig)
    preview: PreviewConfig = field(default_factory=PreviewConfig)
    vehicle: VehicleConfig = field(default_factory=VehicleConfig)
    planner: PlannerConfig = field(default_factory=PlannerConfig)
    fleet: FleetConfig = field(default_factory=FleetConfig)
    demand: DemandConfig = field(default_factory=DemandConfig)
    schedule: ScheduleConfig = field(default_factory=ScheduleConfig)
    episode: EpisodeConfig = field(default_factory=EpisodeConfig)
    render: RenderConfig = field(default_factory=RenderConfig)
    lmm: LMMConfig = field(default_factory=LMMConfig)
    memory: MemoryConfig = field(default_factory=MemoryConfig)


@dataclass(frozen=True)
class WorldConfig:
    """The sections of the experiment config the world reads (and nothing else: no model, memory or rendering)."""

    vehicle: VehicleConfig
    planner: PlannerConfig
    fleet: FleetConfig
    routing: RoutingConfig
    schedule: ScheduleConfig
    episode: EpisodeConfig

    @classmethod
    def of(cls, config: ExperimentConfig) -> WorldConfig:
        return cls(config.vehicle, config.planner, config.fleet, config.routing, config.schedule, config.episode)


_LIST_KEYS = {"schedule.methods", "episode.episodes"}  # list settings; a grid cell holds one value


def apply_values(base: ExperimentConfig, values: dict[str, Any]) -> ExperimentConfig:
    """``base`` with the values of dotted keys (a grid cell's axis values, e.g. ``{"fleet.vehicles": 50}``); a key
    of a list setting (``schedule.methods``, ``episode.episodes``) takes one value."""
    nested: dict = {}
    for key, value in values.items():
        if key in _LIST_KEYS:
            value = [value]
        node = nested
        *parents, leaf = key.split(".")
        for p in parents:
            node = node.setdefault(p, {})
        node[leaf] = value
    return apply_overrides(base, nested)


def parse_episodes(text: str) -> tuple[int, ...]:
    """Episode numbers from ``1,2,5``, ``101-110`` or both (``1-4,9``); ``ConfigError`` for anything else, for
    negative numbers (episode numbers are seeds) and for none."""
    out: list[int] = []
    try:
        for part in (p.strip() for p in text.split(",")):
            if not part:
                continue
            if "-" in part[1:]:
                lo, hi = (int(x) for x in part.split("-", 1))
                if hi < lo:
                    raise ValueError
                out.extend(range(lo, hi + 1))
            else:
                out.append(int(part))
    except ValueError:
        raise ConfigError(f"expected e.g. 1,2,3 or 1-20 or 1-4,9, got {text!r}") from None
    if any(e < 0 for e in out):
        raise ConfigError(f"episode numbers are seeds, 0 or more; got {text!r}")
    if not out:
        raise ConfigError("name at least one episode")
    return tuple(out)


def check_ranges(config: ExperimentConfig) -> None:
    """``check_range`` of every setting of ``config`` (one built in code, not read through ``apply_overrides``)."""
    for section in dataclasses.fields(config):
        part = getattr(config, section.name)
        for f in dataclasses.fields(part):
            check_range(f"{section.name}.{f.name}", getattr(part, f.name))


def to_dict(config: Any) -> dict[str, Any]:
    """The config as plain nested dicts (for YAML/JSON)."""
    return dataclasses.asdict(config)


def _check_value(value: Any, annotation: Any, path: str) -> Any:
    origin = typing.get_origin(annotation)
    if origin in (typing.Union, types.UnionType):
        for option in typing.get_args(annotation):
            if option is type(None):  # None where None is allowed; any other value must be one of the others
                if value is None:
                    return None
                continue
            try:
                return _check_value(value, option, path)
            except ConfigError:
                continue
        raise ConfigError(f"{path}: {value!r} is not of type {annotation}")
    if origin in (tuple, list):
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{path}: expected a list, got {value!r}")
        args = [a for a in typing.get_args(annotation) if a is not Ellipsis]
        item = args[0] if args else Any
        return tuple(_check_value(v, item, f"{path}[{i}]") for i, v in enumerate(value))
    if annotation is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{path}: expected a number, got {value!r}")
        if not math.isfinite(value):
            raise ConfigError(f"{path}: must be a finite number, got {value!r}")
        return float(value)
    if annotation is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{path}: expected an integer, got {value!r}")
        return value
    if annotation in (str, bool) and not isinstance(value, annotation):
        raise ConfigError(f"{path}: expected {annotation.__name__}, got {value!r}")
    return value


@functools.cache
def _fields(cls: type) -> tuple[dict[str, Any], frozenset[str]]:
    """The type hints and field names of a config dataclass (``get_type_hints`` is slow; grids call this a lot)."""
    return typing.get_type_hints(cls), frozenset(f.name for f in dataclasses.fields(cls))


def apply_overrides(config: T, overrides: dict[str, Any] | None, path: str = "", _key: str = "") -> T:
    """A copy of ``config`` with ``overrides`` (nested mapping) applied; strict about keys, types and ranges.
    ``path`` prefixes the dotted paths in messages (``base`` for an experiment file's base)."""
    if not overrides:
        return config
    if not isinstance(overrides, dict):
        raise ConfigError(f"{path or '<root>'}: expected a mapping, got {overrides!r}")
    hints, names = _fields(type(config))
    changes: dict[str, Any] = {}
    for key, value in overrides.items():
        dotted = f"{path}.{key}" if path else str(key)
        setting = f"{_key}.{key}" if _key else str(key)
        if key not in names:
            raise ConfigError(f"{dotted}: unknown key; known: {', '.join(sorted(names))}")
        current = getattr(config, key)
        if dataclasses.is_dataclass(current):
            changes[key] = apply_overrides(current, value, dotted, setting)
        else:
            changes[key] = _check_value(value, hints[key], dotted)
            try:
                check_range(setting, changes[key])
            except ConfigError as exc:
                raise ConfigError(str(exc).replace(setting, dotted, 1)) from None
    return dataclasses.replace(config, **changes)


def load_config(path: str | Path | None = None, overrides: dict[str, Any] | None = None) -> ExperimentConfig:
    """Defaults, then the YAML file at ``path`` (if any), then ``overrides`` (e.g. from CLI flags)."""
    config = ExperimentConfig()
    if path is not None:
        path = Path(path)
        data = read_yaml(path, "config file")
        try:
            config = apply_overrides(config, data or {})
        except ConfigError as exc:
            raise ConfigError(f"{path}: {exc}") from None
    return apply_overrides(config, overrides)
