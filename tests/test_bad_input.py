"""Bad input to the envs answers with a ValueError/TypeError naming the argument, and the
simulator's contact stays within its stated depth under a randomised crash sweep."""

from __future__ import annotations

import math
import re
import time

import numpy as np
import pytest
import torch

from torchrl_park.envs import CarDynamics, ParkingConfig
from torchrl_park.envs.geometry import box_corners
from torchrl_park.envs.highway import HighwayParkingEnv
from torchrl_park.envs.scenarios import SCENARIOS, build_layout, start_is_free
from torchrl_park.envs.simulator import ParkingSimulator

MAX_CONTACT_DEPTH = {3.0: 0.015, 5.0: 0.015}
"""Stated bound on the deepest car/obstacle overlap (m) at the given top speed (m/s), default
10 Hz x 5 physics sub-steps. Measured with ``crash_sweep`` over ~1,000 randomised crash trials
per speed: 1.05 cm at 3 m/s, 1.06 cm at 5 m/s (before the contact slicing of
``ParkingSimulator``: 6.5 cm and 9.7 cm, about one physics sub-step's travel)."""


# ----------------------------------------------------------------------------------------------
# HighwayParkingEnv actions, batch size, seed
# ----------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def highway():
    env = HighwayParkingEnv(seed=0)
    yield env
    env.close()


@pytest.mark.parametrize("shape", [(3,), (2, 2), (1,), (), (1, 2)])
def test_highway_refuses_wrong_action_shapes(highway, shape):
    td = highway.reset()
    td["action"] = torch.zeros(shape)
    with pytest.raises(ValueError, match=r"'action' must have shape \(2,\).*got " + re.escape(str(shape))):
        highway.step(td)


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_highway_refuses_non_finite_actions(highway, bad):
    td = highway.reset()
    td["action"] = torch.tensor([0.5, bad])
    with pytest.raises(ValueError, match="'action' contains NaN or inf"):
        highway.step(td)


def test_highway_refuses_integer_actions(highway):
    td = highway.reset()
    td["action"] = torch.zeros(2, dtype=torch.int64)
    with pytest.raises(TypeError, match="'action' must be a floating-point tensor"):
        highway.step(td)


def test_highway_takes_any_float_dtype_and_clips_like_parking_env():
    reference = None
    for dtype, action in ((torch.float32, [0.5, -0.25]), (torch.bfloat16, [0.5, -0.25]),
                          (torch.float16, [0.5, -0.25]), (torch.float64, [0.5, -0.25])):
        env = HighwayParkingEnv(seed=3)
        td = env.reset()
        td["action"] = torch.tensor(action, dtype=dtype)  # all exactly representable
        obs = env.step(td)["next", "observation"]
        env.close()
        reference = obs if reference is None else reference
        assert torch.equal(obs, reference), dtype
    clipped, inside = HighwayParkingEnv(seed=3), HighwayParkingEnv(seed=3)
    a, b = clipped.reset(), inside.reset()
    a["action"], b["action"] = torch.tensor([7.0, -3.0]), torch.tensor([1.0, -1.0])
    assert torch.equal(clipped.step(a)["next", "observation"], inside.step(b)["next", "observation"])


@pytest.mark.parametrize("batch_size, error", [(4, ValueError), ((4,), ValueError),
                                               (True, TypeError), ("4", TypeError)])
def test_highway_batch_size_is_unbatched_only(batch_size, error):
    with pytest.raises(error, match="batch_size must be \\(\\)"):
        HighwayParkingEnv(batch_size=batch_size)


@pytest.mark.parametrize("seed", [-1, 1.5, True, "0"])
def test_bad_seeds_name_seed(seed):
    with pytest.raises(ValueError, match="seed must be an int >= 0"):
        HighwayParkingEnv(seed=seed)
    with pytest.raises(ValueError, match="seed must be an int >= 0"):
        ParkingSimulator(ParkingConfig(scenario="empty"), 1, seed=seed)


def test_bad_sub_env_seeds_name_seeds():
    sim = ParkingSimulator(ParkingConfig(scenario="empty"), 2, seed=0)
    with pytest.raises(ValueError, match=r"seeds\[1\] must be an int >= 0, got -3"):
        sim.seed_sub_envs([1, -3])


# ----------------------------------------------------------------------------------------------
# Car and config
# ----------------------------------------------------------------------------------------------
@pytest.mark.parametrize("steering", [math.pi / 2, 1.6, math.pi])
def test_car_dynamics_refuses_steering_at_or_beyond_90_degrees(steering):
    with pytest.raises(ValueError, match=r"CarDynamics.max_steering must be < pi/2"):
        CarDynamics(max_steering=steering)
    assert CarDynamics(max_steering=math.radians(89)).max_steering < math.pi / 2


