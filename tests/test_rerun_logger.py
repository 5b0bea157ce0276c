"""RolloutLogger: read the .rrd back and check entity paths, row counts, steps and geometry."""

from __future__ import annotations

import math
import os
import shutil
import subprocess
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest
import torch
from rerun.chunk import RrdReader
from tensordict import TensorDict

from torchrl_park.envs.dynamics import CarDynamics
from torchrl_park.evaluation.rollouts import split_rollout
from torchrl_park.viz.rerun_logger import RolloutLogger

OBSTACLES = torch.tensor([
    [0.0, 10.0, 15.0, 0.1, 1.0, 0.0],  # wall
    [6.0, 5.0, 2.35, 0.95, 0.0, 1.0],  # parked car
    [0.0, 0.0, 0.0, 0.0, 1.0, 0.0],  # padding
])
MASK = torch.tensor([True, True, False])
GOAL_SLOT = torch.tensor([3.0, 5.0, 2.6, 1.2, 0.0, 1.0])


def read_rrd(path) -> dict[str, dict]:
    """Entity path -> {"rows", "static", "step" (sorted), "columns" {name: values in step order}}."""
    out: dict[str, dict] = defaultdict(lambda: {"rows": 0, "static": False, "step": [], "columns": defaultdict(list)})
    for chunk in RrdReader(path).stream():
        entry = out[chunk.entity_path]
        entry["rows"] += chunk.num_rows
        entry["static"] = chunk.is_static
        batch = chunk.to_record_batch()
        steps = batch.column("step").to_pylist() if "step" in batch.schema.names else [None] * chunk.num_rows
        entry["step"].extend(steps)
        for name in batch.schema.names:
            if ":" in name:
                entry["columns"][name].extend(zip(steps, batch.column(name).to_pylist(), strict=True))
    for entry in out.values():
        if not entry["static"]:
            entry["step"].sort()
            entry["columns"] = {k: [v for _, v in sorted(vs, key=lambda sv: sv[0])] for k, vs in entry["columns"].items()}
    return dict(out)


def state(x, y, heading, speed=1.0):
    return torch.tensor([x, y, speed * math.cos(heading), speed * math.sin(heading),
                         math.cos(heading), math.sin(heading)])


def first_td():
    return TensorDict(observation=state(-8.0, -4.0, 0.0), obstacles=OBSTACLES, obstacles_mask=MASK,
                      goal_slot=GOAL_SLOT, desired_goal=torch.tensor([3.0, 5.0, 0.0, 0.0, 0.0, 1.0]))


def step_td(t, *, hull=False, candidates=12, horizon=5):
    heading = 0.1 * t
    td = TensorDict(
        observation=state(-8.0 + t, -4.0 + 0.5 * t, heading, speed=-0.5 if t == 2 else 1.0),
        obstacles=OBSTACLES, obstacles_mask=MASK, goal_slot=GOAL_SLOT,
        action=torch.tensor([0.25 * (t % 3) - 0.25, -0.1 * t]),
        plan_states=torch.randn(horizon, 6),
        candidate_states=torch.randn(candidates, horizon, 6),
        planning_ms=torch.tensor([2.0 + t]),
        next=TensorDict(reward=torch.tensor([-1.0 / (t + 1)])),
    )
    if hull:
        lo = torch.randn(horizon, 6)
        td["hull_lo"], td["hull_hi"] = lo, lo + torch.rand(horizon, 6)
    return td


def log_episode(logger, index, steps, **kwargs):
    logger.begin_episode(index, first_td())
    for t in range(steps):
        logger.log_step(step_td(t, **kwargs))
    logger.end_episode()


def rerun_cli() -> str:
    exe = Path(sys.executable).with_name("rerun")
    return str(exe) if exe.exists() else shutil.which("rerun")


def assert_verifies(path):
    """``rerun rrd verify`` accepts the file (exit code 0)."""
    env = {**os.environ, "CI": "1"}  # the CLI skips its usage analytics on CI
    result = subprocess.run([rerun_cli(), "rrd", "verify", str(path)], capture_output=True, text=True,
                            timeout=120, env=env)
    assert result.returncode == 0, result.stdout + result.stderr


def test_car_size_defaults_match_car_dynamics(tmp_path):
    logger = RolloutLogger(tmp_path / "a.rrd")
    assert (logger.car_length, logger.car_width) == (CarDynamics().length, CarDynamics().width)
    logger.close()


