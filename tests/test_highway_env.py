"""HighwayParkingEnv: conversion against highway-env's own observation, obstacles, flags, seeding."""

import math

import gymnasium
import numpy as np
import pytest
import torch
from torchrl.envs import SerialEnv
from torchrl.envs.utils import check_env_specs

from torchrl_park import contract as K
from torchrl_park.envs.highway import (
    HIGHWAY_SCALES,
    IS_SUCCESS_STRICT,
    HighwayParkingConfig,
    HighwayParkingEnv,
    strict_parking_success,
)
from torchrl_park.envs.simulator import SuccessCriterion
from torchrl_park.planning.geometry import box_corners

N_PARKED = 6


@pytest.fixture(scope="module")
def env():
    env = HighwayParkingEnv({"vehicles_count": N_PARKED}, seed=5)
    yield env
    env.close()


def _random_actions(n, seed):
    return torch.rand(n, 2, generator=torch.Generator().manual_seed(seed)) * 2 - 1


def _highway_obs_in_metres(env):
    obs = env.highway.observation_type.observe()
    return {k: obs[k] * HIGHWAY_SCALES for k in ("observation", "desired_goal", "achieved_goal")}


def test_observation_matches_highway_env_own_observation(env):
    td = env.reset()
    moved = 0.0
    for action in _random_actions(25, seed=0):
        td["action"] = action
        td = env.step(td)["next"]
        ref = _highway_obs_in_metres(env)
        for ours, theirs in ((K.OBSERVATION, "observation"), (K.DESIRED_GOAL, "desired_goal"),
                             (K.ACHIEVED_GOAL, "achieved_goal")):
            np.testing.assert_allclose(td[ours].numpy(), ref[theirs].astype(np.float32),
                                       rtol=1e-6, atol=1e-6, err_msg=ours)
        moved = max(moved, float(td[K.OBSERVATION][:2].norm()))
        if td["done"]:
            break
    assert moved > 0.05, "the car never moved: the comparison would be vacuous"


def test_fast_path_equals_gym_step_path():
    actions = _random_actions(40, seed=1)
    rollouts = []
    for fast in (True, False):
        env = HighwayParkingEnv({"vehicles_count": 3, "duration": 6}, seed=11,
                                fast_observation=fast)
        td = env.reset()
        steps = []
        for a in actions:
            td["action"] = a
            out = env.step(td)
            steps.append(out["next"].clone())
            td = env.step_mdp(out)
            if out["next", "done"]:
                td = env.reset()
        rollouts.append(torch.stack(steps))
        env.close()
    fast, slow = rollouts
    assert fast["done"].any(), "no episode ended: termination/truncation untested"
    for key in fast.keys(True, True):
        assert torch.equal(fast[key], slow[key]), key


def test_obstacles_are_walls_and_parked_cars_with_highway_geometry(env):
    td = env.reset()
    mask = td[K.OBSTACLES_MASK]
    assert mask.shape == (env.max_obstacles,) and int(mask.sum()) == 4 + N_PARKED
    boxes = td[K.OBSTACLES][mask].double()
    road, ego = env.highway.road, env.highway.vehicle
    expected = [o for o in road.objects if o.solid and o.collidable]
    expected += [v for v in road.vehicles if v is not ego]
    assert len(expected) == len(boxes)
    for box, obj in zip(boxes, expected, strict=True):
        ours = np.sort(np.round(box_corners(box).numpy(), 4), axis=0)
        theirs = np.sort(np.round(obj.polygon()[:4], 4), axis=0)
        np.testing.assert_allclose(ours, theirs, atol=1e-3)
    walls = boxes[:4]
    torch.testing.assert_close(walls[:, 2:4], torch.tensor(
        [[35.0, 0.5], [35.0, 0.5], [21.0, 0.5], [21.0, 0.5]], dtype=torch.float64))
    parked = boxes[4:]
    torch.testing.assert_close(parked[:, 2:4], torch.tensor([[2.5, 1.0]] * N_PARKED,
                                                            dtype=torch.float64))
    assert torch.allclose(parked[:, 1].abs(), torch.full((N_PARKED,), 14.0, dtype=torch.float64))
    # Padding rows are zero and the goal slot is a 8 m x 4 m spot centred on the goal.
    assert torch.all(td[K.OBSTACLES][~mask] == 0)
    slot = td[K.GOAL_SLOT]
    torch.testing.assert_close(slot[:2], td[K.DESIRED_GOAL][:2])
    torch.testing.assert_close(slot[2:4], torch.tensor([4.0, 2.0]))


