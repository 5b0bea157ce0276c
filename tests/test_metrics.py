"""Episode metrics on hand-built rollouts, Wilson intervals, summaries and table writers."""

import csv
import math

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from torchrl_park.envs.geometry import box_clearance, make_box
from torchrl_park.evaluation.metrics import (
    NEAR_MISS_CLEARANCE,
    EpisodeMetrics,
    episode_metrics,
    summarize,
    to_markdown,
    wilson_interval,
    write_csv,
)

DT = 0.1


def _pose(x, y, heading_deg=0.0, speed=0.0):
    h = math.radians(heading_deg)
    return [x, y, speed * math.cos(h), speed * math.sin(h), math.cos(h), math.sin(h)]


def make_rollout(states, actions, success=None, crashed=None, truncated=None, goal=(0, 0, 0),
                 extra=None):
    """A [T] rollout: ``states`` has T+1 rows (start + every reached state); flags are per step."""
    steps = len(actions)
    states = torch.tensor(states, dtype=torch.float32)
    assert states.shape[0] == steps + 1

    def flag(values):
        values = [False] * steps if values is None else values
        return torch.tensor(values, dtype=torch.bool).reshape(steps, 1)

    success, crashed, truncated = flag(success), flag(crashed), flag(truncated)
    terminated = success | crashed
    goal = torch.tensor(_pose(*goal), dtype=torch.float32).expand(steps, 6)
    td = TensorDict({
        "observation": states[:-1], "achieved_goal": states[:-1], "desired_goal": goal,
        "action": torch.tensor(actions, dtype=torch.float32),
        "next": {
            "observation": states[1:], "achieved_goal": states[1:], "desired_goal": goal,
            "reward": -torch.ones(steps, 1), "is_success": success, "crashed": crashed,
            "terminated": terminated, "truncated": truncated, "done": terminated | truncated,
        },
    }, batch_size=[steps])
    for key, value in (extra or {}).items():
        td.set(key, value)
    return td


def test_path_length_jerk_steering_and_time_to_park_on_a_known_episode():
    # 3-4-5 triangle legs: path length 5 + 5 = 10 m (a straight line would be shorter).
    states = [_pose(0, 0), _pose(3, 4), _pose(6, 0, heading_deg=30)]
    actions = [[0.0, 0.5], [0.6, -0.5]]
    (m,) = episode_metrics(make_rollout(states, actions, success=[False, True], goal=(6, 0, 0)), DT)
    assert m.path_length == pytest.approx(10.0)
    assert m.jerk == pytest.approx(0.6 / DT, rel=1e-5)  # one change of 0.6 in 0.1 s
    assert m.steering_change == pytest.approx(1.0)
    assert m.success and m.success_strict and not m.collision and not m.timeout
    assert m.time_to_park == pytest.approx(2 * DT)
    assert m.steps == 2
    assert m.final_position_error == pytest.approx(0.0, abs=1e-6)
    assert m.final_heading_error == pytest.approx(30.0, abs=1e-4)
    assert m.episode_return == pytest.approx(-2.0)
    assert math.isnan(m.planning_ms)


def test_crash_and_timeout_classification():
    states = [_pose(i, 0) for i in range(4)]
    actions = [[0.1, 0.0]] * 3
    (crash,) = episode_metrics(make_rollout(states, actions, crashed=[False, True, True]), DT)
    assert crash.collision and not crash.success and not crash.timeout
    assert math.isnan(crash.time_to_park)
    (timeout,) = episode_metrics(make_rollout(states, actions, truncated=[False, False, True]), DT)
    assert timeout.timeout and not timeout.collision and not timeout.success
    # Cut by the evaluation's max_steps (no done at all) is a timeout too.
    (cut,) = episode_metrics(make_rollout(states, actions), DT)
    assert cut.timeout


def test_heading_error_wraps_around_and_goal_distance():
    states = [_pose(0, 0), _pose(1, 1, heading_deg=-170)]
    (m,) = episode_metrics(make_rollout(states, [[0.0, 0.0]], goal=(4, 5, 170)), DT)
    assert m.final_heading_error == pytest.approx(20.0, abs=1e-4)
    assert m.final_position_error == pytest.approx(5.0)


def test_batched_rollout_scores_only_the_first_episode_of_each_row():
    states = [_pose(i, 0) for i in range(5)]
    actions = [[0.0, 0.0]] * 4
    done_early = make_rollout(states, actions, crashed=[False, True, True, True])
    # TorchRL pads a finished row by repeating its last step: make the padding move the car so
    # that counting it would show in the path length.
    rows = torch.stack([done_early, make_rollout(states, actions, success=[False] * 3 + [True])])
    first, second = episode_metrics(rows, DT)
    assert first.steps == 2 and first.path_length == pytest.approx(2.0) and first.collision
    assert second.steps == 4 and second.path_length == pytest.approx(4.0) and second.success
    # "all" cuts at every done: the three padded done steps of row 0 would count as episodes,
    # which is why "first" is the default for break-when-done rollouts.
    assert len(episode_metrics(rows, DT, episodes="all")) == 4