@pytest.mark.parametrize("scenario, car", [
    ("perpendicular", dict(length=12.0)),
    ("pillars", dict(width=12.0)),
    ("parallel", dict(width=4.5)),
    ("parallel", dict(length=12.0)),
    ("empty", dict(length=15.0)),
])
def test_oversized_car_names_car_size_and_lot(scenario, car):
    dynamics = CarDynamics(**car)
    size = f"{dynamics.length:g} x {dynamics.width:g} m"
    with pytest.raises(ValueError, match=f"car of {size}.*scenario '{scenario}'.*(lot|street|garage)"):
        ParkingConfig(scenario=scenario, dynamics=dynamics)
    with pytest.raises(ValueError, match=f"car of {size}"):
        build_layout(scenario, np.random.default_rng(0), None, dynamics)


def test_every_car_the_check_accepts_builds_a_layout():
    """The fit check is not too loose: accepted cars near the limits always get a lot."""
    rng = np.random.default_rng(0)
    built = 0
    for trial in range(400):
        name = sorted(SCENARIOS)[trial % 4]
        spec = SCENARIOS[name]
        length, width = rng.uniform(2.0, 12.0), rng.uniform(1.0, 6.0)
        clearance = rng.uniform(spec.min_clearance, 3.0)
        car = CarDynamics(length=length, width=width, wheelbase=0.6 * length)
        try:
            ParkingConfig(scenario=name, dynamics=car, slot_clearance=clearance)
        except ValueError as err:
            assert "does not fit" in str(err)
            continue
        build_layout(name, np.random.default_rng(trial), clearance, car)
        built += 1
    assert built > 100


@pytest.mark.parametrize("value", [math.inf, math.nan, 0.0, -1.0, True, "20"])
def test_range_sensor_max_must_be_finite_and_positive(value):
    with pytest.raises(ValueError, match="range_sensor_max must be a finite number of metres > 0"):
        ParkingConfig(range_sensor_rays=8, range_sensor_max=value)


# ----------------------------------------------------------------------------------------------
# Contact depth under a randomised crash sweep
# ----------------------------------------------------------------------------------------------
def _depth(corners: np.ndarray, boxes: np.ndarray, car: CarDynamics) -> float:
    """Deepest overlap (m) of the ego footprint [4, 2] with boxes [K, 6], both ways."""
    edge = corners[0] - corners[1]
    ego = np.array([*corners.mean(0), car.length / 2, car.width / 2, *(edge / np.linalg.norm(edge))])
    reach = np.hypot(boxes[:, 2], boxes[:, 3]) + math.hypot(ego[2], ego[3])
    depth = 0.0
    for box in boxes[np.hypot(*(boxes[:, :2] - ego[:2]).T) < reach]:
        for points, frame in ((corners, box), (box_corners(box), ego)):
            d = points - frame[:2]
            along = np.abs(d @ frame[4:6])
            across = np.abs(d @ np.array([-frame[5], frame[4]]))
            inside = (along < frame[2]) & (across < frame[3])
            if inside.any():
                depth = max(depth, float(np.min(np.stack([frame[2] - along, frame[3] - across])[:, inside],
                                                axis=0).max()))
    return depth


def crash_sweep(trials: int, top_speed: float, seed: int = 0, steps: int = 50):
    """Random lots, starts and headings; full throttle (forward or reverse), random steering."""
    car = CarDynamics(max_speed=top_speed, max_reverse_speed=top_speed)
    rng = np.random.default_rng(seed)
    depths, crashed = [], []
    for trial in range(trials):
        name = ("perpendicular", "parallel", "pillars", "empty")[trial % 4]
        config = ParkingConfig(scenario=name, terminate_on_collision=False, dynamics=car)
        sim = ParkingSimulator(config, 1, seed=trial)
        layout = build_layout(name, np.random.default_rng(int(rng.integers(1 << 30))), None, car)
        half_x, half_y = layout.extent
        layout.start = np.array([rng.uniform(-half_x + 3, half_x - 3), rng.uniform(-half_y + 2, half_y - 2),
                                 rng.uniform(-math.pi, math.pi)])
        if not start_is_free(layout, car, 0.0):
            continue
        sim.reset(layouts={0: layout})
        throttle, steer = rng.choice([-1.0, 1.0]), rng.uniform(-1, 1)
        deepest = 0.0
        for _ in range(steps):
            sim.step(np.array([[throttle, steer]]))
            deepest = max(deepest, _depth(sim.footprint()[0], layout.all_obstacles, car))
        depths.append(deepest)
        crashed.append(bool(sim.crashed[0]))
    return np.array(depths), np.array(crashed)


@pytest.mark.parametrize("top_speed", sorted(MAX_CONTACT_DEPTH))
def test_randomised_crashes_stay_within_the_stated_depth(top_speed):
    start = time.perf_counter()
    depths, crashed = crash_sweep(40, top_speed, seed=int(top_speed))
    assert crashed.sum() >= 15, "the sweep must actually crash"
    assert depths.max() < MAX_CONTACT_DEPTH[top_speed], f"{depths.max() * 100:.2f} cm"
    assert time.perf_counter() - start < 60
