"""The batched pymunk parking simulator behind ParkingEnv and the gymnasium env.

Pure NumPy + pymunk (no torch), one pymunk ``Space`` per sub-env so sub-envs are independent
and a sub-env's trajectory does not depend on its neighbours.

How the car moves. A kinematic bicycle (``dynamics.plan_substeps``) gives the commanded
body velocity and yaw rate each physics sub-step. The dynamic car body is tied to a kinematic
*control body* by a pivot joint and a gear joint with no position bias and bounded force (the
"tank" pattern of pymunk's examples), so the contact solver, not our code, decides how far the
car may move into a wall. While the car touches nothing we also write the command straight
into the car's velocity, which makes free motion an exact explicit-Euler bicycle step (the
``KinematicBicycleModel`` oracle repeats it); once a contact begins only the joints push, and
the speed state is read back from the body so a car that hits a wall stops.

Contact depth. Chipmunk finds a contact only after it has moved the car, so a whole physics
sub-step's travel (6 cm at 3 m/s) could end up inside an obstacle. The sub-step in which a
contact begins is undone and replayed in slices of at most ``CONTACT_SLICE`` (1 cm), and while
the car touches something every sub-step is sliced the same way; free motion is untouched.
Deepest overlap over ~1,000 randomised crash trials: about 1 cm at 3 and 5 m/s (tested < 1.5 cm).

The hot loop calls the Chipmunk functions that pymunk's own ``Body.velocity`` /
``Space.step`` wrap (``pymunk._chipmunk.lib``): the Python wrappers cost more than the physics
here (about 1 us per attribute), and we use none of the extra bookkeeping ``Space.step`` does
(adding/removing bodies during callbacks, post-step callbacks). pymunk is pinned to 7.x.
"""

from __future__ import annotations

import math
import operator
from dataclasses import dataclass, field

import numpy as np
import pymunk
from pymunk._chipmunk import lib as chipmunk

from torchrl_park.envs.dynamics import (
    CarDynamics,
    DynamicsRandomization,
    advance_speed,
    plan_substeps,
)
from torchrl_park.envs.geometry import box_corners
from torchrl_park.envs.scenarios import Layout, build_layout, check_car_fits, get_scenario

EGO = 1
OBSTACLE = 2
CONTACT_SLICE = 0.01
"""Longest move (m) of the physics step in which a contact begins (see ``_refine_first_contact``)."""
PARAM_NAMES = ("wheelbase", "max_steering", "steering_gain", "max_acceleration", "max_speed",
               "max_reverse_speed", "drag", "rolling_resistance", "actuation_lag")


@dataclass(frozen=True)
class RewardConfig:
    """Dense goal reward ``-(sum_i w_i |s_i - g_i|)^power`` plus a collision penalty.

    The shape is highway-env's parking reward; the weights are in metre / m/s units (highway-env
    weights [1, .3, 0, 0, .02, .02] act on positions divided by 100). Unlike highway-env the
    velocity carries a small weight, because strict success needs the car to stop.
    """

    weights: tuple[float, ...] = (0.01, 0.01, 0.002, 0.002, 0.02, 0.02)
    """Weights on |x|, |y|, |vx|, |vy|, |cos h|, |sin h| errors to the goal."""
    power: float = 0.5
    """Exponent p of the weighted L1 error (p < 1 sharpens the reward near the goal)."""
    collision_penalty: float = 5.0
    """Subtracted from the reward on every step the car is crashed."""

    def __post_init__(self):
        if len(self.weights) != 6 or not all(math.isfinite(w) and w >= 0 for w in self.weights):
            raise ValueError(f"RewardConfig.weights must be 6 finite non-negative numbers, got {self.weights!r}")
        if not (math.isfinite(self.power) and self.power > 0):
            raise ValueError(f"RewardConfig.power must be > 0, got {self.power!r}")
        if not (math.isfinite(self.collision_penalty) and self.collision_penalty >= 0):
            raise ValueError(f"RewardConfig.collision_penalty must be >= 0, got {self.collision_penalty!r}")


