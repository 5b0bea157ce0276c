"""``rs+tracker``: an OMPL Reeds-Shepp path in the observed lot, tracked by pure pursuit.

Which point the path is for. Both simulators reference the car at the centre of its footprint
with a kinematic bicycle whose centre of mass sits half-way along the wheelbase
(``beta = atan(tan(delta) / 2)``, yaw rate ``v cos(beta) tan(delta) / wheelbase``; see
``torchrl_park.models.bicycle`` and, for highway-env, ``torchrl_park.models.highway_vehicle``
whose ``speed sin(beta) / (length / 2)`` is the same law with wheelbase = length). The rear
axle, ``wheelbase / 2`` behind the centre, then moves exactly along the heading with
curvature ``tan(delta) / wheelbase``: a Reeds-Shepp car of turning radius
``wheelbase / tan(max_steering)`` (4.0 m for ParkingEnv's nominal car, 5.0 m for
highway-env's). Paths are planned for the rear axle (with a radius a little larger than the
minimum, so the tracker keeps steering headroom) and checked with the whole footprint.

Planning: ``og.BITstar`` (or ``og.RRTstar``) over ``ob.ReedsSheppStateSpace``, bounds from
the obstacles' extent, state validity = the footprint (with a margin) overlaps no obstacle
box (``torchrl_park.envs.geometry.boxes_overlap``), a fixed time budget per plan, OMPL's RNG
seeded per plan for reproducibility. The path is then re-checked densely (every 2 cm).

Tracking: the path is cut at its cusps into forward / reverse segments; pure pursuit on the
rear axle (the same steering law holds in reverse), a speed profile that comes to rest at
every cusp and at the goal, a P controller with drag compensation on the speed. The car
replans when it deviates from the path beyond a threshold or stops short of the goal; when no
path is found it brakes with straight wheels and sets ``planner_fallback``.

The module also holds what ``torchrl_park.baselines.nmpc`` shares with it: ``VehicleSpec``
(the nominal car as the baselines see it) and the per-row key handling of
``_RowPolicyBase``. ``ompl`` is imported only when a planner is built.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from torchrl_park import contract as K
from torchrl_park.envs.dynamics import CarDynamics
from torchrl_park.envs.geometry import box_corners, boxes_overlap, points_in_box, wrap_angle

__all__ = [
    "PlannedPath",
    "ReedsSheppConfig",
    "ReedsSheppPlanner",
    "ReedsSheppTrackerPolicy",
    "VehicleSpec",
    "require_ompl",
]


# --------------------------------------------------------------------------------------------
# the nominal car, as both baselines see it


@dataclass(frozen=True)
class VehicleSpec:
    """Geometry and kinematic-bicycle constants of the nominal car (SI units).

    Build it with :meth:`from_car` from a ``CarDynamics`` (ParkingEnv) or a
    ``HighwayVehicleParams`` (highway-env's parking-v0).
    """

    length: float
    width: float
    wheelbase: float
    max_steering: float
    max_acceleration: float
    max_speed: float
    max_reverse_speed: float
    drag: float
    dt: float
    """Seconds per decision."""
    substeps: int
    """Integration sub-steps per decision."""
    highway_order: bool = False
    """highway-env's update order (position -> heading -> speed, no drag) instead of
    ParkingEnv's (speed -> position -> heading)."""

    @classmethod
    def from_car(cls, car=None, dt: float | None = None) -> VehicleSpec:
        car = CarDynamics() if car is None else car
        if isinstance(car, CarDynamics):
            dt = 0.1 if dt is None else float(dt)
            return cls(length=car.length, width=car.width, wheelbase=car.wheelbase,
                       max_steering=car.max_steering, max_acceleration=car.max_acceleration,
                       max_speed=car.max_speed, max_reverse_speed=car.max_reverse_speed,
                       drag=car.drag, dt=dt, substeps=5)
        # HighwayVehicleParams (duck-typed so highway-env stays an optional import)
        if all(hasattr(car, name) for name in ("length", "max_steering", "policy_frequency",
                                               "simulation_frequency")):
            period = 1.0 / car.policy_frequency
            if dt is not None and abs(float(dt) - period) > 1e-9:
                raise ValueError(f"dt={dt} disagrees with the car's policy_frequency "
                                 f"({car.policy_frequency} Hz)")
            return cls(length=car.length, width=2.0, wheelbase=car.length,
                       max_steering=car.max_steering, max_acceleration=car.max_acceleration,
                       max_speed=car.max_speed, max_reverse_speed=car.max_speed, drag=0.0,
                       dt=period, substeps=car.simulation_frequency // car.policy_frequency,
                       highway_order=True)
        raise TypeError(f"car must be a CarDynamics or HighwayVehicleParams, got {type(car).__name__}")

    @property
    def min_turning_radius(self) -> float:
        """Turning radius of the rear axle at full lock (m)."""
        return self.wheelbase / math.tan(self.max_steering)

    def rear_from_centre(self, x, y, heading):
        half = 0.5 * self.wheelbase
        return x - half * np.cos(heading), y - half * np.sin(heading)

    def centre_from_rear(self, x, y, heading):
        half = 0.5 * self.wheelbase
        return x + half * np.cos(heading), y + half * np.sin(heading)

    def footprint(self, x, y, heading, centre: bool = True) -> np.ndarray:
        """Footprint boxes ``[..., 6]`` of poses given at the centre (or at the rear axle)."""
        x, y, heading = np.broadcast_arrays(*(np.asarray(v, dtype=np.float64) for v in (x, y, heading)))
        if not centre:
            x, y = self.centre_from_rear(x, y, heading)
        return np.stack([x, y, np.full_like(x, 0.5 * self.length), np.full_like(x, 0.5 * self.width),
                         np.cos(heading), np.sin(heading)], axis=-1)

    def brake(self, speed: float) -> np.ndarray:
        """Brake towards standstill with straight wheels (the fallback action)."""
        accel = float(np.clip(-speed / (self.max_acceleration * self.dt), -1.0, 1.0))
        return np.array([accel, 0.0])


def pose_and_speed(observation: np.ndarray) -> tuple[float, float, float, float]:
    """``x, y, heading, signed speed`` of one observation row (either env's convention)."""
    x, y, vx, vy, c, s = (float(v) for v in observation[:6])
    speed = math.hypot(vx, vy)
    if vx * c + vy * s < 0:
        speed = -speed
    return x, y, math.atan2(s, c), speed


def lot_obstacles(obstacles: np.ndarray | None, mask: np.ndarray | None) -> np.ndarray:
    if obstacles is None:
        return np.zeros((0, K.BOX_DIM))
    obstacles = np.asarray(obstacles, dtype=np.float64).reshape(-1, K.BOX_DIM)
    if mask is not None:
        obstacles = obstacles[np.asarray(mask, dtype=bool).reshape(-1)]
    return obstacles[np.isfinite(obstacles).all(-1)]


# --------------------------------------------------------------------------------------------
# per-row key handling shared by the baselines


class _RowPolicyBase(TensorDictModuleBase):
    """Reads the contract keys row by row (``[B, ...]`` or unbatched), writes ``action``,
    ``planning_ms`` (wall time of that row's decision) and ``planner_fallback``.

    Subclasses keep one state object per row (``_new_row_state``) and implement
    ``_decide(row, state, obs, goal, slot, obstacles) -> (action [2], fallback)``. A row's
    state is dropped by ``reset()``, when its ``desired_goal`` changes, or when the batch size
    changes without ``keep_rows``.
    """

    def __init__(self):
        super().__init__()
        self.in_keys = [K.OBSERVATION, K.DESIRED_GOAL, K.GOAL_SLOT, K.OBSTACLES, K.OBSTACLES_MASK]
        self.out_keys = [K.ACTION, K.PLANNING_MS, K.PLANNER_FALLBACK]
        self._rows: list = []
        self._goals: list = []
        self.last_error: Exception | None = None

    def _new_row_state(self):
        raise NotImplementedError

    def _decide(self, row: int, state, obs, goal, slot, obstacles) -> tuple[np.ndarray, bool]:
        raise NotImplementedError

    def reset(self) -> None:
        """Forget every row's path / warm start (called before each batch of episodes)."""
        self._rows, self._goals = [], []

    def keep_rows(self, index) -> None:
        """Keep the state of rows ``index`` only, in that order (finished episodes dropped)."""
        index = [int(i) for i in torch.as_tensor(index).reshape(-1).tolist()]
        if self._rows:
            self._rows = [self._rows[i] for i in index]
            self._goals = [self._goals[i] for i in index]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        obs_t, goal_t = K.observation_and_goal(tensordict)
        batch = obs_t.shape[:-1]
        flat = int(math.prod(batch))
        obs = obs_t.detach().reshape(flat, K.STATE_DIM).cpu().double().numpy()
        goal = goal_t.detach().reshape(flat, K.STATE_DIM).cpu().double().numpy()
        slot_t = tensordict.get(K.GOAL_SLOT, None)
        slot = None if slot_t is None else slot_t.detach().reshape(flat, K.BOX_DIM).cpu().double().numpy()
        obst_t = tensordict.get(K.OBSTACLES, None)
        mask_t = tensordict.get(K.OBSTACLES_MASK, None)
        obst = None if obst_t is None else obst_t.detach().reshape(flat, -1, K.BOX_DIM).cpu().double().numpy()
        mask = None if mask_t is None else mask_t.detach().reshape(flat, -1).cpu().numpy()
        if len(self._rows) != flat:
            self._rows = [self._new_row_state() for _ in range(flat)]
            self._goals = [None] * flat
        actions = np.zeros((flat, K.ACTION_DIM))
        fallback = np.zeros(flat, dtype=bool)
        elapsed = np.zeros(flat)
        for i in range(flat):
            start = time.perf_counter()
            if self._goals[i] is None or np.abs(self._goals[i] - goal[i]).max() > 1e-6:
                self._rows[i] = self._new_row_state()
                self._goals[i] = goal[i].copy()
            obstacles = lot_obstacles(None if obst is None else obst[i], None if mask is None else mask[i])
            try:
                action, failed = self._decide(i, self._rows[i], obs[i], goal[i],
                                              None if slot is None else slot[i], obstacles)
            except Exception as exc:  # noqa: BLE001 - a baseline must never take the evaluation down
                self.last_error = exc  # kept for debugging; the row brakes and is flagged
                action, failed = None, True
            if action is None or not np.isfinite(action).all():
                action, failed = self.spec.brake(pose_and_speed(np.nan_to_num(obs[i]))[3]), True
            actions[i] = np.clip(action, -1.0, 1.0)
            fallback[i] = failed
            elapsed[i] = (time.perf_counter() - start) * 1e3
        device = tensordict.device or obs_t.device
        tensordict.set(K.ACTION, torch.as_tensor(actions, dtype=torch.float32, device=device)
                       .reshape(*batch, K.ACTION_DIM))
        tensordict.set(K.PLANNING_MS, torch.as_tensor(elapsed, dtype=torch.float32, device=device)
                       .reshape(*batch, 1))
        tensordict.set(K.PLANNER_FALLBACK, torch.as_tensor(fallback, device=device).reshape(*batch, 1))
        return tensordict


# --------------------------------------------------------------------------------------------
# planner


def require_ompl():
    """Import OMPL's Python bindings, with the install line when they are missing."""
    try:
        from ompl import base as ob
        from ompl import geometric as og
        from ompl import util as ou
    except ImportError as exc:  # pragma: no cover - depends on the install
        raise ImportError('rs+tracker needs OMPL: pip install "ompl>=2.0,<3"') from exc
    return ob, og, ou


@dataclass(frozen=True)
class ReedsSheppConfig:
    """Planner and tracker settings of ``rs+tracker``."""

    planner: str = "rrtstar"
    """``"rrtstar"`` (og.RRTstar, which refines for the whole budget) or ``"bitstar"``
    (og.BITstar; it returns its first solution, typically within 0.1 s, but the OMPL 2.0.1
    wheels' BIT* segfaults inside ``solve()`` on some perpendicular lots -- reproducibly on one
    lot of the first 30 evaluation episodes -- so it is not the default)."""
    planning_time: float = 1.0
    """OMPL time budget per plan (s); RRT* keeps improving the path until it runs out."""
    radius_factor: float = 1.15
    """Planned turning radius / the car's minimum (> 1 leaves the tracker steering headroom)."""
    margin: float = 0.1
    """Clearance between the footprint and any obstacle box demanded by the planner (m)."""
    min_margin: float = 0.02
    """When the start or goal pose is invalid with ``margin``, the margin is halved down to this."""
    check_resolution: float = 0.1
    """OMPL's motion-validation step (m of state-space distance)."""
    dense_step: float = 0.02
    """Spacing of the dense path the tracker follows and the final collision check uses (m)."""
    staging_distance: float | None = None
    """Staging pose this far out of the slot along the goal heading, when the straight drive in
    from it is free (see ``ReedsSheppPlanner.plan``); None = car length + 1.5 m, 0 = off."""
    seed: int = 0
    """OMPL RNG seed (each plan is seeded with seed + the plan's index in the episode)."""
    cruise_speed: float = 2.0
    """Speed cap forward (m/s); also limited by the car's max_speed."""
    reverse_speed: float = 1.5
    """Speed cap in reverse (m/s); RRT* / BIT* minimise length whatever the direction, so
    long reverse legs happen and a slow reverse runs into the time limit."""
    decel: float = 0.8
    """Deceleration of the stopping profile towards cusps and the goal (m/s^2)."""
    speed_gain: float = 4.0
    """P gain of the speed loop (1/s)."""
    lookahead_min: float = 1.0
    """Pure-pursuit look-ahead at standstill (m)."""
    lookahead_gain: float = 0.5
    """Extra look-ahead per m/s of speed (s)."""
    lookahead_max: float = 4.0
    """Largest look-ahead (m)."""
    replan_distance: float = 0.3
    """Replan when the rear axle is this far from the path (m)."""
    replan_heading_deg: float = 30.0
    """... or its heading this far from the path's (deg)."""
    arrive_tolerance: float = 0.15
    """A segment is done when the car is at rest within this distance of its end (m)."""
    goal_tolerance: float = 0.3
    """Without a ``goal_slot``: at rest at the end of the path but farther than this from the
    goal centre, replan (m). With one, the footprint must lie inside the slot."""
    park_heading_deg: float = 5.0
    """At rest at the end of the path with a larger heading error: replan (deg)."""
    relax: bool = False
    """When no path is found, try once more at the car's minimum turning radius with half the
    margin. Off by default: it finds paths into the tightest parallel slots, but the tracker
    has no steering headroom left on them and touched the neighbours in 6 of 20 tuning
    episodes (vs 1 of 20 without)."""
    max_plans: int = 8
    """Plans per episode at most (first plan included); then the car brakes (fallback)."""
    retry_every: int = 10
    """Decisions between planning attempts after a failed one."""

    def __post_init__(self):
        if self.planner not in ("rrtstar", "bitstar"):
            raise ValueError(f"ReedsSheppConfig.planner must be 'rrtstar' or 'bitstar', got {self.planner!r}")
        positive = ("planning_time", "radius_factor", "check_resolution", "dense_step", "cruise_speed",
                    "reverse_speed", "decel", "speed_gain", "lookahead_min", "lookahead_max",
                    "replan_distance", "replan_heading_deg", "arrive_tolerance", "goal_tolerance")
        for name in positive:
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"ReedsSheppConfig.{name} must be finite and > 0, got {value!r}")
        if self.radius_factor < 1.0:
            raise ValueError("ReedsSheppConfig.radius_factor must be >= 1 (the car cannot turn tighter)")
        if not 0 <= self.min_margin <= self.margin:
            raise ValueError("ReedsSheppConfig needs 0 <= min_margin <= margin")
        if self.max_plans < 1 or self.retry_every < 1:
            raise ValueError("ReedsSheppConfig.max_plans and retry_every must be >= 1")