def test_highway_strict_flag_planning_time_and_clean_positions():
    states = [_pose(0, 0), _pose(1, 0)]
    noisy = torch.tensor([_pose(0.5, 0.5)], dtype=torch.float32)
    td = make_rollout(states, [[0.0, 0.0]], success=[True],
                      extra={("next", "is_success_strict"): torch.tensor([[False]]),
                             "planning_ms": torch.tensor([[12.5]])})
    td.set("observation", noisy)  # a noise transform perturbs observation, not achieved_goal
    (m,) = episode_metrics(td, DT)
    assert m.success and not m.success_strict
    assert m.planning_ms == pytest.approx(12.5)
    assert m.path_length == pytest.approx(1.0)


def test_bad_inputs_raise():
    td = make_rollout([_pose(0, 0), _pose(1, 0)], [[0.0, 0.0]])
    with pytest.raises(ValueError, match="dt"):
        episode_metrics(td, 0.0)
    with pytest.raises(ValueError, match="episodes"):
        episode_metrics(td, DT, episodes="some")
    with pytest.raises(TypeError, match="TensorDict"):
        episode_metrics({"observation": 1}, DT)
    with pytest.raises(ValueError, match="non-empty"):
        summarize([])


def test_wilson_interval_known_values():
    low, high = wilson_interval(0, 10)
    assert low == 0.0 and high == pytest.approx(0.27753, abs=1e-5)
    low, high = wilson_interval(5, 10)
    assert (low, high) == (pytest.approx(0.23659, abs=1e-5), pytest.approx(0.76341, abs=1e-5))
    for n in range(1, 30):  # exact bounds at 0/n and n/n (error bars must not go negative)
        assert wilson_interval(0, n)[0] == 0.0 and wilson_interval(n, n)[1] == 1.0


def _metrics(success, collision, time_to_park, error):
    nan = math.nan
    return EpisodeMetrics(success=success, success_strict=success, collision=collision,
                          timeout=not (success or collision), near_miss=collision,
                          least_clearance=0.0 if collision else 0.3, steps=10,
                          time_to_park=time_to_park, final_position_error=error,
                          final_heading_error=1.0, path_length=2.0, steering_change=0.1,
                          jerk=0.5, episode_return=-1.0, planning_ms=nan)


def test_summarize_rates_intervals_medians():
    metrics = [_metrics(True, False, 2.0, 0.1), _metrics(True, False, 4.0, 0.3),
               _metrics(False, True, math.nan, 5.0), _metrics(False, False, math.nan, 3.0),
               _metrics(True, False, 3.0, 0.2)]
    s = summarize(metrics)
    assert s["episodes"] == 5
    assert s["success_count"] == 3 and s["success_rate"] == pytest.approx(0.6)
    assert (s["success_ci_low"], s["success_ci_high"]) == wilson_interval(3, 5)
    assert s["collision_rate"] == pytest.approx(0.2) and s["timeout_rate"] == pytest.approx(0.2)
    # time to park over the successful episodes only: 2, 3, 4
    assert s["time_to_park_median"] == pytest.approx(3.0)
    assert (s["time_to_park_q25"], s["time_to_park_q75"]) == (pytest.approx(2.5), pytest.approx(3.5))
    assert s["final_position_error_median"] == pytest.approx(0.3)
    assert s["jerk_mean"] == pytest.approx(0.5)
    assert math.isnan(s["planning_ms_mean"])


def test_markdown_table():
    rows = [{"method": "a|b", "rate": 0.5, "err": math.nan, "n": 3},
            {"method": "c", "rate": 0.123456, "err": 2.0, "n": 4}]
    text = to_markdown(rows, ["method", ("rate", "success rate"), "err"])
    lines = text.strip().splitlines()
    assert lines[0] == "| method | success rate | err |"
    assert lines[2] == "| a\\|b | 0.5 | – |"
    assert lines[3] == "| c | 0.123 | 2 |"
    with pytest.raises(ValueError, match="'missing'"):
        to_markdown(rows, ["missing"])
    with pytest.raises(ValueError, match="empty"):
        to_markdown([])