@dataclass(frozen=True)
class SuccessCriterion:
    """Strict parking success: whole footprint in the slot, heading and speed small."""

    max_heading_error_deg: float = 10.0
    """|heading - goal heading| bound (degrees); the goal heading is nose-in for bays."""
    max_speed: float = 0.2
    """Speed bound (m/s)."""

    def __call__(self, car: np.ndarray, speed: np.ndarray, slot: np.ndarray) -> np.ndarray:
        """``car`` and ``slot`` are boxes [..., 6]; ``speed`` the signed speed [...]."""
        # Relative heading and the car centre in the slot frame.
        cos_d = car[..., 4] * slot[..., 4] + car[..., 5] * slot[..., 5]
        sin_d = car[..., 5] * slot[..., 4] - car[..., 4] * slot[..., 5]
        dx, dy = car[..., 0] - slot[..., 0], car[..., 1] - slot[..., 1]
        along = dx * slot[..., 4] + dy * slot[..., 5]
        across = dy * slot[..., 4] - dx * slot[..., 5]
        # A rectangle lies inside another iff its extent along each of the other's axes does.
        reach_along = car[..., 2] * np.abs(cos_d) + car[..., 3] * np.abs(sin_d)
        reach_across = car[..., 2] * np.abs(sin_d) + car[..., 3] * np.abs(cos_d)
        inside = (np.abs(along) + reach_along <= slot[..., 2]) & (
            np.abs(across) + reach_across <= slot[..., 3])
        aligned = cos_d >= math.cos(math.radians(self.max_heading_error_deg))
        return inside & aligned & (np.abs(speed) <= self.max_speed)


@dataclass(frozen=True)
class ParkingConfig:
    """Everything that defines a ParkingEnv besides its batch size, seed and device."""

    scenario: str = "perpendicular"
    """Layout name: one of ``torchrl_park.envs.scenarios.SCENARIOS``."""
    slot_clearance: float | None = None
    """Difficulty knob: free space (m) around the car in the target slot; None = scenario default."""
    dynamics: CarDynamics = field(default_factory=CarDynamics)
    """Nominal car parameters."""
    randomization: DynamicsRandomization = field(default_factory=DynamicsRandomization)
    """Optional per-episode ranges for the dynamics parameters."""
    policy_frequency: float = 10.0
    """Decisions per second (Hz)."""
    physics_substeps: int = 5
    """pymunk steps per decision."""
    max_episode_steps: int = 300
    """Time limit in decisions; reaching it truncates the episode."""
    terminate_on_collision: bool = True
    """End the episode (as a failure) at the first contact; if False the car keeps going."""
    terminate_on_success: bool = True
    """End the episode when the strict success test passes."""
    reward: RewardConfig = field(default_factory=RewardConfig)
    """Reward shape and weights."""
    success: SuccessCriterion = field(default_factory=SuccessCriterion)
    """Strict success thresholds."""
    range_sensor_rays: int = 0
    """Number of range-sensor rays around the car (0 = no ``range`` key)."""
    range_sensor_max: float = 20.0
    """Range-sensor reach (m)."""
    max_obstacles: int | None = None
    """Rows of the padded ``obstacles`` key; None = the scenario's capacity."""
    expose_car: bool = False
    """Privileged: write the episode's true car (``car_params``, the ``PARAM_NAMES`` fields) into
    every observation, for oracle baselines told the true car. Off for every honest method."""

    def __post_init__(self):
        spec = get_scenario(self.scenario)
        clearance = spec.default_clearance if self.slot_clearance is None else self.slot_clearance
        if not (math.isfinite(clearance) and spec.min_clearance <= clearance <= 3.0):
            raise ValueError(
                f"slot_clearance for scenario {self.scenario!r} must be in "
                f"[{spec.min_clearance}, 3.0] m, got {self.slot_clearance!r}"
            )
        if not (math.isfinite(self.policy_frequency) and 0 < self.policy_frequency <= 100):
            raise ValueError(f"policy_frequency must be in (0, 100] Hz, got {self.policy_frequency!r}")
        if not (isinstance(self.physics_substeps, int) and 1 <= self.physics_substeps <= 100):
            raise ValueError(f"physics_substeps must be an int in [1, 100], got {self.physics_substeps!r}")
        # Keep each sub-step's motion well below the thinnest obstacle (pillars).
        step = max(self.dynamics.max_speed, self.dynamics.max_reverse_speed) / (
            self.policy_frequency * self.physics_substeps)
        if step > 0.1:
            raise ValueError(
                f"physics_substeps={self.physics_substeps} at {self.policy_frequency} Hz moves the car "
                f"{step:.2f} m per sub-step at top speed (limit 0.1 m): raise physics_substeps"
            )
        if not isinstance(self.expose_car, bool):
            raise TypeError(f"expose_car must be a bool, got {type(self.expose_car).__name__}")
        if not (isinstance(self.max_episode_steps, int) and self.max_episode_steps >= 1):
            raise ValueError(f"max_episode_steps must be an int >= 1, got {self.max_episode_steps!r}")
        if not (isinstance(self.range_sensor_rays, int) and 0 <= self.range_sensor_rays <= 360):
            raise ValueError(f"range_sensor_rays must be an int in [0, 360], got {self.range_sensor_rays!r}")
        if isinstance(self.range_sensor_max, bool) or not isinstance(self.range_sensor_max, (int, float)) \
                or not (math.isfinite(self.range_sensor_max) and self.range_sensor_max > 0):
            # inf would make every ray miss and the observation all-inf.
            raise ValueError(f"range_sensor_max must be a finite number of metres > 0, got "
                             f"{self.range_sensor_max!r}")
        check_car_fits(self.scenario, clearance, self.dynamics)
        capacity = spec.max_obstacles(clearance, self.dynamics)
        if self.max_obstacles is not None and not (
                isinstance(self.max_obstacles, int) and self.max_obstacles >= capacity):
            raise ValueError(
                f"max_obstacles must be an int >= {capacity} (the capacity of scenario "
                f"{self.scenario!r}), got {self.max_obstacles!r}"
            )

    @property
    def dt(self) -> float:
        return 1.0 / self.policy_frequency

    @property
    def obstacle_rows(self) -> int:
        spec = get_scenario(self.scenario)
        clearance = spec.default_clearance if self.slot_clearance is None else self.slot_clearance
        return self.max_obstacles or spec.max_obstacles(clearance, self.dynamics)


