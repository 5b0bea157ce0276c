"""HighwayVehicleModel: highway-env's own car, step for step, as a torch world model."""

import math

import numpy as np
import pytest
import torch

from torchrl_park import contract as K
from torchrl_park.envs.highway import HighwayParkingEnv
from torchrl_park.models.highway_vehicle import HighwayVehicleModel, HighwayVehicleParams


def test_model_matches_highway_env_in_free_space():
    env = HighwayParkingEnv({"vehicles_count": 0, "add_walls": False}, seed=3)
    model = HighwayVehicleModel()
    td = env.reset()
    generator = torch.Generator().manual_seed(0)
    worst, moved, steps = 0.0, 0.0, 0
    for _ in range(30):
        action = torch.rand(2, generator=generator, dtype=torch.float64) * 2 - 1
        obs = td[K.OBSERVATION].to(torch.float64)
        td["action"] = action.float()
        out = env.step(td)["next"]
        if out[K.CRASHED] or out["done"]:
            break
        predicted = model(obs, action.float().to(torch.float64))
        worst = max(worst, float((predicted - out[K.OBSERVATION].to(torch.float64)).abs().max()))
        moved = max(moved, float(torch.linalg.vector_norm(out[K.OBSERVATION][:2] - td[K.OBSERVATION][:2])))
        steps += 1
        td = out
    env.close()
    assert steps >= 10 and moved > 0.1, "the car hardly moved: the comparison would be vacuous"
    assert worst < 1e-4, worst  # float32 observations; the arithmetic is highway-env's


def test_batched_shapes_dtype_and_speed_limit():
    model = HighwayVehicleModel()
    obs = torch.zeros(4, 3, 6)
    obs[..., 4] = 1.0
    obs[..., 2] = 39.9
    action = torch.zeros(4, 3, 2)
    action[..., 0] = 1.0  # full throttle, wheels straight
    out = model(obs, action)
    assert out.shape == (4, 3, 6) and out.dtype == torch.float32
    speed = out[..., 2] * out[..., 4] + out[..., 3] * out[..., 5]
    assert float(speed.max()) < 41.0  # +5 m/s^2 for 0.2 s would give 40.9; the soft limit holds it
    # straight ahead: position first, then speed (x += h v; v += h a), as Vehicle.step
    h, v, x = 1 / 15, 39.9, 0.0
    for _ in range(3):
        x += h * v
        v += h * (5.0 if v <= 40.0 else min(5.0, 40.0 - v))
    np.testing.assert_allclose(out[0, 0, 0].item(), x, rtol=1e-6)
    np.testing.assert_allclose(speed[0, 0].item(), v, rtol=1e-6)


def test_params_validated():
    with pytest.raises(ValueError, match="length"):
        HighwayVehicleParams(length=0.0)
    with pytest.raises(ValueError, match="multiple of policy_frequency"):
        HighwayVehicleParams(simulation_frequency=16)
    with pytest.raises(TypeError, match="HighwayVehicleParams"):
        HighwayVehicleModel({"length": 5.0})
    assert math.isclose(HighwayVehicleParams().dt, 0.2)
