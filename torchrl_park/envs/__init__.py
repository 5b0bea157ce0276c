"""Parking environments as TorchRL ``EnvBase`` (ParkingEnv: pymunk; HighwayParkingEnv: highway-env).

The TorchRL envs (``ParkingEnv``, ``HighwayParkingEnv``, ``HighwayParkingConfig``) are imported
on first attribute access, so that ``gymnasium.make("torchrl_park.envs:Parking-v0")``, which
imports this package, pays for neither torch nor TorchRL (TorchRL costs seconds and switches
multiprocessing to spawn on import) and ``import torchrl_park.envs`` does not pay for
highway-env (and pygame) when only the pymunk env is needed. Everything imported eagerly here is
NumPy + pymunk + gymnasium.
"""

import importlib

from torchrl_park.envs import gym_parking  # noqa: F401  (registers the gymnasium id)
from torchrl_park.envs.dynamics import CarDynamics, DynamicsRandomization
from torchrl_park.envs.gym_parking import ParkingGymEnv
from torchrl_park.envs.scenarios import SCENARIOS, Layout
from torchrl_park.envs.simulator import ParkingConfig, RewardConfig, SuccessCriterion

_LAZY = {"ParkingEnv": "parking", "HighwayParkingEnv": "highway", "HighwayParkingConfig": "highway"}
"""Attribute -> submodule, for the names that need torch/TorchRL (imported on first use)."""

__all__ = ["CarDynamics", "DynamicsRandomization", "HighwayParkingConfig", "HighwayParkingEnv",
           "Layout", "ParkingConfig", "ParkingEnv", "ParkingGymEnv", "RewardConfig", "SCENARIOS",
           "SuccessCriterion"]


def __getattr__(name):
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f"{__name__}.{module}"), name)
    globals()[name] = value  # later look-ups skip __getattr__
    return value


def __dir__():
    return sorted(set(globals()) | set(_LAZY))