class _World:
    """One sub-env: its pymunk space, car, control body and contact bookkeeping."""

    def __init__(self, layout: Layout, car: CarDynamics):
        self.layout = layout
        self.contacts = 0
        self.crashed = False
        space = pymunk.Space()
        space.collision_slop = 0.005  # metres of allowed overlap (default 0.1 is a whole kerb)
        space.iterations = 20
        static = []
        for corners in box_corners(layout.all_obstacles).tolist():
            shape = pymunk.Poly(space.static_body, corners)
            shape.collision_type = OBSTACLE
            shape.friction = 0.8
            static.append(shape)
        space.add(*static)
        x, y, heading = layout.start
        body = pymunk.Body(car.mass, pymunk.moment_for_box(car.mass, (car.length, car.width)))
        body.position = (float(x), float(y))
        body.angle = float(heading)
        shape = pymunk.Poly.create_box(body, (car.length, car.width))
        shape.collision_type = EGO
        shape.friction = 0.8
        control = pymunk.Body(body_type=pymunk.Body.KINEMATIC)
        control.position = body.position
        control.angle = body.angle
        pivot = pymunk.PivotJoint(control, body, (0, 0), (0, 0))
        pivot.max_bias = 0.0
        gear = pymunk.GearJoint(control, body, 0.0, 1.0)
        gear.max_bias = 0.0
        # The joints only act while the car touches something (``engage``); in free motion the
        # car's velocity is written directly and the control body need not follow.
        self._joint_forces = ((pivot._constraint, car.mass * 4 * car.max_acceleration),
                              (gear._constraint, 4 * car.mass * car.length ** 2))
        pivot.max_force = gear.max_force = 0.0
        self.engaged = False
        space.add(body, shape, control, pivot, gear)
        space.on_collision(EGO, OBSTACLE, begin=self._begin, separate=self._separate)
        self.space, self.body, self.shape, self.control = space, body, shape, control
        # Raw Chipmunk handles for the hot loop (see the module docstring).
        self.space_ptr, self.body_ptr, self.control_ptr = space._space, body._body, control._body
        self.ray_filter = pymunk.ShapeFilter(group=1)
        shape.filter = self.ray_filter

    def engage(self, on: bool) -> None:
        for constraint, force in self._joint_forces:
            chipmunk.cpConstraintSetMaxForce(constraint, force if on else 0.0)
        self.engaged = on

    def _begin(self, arbiter, space, data):
        self.contacts += 1
        self.crashed = True

    def _separate(self, arbiter, space, data):
        self.contacts -= 1