def test_manual_episode_paths_rows_and_geometry(tmp_path):
    steps = 7
    path = tmp_path / "rollouts.rrd"
    with RolloutLogger(path, car_length=4.0, car_width=2.0, max_candidates=8) as logger:
        assert not path.exists() and (tmp_path / "rollouts.rrd.partial").exists()
        log_episode(logger, 0, steps)
    assert path.exists() and not (tmp_path / "rollouts.rrd.partial").exists()
    data = read_rrd(path)
    p = "/episodes/0"
    for static in ("lot/obstacles", "lot/goal_slot", "lot/goal_pose"):
        assert data[f"{p}/{static}"]["static"] and data[f"{p}/{static}"]["rows"] == 1
    for name in ("ego/footprint", "ego/trail", "plan/chosen", "plan/candidates", "metrics/reward",
                 "metrics/speed", "metrics/steering", "metrics/acceleration", "metrics/planning_ms"):
        assert data[f"{p}/{name}"]["rows"] == steps, name
        assert data[f"{p}/{name}"]["step"] == list(range(steps)), name
    assert f"{p}/plan/hull" not in data  # no hull keys given, no hull entity

    # Only the two real obstacle rows are drawn, each a closed 5-point polygon.
    obstacle_strips = data[f"{p}/lot/obstacles"]["columns"]["LineStrips2D:strips"][0][1]
    assert len(obstacle_strips) == 2 and all(len(s) == 5 and s[0] == s[-1] for s in obstacle_strips)

    # The footprint at step 3 is a 4 x 2 rectangle around (x, y) rotated by the heading.
    corners = np.array(data[f"{p}/ego/footprint"]["columns"]["LineStrips2D:strips"][3][0])[:4]
    x, y, heading = -8.0 + 3, -4.0 + 1.5, 0.3
    assert np.allclose(corners.mean(0), [x, y], atol=1e-5)
    forward = corners[0] - corners[1]
    side = corners[0] - corners[3]
    assert np.isclose(np.linalg.norm(forward), 4.0, atol=1e-5) and np.isclose(np.linalg.norm(side), 2.0, atol=1e-5)
    assert np.isclose(math.atan2(forward[1], forward[0]), heading, atol=1e-5)

    # The trail grows by one point per step and ends at the current position.
    trails = data[f"{p}/ego/trail"]["columns"]["LineStrips2D:strips"]
    assert [len(t[0]) for t in trails] == list(range(1, steps + 1))
    assert np.allclose(trails[-1][0][-1], [-8.0 + steps - 1, -4.0 + 0.5 * (steps - 1)], atol=1e-5)

    # Time series carry the step's values; speed is signed (reversing at step 2).
    def series(name):
        return [v[0] for v in data[f"{p}/metrics/{name}"]["columns"]["Scalars:scalars"]]
    assert np.allclose(series("reward"), [-1.0 / (t + 1) for t in range(steps)])
    assert np.allclose(series("steering"), [-0.1 * t for t in range(steps)], atol=1e-6)
    assert np.allclose(series("planning_ms"), [2.0 + t for t in range(steps)])
    assert series("speed")[2] == pytest.approx(-0.5) and series("speed")[3] == pytest.approx(1.0)

    # Candidates are capped at max_candidates.
    assert all(len(c) == 8 for c in data[f"{p}/plan/candidates"]["columns"]["LineStrips2D:strips"])


def test_hull_boxes_only_when_given_and_file_verifies(tmp_path):
    path = tmp_path / "hull.rrd"
    with RolloutLogger(path) as logger:
        log_episode(logger, 0, 4)
        log_episode(logger, 1, 6, hull=True, horizon=3)
    data = read_rrd(path)
    assert "/episodes/0/plan/hull" not in data
    hull = data["/episodes/1/plan/hull"]
    assert hull["rows"] == 6 and all(len(boxes) == 3 for boxes in hull["columns"]["Boxes2D:centers"])
    assert_verifies(path)
    assert len(RrdReader(path).blueprints()) == 1  # the default layout: a tab per episode


def test_no_blueprint_when_disabled(tmp_path):
    with RolloutLogger(tmp_path / "plain.rrd", blueprint=False) as logger:
        log_episode(logger, 0, 2)
    assert RrdReader(tmp_path / "plain.rrd").blueprints() == []
    assert read_rrd(tmp_path / "plain.rrd")["/episodes/0/ego/footprint"]["rows"] == 2


def test_two_loggers_coexist(tmp_path):
    a, b = RolloutLogger(tmp_path / "a.rrd"), RolloutLogger(tmp_path / "b.rrd")
    a.begin_episode(0, first_td())
    b.begin_episode(0, first_td())
    for t in range(5):
        a.log_step(step_td(t))
        if t < 3:
            b.log_step(step_td(t))
    a.close()
    b.close()
    assert read_rrd(tmp_path / "a.rrd")["/episodes/0/ego/footprint"]["rows"] == 5
    assert read_rrd(tmp_path / "b.rrd")["/episodes/0/ego/footprint"]["rows"] == 3


