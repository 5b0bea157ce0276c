"""Parking environments as TorchRL ``EnvBase`` (ParkingEnv: pymunk; HighwayParkingEnv: highway-env)."""

from torchrl_park.envs import gym_parking  # noqa: F401  (registers the gymnasium id)
from torchrl_park.envs.dynamics import CarDynamics, DynamicsRandomization
from torchrl_park.envs.parking import ParkingEnv
from torchrl_park.envs.scenarios import SCENARIOS
from torchrl_park.envs.simulator import ParkingConfig, RewardConfig, SuccessCriterion

__all__ = ["CarDynamics", "DynamicsRandomization", "ParkingConfig", "ParkingEnv", "RewardConfig",
           "SCENARIOS", "SuccessCriterion"]
