"""ParkingEnv's simulator as a gymnasium env with a goal-dict observation.

For users of other RL libraries (SB3 + HER, CleanRL): ``observation``, ``achieved_goal``,
``desired_goal`` as highway-env's parking env has them, plus ``obstacles`` and
``obstacles_mask``. Create it with ``gymnasium.make("torchrl_park.envs:Parking-v0")``
(gymnasium imports the package, which registers the id) or construct ``ParkingGymEnv`` directly.

This module and the package ``__init__`` it runs need only NumPy, pymunk and gymnasium: no torch,
no TorchRL (TorchRL switches multiprocessing to spawn on import, which breaks unguarded
``gymnasium.make_vec(..., vectorization_mode="async")`` scripts, and costs seconds).
"""

from __future__ import annotations

import dataclasses

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from torchrl_park.envs.simulator import ParkingConfig, ParkingSimulator, RewardConfig

ENV_ID = "Parking-v0"
INFO_KEYS = ("is_success", "crashed")
"""Keys of every ``info``; ``compute_reward`` reads ``crashed`` (the collision penalty)."""


def _crashed_flags(info) -> np.ndarray:
    """``info["crashed"]`` as a bool array, for one info dict or an array/list of them (HER)."""
    if isinstance(info, dict):
        if "crashed" not in info:
            raise ValueError(
                f"info must carry 'crashed' (the collision penalty depends on it); got keys "
                f"{sorted(info)}, expected at least {list(INFO_KEYS)}. With SB3's HerReplayBuffer "
                "pass replay_buffer_kwargs={'copy_info_dict': True} (by default it hands "
                "compute_reward empty info dicts)")
        return np.asarray(info["crashed"], dtype=bool)
    if isinstance(info, (np.ndarray, list, tuple)):
        infos = np.asarray(info, dtype=object)
        flags = np.empty(infos.shape, dtype=bool)
        for index, item in np.ndenumerate(infos):
            flags[index] = bool(_crashed_flags(item))
        return flags
    raise TypeError(f"info must be a dict with 'crashed' or an array/list of such dicts, "
                    f"got {type(info).__name__}")


def goal_reward(achieved_goal, desired_goal, crashed, config: RewardConfig) -> np.ndarray:
    """``-(sum_i w_i |a_i - d_i|)^p - penalty * crashed`` on ``[..., 6]`` goals, in float64.

    Only elementwise operations, summed in a fixed order, so a batch ``(n, 6)`` gives bit for
    bit the numbers of n single calls (a matrix product rounds differently by shape, which
    SB3's checker and HER relabelling catch).
    """
    achieved = np.asarray(achieved_goal, dtype=np.float64)
    desired = np.asarray(desired_goal, dtype=np.float64)
    if achieved.shape[-1:] != (6,) or desired.shape[-1:] != (6,):
        raise ValueError(f"achieved_goal and desired_goal must have shape [..., 6], got "
                         f"{achieved.shape} and {desired.shape}")
    diff = np.abs(achieved - desired)
    weights = config.weights
    error = diff[..., 0] * weights[0]
    for i in range(1, 6):
        error = error + diff[..., i] * weights[i]
    # Through one contiguous 1-d array whatever the shape, so every element takes the same
    # ufunc loop (np.power's SIMD and scalar paths may differ in the last bit).
    flat = np.ascontiguousarray(error, dtype=np.float64).reshape(-1)
    root = np.sqrt(flat) if config.power == 0.5 else np.power(flat, config.power)
    return -root.reshape(np.shape(error)) - config.collision_penalty * np.asarray(crashed, dtype=bool)


class ParkingGymEnv(gym.Env):
    """One parking lot; ``info`` carries ``is_success`` and ``crashed`` every step.

    The step reward is ``compute_reward(obs["achieved_goal"], obs["desired_goal"], info)`` on
    the float32 observation, collision penalty included (it is within ~1e-8 of the TorchRL
    env's reward, which is computed from the simulator's float64 state).
    """

    metadata = {"render_modes": []}

    def __init__(self, scenario: str = "perpendicular", config: ParkingConfig | None = None,
                 render_mode: str | None = None, **overrides):
        if render_mode is not None:
            raise ValueError(f"render_mode {render_mode!r} is not supported; allowed: [None] "
                             "(log rollouts with torchrl_park.viz instead)")
        allowed = [f.name for f in dataclasses.fields(ParkingConfig) if f.name != "scenario"]
        unknown = sorted(set(overrides) - set(allowed))
        if unknown:
            raise ValueError(f"unknown Parking-v0 option(s) {unknown}; allowed: {allowed}")
        config = dataclasses.replace(config or ParkingConfig(), scenario=scenario, **overrides)
        self.config = config
        self.sim = ParkingSimulator(config, 1, seed=None)
        m = self.sim.obstacle_rows
        # Finite bounds (a lot is tens of metres) keep gymnasium's checker and wrappers happy.
        state = spaces.Box(-1e3, 1e3, shape=(6,), dtype=np.float32)
        self.observation_space = spaces.Dict({
            "observation": state,
            "achieved_goal": state,
            "desired_goal": state,
            "obstacles": spaces.Box(-1e3, 1e3, shape=(m, 6), dtype=np.float32),
            "obstacles_mask": spaces.MultiBinary(m),
        })
        self.action_space = spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)

    def _obs(self) -> dict:
        sim = self.sim
        observation = sim.observation()[0].astype(np.float32)
        return {
            "observation": observation,
            "achieved_goal": observation.copy(),
            "desired_goal": sim.desired_goal()[0].astype(np.float32),
            "obstacles": sim.obstacles[0].astype(np.float32),
            "obstacles_mask": sim.obstacles_mask[0].astype(np.int8),
        }

    def _info(self) -> dict:
        return {"is_success": bool(self.sim.success[0]), "crashed": bool(self.sim.crashed[0])}

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is not None:
            self.sim.seed(seed)
        elif self.sim.worlds[0] is None:
            # No seed ever given: draw one from gymnasium's np_random so the env is still seeded.
            self.sim.seed(int(self.np_random.integers(2**63 - 1)))
        self.sim.reset()
        return self._obs(), self._info()

    def step(self, action):
        action = np.asarray(action, dtype=np.float64)
        if action.shape != (2,):
            raise ValueError(f"action must have shape (2,) (acceleration, steering), got {action.shape}")
        if not np.isfinite(action).all():
            raise ValueError("action contains NaN or inf; actions must be finite")
        self.sim.step(np.clip(action, -1.0, 1.0)[None])
        obs, info = self._obs(), self._info()
        reward = float(self.compute_reward(obs["achieved_goal"], obs["desired_goal"], info))
        return obs, reward, bool(self.sim.terminated()[0]), bool(self.sim.truncated()[0]), info

    def compute_reward(self, achieved_goal, desired_goal, info):
        """The step reward for (relabelled) goals, collision penalty included.

        ``info`` is a step's info dict, or an array/list of them for a batch ``[n, 6]`` (as
        HER passes it); its ``crashed`` flag carries the penalty, which depends on where the
        car drove, not on the goal. A missing ``crashed`` raises ValueError rather than silently
        dropping the penalty: SB3's ``HerReplayBuffer`` needs ``copy_info_dict=True``.
        Returns float64 ``[...]``: a scalar for one goal.
        """
        reward = goal_reward(achieved_goal, desired_goal, _crashed_flags(info), self.config.reward)
        return reward[()] if reward.ndim == 0 else reward


if ENV_ID not in gym.registry:
    gym.register(id=ENV_ID, entry_point=ParkingGymEnv, max_episode_steps=None)