def test_no_walls_no_vehicles_gives_one_padded_row():
    env = HighwayParkingEnv({"add_walls": False}, seed=0)
    td = env.reset()
    assert td[K.OBSTACLES].shape == (1, 6) and not td[K.OBSTACLES_MASK].any()
    env.close()


def _park_ego(env, heading_error_deg, speed=0.0, offset=0.0):
    """Put the ego on the goal pose (with an error), step with a zero action."""
    td = env.reset()
    ego, goal = env.highway.vehicle, env.highway.vehicle.goal
    ego.position = goal.position + np.array([offset, 0.0])
    ego.heading = goal.heading + math.radians(heading_error_deg)
    ego.speed = speed
    td["action"] = torch.zeros(2)
    return env.step(td)["next"]


def test_success_flags_highway_loose_vs_strict():
    env = HighwayParkingEnv({"vehicles_count": 0}, seed=2)
    parked = _park_ego(env, 0.0)
    assert parked[K.IS_SUCCESS] and parked[IS_SUCCESS_STRICT] and parked["terminated"]
    # 25 deg off: highway-env still calls it a success, the strict test does not.
    skewed = _park_ego(env, 25.0)
    assert skewed[K.IS_SUCCESS] and not skewed[IS_SUCCESS_STRICT]
    # Sideways out of the 4 m wide slot by 1.5 m: footprint leaves the slot.
    shifted = _park_ego(env, 0.0, offset=1.5)
    assert not shifted[IS_SUCCESS_STRICT]
    # Far away: neither.
    td = env.reset()
    td["action"] = torch.zeros(2)
    far = env.step(td)["next"]
    assert not far[K.IS_SUCCESS] and not far[IS_SUCCESS_STRICT] and not far["terminated"]
    env.close()


def test_strict_parking_success_function_batched():
    slot = torch.tensor([0.0, 14.0, 4.0, 2.0, 0.0, 1.0]).expand(5, 6)
    goal = torch.tensor([0.0, 14.0, 0.0, 0.0, 0.0, 1.0]).expand(5, 6)
    h = math.radians
    obs = torch.tensor([
        [0.0, 14.0, 0.0, 0.0, 0.0, 1.0],                                     # parked
        [0.0, 14.0, 0.0, 0.0, math.cos(h(90 + 9)), math.sin(h(90 + 9))],     # 9 deg: ok
        [0.0, 14.0, 0.0, 0.0, math.cos(h(90 + 12)), math.sin(h(90 + 12))],   # 12 deg: no
        [0.0, 14.0, 0.0, 0.3, 0.0, 1.0],                                     # 0.3 m/s: no
        [0.0, 15.6, 0.0, 0.0, 0.0, 1.0],                                     # nose 0.1 m out
    ])
    ok = strict_parking_success(obs, goal, slot, car_half_length=2.5, car_half_width=1.0)
    assert ok.tolist() == [True, True, False, False, False]
    # NumPy input works too.
    assert strict_parking_success(obs.numpy(), goal.numpy(), slot.numpy(), 2.5, 1.0).tolist() \
        == ok.tolist()


def test_strict_torch_twin_agrees_with_parking_env_criterion():
    g = torch.Generator().manual_seed(0)
    n = 400
    heading = (torch.rand(n, generator=g) - 0.5) * math.radians(40) + math.pi / 2
    speed = torch.rand(n, generator=g) * 0.4
    xy = torch.stack([torch.rand(n, generator=g) - 0.5, 14 + (torch.rand(n, generator=g) - 0.5) * 3],
                     dim=-1)
    direction = torch.stack([heading.cos(), heading.sin()], dim=-1)
    obs = torch.cat([xy, speed[:, None] * direction, direction], dim=-1).double()
    slot = torch.tensor([0.0, 14.0, 4.0, 2.0, 0.0, 1.0], dtype=torch.float64).expand(n, 6)
    ours = strict_parking_success(obs, slot, slot, 2.5, 1.0)
    car = torch.cat([xy, torch.full((n, 2), 0.0), direction], dim=-1).double()
    car[:, 2], car[:, 3] = 2.5, 1.0
    theirs = SuccessCriterion()(car.numpy(), speed.double().numpy(), slot.numpy())
    assert 20 < int(ours.sum()) < n - 20, "both outcomes must be exercised"
    assert ours.tolist() == theirs.tolist()