@dataclass
class PlannedPath:
    """A dense Reeds-Shepp path of the rear axle, cut into constant-direction segments."""

    rear: np.ndarray
    """``[P, 3]`` rear-axle poses ``x, y, heading``."""
    direction: np.ndarray
    """``[P]`` +1 forward / -1 reverse (the direction of travel *into* each point; point 0
    takes point 1's)."""
    segments: list[tuple[int, int]]
    """Inclusive index ranges ``(first, last)``; consecutive segments share their cusp point."""
    margin: float
    """Clearance the path was checked with (m)."""
    planning_ms: float

    def centre(self, spec: VehicleSpec) -> np.ndarray:
        """``[P, 3]`` footprint-centre poses."""
        x, y = spec.centre_from_rear(self.rear[:, 0], self.rear[:, 1], self.rear[:, 2])
        return np.stack([x, y, self.rear[:, 2]], axis=-1)


def path_collides(spec: VehicleSpec, rear_poses: np.ndarray, obstacles: np.ndarray, margin: float = 0.0) -> np.ndarray:
    """``[P]`` whether each rear-axle pose's footprint comes within ``margin`` of an obstacle."""
    if obstacles.shape[0] == 0 or rear_poses.shape[0] == 0:
        return np.zeros(rear_poses.shape[0], dtype=bool)
    boxes = spec.footprint(rear_poses[:, 0], rear_poses[:, 1], rear_poses[:, 2], centre=False)
    return boxes_overlap(boxes[:, None, :], obstacles[None, :, :], margin).any(-1)