def synthetic_rollout(batch, steps, done_at=()):
    """A [B, T] rollout TensorDict shaped like TorchRL's, with done set at (row, t) pairs."""
    tds = [step_td(t) for t in range(steps)]
    row = torch.stack(tds)
    row["next", "observation"] = row["observation"] + 0.1
    row["next", "done"] = torch.zeros(steps, 1, dtype=torch.bool)
    rollout = torch.stack([row.clone() for _ in range(batch)])
    for b, t in done_at:
        rollout["next", "done"][b, t] = True
    return rollout


def test_log_rollout_batched_splits_rows_and_dones(tmp_path):
    rollout = synthetic_rollout(batch=2, steps=6, done_at=[(0, 2)])
    path = tmp_path / "r.rrd"
    with RolloutLogger(path) as logger:
        indices = logger.log_rollout(rollout, episode_index=3)
        assert indices == [3, 4, 5]  # row 0 -> steps 0..2 and 3..5; row 1 -> 0..5
        assert logger.log_rollout(rollout[0], episodes="first") == [6]
    data = read_rrd(path)
    rows = {i: data[f"/episodes/{i}/ego/footprint"]["rows"] for i in (3, 4, 5, 6)}
    assert rows == {3: 3, 4: 3, 5: 6, 6: 3}
    assert data["/episodes/4/metrics/reward"]["step"] == [0, 1, 2]  # each episode restarts at step 0
    assert not any(k.startswith(("/episodes/0/", "/episodes/1/", "/episodes/2/")) for k in data)


def test_split_rollout_modes():
    rollout = synthetic_rollout(batch=1, steps=5, done_at=[(0, 1), (0, 3)])[0]
    assert [p.batch_size[0] for p in split_rollout(rollout)] == [2, 2, 1]
    assert [p.batch_size[0] for p in split_rollout(rollout, "first")] == [2]
    with pytest.raises(ValueError, match="episodes must be one of"):
        split_rollout(rollout, "last")


def test_bad_input(tmp_path):
    with pytest.raises(ValueError, match=".rrd"):
        RolloutLogger(tmp_path / "x.txt")
    with pytest.raises(ValueError, match="does not exist"):
        RolloutLogger(tmp_path / "missing" / "x.rrd")
    logger = RolloutLogger(tmp_path / "x.rrd")
    with pytest.raises(RuntimeError, match="begin_episode"):
        logger.log_step(step_td(0))
    logger.begin_episode(0, first_td())
    with pytest.raises(ValueError, match="'observation' must .*shape \\[6\\]"):
        logger.log_step(TensorDict(observation=torch.zeros(4)))
    with pytest.raises(ValueError, match="no 'observation' key"):
        logger.log_step(TensorDict(action=torch.zeros(2)))
    with pytest.raises(ValueError, match="unbatched"):
        logger.log_step(TensorDict(observation=torch.zeros(3, 6), batch_size=[3]))
    bad = step_td(0)
    bad["hull_lo"] = torch.zeros(5, 6)
    with pytest.raises(ValueError, match="given together"):
        logger.log_step(bad)
    with pytest.raises(ValueError, match="'action' must end in shape"):
        logger.log_step(TensorDict(observation=torch.zeros(6), action=torch.zeros(3)))
    logger.end_episode()
    with pytest.raises(ValueError, match="already logged"):
        logger.begin_episode(0, first_td())
    with pytest.raises(ValueError, match="obstacles_mask"):
        logger.begin_episode(1, TensorDict(obstacles=OBSTACLES, obstacles_mask=MASK[:2]))
    with pytest.raises(ValueError, match="episodes must be one of"):
        logger.log_rollout(synthetic_rollout(1, 2), episodes="some")
    logger.close()
    with pytest.raises(RuntimeError, match="closed"):
        logger.begin_episode(5, first_td())


# ---- with the real environment ------------------------------------------------------------------
@pytest.fixture(scope="module")
def parking():
    return pytest.importorskip("torchrl_park.envs.parking", reason="ParkingEnv not available")


class PlanningPolicy:
    """A stand-in planner: random actions plus the extra keys a planner writes."""

    def __init__(self, batch=()):
        self.generator = torch.Generator().manual_seed(0)
        self.batch = tuple(batch)

    def __call__(self, td):
        td["action"] = torch.rand(*self.batch, 2, generator=self.generator) * 2 - 1
        td["plan_states"] = td["observation"].unsqueeze(-2).expand(*self.batch, 4, 6).clone()
        td["planning_ms"] = torch.full((*self.batch, 1), 1.5)
        return td


