"""ParkingEnv's simulator as a gymnasium env with a goal-dict observation.

For users of other RL libraries (SB3 + HER, CleanRL): ``observation``, ``achieved_goal``,
``desired_goal`` as highway-env's parking env has them, plus ``obstacles`` and
``obstacles_mask``. Create it with ``gymnasium.make("torchrl_park.envs:Parking-v0")``
(gymnasium imports the module, which registers the id) or construct ``ParkingGymEnv`` directly.
"""

from __future__ import annotations

import dataclasses

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from torchrl_park.envs.simulator import ParkingConfig, ParkingSimulator

ENV_ID = "Parking-v0"


class ParkingGymEnv(gym.Env):
    """One parking lot; ``info`` carries ``is_success`` and ``crashed`` every step."""

    metadata = {"render_modes": []}

    def __init__(self, scenario: str = "perpendicular", config: ParkingConfig | None = None,
                 render_mode: str | None = None, **overrides):
        if render_mode is not None:
            raise ValueError(f"render_mode {render_mode!r} is not supported; allowed: [None] "
                             "(log rollouts with torchrl_park.viz instead)")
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
        obs = self._obs()
        reward = float(self.sim.reward()[0])
        return obs, reward, bool(self.sim.terminated()[0]), bool(self.sim.truncated()[0]), self._info()

    def compute_reward(self, achieved_goal, desired_goal, info):
        """Goal reward for relabelled goals (HER); the collision penalty is not included."""
        cfg = self.config.reward
        error = np.abs(np.asarray(achieved_goal) - np.asarray(desired_goal)) @ np.asarray(cfg.weights)
        return -np.power(error, cfg.power)


if ENV_ID not in gym.registry:
    gym.register(id=ENV_ID, entry_point=ParkingGymEnv, max_episode_steps=None)