class FootprintChecker:
    """Whether the footprint at one pose clears every obstacle box by ``margin``.

    The same separating-axis test as ``torchrl_park.envs.geometry.boxes_overlap`` (which
    checks whole paths here and is the reference in the tests), with the obstacles' corners,
    axes and projections computed once per lot and a bounding-circle cull: OMPL calls it once
    per state, ~10x faster than the general broadcast version.
    """

    def __init__(self, spec: VehicleSpec, obstacles: np.ndarray, margin: float):
        self.spec = spec
        self.margin = float(margin)
        self.obstacles = np.asarray(obstacles, dtype=np.float64).reshape(-1, K.BOX_DIM)
        obst = self.obstacles
        self.corners = box_corners(obst)  # [M, 4, 2]
        self.axes = np.stack([obst[:, 4:6], np.stack([-obst[:, 5], obst[:, 4]], -1)], axis=1)  # [M, 2, 2]
        proj = np.einsum("mkd,mad->mak", self.corners, self.axes)  # [M, 2, 4]
        self.lo, self.hi = proj.min(-1), proj.max(-1)  # [M, 2]
        self.half = np.array([0.5 * spec.length, 0.5 * spec.width])
        self.reach = math.hypot(*self.half) + np.hypot(obst[:, 2], obst[:, 3]) + self.margin
        # plain-float rows for the per-state loop (NumPy's per-call overhead dominates there)
        self._rows = [(float(o[0]), float(o[1]), float(r) ** 2, self.axes[i].tolist(), self.lo[i].tolist(),
                       self.hi[i].tolist(), [tuple(p) for p in self.corners[i].tolist()])
                      for i, (o, r) in enumerate(zip(obst, self.reach, strict=True))]

    def free_rear(self, x: float, y: float, heading: float) -> bool:
        half = 0.5 * self.spec.wheelbase
        c, s = math.cos(heading), math.sin(heading)
        return self.free(x + half * c, y + half * s, c, s)

    def free(self, cx: float, cy: float, c: float, s: float) -> bool:
        m = self.margin
        hl, hw = float(self.half[0]), float(self.half[1])
        corners = None
        for ox, oy, reach, axes, lo, hi, ocorners in self._rows:
            if (ox - cx) ** 2 + (oy - cy) ** 2 > reach:
                continue
            if corners is None:
                ax, ay, bx, by = hl * c, hl * s, -hw * s, hw * c
                corners = ((cx + ax + bx, cy + ay + by), (cx - ax + bx, cy - ay + by),
                           (cx - ax - bx, cy - ay - by), (cx + ax - bx, cy + ay - by))
                car_axes = ((c, s, c * cx + s * cy, hl), (-s, c, -s * cx + c * cy, hw))
            separated = False
            for (ux, uy), a_lo, a_hi in zip(axes, lo, hi, strict=True):
                p = [ux * px + uy * py for px, py in corners]
                if max(p) + m < a_lo or a_hi + m < min(p):
                    separated = True
                    break
            if not separated:
                for ux, uy, centre, extent in car_axes:
                    p = [ux * px + uy * py for px, py in ocorners]
                    if max(p) + m < centre - extent or centre + extent + m < min(p):
                        separated = True
                        break
            if not separated:
                return False
        return True