@pytest.mark.parametrize("break_when_any_done", [True, False])
def test_callback_on_real_rollout(tmp_path, parking, break_when_any_done):
    steps = 6
    env = parking.ParkingEnv("perpendicular", seed=0)
    path = tmp_path / "cb.rrd"
    with RolloutLogger(path) as logger:
        rollout = env.rollout(steps, PlanningPolicy(), callback=logger.as_rollout_callback(),
                              break_when_any_done=break_when_any_done)
        assert rollout.batch_size == (steps,)
        assert logger.log_rollout(rollout) == [1]
    assert_verifies(path)
    data = read_rrd(path)
    # TorchRL calls back after every step but the last: steps - 1 calls.
    live, full = "/episodes/0", "/episodes/1"
    assert data[f"{live}/ego/footprint"]["rows"] == steps - 1
    if break_when_any_done:  # the td after step_mdp: reached state, the step's action, no reward
        assert data[f"{live}/ego/footprint"]["step"] == list(range(1, steps))
        assert data[f"{live}/metrics/steering"]["step"] == list(range(steps - 1))
        assert f"{live}/metrics/reward" not in data
    else:  # the full transition, reward included
        assert data[f"{live}/ego/footprint"]["step"] == list(range(steps - 1))
        assert data[f"{live}/metrics/reward"]["rows"] == steps - 1
    assert data[f"{live}/plan/chosen"]["rows"] == steps - 1
    assert data[f"{live}/lot/obstacles"]["static"]
    # log_rollout has the whole record: one footprint per step, rewards included.
    assert data[f"{full}/ego/footprint"]["rows"] == steps
    assert data[f"{full}/metrics/reward"]["rows"] == steps
    n_obstacles = int(rollout[0]["obstacles_mask"].sum())
    assert len(data[f"{full}/lot/obstacles"]["columns"]["LineStrips2D:strips"][0][1]) == n_obstacles
    # The live footprints are the rollout's states: the callback's step t + 1 is rollout[t + 1].
    live_centres = np.array([np.array(s[0])[:4].mean(0)
                             for s in data[f"{live}/ego/footprint"]["columns"]["LineStrips2D:strips"]])
    first = 1 if break_when_any_done else 0
    assert np.allclose(live_centres, rollout["observation"][first:first + steps - 1, :2].numpy(), atol=1e-4)


def test_callback_batched_env_logs_each_row(tmp_path, parking):
    steps, batch = 5, 2
    env = parking.ParkingEnv("parallel", batch_size=(batch,), seed=1)
    path = tmp_path / "batched.rrd"
    with RolloutLogger(path) as logger:
        rollout = env.rollout(steps, PlanningPolicy((batch,)), callback=logger.as_rollout_callback(first_index=10),
                              break_when_any_done=False)
        indices = logger.log_rollout(rollout)
    data = read_rrd(path)
    for row in range(batch):
        assert data[f"/episodes/{10 + row}/ego/footprint"]["rows"] == steps - 1
    assert indices == [12, 13]
    for i in indices:
        assert data[f"/episodes/{i}/ego/footprint"]["rows"] == steps


def test_callback_auto_reset_starts_new_episodes(tmp_path, parking):
    steps = 8
    env = parking.ParkingEnv("empty", seed=2, max_episode_steps=3)
    path = tmp_path / "resets.rrd"
    with RolloutLogger(path) as logger:
        rollout = env.rollout(steps, PlanningPolicy(), callback=logger.as_rollout_callback(),
                              break_when_any_done=False)
        assert rollout["next", "truncated"].sum() == 2
        # the same rollout, cut at its dones: 3 + 3 + 2 steps
        assert logger.log_rollout(rollout) == [3, 4, 5]
    data = read_rrd(path)
    # callback: steps 0..6 (TorchRL skips the last) -> episodes of 3, 3 and 1 steps
    assert [data[f"/episodes/{i}/ego/footprint"]["rows"] for i in range(3)] == [3, 3, 1]
    assert [data[f"/episodes/{i}/ego/footprint"]["rows"] for i in (3, 4, 5)] == [3, 3, 2]
    # a new episode starts at the reset state, at step 0
    start = np.array(data["/episodes/1/ego/footprint"]["columns"]["LineStrips2D:strips"][0][0])[:4].mean(0)
    assert np.allclose(start, rollout["observation"][3, :2].numpy(), atol=1e-4)
