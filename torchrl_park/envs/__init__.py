"""Parking environments as TorchRL ``EnvBase`` (ParkingEnv: pymunk; HighwayParkingEnv: highway-env).

``HighwayParkingEnv`` is imported on first use so that ``import torchrl_park.envs`` does not
pay for highway-env (and pygame) when only the pymunk env is needed.
"""

from torchrl_park.envs import gym_parking  # noqa: F401  (registers the gymnasium id)
from torchrl_park.envs.dynamics import CarDynamics, DynamicsRandomization
from torchrl_park.envs.parking import ParkingEnv
from torchrl_park.envs.scenarios import SCENARIOS, Layout
from torchrl_park.envs.simulator import ParkingConfig, RewardConfig, SuccessCriterion

__all__ = ["CarDynamics", "DynamicsRandomization", "HighwayParkingConfig", "HighwayParkingEnv",
           "Layout", "ParkingConfig", "ParkingEnv", "RewardConfig", "SCENARIOS", "SuccessCriterion"]


def __getattr__(name):
    if name in ("HighwayParkingEnv", "HighwayParkingConfig"):
        from torchrl_park.envs import highway

        return getattr(highway, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
