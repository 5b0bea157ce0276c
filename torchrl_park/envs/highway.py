"""highway-env ``parking-v0`` as a TorchRL ``EnvBase`` speaking the torchrl_park key contract.

Why a custom ``EnvBase`` rather than ``GymWrapper``: highway-env's own observation is
normalised (``[x/100, y/100, vx/5, vy/5, cos h, sin h]``), omits the walls and parked cars, and
is built through pandas four times per step (observation, reward, termination, info), which is
about 80% of a step. This env owns the gymnasium env, advances its simulation itself and reads
the ego, goal and obstacles straight from the vehicle state, in metres and m/s, so every world
model, planner and logger of ours runs on it unchanged.

The env is unbatched (``batch_size=()``); batch it with ``SerialEnv`` / ``ParallelEnv``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Any

import gymnasium
import highway_env  # noqa: F401  (registers parking-v0)
import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Binary, Bounded, Composite, Unbounded
from torchrl.envs import EnvBase

from torchrl_park import contract as K
from torchrl_park.envs.geometry import box_corners
from torchrl_park.envs.simulator import SuccessCriterion, check_seed

HIGHWAY_SCALES = np.array([100.0, 100.0, 5.0, 5.0, 1.0, 1.0])
"""highway-env's normalisation of the ego/goal vector (``parking-v0`` default config)."""
PARKING_SPOTS = 28
"""Spots highway-env's parking lot creates (14 lanes on each side)."""
MAX_PARKED = PARKING_SPOTS - 2
"""The ego's own spot and the goal spot are never occupied by parked cars."""
IS_SUCCESS_STRICT = K.IS_SUCCESS_STRICT
"""Key of ParkingEnv's strict criterion reported on highway-env for honest comparisons."""


# ----------------------------------------------------------------------------------------------
# Strict success criterion (shared with ParkingEnv so results on both envs are comparable)
# ----------------------------------------------------------------------------------------------
def strict_parking_success(observation: torch.Tensor, desired_goal: torch.Tensor,
                           goal_slot: torch.Tensor, car_half_length: float, car_half_width: float,
                           criterion: SuccessCriterion | None = None) -> torch.Tensor:
    """ParkingEnv's strict test on contract tensors: footprint in the slot, heading, speed.

    The batched torch twin of ``SuccessCriterion.__call__`` (NumPy, what the envs use), for
    scoring stored rollouts and datasets. Any batch shape: ``observation``/``desired_goal``/
    ``goal_slot`` are ``[..., 6]`` (metres); returns bool ``[...]``. NumPy input is accepted.
    """
    criterion = criterion or SuccessCriterion()
    observation = torch.as_tensor(observation)
    desired_goal = torch.as_tensor(desired_goal, dtype=observation.dtype)
    goal_slot = torch.as_tensor(goal_slot, dtype=observation.dtype)
    car = torch.cat([
        observation[..., 0:2],
        torch.full_like(observation[..., 0:1], car_half_length),
        torch.full_like(observation[..., 0:1], car_half_width),
        observation[..., 4:6],
    ], dim=-1)
    corners = torch.as_tensor(box_corners(car.numpy())) - goal_slot[..., None, 0:2]  # [..., 4, 2] from the slot centre
    cos, sin = goal_slot[..., None, 4], goal_slot[..., None, 5]
    along = corners[..., 0] * cos + corners[..., 1] * sin
    across = -corners[..., 0] * sin + corners[..., 1] * cos
    inside = ((along.abs() <= goal_slot[..., None, 2])
              & (across.abs() <= goal_slot[..., None, 3])).all(dim=-1)
    # Heading error through atan2 of the cross/dot products: no wrap-around issue.
    cross = observation[..., 4] * desired_goal[..., 5] - observation[..., 5] * desired_goal[..., 4]
    dot = observation[..., 4] * desired_goal[..., 4] + observation[..., 5] * desired_goal[..., 5]
    heading_ok = torch.atan2(cross, dot).abs() <= math.radians(criterion.max_heading_error_deg)
    speed_ok = torch.linalg.vector_norm(observation[..., 2:4], dim=-1) <= criterion.max_speed
    return inside & heading_ok & speed_ok