def test_crash_into_wall_sets_crashed_and_terminates():
    env = HighwayParkingEnv({"vehicles_count": 0}, seed=0)
    td = env.reset()
    ego = env.highway.vehicle  # drive straight at the top wall (y = 21) from 2 m away
    ego.position, ego.heading, ego.speed = np.array([0.0, 17.0]), math.pi / 2, 5.0
    out = None
    for _ in range(10):
        td["action"] = torch.tensor([1.0, 0.0])
        out = env.step(td)["next"]
        if out["done"]:
            break
        td = out
    assert out[K.CRASHED] and out["terminated"] and out["reward"] < -1
    assert not out[K.IS_SUCCESS]
    env.close()


def test_truncation_after_duration_seconds_as_highway_counts():
    config = {"duration": 2, "policy_frequency": 5}
    raw = gymnasium.make("parking-v0", config=config)
    raw.reset(seed=0)
    raw_steps, truncated = 0, False
    while not truncated:
        *_, truncated, _ = raw.step(np.zeros(2))
        raw_steps += 1
    raw.close()
    env = HighwayParkingEnv(config, seed=0)
    td = env.rollout(50)  # random actions cannot reach a wall or the goal in 2 s
    assert raw_steps in (10, 11)  # 2 s at 5 Hz, plus highway-env's float accumulation
    assert len(td) == raw_steps and td["next", "truncated"][-1]
    assert not td["next", "terminated"].any()
    env.close()


def test_same_seed_same_episode_different_seed_different():
    def first_obs(seed):
        env = HighwayParkingEnv({"vehicles_count": 4}, seed=seed)
        a, b = env.reset(), env.reset()
        env.close()
        return a, b
    a1, b1 = first_obs(7)
    a2, _ = first_obs(7)
    a3, _ = first_obs(8)
    assert torch.equal(a1[K.OBSERVATION], a2[K.OBSERVATION])
    assert torch.equal(a1[K.OBSTACLES], a2[K.OBSTACLES])
    assert not torch.equal(a1[K.OBSERVATION], a3[K.OBSERVATION])
    assert not torch.equal(a1[K.OBSERVATION], b1[K.OBSERVATION]), "resets must not repeat"


@pytest.mark.parametrize("config, key", [
    ({"lanes_count": 3}, "lanes_count"),
    ({"vehicles_count": -1}, "vehicles_count"),
    ({"vehicles_count": 27}, "vehicles_count"),
    ({"vehicles_count": "3"}, "vehicles_count"),
    ({"add_walls": 1}, "add_walls"),
    ({"duration": 0}, "duration"),
    ({"policy_frequency": 0}, "policy_frequency"),
    ({"simulation_frequency": 16}, "simulation_frequency"),
])
def test_bad_config_names_the_key(config, key):
    with pytest.raises(ValueError, match=key):
        HighwayParkingConfig.from_dict(config)


def test_bad_max_obstacles_and_config_type():
    with pytest.raises(ValueError, match="max_obstacles"):
        HighwayParkingEnv({"vehicles_count": 5}, max_obstacles=3)
    with pytest.raises(TypeError, match="config"):
        HighwayParkingEnv(config=[("vehicles_count", 1)])


def test_check_env_specs(env):
    check_env_specs(env)


def test_serial_env_batches_and_passes_specs():
    serial = SerialEnv(2, lambda: HighwayParkingEnv({"vehicles_count": 2, "duration": 2}))
    serial.set_seed(3)
    check_env_specs(serial)
    td = serial.rollout(12, break_when_any_done=False)
    assert td.batch_size == (2, 12)
    assert td[K.OBSTACLES].shape == (2, 12, 6, 6)
    assert not torch.equal(td[K.DESIRED_GOAL][0, 0], td[K.DESIRED_GOAL][1, 0]) or \
        not torch.equal(td[K.OBSERVATION][0, 0], td[K.OBSERVATION][1, 0])
    serial.close()


@pytest.mark.slow
def test_parallel_env():
    from functools import partial

    from torchrl.envs import ParallelEnv
    par = ParallelEnv(2, partial(HighwayParkingEnv, {"duration": 2}))
    par.set_seed(0)
    check_env_specs(par)
    assert par.rollout(5).batch_size == (2, 5)
    par.close()
