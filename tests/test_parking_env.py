"""ParkingEnv: specs, contact, success, seeding, batching, bad input, ecosystem fit."""

from __future__ import annotations

import functools
import math

import numpy as np
import pytest
import torch
from torchrl.envs.utils import check_env_specs

from torchrl_park.envs import (
    SCENARIOS,
    CarDynamics,
    DynamicsRandomization,
    ParkingConfig,
    ParkingEnv,
)
from torchrl_park.envs.geometry import box_corners, make_box, points_in_box
from torchrl_park.envs.scenarios import Layout, _walls
from torchrl_park.envs.simulator import ParkingSimulator
from torchrl_park.models.bicycle import KinematicBicycleModel

CAR = CarDynamics()


def _random_actions(steps: int, batch: tuple, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.rand(steps, *batch, 2, generator=g) * 2 - 1


def _drive(env: ParkingEnv, actions: torch.Tensor):
    td = env.reset()
    out = []
    for a in actions:
        td["action"] = a
        td = env.step(td)
        out.append(td["next"].clone())
        td = td["next"]
    return torch.stack(out)


def _penetration(corners: np.ndarray, boxes: np.ndarray) -> float:
    """Deepest overlap (m) between an ego footprint [4,2] and boxes [K,6], both ways."""
    ego = np.array([*corners.mean(0), CAR.length / 2, CAR.width / 2, 0, 0])
    edge = corners[0] - corners[1]
    ego[4:] = edge / np.linalg.norm(edge)
    depth = 0.0
    for box in boxes:
        for pts, b in ((corners, box), (box_corners(box), ego)):
            d = pts - b[:2]
            along = np.abs(d @ b[4:6])
            across = np.abs(d @ np.array([-b[5], b[4]]))
            inside = (along < b[2]) & (across < b[3])
            if inside.any():
                depth = max(depth, float(np.min(np.stack([b[2] - along, b[3] - across])[:, inside], axis=0).max()))
    return depth


@pytest.mark.parametrize("scenario", sorted(SCENARIOS))
def test_check_env_specs_every_scenario(scenario):
    check_env_specs(ParkingEnv(scenario, seed=1))


def test_check_env_specs_batched_with_range_sensor():
    env = ParkingEnv("pillars", batch_size=(3,), seed=0, range_sensor_rays=6)
    check_env_specs(env)
    td = env.reset()
    assert td["obstacles"].shape == (3, env.sim.obstacle_rows, 6)
    assert td["range"].shape == (3, 6)
    assert td["obstacles_mask"].sum(-1).min() >= 4  # at least the walls


def test_same_seed_bit_identical_and_different_seed_differs():
    actions = _random_actions(40, (2,), seed=0)
    a = _drive(ParkingEnv("perpendicular", batch_size=(2,), seed=7), actions)
    b = _drive(ParkingEnv("perpendicular", batch_size=(2,), seed=7), actions)
    c = _drive(ParkingEnv("perpendicular", batch_size=(2,), seed=8), actions)
    assert (a == b).all()
    assert not torch.equal(a["observation"], c["observation"])


def test_sub_envs_are_independent_of_batch_size():
    actions = _random_actions(30, (3,), seed=1)
    three = _drive(ParkingEnv("parallel", batch_size=(3,), seed=3), actions)
    two = _drive(ParkingEnv("parallel", batch_size=(2,), seed=3), actions[:, :2])
    assert torch.equal(three[:, :2]["observation"], two["observation"])
    assert not torch.equal(three[:, 0]["desired_goal"], three[:, 1]["desired_goal"])


def test_partial_reset_touches_only_masked_sub_envs():
    env = ParkingEnv("perpendicular", batch_size=(3,), seed=0)
    td = env.reset()
    td["action"] = torch.full((3, 2), 0.5)
    td = env.step(td)["next"]
    before = td.clone()
    mask = torch.tensor([[False], [True], [False]])
    after = env.reset(td.set("_reset", mask))
    for i in (0, 2):
        assert torch.equal(after["observation"][i], before["observation"][i])
        assert torch.equal(after["desired_goal"][i], before["desired_goal"][i])
    assert not torch.equal(after["desired_goal"][1], before["desired_goal"][1])
    assert (after["observation"][1, 2:4] == 0).all()  # a fresh episode starts at rest


def test_free_motion_matches_the_oracle_bicycle():
    env = ParkingEnv("empty", batch_size=(4,), seed=2)
    model = KinematicBicycleModel(CAR, dt=env.config.dt, substeps=env.config.physics_substeps)
    td = env.reset()
    worst = 0.0
    for a in _random_actions(25, (4,), seed=5):
        td["action"] = a
        predicted = model(td["observation"].double(), a.double())
        td = env.step(td)["next"]
        assert not td["crashed"].any()
        worst = max(worst, (predicted - td["observation"].double()).abs().max().item())
    # float32 observations in, float32 out: agreement to float32 rounding
    assert worst < 1e-4


def test_observation_is_the_pymunk_body_pose():
    env = ParkingEnv("empty", seed=0)
    td = env.reset()
    td["action"] = torch.tensor([1.0, 0.7])
    td = env.step(td)["next"]
    body = env.sim.worlds[0].body
    expected = [body.position.x, body.position.y, body.velocity.x, body.velocity.y,
                math.cos(body.angle), math.sin(body.angle)]
    assert torch.allclose(td["observation"].double(), torch.tensor(expected, dtype=torch.float64), atol=1e-5)


def _wall_layout(start):
    walls = _walls(20.0, 15.0)
    parked = make_box(10.0, 0.0, CAR.length, CAR.width, math.pi / 2)
    slot = make_box(-10.0, 0.0, 6.0, 3.0, 0.0)
    return Layout((20.0, 15.0), walls, parked[None], slot, np.asarray(start, dtype=float))


@pytest.mark.parametrize(
    "start, throttle, steer",
    [
        ((0.0, 0.0, 0.0), 1.0, 0.0),  # head-on into a parked car at full speed
        ((12.0, 8.0, math.radians(80)), 1.0, 0.3),  # steep, steering into the top wall
        ((0.0, 11.0, math.radians(8)), 1.0, 0.15),  # grazing the top wall
        ((0.0, 0.0, math.pi), -1.0, 0.0),  # reversing at full speed into the parked car
        ((-5.0, 0.0, 0.0), -1.0, 0.2),  # reversing into the left wall
        ((0.0, -10.0, math.radians(-45)), 1.0, -1.0),  # full lock into the bottom wall
    ],
)
def test_car_never_passes_through_walls_or_cars(start, throttle, steer):
    config = ParkingConfig(scenario="empty", terminate_on_collision=False, max_obstacles=8)
    sim = ParkingSimulator(config, 1, seed=0)
    layout = _wall_layout(start)
    sim.reset(layouts={0: layout})
    boxes = layout.all_obstacles
    deepest, top_speed = 0.0, 0.0
    for _ in range(120):
        sim.step(np.array([[throttle, steer]]))
        top_speed = max(top_speed, abs(sim.speed[0]))
        deepest = max(deepest, _penetration(sim.footprint()[0], boxes))
    assert sim.crashed[0], "the car was meant to hit something"
    assert top_speed > 0.9 * min(CAR.max_speed, CAR.max_reverse_speed)
    assert deepest < 0.05, f"penetrated {deepest:.3f} m"
    # never on the far side of the parked car / walls
    x, y = sim.pose[0, :2]
    assert -20 < x < 20 and -15 < y < 15
    assert not points_in_box(sim.pose[:, None, :2], boxes[-1:]).any()


def test_collision_terminates_by_default_and_latches_when_not():
    layout = _wall_layout((0.0, 0.0, 0.0))
    for terminate in (True, False):
        sim = ParkingSimulator(ParkingConfig(scenario="empty", terminate_on_collision=terminate,
                                             max_obstacles=8), 1, seed=0)
        sim.reset(layouts={0: layout})
        hit_at = None
        for k in range(60):
            sim.step(np.array([[1.0, 0.0]]))
            if sim.crashed[0] and hit_at is None:
                hit_at = k
        assert hit_at is not None
        assert sim.terminated()[0] == terminate
        assert sim.crashed[0]  # latched even after the car bounced off
        reward = sim.reward()[0]
        assert reward < -sim.config.reward.collision_penalty


def test_strict_success_needs_footprint_heading_and_speed():
    config = ParkingConfig(scenario="empty", max_obstacles=8)
    slot = make_box(-10.0, 0.0, CAR.length + 0.8, CAR.width + 0.8, 0.0)

    def outcome(start):
        sim = ParkingSimulator(config, 1, seed=0)
        sim.reset(layouts={0: Layout((20.0, 15.0), _walls(20.0, 15.0), np.zeros((0, 6)), slot,
                                     np.asarray(start, dtype=float))})
        sim.step(np.zeros((1, 2)))
        return bool(sim.success[0]), bool(sim.terminated()[0])

    assert outcome((-10.0, 0.0, math.radians(5))) == (True, True)
    assert outcome((-10.0, 0.0, math.radians(15)))[0] is False  # heading error > 10 deg
    assert outcome((-10.0, 0.0, math.pi))[0] is False  # parked the wrong way round
    assert outcome((-9.4, 0.0, 0.0))[0] is False  # nose 0.2 m out of the slot
    assert outcome((-10.0, 0.0, 0.0))[0] is True

    sim = ParkingSimulator(config, 1, seed=0)
    sim.reset(layouts={0: Layout((20.0, 15.0), _walls(20.0, 15.0), np.zeros((0, 6)), slot,
                                 np.array([-10.0, 0.0, 0.0]))})
    sim.step(np.array([[1.0, 0.0]]))  # 0.3 m/s after one step: too fast
    assert not sim.success[0]


def test_reward_is_weighted_goal_distance():
    env = ParkingEnv("perpendicular", seed=4)
    td = env.reset()
    td["action"] = torch.tensor([0.3, -0.2])
    nxt = env.step(td)["next"]
    w = torch.tensor(env.config.reward.weights)
    expected = -((nxt["observation"] - nxt["desired_goal"]).abs() @ w).sqrt()
    assert torch.allclose(nxt["reward"].squeeze(), expected, atol=1e-5)


def test_time_limit_truncates():
    env = ParkingEnv("empty", seed=0, max_episode_steps=5)
    from tensordict.nn import TensorDictModule

    still = TensorDictModule(lambda obs: torch.zeros(2), in_keys=["observation"], out_keys=["action"])
    td = env.rollout(20, policy=still)
    assert td.shape[-1] == 5
    assert td["next", "truncated"][-1].item() and not td["next", "terminated"][-1].item()


def test_out_of_range_actions_are_clipped_to_the_spec():
    a = _drive(ParkingEnv("empty", seed=3), torch.tensor([[[5.0, -9.0]]] * 5).squeeze(1))
    b = _drive(ParkingEnv("empty", seed=3), torch.tensor([[[1.0, -1.0]]] * 5).squeeze(1))
    assert torch.equal(a["observation"], b["observation"])


@pytest.mark.parametrize("bad, error", [
    (torch.tensor([[float("nan"), 0.0], [0.0, 0.0]]), ValueError),
    (torch.tensor([[float("inf"), 0.0], [0.0, 0.0]]), ValueError),
    (torch.zeros(2, 3), ValueError),
    (torch.zeros(2), ValueError),
    (torch.zeros(2, 2, dtype=torch.int64), TypeError),
])
def test_bad_actions_raise_naming_the_key(bad, error):
    env = ParkingEnv("empty", batch_size=(2,), seed=0)
    td = env.reset()
    with pytest.raises(error, match="action"):
        env.step(td.set("action", bad))


def test_unknown_scenario_and_impossible_configs_list_allowed_values():
    with pytest.raises(ValueError, match="allowed.*empty.*parallel.*perpendicular.*pillars"):
        ParkingEnv("garage")
    with pytest.raises(ValueError, match="slot_clearance"):
        ParkingEnv("perpendicular", slot_clearance=0.05)
    with pytest.raises(ValueError, match="physics_substeps"):
        ParkingEnv("empty", physics_substeps=1)
    with pytest.raises(ValueError, match="unknown ParkingEnv option.*allowed"):
        ParkingEnv("empty", max_steps=3)
    with pytest.raises(ValueError, match="max_obstacles"):
        ParkingEnv("perpendicular", max_obstacles=3)
    with pytest.raises(ValueError, match="wheelbase"):
        CarDynamics(wheelbase=-1.0)
    with pytest.raises(ValueError, match="allowed"):
        DynamicsRandomization({"mass": (1.0, 2.0)})
    with pytest.raises(TypeError, match="scenario.*config="):  # a config passed where the name goes
        ParkingEnv(ParkingConfig(scenario="empty"))
    with pytest.raises(TypeError, match="config must be a ParkingConfig"):
        ParkingEnv(config={"scenario": "empty"})


def test_dynamics_randomisation_is_per_sub_env_and_within_range():
    rand = DynamicsRandomization({"wheelbase": (2.4, 3.2), "drag": (0.0, 0.5)})
    env = ParkingEnv("empty", batch_size=(4,), seed=0, randomization=rand)
    env.reset()
    wb = env.dynamics_parameters["wheelbase"]
    assert ((wb >= 2.4) & (wb <= 3.2)).all() and wb.unique().numel() == 4
    first = wb.clone()
    env.reset()
    assert not torch.equal(first, env.dynamics_parameters["wheelbase"])


def test_range_sensor_measures_distance_to_walls():
    config = ParkingConfig(scenario="empty", range_sensor_rays=4, range_sensor_max=30.0, max_obstacles=8)
    sim = ParkingSimulator(config, 1, seed=0)
    sim.reset(layouts={0: Layout((20.0, 15.0), _walls(20.0, 15.0), np.zeros((0, 6)),
                                 make_box(5, 5, 5, 2, 0), np.array([0.0, 0.0, 0.0]))})
    # rays at 0, 90, 180, 270 degrees from the car centre; the ego itself is not seen
    assert np.allclose(sim.ranges()[0], [20.0, 15.0, 20.0, 15.0], atol=1e-6)


def test_obstacles_rows_are_the_layout():
    env = ParkingEnv("perpendicular", seed=5)
    td = env.reset()
    layout = env.sim.worlds[0].layout
    n = len(layout.all_obstacles)
    assert td["obstacles_mask"].sum().item() == n
    assert torch.allclose(td["obstacles"][:n].double(), torch.from_numpy(layout.all_obstacles), atol=1e-5)
    assert (td["obstacles"][n:] == 0).all()
    slot = td["goal_slot"]
    assert torch.allclose(td["desired_goal"][[0, 1, 4, 5]], slot[[0, 1, 4, 5]])


def test_serial_env_and_collector():
    from torchrl.collectors import Collector
    from torchrl.envs import SerialEnv

    serial = SerialEnv(2, lambda: ParkingEnv("perpendicular", seed=0))
    check_env_specs(serial)
    serial.set_seed(11)
    assert serial.rollout(5).shape == (2, 5)
    collector = Collector(ParkingEnv("parallel", batch_size=(2,), seed=0), policy=None,
                          frames_per_batch=20, total_frames=40)
    batches = [b for b in collector]
    collector.shutdown()
    assert len(batches) == 2 and batches[0].numel() == 20


def _lots(td) -> torch.Tensor:
    """What makes a lot: the obstacles, the goal slot and the start state, per sub-env."""
    return torch.cat([td["obstacles"].flatten(-2), td["goal_slot"], td["observation"]], -1)


def test_unseeded_envs_draw_fresh_lots_and_set_seed_reproduces():
    lots = [_lots(ParkingEnv("perpendicular").reset()) for _ in range(2)]
    assert not torch.equal(lots[0], lots[1])  # seed=None: fresh entropy, not seed 0
    actions = _random_actions(20, (2,), seed=3)
    runs = []
    for _ in range(2):
        env = ParkingEnv("perpendicular", batch_size=(2,))
        env.set_seed(21)
        runs.append(_drive(env, actions))
    assert (runs[0] == runs[1]).all()  # set_seed on an unseeded env is bit-reproducible
    seeded = _drive(ParkingEnv("perpendicular", batch_size=(2,), seed=21), actions)
    assert (seeded == runs[0]).all()  # and the same as passing the seed to the constructor


def test_serial_env_workers_get_distinct_lots_unless_seeded():
    from torchrl.envs import SerialEnv

    unseeded = SerialEnv(2, lambda: ParkingEnv("perpendicular"))
    lots = _lots(unseeded.reset())
    assert not torch.equal(lots[0], lots[1])  # each worker drew its own entropy
    seeded = []
    for _ in range(2):
        env = SerialEnv(2, lambda: ParkingEnv("perpendicular"))
        env.set_seed(11)
        torch.manual_seed(0)  # rollout() without a policy samples actions from torch's generator
        seeded.append(env.rollout(8, break_when_any_done=False))
    assert (seeded[0] == seeded[1]).all()
    first = _lots(seeded[0][:, 0])
    assert not torch.equal(first[0], first[1])  # set_seed hands each worker its own seed


@pytest.mark.slow
def test_parallel_env_workers_get_distinct_lots_unless_seeded():
    from torchrl.envs import ParallelEnv

    parallel = ParallelEnv(2, functools.partial(ParkingEnv, "pillars"))
    try:
        lots = _lots(parallel.reset())
        assert not torch.equal(lots[0], lots[1])
        parallel.set_seed(11)
        torch.manual_seed(0)
        roll = parallel.rollout(5)
        assert roll.shape == (2, 5) and roll["next", "observation"].isfinite().all()
        parallel.set_seed(11)
        torch.manual_seed(0)
        again = parallel.rollout(5)
        assert torch.equal(roll["observation"], again["observation"])
    finally:
        parallel.close()


@pytest.mark.parametrize("bad", [-1, -(2**40), 1.5, "3", True])
def test_bad_seeds_raise_naming_the_seed(bad):
    with pytest.raises(ValueError, match=r"^seed must be an int >= 0 or None, got"):
        ParkingEnv("empty", seed=bad)
    env = ParkingEnv("empty", batch_size=(2,), seed=0)
    with pytest.raises(ValueError, match=r"^seed must be an int >= 0 or None, got"):
        env.set_seed(bad)
    with pytest.raises(ValueError, match=r"^seeds\[1\] must be an int >= 0, got"):
        env.seed_sub_envs([0, bad])
    with pytest.raises(ValueError, match=r"^seeds\[0\] must be an int >= 0, got None"):
        env.seed_sub_envs([None, 1])
    with pytest.raises(ValueError, match="seeds has 3 entries for 2 sub-envs"):
        env.seed_sub_envs([0, 1, 2])
    env.seed_sub_envs([np.int64(4), torch.tensor(5)])  # integer-likes are seeds
    check = ParkingEnv("empty", seed=4).reset()
    assert torch.equal(env.reset()["observation"][0], check["observation"])