# ----------------------------------------------------------------------------------------------
# Config
# ----------------------------------------------------------------------------------------------
OWN_KEYS = ("end_on_strict_success",)
"""``HighwayParkingConfig`` fields that are the adapter's, not highway-env's."""


@dataclass(frozen=True)
class HighwayParkingConfig:
    """The part of highway-env's ``parking-v0`` config we pass through and rely on.

    Other highway-env keys are refused rather than passed silently: the observation, action
    and reward definitions are what our fast path and the contract assume.
    """

    vehicles_count: int = 0
    """Parked cars placed in random free spots (0..26; more are silently capped by highway-env,
    so we refuse them)."""
    add_walls: bool = True
    """The four walls around the 70 m x 42 m lot."""
    duration: float = 100.0
    """Episode length in *seconds* (highway-env's unit): 100 s at 5 Hz = 500 steps. highway-env
    accumulates ``time += 1/policy_frequency`` in floats, so some values give one step more
    (2 s at 5 Hz = 11 steps, 20 s at 5 Hz = 101); we keep its count exactly."""
    policy_frequency: int = 5
    """Decisions per second (Hz)."""
    simulation_frequency: int = 15
    """Physics steps per second (Hz); must be a multiple of policy_frequency."""
    end_on_strict_success: bool = False
    """Keep the episode running past highway-env's loose success (reward > -0.12, which passes
    a car 2 m from the spot centre at 3 m/s) until ParkingEnv's strict test passes, the car
    crashes or the time limit truncates (not a highway-env key: ours)."""

    def __post_init__(self):
        if isinstance(self.vehicles_count, bool) or not isinstance(self.vehicles_count, int) \
                or not 0 <= self.vehicles_count <= MAX_PARKED:
            raise ValueError(f"HighwayParkingConfig.vehicles_count must be an int in "
                             f"[0, {MAX_PARKED}], got {self.vehicles_count!r}")
        if not isinstance(self.end_on_strict_success, bool):
            raise ValueError(f"HighwayParkingConfig.end_on_strict_success must be True or False, got "
                             f"{self.end_on_strict_success!r}")
        if not isinstance(self.add_walls, bool):
            raise ValueError(f"HighwayParkingConfig.add_walls must be True or False, got "
                             f"{self.add_walls!r}")
        if isinstance(self.duration, bool) or not isinstance(self.duration, (int, float)) \
                or not (math.isfinite(self.duration) and self.duration > 0):
            raise ValueError(f"HighwayParkingConfig.duration must be a finite number of seconds "
                             f"> 0, got {self.duration!r}")
        for name in ("policy_frequency", "simulation_frequency"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value <= 0:
                raise ValueError(f"HighwayParkingConfig.{name} must be a positive int (Hz), "
                                 f"got {value!r}")
        if self.simulation_frequency % self.policy_frequency:
            raise ValueError(
                f"HighwayParkingConfig.simulation_frequency ({self.simulation_frequency}) must be "
                f"a multiple of policy_frequency ({self.policy_frequency})")

    @classmethod
    def from_dict(cls, config: dict[str, Any]) -> HighwayParkingConfig:
        allowed = [f.name for f in fields(cls)]
        unknown = sorted(set(config) - set(allowed))
        if unknown:
            raise ValueError(f"unknown highway-env config key(s) {unknown}; allowed: {allowed}")
        return cls(**config)

    def to_highway(self) -> dict[str, Any]:
        """The highway-env config keys (without ours, ``OWN_KEYS``)."""
        return {f.name: getattr(self, f.name) for f in fields(self) if f.name not in OWN_KEYS}


# ----------------------------------------------------------------------------------------------
# Reading the highway-env state
# ----------------------------------------------------------------------------------------------
def ego_state(vehicle) -> np.ndarray:
    """Contract ego vector (float64, metres) exactly as highway-env's KinematicsGoal builds it."""
    x, y = vehicle.position
    vx, vy = vehicle.velocity
    cos, sin = vehicle.direction
    return np.array([x, y, vx, vy, cos, sin], dtype=np.float64)


def goal_state(goal) -> np.ndarray:
    """Contract goal vector (float64): highway-env's Landmark has zero velocity."""
    x, y = goal.position
    return np.array([x, y, 0.0, 0.0, math.cos(goal.heading), math.sin(goal.heading)])


def object_box(obj) -> np.ndarray:
    """Oriented box of a road object / vehicle (``LENGTH``/``WIDTH`` may be per instance)."""
    x, y = obj.position
    return np.array([x, y, obj.LENGTH / 2, obj.WIDTH / 2, math.cos(obj.heading),
                     math.sin(obj.heading)], dtype=np.float64)


def obstacle_boxes(road, ego) -> np.ndarray:
    """Walls and parked cars ``[K, 6]``: every solid, collidable object or vehicle but the ego."""
    rows = [object_box(o) for o in road.objects if o.solid and o.collidable]
    rows += [object_box(v) for v in road.vehicles if v is not ego]
    return np.stack(rows) if rows else np.zeros((0, K.BOX_DIM))


def goal_slot_box(road, goal) -> np.ndarray:
    """The goal's parking spot (its lane) as an oriented box."""
    lane = road.network.get_lane(road.network.get_closest_lane_index(goal.position, goal.heading))
    x, y = goal.position
    return np.array([x, y, lane.length / 2, lane.width / 2, math.cos(goal.heading),
                     math.sin(goal.heading)], dtype=np.float64)


# ----------------------------------------------------------------------------------------------
# The env
# ----------------------------------------------------------------------------------------------
class HighwayParkingEnv(EnvBase):
    """highway-env ``parking-v0`` with the torchrl_park contract keys.

    Writes ``observation``, ``achieved_goal``, ``desired_goal`` ``[6]`` (metres, m/s),
    ``obstacles`` ``[M, 6]`` + ``obstacles_mask`` ``[M]`` (walls and parked cars), ``goal_slot``
    ``[6]``, ``is_success`` (highway-env's own loose test: reward > -0.12), ``crashed`` and
    ``is_success_strict`` (ParkingEnv's own ``SuccessCriterion``: whole footprint in the goal
    spot, |heading error| <= 10 deg, speed <= 0.2 m/s) ``[1]``.
    Actions ``[2]`` in [-1, 1] map to highway-env's acceleration (+-5 m/s^2) and steering
    (+-45 deg); as in ParkingEnv they are clipped to [-1, 1], any float dtype is converted,
    and a wrong shape, a non-float dtype or NaN/inf raises naming ``action``. Episodes
    terminate on crash or highway success and truncate after ``duration`` seconds.

    Unbatched (``batch_size=()``): batch it with ``SerialEnv``/``ParallelEnv`` (``set_seed``
    hands out consecutive seeds, so sub-env j of a batch seeded s runs the episode of seed s + j).

    ``fast_observation=True`` (default) advances highway-env's simulation with its own
    ``_simulate`` and computes observation, reward and flags from the vehicle state (same
    numbers, no pandas); ``False`` goes through ``gym_env.step`` and converts its observation
    (the reference path the tests compare against). Relies on highway-env 1.12 internals
    (``_simulate``, ``compute_reward``), hence the pinned range.
    """

    batch_locked = True

    def __init__(self, config: HighwayParkingConfig | dict | None = None, *,
                 seed: int | None = 0, max_obstacles: int | None = None,
                 fast_observation: bool = True, strict: SuccessCriterion | None = None,
                 device: str | torch.device = "cpu", batch_size=()):
        if isinstance(batch_size, bool) or not isinstance(batch_size, (int, tuple, list, torch.Size)):
            raise TypeError(f"batch_size must be () (HighwayParkingEnv is unbatched), got "
                            f"{batch_size!r}")
        if isinstance(batch_size, int) or len(batch_size) != 0:
            raise ValueError(f"HighwayParkingEnv is unbatched: batch_size must be (), got "
                             f"{batch_size!r}; batch it with SerialEnv/ParallelEnv(B, "
                             f"lambda: HighwayParkingEnv(...))")
        if config is None:
            config = HighwayParkingConfig()
        elif isinstance(config, dict):
            config = HighwayParkingConfig.from_dict(config)
        elif not isinstance(config, HighwayParkingConfig):
            raise TypeError(f"config must be a HighwayParkingConfig or dict, got {type(config)}")
        needed = 4 * config.add_walls + config.vehicles_count
        if max_obstacles is None:
            max_obstacles = max(needed, 1)
        if not isinstance(max_obstacles, int) or max_obstacles < max(needed, 1):
            raise ValueError(f"max_obstacles must be an int >= {max(needed, 1)} (walls + "
                             f"vehicles_count), got {max_obstacles!r}")
        super().__init__(device=device, batch_size=())
        self.config = config
        self.max_obstacles = max_obstacles
        self.fast_observation = bool(fast_observation)
        self.strict = strict or SuccessCriterion()
        self.gym_env = gymnasium.make("parking-v0", config=config.to_highway())
        self.highway = self.gym_env.unwrapped
        self._next_seed: int | None = None
        self._make_specs()
        if seed is not None:
            self.set_seed(seed)

    # -- specs ---------------------------------------------------------------------------------
    def _make_specs(self) -> None:
        m = self.max_obstacles
        f32 = torch.float32
        flag = Binary(n=1, shape=(1,), dtype=torch.bool, device=self.device)
        self.observation_spec = Composite(
            {
                K.OBSERVATION: Unbounded((K.STATE_DIM,), dtype=f32, device=self.device),
                K.ACHIEVED_GOAL: Unbounded((K.STATE_DIM,), dtype=f32, device=self.device),
                K.DESIRED_GOAL: Unbounded((K.STATE_DIM,), dtype=f32, device=self.device),
                K.OBSTACLES: Unbounded((m, K.BOX_DIM), dtype=f32, device=self.device),
                K.OBSTACLES_MASK: Binary(n=m, shape=(m,), dtype=torch.bool, device=self.device),
                K.GOAL_SLOT: Unbounded((K.BOX_DIM,), dtype=f32, device=self.device),
                K.IS_SUCCESS: flag.clone(),
                IS_SUCCESS_STRICT: flag.clone(),
                K.CRASHED: flag.clone(),
            },
            shape=(),
            device=self.device,
        )
        self.action_spec = Bounded(-1.0, 1.0, (K.ACTION_DIM,), dtype=f32, device=self.device)
        self.reward_spec = Unbounded((1,), dtype=f32, device=self.device)
        self.done_spec = Composite(
            {name: flag.clone() for name in ("done", "terminated", "truncated")},
            shape=(), device=self.device)

    # -- reading state -------------------------------------------------------------------------
    def _read_state(self) -> dict[str, np.ndarray]:
        hw = self.highway
        ego = hw.vehicle
        obs = ego_state(ego)
        goal = goal_state(ego.goal)
        return {"observation": obs, "goal": goal,
                "obstacles": obstacle_boxes(hw.road, ego), "crashed": bool(ego.crashed)}

    def _highway_success(self, obs: np.ndarray, goal: np.ndarray) -> bool:
        return bool(self.highway._is_success(obs / HIGHWAY_SCALES, goal / HIGHWAY_SCALES))

    def _strict_success(self) -> bool:
        ego = self.highway.vehicle
        return bool(self.strict(object_box(ego), np.asarray(ego.speed), self._goal_slot))

    def _to_tensordict(self, state: dict[str, np.ndarray], success: bool, strict: bool | None = None,
                       **extra) -> TensorDict:
        m = self.max_obstacles
        boxes = state["obstacles"]
        obstacles = np.zeros((m, K.BOX_DIM))
        obstacles[: len(boxes)] = boxes
        mask = np.zeros(m, dtype=bool)
        mask[: len(boxes)] = True
        strict = self._strict_success() if strict is None else strict
        f32 = torch.float32
        obs = torch.as_tensor(state["observation"], dtype=f32)
        out = {
            K.OBSERVATION: obs,
            K.ACHIEVED_GOAL: obs.clone(),
            K.DESIRED_GOAL: torch.as_tensor(state["goal"], dtype=f32),
            K.OBSTACLES: torch.as_tensor(obstacles, dtype=f32),
            K.OBSTACLES_MASK: torch.from_numpy(mask),
            K.GOAL_SLOT: torch.as_tensor(self._goal_slot, dtype=f32),
            K.IS_SUCCESS: torch.tensor([success]),
            IS_SUCCESS_STRICT: torch.tensor([bool(strict)]),
            K.CRASHED: torch.tensor([state["crashed"]]),
        }
        for key, value in extra.items():
            out[key] = value
        return TensorDict(out, batch_size=(), device=self.device)

    # -- EnvBase API ---------------------------------------------------------------------------
    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDict:
        seed, self._next_seed = self._next_seed, None
        _, info = self.gym_env.reset(seed=seed)
        hw = self.highway
        self._goal_slot = goal_slot_box(hw.road, hw.vehicle.goal)
        state = self._read_state()
        false = torch.zeros(1, dtype=torch.bool)
        return self._to_tensordict(state, bool(info["is_success"]), done=false.clone(),
                                   terminated=false.clone(), truncated=false.clone())

    def _validated_action(self, action) -> np.ndarray:
        """The action as float64 ``[2]`` clipped to [-1, 1], as ParkingEnv takes it.

        Any float dtype is accepted (bfloat16/float16 are converted: NumPy has no bfloat16);
        a wrong shape, a non-float dtype or NaN/inf is refused before highway-env sees it.
        """
        expected = (K.ACTION_DIM,)
        if action is None:
            raise ValueError(f"the input tensordict has no {K.ACTION!r} key (expected shape "
                             f"{expected})")
        if not isinstance(action, torch.Tensor) or not action.is_floating_point():
            raise TypeError(f"{K.ACTION!r} must be a floating-point tensor, got "
                            f"{getattr(action, 'dtype', type(action))}")
        if tuple(action.shape) != expected:
            raise ValueError(f"{K.ACTION!r} must have shape {expected} (acceleration, steering), "
                             f"got {tuple(action.shape)}")
        array = action.detach().to("cpu", torch.float64).numpy()
        if not np.isfinite(array).all():
            raise ValueError(f"{K.ACTION!r} contains NaN or inf ({array.tolist()}); actions must "
                             f"be finite")
        return np.minimum(np.maximum(array, -1.0), 1.0)  # clip to the spec

    def _step(self, tensordict: TensorDictBase) -> TensorDict:
        action = self._validated_action(tensordict.get(K.ACTION, None))
        if self.fast_observation:
            hw = self.highway
            hw.time += 1 / hw.config["policy_frequency"]
            hw._simulate(action)
            state = self._read_state()
            success = self._highway_success(state["observation"], state["goal"])
            reward = float(hw.compute_reward(state["observation"] / HIGHWAY_SCALES,
                                             state["goal"] / HIGHWAY_SCALES, {}))
            reward += hw.config["collision_reward"] * state["crashed"]
            terminated = state["crashed"] or success
            truncated = hw._is_truncated()
        else:
            obs, reward, terminated, truncated, info = self.gym_env.step(action)
            state = {
                "observation": obs["observation"] * HIGHWAY_SCALES,
                "goal": obs["desired_goal"] * HIGHWAY_SCALES,
                "obstacles": obstacle_boxes(self.highway.road, self.highway.vehicle),
                "crashed": bool(info["crashed"]),
            }
            success = bool(info["is_success"])
        strict = self._strict_success()
        if self.config.end_on_strict_success:  # past highway-env's loose test, until the strict one
            terminated = bool(state["crashed"]) or strict
        terminated, truncated = bool(terminated), bool(truncated)
        return self._to_tensordict(
            state, success, strict=strict,
            reward=torch.tensor([reward], dtype=torch.float32),
            done=torch.tensor([terminated or truncated]),
            terminated=torch.tensor([terminated]),
            truncated=torch.tensor([truncated]),
        )

    def set_seed(self, seed: int | None = None, static_seed: bool = False) -> int | None:
        """Seed the next reset and return ``seed + 1`` as the next env's seed (TorchRL's default
        returns a hash): ``SerialEnv(B, ...).set_seed(s)`` then seeds sub-env j with ``s + j``,
        exactly the episode an unbatched env seeded ``s + j`` runs."""
        self._set_seed(seed)
        if seed is None or static_seed:
            return seed
        return int(seed) + 1

    def _set_seed(self, seed: int | None) -> None:
        # Applied at the next reset through gymnasium's seeding; later resets continue the stream.
        self._next_seed = check_seed(seed)  # ValueError naming seed, as ParkingEnv

    def close(self, *, raise_if_closed: bool = True):
        gym_env = getattr(self, "gym_env", None)
        if gym_env is not None:
            gym_env.close()
        super().close(raise_if_closed=raise_if_closed)