def check_seed(seed, name: str = "seed", allow_none: bool = True) -> int | None:
    """None or an int >= 0 (NumPy ints and integer tensors too), else a ValueError naming
    ``name``: NumPy's own message for a negative seed does not say which argument it was."""
    if seed is None and allow_none:
        return None
    try:
        if isinstance(seed, bool):
            raise TypeError
        value = operator.index(seed)  # not floats or strings
    except TypeError:
        value = None
    if value is None or value < 0:
        allowed = "an int >= 0 or None" if allow_none else "an int >= 0"
        raise ValueError(f"{name} must be {allowed}, got {seed!r}")
    return value


class ParkingSimulator:
    """B independent parking worlds stepped together; NumPy arrays in and out."""

    def __init__(self, config: ParkingConfig, num_envs: int, seed: int | None = None):
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        self.config = config
        self.num_envs = num_envs
        self.obstacle_rows = config.obstacle_rows
        self.worlds: list[_World | None] = [None] * num_envs
        self.seed(seed)
        b = num_envs
        self.speed = np.zeros(b)
        self.accel = np.zeros(b)
        self.steer = np.zeros(b)
        self.steps = np.zeros(b, dtype=np.int64)
        self.params = {name: np.full(b, float(getattr(config.dynamics, name))) for name in PARAM_NAMES}
        self.pose = np.zeros((b, 3))
        self.velocity = np.zeros((b, 2))
        self.obstacles = np.zeros((b, self.obstacle_rows, 6))
        self.obstacles_mask = np.zeros((b, self.obstacle_rows), dtype=bool)
        self.goal_slot = np.zeros((b, 6))
        self.crashed = np.zeros(b, dtype=bool)
        self.success = np.zeros(b, dtype=bool)
        self._observation = np.zeros((b, 6))
        self._goal = np.zeros((b, 6))
        self._reward_weights = np.asarray(config.reward.weights, dtype=float)
        if config.range_sensor_rays:
            angles = np.linspace(0, 2 * math.pi, config.range_sensor_rays, endpoint=False)
            self._ray_directions = np.stack([np.cos(angles), np.sin(angles)], -1)

    def seed(self, seed: int | None) -> None:
        """One NumPy generator per sub-env, spawned from ``seed`` (None = fresh entropy)."""
        seed = check_seed(seed)
        children = np.random.SeedSequence(seed).spawn(self.num_envs)
        self.rngs = [np.random.default_rng(child) for child in children]

    def seed_sub_envs(self, seeds) -> None:
        """Seed sub-env j with ``seeds[j]`` so it draws what an unbatched sim seeded so draws.

        Lets a batch of evaluation episodes reproduce episode-by-episode unbatched runs.
        """
        seeds = [check_seed(s, f"seeds[{j}]", allow_none=False) for j, s in enumerate(seeds)]
        if len(seeds) != self.num_envs:
            raise ValueError(f"seeds has {len(seeds)} entries for {self.num_envs} sub-envs")
        self.rngs = [np.random.default_rng(np.random.SeedSequence(s).spawn(1)[0]) for s in seeds]

    # ------------------------------------------------------------------ reset
    def reset(self, mask: np.ndarray | None = None, layouts: dict[int, Layout] | None = None) -> None:
        """Start new episodes in the sub-envs selected by ``mask`` (all when None).

        ``layouts`` maps sub-env indices to hand-made ``Layout``s to use instead of drawing one
        (tests and custom scenes); their obstacles must fit in ``obstacle_rows``.
        """
        indices = range(self.num_envs) if mask is None else np.flatnonzero(mask)
        cfg = self.config
        layouts = layouts or {}
        for i in indices:
            rng = self.rngs[i]
            car = cfg.randomization.sample(cfg.dynamics, rng)
            if i in layouts:
                layout = layouts[i]
                if len(layout.all_obstacles) > self.obstacle_rows:
                    raise ValueError(f"layout for sub-env {i} has {len(layout.all_obstacles)} "
                                     f"obstacles; obstacles has {self.obstacle_rows} rows")
            else:
                layout = build_layout(cfg.scenario, rng, cfg.slot_clearance, car)
            self.worlds[i] = _World(layout, car)
            for name in PARAM_NAMES:
                self.params[name][i] = getattr(car, name)
            boxes = layout.all_obstacles
            self.obstacles[i] = 0.0
            self.obstacles[i, : len(boxes)] = boxes
            self.obstacles_mask[i] = False
            self.obstacles_mask[i, : len(boxes)] = True
            self.goal_slot[i] = layout.goal_slot
            slot = layout.goal_slot
            self._goal[i] = (slot[0], slot[1], 0.0, 0.0, slot[4], slot[5])
            self.pose[i] = layout.start
            self.velocity[i] = 0.0
            self.speed[i] = self.accel[i] = self.steer[i] = 0.0
            self.steps[i] = 0
            self.crashed[i] = False
            self.success[i] = False
        self._update_observation()

    # ------------------------------------------------------------------- step
    def step(self, action: np.ndarray) -> None:
        """Advance every sub-env by one decision with ``action`` [B, 2], already clipped."""
        n = self.config.physics_substeps
        dt = self.config.dt / n
        plan = plan_substeps(self.speed, self.accel, self.steer, action, self.params, dt, n)
        # Free motion: heading_k = heading_{k-1} + omega_k dt, the same float additions
        # Chipmunk makes, so the commanded velocities can be laid out for every sub-step.
        omega = plan.speed * plan.yaw_per_speed
        heading = np.cumsum(np.concatenate([self.pose[None, :, 2], omega * dt]), axis=0)
        direction = heading[:-1] + plan.beta
        vx = (plan.speed * np.cos(direction)).T.tolist()
        vy = (plan.speed * np.sin(direction)).T.tolist()
        omega_list = omega.T.tolist()
        final_speed = plan.speed[-1].copy()
        for i, world in enumerate(self.worlds):
            cvx, cvy, cw = vx[i], vy[i], omega_list[i]
            body, space = world.body_ptr, world.space_ptr
            for k in range(n):
                if world.contacts:
                    final_speed[i] = self._contact_substeps(i, world, plan, k, dt)
                    break
                if world.engaged:
                    world.engage(False)
                chipmunk.cpBodySetVelocity(body, (cvx[k], cvy[k]))
                chipmunk.cpBodySetAngularVelocity(body, cw[k])
                chipmunk.cpSpaceStep(space, dt)
                if world.contacts:
                    self._refine_first_contact(world, cvx[k], cvy[k], cw[k], dt)
            p = chipmunk.cpBodyGetPosition(world.body_ptr)
            v = chipmunk.cpBodyGetVelocity(world.body_ptr)
            self.pose[i] = (p.x, p.y, chipmunk.cpBodyGetAngle(world.body_ptr))
            self.velocity[i] = (v.x, v.y)
            self.crashed[i] = world.crashed
        self.speed, self.accel, self.steer = final_speed, plan.accel[-1].copy(), plan.steer[-1].copy()
        self.steps += 1
        self._update_observation()
        self.success = self.config.success(self.ego_box(), self.speed, self.goal_slot)

    @staticmethod
    def _refine_first_contact(world: _World, vx: float, vy: float, omega: float, dt: float) -> None:
        """Redo the free sub-step in which a contact began, in slices of <= ``CONTACT_SLICE`` m.

        Chipmunk detects contact after it has moved the car, so a car arriving at speed v sinks
        up to ``v * dt`` into the obstacle before the solver can act (6 cm at 3 m/s and 50 Hz
        physics). Moving the car back along the velocity it was given and replaying the sub-step
        in short slices finds the contact within one slice; from there the joints drive it, as
        in ``_contact_substeps``. Free motion is untouched: this runs once per new contact.
        """
        body, space = world.body_ptr, world.space_ptr
        p = chipmunk.cpBodyGetPosition(body)
        chipmunk.cpBodySetPosition(body, (p.x - vx * dt, p.y - vy * dt))
        chipmunk.cpBodySetAngle(body, chipmunk.cpBodyGetAngle(body) - omega * dt)
        slices = max(1, math.ceil(math.hypot(vx, vy) * dt / CONTACT_SLICE))
        h = dt / slices
        for j in range(slices):
            # Slice 0 starts from the pose before the contact: the count there is stale.
            if j and world.contacts:
                if not world.engaged:
                    world.engage(True)
                chipmunk.cpBodySetVelocity(world.control_ptr, (vx, vy))
                chipmunk.cpBodySetAngularVelocity(world.control_ptr, omega)
            else:
                chipmunk.cpBodySetVelocity(body, (vx, vy))
                chipmunk.cpBodySetAngularVelocity(body, omega)
            chipmunk.cpSpaceStep(space, h)

    def _contact_substeps(self, i: int, world: _World, plan, start: int, dt: float) -> float:
        """Sub-steps ``start..`` of sub-env ``i`` once it touches something; returns its speed.

        Only the joints push the car now, and the speed state follows the body, so pushing
        against a wall does not wind the speed up.
        """
        params = {name: values[i] for name, values in self.params.items()}
        speed = plan.speed[start - 1, i] if start else self.speed[i]
        if not world.engaged:
            world.engage(True)
        for k in range(start, self.config.physics_substeps):
            heading = chipmunk.cpBodyGetAngle(world.body_ptr)
            direction = heading + plan.beta[k, i]
            if world.contacts:
                v = chipmunk.cpBodyGetVelocity(world.body_ptr)
                speed = v.x * math.cos(direction) + v.y * math.sin(direction)
            speed = float(advance_speed(speed, plan.accel[k, i], params, dt))
            omega = speed * plan.yaw_per_speed[k, i]
            velocity = (speed * math.cos(direction), speed * math.sin(direction))
            chipmunk.cpBodySetVelocity(world.control_ptr, velocity)
            chipmunk.cpBodySetAngularVelocity(world.control_ptr, omega)
            # Around obstacles the step is sliced too (<= CONTACT_SLICE m of motion each), so
            # a car that bounces off and comes back, or slides into a second obstacle, does not
            # sink a whole sub-step's travel into it. Only contact episodes pay for this.
            slices = max(1, math.ceil(abs(speed) * dt / CONTACT_SLICE))
            for _ in range(slices):
                if not world.contacts:
                    chipmunk.cpBodySetVelocity(world.body_ptr, velocity)
                    chipmunk.cpBodySetAngularVelocity(world.body_ptr, omega)
                chipmunk.cpSpaceStep(world.space_ptr, dt / slices)
        return speed

    # ---------------------------------------------------------------- queries
    def _update_observation(self) -> None:
        obs = self._observation
        obs[:, :2] = self.pose[:, :2]
        obs[:, 2:4] = self.velocity
        obs[:, 4] = np.cos(self.pose[:, 2])
        obs[:, 5] = np.sin(self.pose[:, 2])

    def ego_box(self) -> np.ndarray:
        """The ego footprint as boxes [B, 6]."""
        car = self.config.dynamics
        box = np.empty((self.num_envs, 6))
        box[:, :2] = self._observation[:, :2]
        box[:, 2] = car.length / 2
        box[:, 3] = car.width / 2
        box[:, 4:] = self._observation[:, 4:]
        return box

    def footprint(self) -> np.ndarray:
        """Ego corners [B, 4, 2]."""
        return box_corners(self.ego_box())

    def observation(self) -> np.ndarray:
        """Ego state [B, 6]: x, y, vx, vy, cos h, sin h (the pymunk body's pose and velocity)."""
        return self._observation.copy()

    def desired_goal(self) -> np.ndarray:
        """Goal state [B, 6]: the slot centre and heading, at rest."""
        return self._goal.copy()

    def reward(self, observation: np.ndarray | None = None, goal: np.ndarray | None = None) -> np.ndarray:
        """Reward [B] for the current step (or for the given observation/goal arrays)."""
        cfg = self.config.reward
        observation = self._observation if observation is None else observation
        goal = self._goal if goal is None else goal
        error = np.abs(observation - goal) @ self._reward_weights
        return -np.power(error, cfg.power) - cfg.collision_penalty * self.crashed

    def ranges(self) -> np.ndarray:
        """Range-sensor distances [B, N] (m): pymunk segment queries from the car centre."""
        cfg = self.config
        out = np.full((self.num_envs, cfg.range_sensor_rays), cfg.range_sensor_max)
        for i, world in enumerate(self.worlds):
            start = world.body.position
            for k, (dx, dy) in enumerate(self._ray_directions):
                end = (start.x + dx * cfg.range_sensor_max, start.y + dy * cfg.range_sensor_max)
                hit = world.space.segment_query_first(start, end, 0.0, world.ray_filter)
                if hit is not None:
                    out[i, k] = hit.alpha * cfg.range_sensor_max
        return out

    def terminated(self) -> np.ndarray:
        cfg = self.config
        return (self.crashed & cfg.terminate_on_collision) | (self.success & cfg.terminate_on_success)

    def truncated(self, terminated: np.ndarray | None = None) -> np.ndarray:
        terminated = self.terminated() if terminated is None else terminated
        return (self.steps >= self.config.max_episode_steps) & ~terminated