def test_write_csv_atomic_and_readable(tmp_path):
    rows = [{"method": "a", "rate": 0.5}, {"method": "b", "rate": math.nan, "extra": 1}]
    path = write_csv(rows, tmp_path / "results.csv")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["results.csv"]  # no temp files left
    with open(path, newline="") as handle:
        back = list(csv.DictReader(handle))
    assert list(back[0]) == ["method", "rate", "extra"]
    assert back[0] == {"method": "a", "rate": "0.5", "extra": ""}
    assert math.isnan(float(back[1]["rate"])) and back[1]["extra"] == "1"
    with pytest.raises(ValueError, match="folder"):
        write_csv(rows, tmp_path / "missing" / "x.csv")


def _sampled_gap(a, b, n=400):
    """Brute force: least distance between points spread along both boxes' edges."""
    from torchrl_park.envs.geometry import box_corners

    def edge_points(box):
        corners = box_corners(box)
        t = np.linspace(0, 1, n)[:, None]
        return np.concatenate([corners[k] + t * (corners[(k + 1) % 4] - corners[k]) for k in range(4)])

    pa, pb = edge_points(a), edge_points(b)
    return np.linalg.norm(pa[:, None] - pb[None], axis=-1).min()


def test_box_clearance_is_the_gap_between_boxes_and_zero_where_they_overlap():
    rng = np.random.default_rng(0)
    car = make_box(0.0, 0.0, 4.7, 1.9, 0.3)
    # Corner against edge, edge against edge, and rotated boxes: the sampled boundary distance.
    for _ in range(20):
        other = make_box(rng.uniform(-6, 6), rng.uniform(-6, 6), rng.uniform(0.3, 5), rng.uniform(0.3, 2),
                         rng.uniform(-np.pi, np.pi))
        gap = float(box_clearance(car, other))
        if gap > 0:
            assert gap == pytest.approx(_sampled_gap(car, other), abs=2e-2)
    side = make_box(0.0, 1.9 / 2 + 0.5 + 0.07, 3.0, 1.0, 0.0)  # 7 cm beside the car's long side
    assert float(box_clearance(make_box(0, 0, 4.7, 1.9, 0.0), side)) == pytest.approx(0.07)
    # A cross: no corner inside the other box, yet they overlap.
    cross = box_clearance(make_box(0, 0, 6.0, 0.5, 0.0), make_box(0, 0, 0.5, 6.0, 0.0))
    assert float(cross) == 0.0
    batch = box_clearance(car[None, None], np.stack([side, side + [10, 0, 0, 0, 0, 0]])[None])
    assert batch.shape == (1, 2)


def test_least_clearance_and_near_miss_follow_the_closest_pose_between_decisions():
    # A car drives along x past a parked box whose corner pokes towards the path between two
    # decisions; the 1 x 1 box sits 0.5 + 0.04 m beside the car's flank at x = 1.
    wall = torch.tensor(make_box(1.0, 1.9 / 2 + 0.5 + 0.04, 1.0, 1.0, 0.0), dtype=torch.float32)
    far = torch.tensor(make_box(30.0, 30.0, 1.0, 1.0, 0.0), dtype=torch.float32)

    def rollout(y_offset, masked_far=True):
        states = [_pose(-6.0, y_offset), _pose(8.0, y_offset), _pose(20.0, y_offset)]
        obstacles = torch.stack([wall, far]).expand(2, 2, 6)
        mask = torch.tensor([[True, masked_far]] * 2)
        return make_rollout(states, [[0.0, 0.0]] * 2, extra={"obstacles": obstacles, "obstacles_mask": mask})

    car = (4.7, 1.9)
    (close,) = episode_metrics(rollout(0.0), DT, car_size=car)
    # The decisions at x = -6 and 8 pass the box 4.15 m away; only the pose half way (x = 1) is
    # beside it and sees the 4 cm gap.
    assert close.least_clearance == pytest.approx(0.04, abs=1e-5)
    assert close.near_miss and not close.collision and 0.04 < NEAR_MISS_CLEARANCE
    (clear,) = episode_metrics(rollout(-0.3), DT, car_size=car)
    assert clear.least_clearance == pytest.approx(0.34, abs=1e-5) and not clear.near_miss
    (none,) = episode_metrics(rollout(0.0), DT)
    assert math.isnan(none.least_clearance) and not none.near_miss
    (crash,) = episode_metrics(make_rollout([_pose(0, 0), _pose(1, 0)], [[0.0, 0.0]], crashed=[True]), DT,
                               car_size=car)
    assert crash.least_clearance == 0.0 and crash.near_miss
    s = summarize([close, clear, none])
    assert s["near_miss_count"] == 1 and s["least_clearance_median"] == pytest.approx(0.19, abs=1e-5)
    for bad in ((4.7,), (4.7, -1.0), (4.7, math.nan), "ab", (True, 1.0)):
        with pytest.raises(ValueError, match="car_size"):
            episode_metrics(rollout(0.0), DT, car_size=bad)