class ReedsSheppPlanner:
    """Collision-free Reeds-Shepp paths of the footprint centre's car in a lot of boxes."""

    def __init__(self, spec: VehicleSpec, config: ReedsSheppConfig | None = None):
        self.spec = spec
        self.config = config or ReedsSheppConfig()
        self.radius = self.config.radius_factor * spec.min_turning_radius
        require_ompl()

    def _valid(self, obstacles: np.ndarray, margin: float):
        checker = FootprintChecker(self.spec, obstacles, margin)

        def valid(state) -> bool:
            return checker.free_rear(state.getX(), state.getY(), state.getYaw())

        return valid

    def _bounds(self, obstacles: np.ndarray, start: np.ndarray, goal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        points = [start[None, :2], goal[None, :2]]
        if obstacles.shape[0]:
            points.append(box_corners(obstacles).reshape(-1, 2))
        points = np.concatenate(points)
        pad = 0.5 * self.spec.length + 1.0
        return points.min(0) - pad, points.max(0) + pad

    def plan(self, start_centre, goal_centre, obstacles: np.ndarray, attempt: int = 0) -> PlannedPath | None:
        """A path from the centre pose ``start_centre`` (x, y, heading) to ``goal_centre``, or
        None when none was found within the time budget (or start / goal are in collision).

        When the goal can be reached by a straight drive in from a staging pose outside the
        slot (``staging_distance`` along the goal heading, either way), OMPL plans to the
        staging pose and the straight is appended: a bay is then an easy goal for RRT* (its
        goal bias rarely lands a collision-free curve in a 0.45 m-clearance slot). Otherwise
        (a parallel slot, say) OMPL plans to the goal itself.
        """
        cfg, spec = self.config, self.spec
        t0 = time.perf_counter()
        start = np.array([*spec.rear_from_centre(*start_centre), start_centre[2]], dtype=np.float64)
        goal = np.array([*spec.rear_from_centre(*goal_centre), goal_centre[2]], dtype=np.float64)
        obstacles = np.asarray(obstacles, dtype=np.float64).reshape(-1, K.BOX_DIM)
        margin = cfg.margin
        while path_collides(spec, np.stack([start, goal]), obstacles, margin).any():
            if margin <= cfg.min_margin:
                return None
            margin = max(0.5 * margin, cfg.min_margin)
        rear = None
        tail = self._straight_in(start, goal, obstacles, margin)
        if tail is not None:
            head = self._solve(start, tail[0], obstacles, margin, attempt)
            if head is not None:
                rear = np.concatenate([head, tail[1:]])
        if rear is None:
            rear = self._solve(start, goal, obstacles, margin, attempt)
        if rear is None and cfg.relax:
            # a tight slot (parallel): full lock and half the margin, one more budget
            rear = self._solve(start, goal, obstacles, 0.5 * margin, attempt, radius=self.spec.min_turning_radius)
            margin = 0.5 * margin
        if rear is None or path_collides(spec, rear, obstacles, 0.0).any():
            return None  # none found, or discretisation let something through: refuse, not crash
        out = _segment(rear)
        out.margin = margin
        out.planning_ms = (time.perf_counter() - t0) * 1e3
        return out

    def _straight_in(self, start, goal, obstacles, margin) -> np.ndarray | None:
        """Dense straight ``[P, 3]`` from a free staging pose to the goal, or None."""
        cfg, spec = self.config, self.spec
        distance = cfg.staging_distance if cfg.staging_distance is not None else spec.length + 1.5
        if distance <= 0 or math.hypot(*(start[:2] - goal[:2])) < distance:
            return None
        c, s = math.cos(goal[2]), math.sin(goal[2])
        n = int(math.ceil(distance / cfg.dense_step)) + 1
        for sign in (-1.0, 1.0):  # drive in forward (staging behind the goal), then in reverse
            t = np.linspace(sign * distance, 0.0, n)
            line = np.stack([goal[0] + t * c, goal[1] + t * s, np.full(n, goal[2])], axis=-1)
            if not path_collides(spec, line, obstacles, margin).any():
                return line
        return None

    def _solve(self, start, goal, obstacles, margin, attempt, radius: float | None = None) -> np.ndarray | None:
        """OMPL's dense rear-axle path ``[P, 3]`` from ``start`` to ``goal``, or None."""
        ob, og, ou = require_ompl()
        cfg = self.config
        ou.setLogLevel(ou.LogLevel.LOG_NONE)
        ou.RNG.setSeed(int(cfg.seed + attempt) % (2**31 - 2) + 1)
        space = ob.ReedsSheppStateSpace(self.radius if radius is None else float(radius))
        lo, hi = self._bounds(obstacles, start, goal)
        bounds = ob.RealVectorBounds(2)
        bounds.setLow(0, float(lo[0]))
        bounds.setLow(1, float(lo[1]))
        bounds.setHigh(0, float(hi[0]))
        bounds.setHigh(1, float(hi[1]))
        space.setBounds(bounds)
        setup = og.SimpleSetup(space)
        checker = self._valid(obstacles, margin)  # kept referenced while OMPL calls it
        setup.setStateValidityChecker(checker)
        info = setup.getSpaceInformation()
        info.setStateValidityCheckingResolution(min(cfg.check_resolution / space.getMaximumExtent(), 0.5))
        s_state, g_state = space.allocState(), space.allocState()
        for state, pose in ((s_state, start), (g_state, goal)):
            state.setX(float(pose[0]))
            state.setY(float(pose[1]))
            state.setYaw(float(wrap_angle(pose[2])))
        setup.setStartAndGoalStates(s_state, g_state, 1e-3)
        planner = og.BITstar(info) if cfg.planner == "bitstar" else og.RRTstar(info)
        setup.setPlanner(planner)
        setup.solve(float(cfg.planning_time))
        if not setup.haveExactSolutionPath():
            return None
        path = setup.getSolutionPath()
        path.interpolate(max(int(math.ceil(path.length() / cfg.dense_step)) + 1, 2))
        rear = np.array([[st.getX(), st.getY(), st.getYaw()]
                         for st in (path.getState(i) for i in range(path.getStateCount()))])
        rear[-1] = goal  # the exact end pose (the goal region is 1e-3 wide)
        return rear


def _segment(rear: np.ndarray) -> PlannedPath:
    """Cut a dense rear-axle path at its cusps (where the direction of travel flips)."""
    n = rear.shape[0]
    step = np.diff(rear[:, :2], axis=0)
    along = step[:, 0] * np.cos(rear[1:, 2]) + step[:, 1] * np.sin(rear[1:, 2])
    travel = np.sign(along)  # [P-1], direction from point i to i+1
    for i in range(travel.size):  # zero-length steps (duplicate states) keep the previous one
        if travel[i] == 0:
            travel[i] = travel[i - 1] if i else 1.0
    if travel.size and travel[0] == 0:
        travel[0] = 1.0
    direction = np.concatenate([travel[:1], travel]) if travel.size else np.ones(n)
    segments, first = [], 0
    for i in range(1, n - 1):
        if travel[i] != travel[i - 1]:  # cusp at point i
            segments.append((first, i))
            first = i
    segments.append((first, n - 1))
    return PlannedPath(rear=rear, direction=direction, segments=segments, margin=0.0, planning_ms=0.0)


# --------------------------------------------------------------------------------------------
# tracker policy


@dataclass
class _TrackState:
    path: PlannedPath | None = None
    segment: int = 0
    index: int = 0
    plans: int = 0
    wait: int = 0
    arrived: bool = False
    steer: float = 0.0
    """The last steering command (held while the car still rolls against a new segment)."""


class ReedsSheppTrackerPolicy(_RowPolicyBase):
    """``rs+tracker``: plan a Reeds-Shepp path with OMPL, track it with pure pursuit.

    Args:
        dynamics: the nominal car, a ``CarDynamics`` (ParkingEnv) or ``HighwayVehicleParams``
            (highway-env parking-v0); None = ``CarDynamics()``. The policy never sees the
            perturbed car of a mismatch run.
        dt: seconds per decision (ParkingEnv's ``config.dt``); for ``HighwayVehicleParams`` it
            comes from the params.
        config: planner / tracker settings.

    Per-row state (the path, the segment being tracked, how many plans this episode) follows
    ``keep_rows`` and is dropped by ``reset()`` and when a row's goal changes.
    """

    def __init__(self, dynamics=None, dt: float | None = None, config: ReedsSheppConfig | None = None):
        super().__init__()
        self.spec = VehicleSpec.from_car(dynamics, dt)
        self.config = config or ReedsSheppConfig()
        self.planner = ReedsSheppPlanner(self.spec, self.config)

    def _new_row_state(self):
        return _TrackState()

    def _replan(self, state: _TrackState, pose, goal_pose, obstacles) -> bool:
        state.path, state.segment, state.index, state.arrived = None, 0, 0, False
        if state.plans >= self.config.max_plans:
            return False
        state.plans += 1
        path = self.planner.plan(pose, goal_pose, obstacles, attempt=state.plans - 1)
        state.wait = 0 if path is not None else self.config.retry_every
        state.path = path
        return path is not None

    def _parked(self, x, y, heading, goal_pose, slot) -> bool:
        """At rest here, would the car count as parked? The footprint inside the goal slot with
        the heading within ``park_heading_deg`` (within ``goal_tolerance`` of the goal centre
        when there is no slot)."""
        cfg = self.config
        if abs(float(wrap_angle(heading - goal_pose[2]))) > math.radians(cfg.park_heading_deg):
            return False
        if slot is None:
            return math.hypot(x - goal_pose[0], y - goal_pose[1]) <= cfg.goal_tolerance
        corners = box_corners(self.spec.footprint(x, y, heading))
        return bool(points_in_box(corners, np.asarray(slot, dtype=np.float64)).all())

    def _decide(self, row, state: _TrackState, obs, goal, slot, obstacles, depth: int = 0):
        cfg, spec = self.config, self.spec
        x, y, heading, speed = pose_and_speed(obs)
        gx, gy, _, _, gc, gs = (float(v) for v in goal[:6])
        goal_pose = (gx, gy, math.atan2(gs, gc))
        if depth > 4 + len(state.path.segments if state.path is not None else ()):
            return spec.brake(speed), True
        if state.path is None:
            if state.wait > 0:
                state.wait -= 1
                return spec.brake(speed), True
            if not self._replan(state, (x, y, heading), goal_pose, obstacles):
                return spec.brake(speed), True
        path = state.path
        rx, ry = spec.rear_from_centre(x, y, heading)
        if state.arrived:
            at_goal = self._parked(x, y, heading, goal_pose, slot)
            if at_goal or abs(speed) > 0.05 or state.plans >= cfg.max_plans:
                return spec.brake(speed), False
            # at rest, short of the goal: plan the last bit again
            if not self._replan(state, (x, y, heading), goal_pose, obstacles):
                return spec.brake(speed), True
            return self._decide(row, state, obs, goal, slot, obstacles, depth + 1)
        first, last = path.segments[state.segment]
        direction = float(path.direction[last])
        # progress: the nearest point in a window ahead on the current segment
        window = slice(state.index, min(last, state.index + 200) + 1)
        pts = path.rear[window]
        dist = np.hypot(pts[:, 0] - rx, pts[:, 1] - ry)
        k = int(np.argmin(dist))
        state.index = window.start + k
        deviation = float(dist[k])
        heading_error = abs(float(wrap_angle(heading - path.rear[state.index, 2])))
        if deviation > cfg.replan_distance or heading_error > math.radians(cfg.replan_heading_deg):
            if not self._replan(state, (x, y, heading), goal_pose, obstacles):
                return spec.brake(speed), True
            return self._decide(row, state, obs, goal, slot, obstacles, depth + 1)
        end = path.rear[last]
        to_end = (end[0] - rx) * math.cos(end[2]) + (end[1] - ry) * math.sin(end[2])
        remaining = max(direction * to_end, 0.0)
        if remaining <= cfg.arrive_tolerance and abs(speed) < 0.03:
            if state.segment + 1 < len(path.segments):
                state.segment += 1
                state.index = path.segments[state.segment][0]
                return self._decide(row, state, obs, goal, slot, obstacles, depth + 1)
            state.arrived = True
            return spec.brake(speed), False
        # pure pursuit on the rear axle (the same steering law forward and in reverse)
        lookahead = float(np.clip(cfg.lookahead_min + cfg.lookahead_gain * abs(speed),
                                  cfg.lookahead_min, cfg.lookahead_max))
        seg = path.rear[state.index:last + 1]
        d = np.hypot(seg[:, 0] - rx, seg[:, 1] - ry)
        beyond = np.nonzero(d >= lookahead)[0]
        if beyond.size:
            tx, ty = seg[beyond[0], 0], seg[beyond[0], 1]
        else:  # near the segment's end: aim along its end tangent, in the direction of travel
            extra = max(lookahead - float(np.hypot(end[0] - rx, end[1] - ry)), 0.0)
            tx = end[0] + direction * extra * math.cos(end[2])
            ty = end[1] + direction * extra * math.sin(end[2])
        dx, dy = tx - rx, ty - ry
        lateral = -dx * math.sin(heading) + dy * math.cos(heading)
        steer = math.atan(2.0 * spec.wheelbase * lateral / max(dx * dx + dy * dy, 1e-6))
        steer_action = float(np.clip(steer / spec.max_steering, -1.0, 1.0))
        # speed profile: cruise, then come to rest at the segment's end (a cusp or the goal)
        cap = (min(cfg.cruise_speed, spec.max_speed) if direction > 0
               else min(cfg.reverse_speed, spec.max_reverse_speed))
        stopping = math.sqrt(2.0 * cfg.decel * remaining)
        v_ref = direction * min(cap, stopping)
        feedforward = -direction * cfg.decel if stopping < cap else 0.0
        if direction * speed < -0.02:  # still rolling the other way (after a cusp): stop first,
            v_ref, feedforward = 0.0, 0.0  # with the wheels where they were (no swing of the nose)
            steer_action = state.steer
        state.steer = steer_action
        error = v_ref - speed
        accel = cfg.speed_gain * error + feedforward
        # never overshoot the reference within one decision
        bound = abs(error) / spec.dt
        accel = float(np.clip(accel, -bound, bound)) + spec.drag * speed
        return np.array([accel / spec.max_acceleration, steer_action]), False
