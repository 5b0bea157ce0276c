"""Evaluation episodes, the mismatch suite, the method registry and the job backends."""

import csv
import dataclasses
import importlib.util
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from tensordict.nn import TensorDictModuleBase

from torchrl_park.envs import ParkingConfig
from torchrl_park.envs.registry import NOMINAL, Perturbation, env_spec, make_env_factory
from torchrl_park.evaluation.catalogue import build_brake
from torchrl_park.evaluation.episodes import EVAL_SEED_BASE, TUNING_SEED_BASE, evaluate_policy
from torchrl_park.evaluation.methods import METHODS, Method, get_methods, register_method
from torchrl_park.evaluation.mismatch import default_suite, select
from torchrl_park.evaluation.runner import (
    Job,
    fingerprint,
    make_grid,
    pooled_rows,
    robustness_rows,
    run_jobs,
)
from torchrl_park.planning.fallback import BrakePolicy

REPO = Path(__file__).resolve().parents[1]
HAS_RAY = importlib.util.find_spec("ray") is not None
SHORT = ParkingConfig(scenario="perpendicular", max_episode_steps=12)


# ---- evaluation ----------------------------------------------------------------------------
def _starts(rollouts):
    return [(r["observation"][0], r["obstacles"][0], r["desired_goal"][0]) for r in rollouts]


def test_evaluation_episodes_are_the_same_whatever_the_policy():
    factory = make_env_factory(SHORT, NOMINAL)
    random_policy = METHODS["random"].build(Job(METHODS["random"], "perpendicular", 0).context())
    _, brake = evaluate_policy(factory, BrakePolicy(), 3, seed=EVAL_SEED_BASE, progress=False)
    metrics, rand = evaluate_policy(factory, random_policy, 3, seed=EVAL_SEED_BASE, progress=False)
    for (obs_a, obst_a, goal_a), (obs_b, obst_b, goal_b) in zip(_starts(brake), _starts(rand), strict=True):
        assert torch.equal(obs_a, obs_b) and torch.equal(obst_a, obst_b) and torch.equal(goal_a, goal_b)
    starts = [s[0] for s in _starts(brake)]
    assert not torch.equal(starts[0], starts[1])  # episodes differ from each other
    assert len(metrics) == 3 and all(m.steps <= 12 for m in metrics)
    # The two policies really drove differently.
    assert not torch.equal(brake[0]["next", "observation"][-1], rand[0]["next", "observation"][-1])
    # Another seed base gives other lots: tuning seeds do not see evaluation episodes.
    _, tuning = evaluate_policy(factory, BrakePolicy(), 1, seed=TUNING_SEED_BASE, progress=False)
    assert not torch.equal(tuning[0]["obstacles"][0], brake[0]["obstacles"][0])


class ConstantPolicy(TensorDictModuleBase):
    """Full throttle, half left steering: deterministic, and it moves the car."""

    in_keys, out_keys = ["observation"], ["action"]

    def forward(self, td):
        td.set("action", torch.tensor([1.0, 0.5]).expand(*td.batch_size, 2).clone())
        return td


def test_batched_evaluation_runs_the_same_episodes_as_unbatched():
    seed = EVAL_SEED_BASE + 40
    single_metrics, single = evaluate_policy(make_env_factory(SHORT, NOMINAL), ConstantPolicy(),
                                             5, seed=seed, progress=False)
    batched_metrics, batched = evaluate_policy(make_env_factory(SHORT, NOMINAL, batch_size=2),
                                               ConstantPolicy(), 5, seed=seed, progress=False)
    assert len(batched) == 5 and len(batched_metrics) == 5  # the last batch is cut to 1
    assert all(m.path_length > 1.0 for m in single_metrics)
    assert [m.as_dict() for m in batched_metrics] == [m.as_dict() for m in single_metrics]
    for a, b in zip(single, batched, strict=True):
        assert a.batch_size == b.batch_size  # each row cut to its own episode
        assert torch.equal(a["obstacles"], b["obstacles"])
        assert torch.equal(a["next", "observation"], b["next", "observation"])
    # Batched + noise transform + dynamics change work together.
    severe = select(default_suite(), ["combined_severe"])[0]
    metrics, rollouts = evaluate_policy(make_env_factory(SHORT, severe, batch_size=3),
                                        BrakePolicy(), 3, seed=seed, progress=False)
    assert [r["obstacles"][0].sum() for r in rollouts] == [r["obstacles"][0].sum() for r in single[:3]]


class RecordingPolicy(ConstantPolicy):
    """ConstantPolicy that records the rows it is given and the keep_rows calls."""

    def __init__(self):
        super().__init__()
        self.sizes, self.kept = [], []

    out_keys = ["action", "call"]

    def forward(self, td):
        self.sizes.append(td.batch_size[0])
        td.set("call", torch.full((*td.batch_size, 1), float(len(self.sizes))))
        return super().forward(td)

    def keep_rows(self, index):
        self.kept.append(index.tolist())


def test_batched_evaluation_plans_only_for_running_episodes():
    config = dataclasses.replace(SHORT, max_episode_steps=60)
    policy = RecordingPolicy()
    metrics, rollouts = evaluate_policy(make_env_factory(config, NOMINAL, batch_size=4), policy, 3,
                                        seed=EVAL_SEED_BASE + 3, progress=False)
    steps = [m.steps for m in metrics]
    for r in rollouts:  # each recorded step keeps the output of its own policy call
        assert r["call"].squeeze(-1).tolist() == [float(t + 1) for t in range(r.batch_size[0])]
    assert len(set(steps)) > 1, "episodes of equal length would not test the shrinking"
    # the filler 4th row is never planned for; then a row leaves as soon as its episode ends
    assert policy.sizes == [sum(n > t for n in steps) for t in range(max(steps))]
    assert len(policy.kept) == len(set(steps)) - 1 and all(policy.kept)


def test_evaluation_on_highway_env_is_seeded_and_logs():
    from torchrl_park.envs.highway import HighwayParkingConfig

    class Logger:
        def __init__(self):
            self.calls = []

        def log_rollout(self, td, episode_index):
            self.calls.append((episode_index, td.batch_size[0]))

    factory = make_env_factory(HighwayParkingConfig(), NOMINAL)
    logger = Logger()
    metrics, first = evaluate_policy(factory, BrakePolicy(), 2, seed=7, max_steps=3,
                                     progress=False, logger=logger)
    _, again = evaluate_policy(factory, BrakePolicy(), 2, seed=7, max_steps=3, progress=False)
    assert logger.calls == [(0, 3), (1, 3)]
    assert all(m.timeout and m.steps == 3 for m in metrics)
    for a, b in zip(first, again, strict=True):
        assert torch.equal(a["observation"], b["observation"])
    assert not torch.equal(first[0]["desired_goal"][0], first[1]["desired_goal"][0])


def test_batched_highway_evaluation_runs_the_same_episodes_as_unbatched():
    from torchrl_park.envs.highway import HighwayParkingConfig

    config = HighwayParkingConfig(vehicles_count=3)
    single_metrics, single = evaluate_policy(make_env_factory(config, NOMINAL), ConstantPolicy(), 3,
                                             seed=7, max_steps=6, progress=False)
    batched_metrics, batched = evaluate_policy(make_env_factory(config, NOMINAL, batch_size=2),
                                               ConstantPolicy(), 3, seed=7, max_steps=6, progress=False)
    assert [m.as_dict() for m in batched_metrics] == [m.as_dict() for m in single_metrics]
    for a, b in zip(single, batched, strict=True):
        assert torch.equal(a["obstacles"], b["obstacles"])
        assert torch.equal(a["next", "observation"], b["next", "observation"])
    assert not torch.equal(single[0]["desired_goal"][0], single[1]["desired_goal"][0])


def test_evaluation_bad_arguments():
    factory = make_env_factory(SHORT, NOMINAL)
    with pytest.raises(ValueError, match="num_episodes"):
        evaluate_policy(factory, BrakePolicy(), 0, seed=0)
    with pytest.raises(ValueError, match="max_steps"):
        evaluate_policy(factory, BrakePolicy(), 1, seed=0, max_steps=0)
    with pytest.raises(TypeError, match="log_rollout"):
        evaluate_policy(factory, BrakePolicy(), 1, seed=0, logger=object())


# ---- mismatch suite ------------------------------------------------------------------------
def test_mismatch_suite_changes_the_dynamics_and_keeps_the_layout():
    suite = {p.name: p for p in default_suite(quick=False)}
    nominal_env = make_env_factory(SHORT, NOMINAL)()
    nominal_env.set_seed(3)
    nominal_td = nominal_env.reset()
    for name in ("wheelbase_severe", "steering_gain_mild", "max_acceleration_severe",
                 "drag_mild", "actuation_lag_severe", "combined_severe"):
        perturbation = suite[name]
        env = make_env_factory(SHORT, perturbation)()
        env.set_seed(3)
        td = env.reset()
        params = env.dynamics_parameters
        for key, value in perturbation.dynamics_changes.items():
            assert params[key].item() == pytest.approx(value)
            assert value != pytest.approx(nominal_env.dynamics_parameters[key].item())
        assert torch.equal(td["obstacles"], nominal_td["obstacles"])
        assert torch.equal(td["achieved_goal"], nominal_td["achieved_goal"])
    assert suite["combined_severe"].dynamics_changes.keys() == {
        "wheelbase", "steering_gain", "max_acceleration", "drag", "actuation_lag"}
    sizes = {p.size for p in suite.values()}
    assert sizes == {0.0, 0.5, 1.0}


def test_noise_perturbation_perturbs_observations_reproducibly():
    noisy = select(default_suite(), ["obs_noise_severe"])[0]
    env = make_env_factory(SHORT, noisy)()
    from torchrl_park.evaluation.episodes import seed_episode

    seed_episode(env, 5)
    first = env.reset()
    seed_episode(env, 5)
    again = env.reset()
    assert not torch.equal(first["observation"], first["achieved_goal"])  # noisy vs true state
    assert torch.equal(first["observation"], again["observation"])  # reseeded per episode
    error = (first["observation"] - first["achieved_goal"]).norm()
    assert 0 < error <= 3 * noisy.obs_noise + 1e-6  # bounded noise


def test_mismatch_bad_names_raise():
    with pytest.raises(ValueError, match="allowed"):
        select(default_suite(), ["nominal", "gravity_severe"])
    with pytest.raises(ValueError, match="wheelbase"):
        Perturbation("bad", {"mass": 1.0})
    with pytest.raises(ValueError, match="obs_noise"):
        Perturbation("bad", obs_noise=-1.0)
    from torchrl_park.envs.highway import HighwayParkingConfig

    with pytest.raises(ValueError, match="highway"):
        make_env_factory(HighwayParkingConfig(), select(default_suite(), ["drag_mild"])[0])


# ---- registry and grid ---------------------------------------------------------------------
def test_registry_and_grid_validation():
    assert {"brake", "random"} <= set(METHODS)
    with pytest.raises(ValueError, match="registered"):
        get_methods(["brake", "telepathy"])
    with pytest.raises(ValueError, match="module-level"):
        Method("lam", "a lambda", build=lambda ctx: BrakePolicy())
    with pytest.raises(ValueError, match="already registered"):
        register_method(Method("brake", "another brake", build=build_random_twin))
    with pytest.raises(ValueError, match="allowed"):
        env_spec("moon-base")
    with pytest.raises(ValueError, match="backend"):
        run_jobs([], backend="threads")
    job = Job(METHODS["brake"], "perpendicular", 0, num_episodes=1)
    with pytest.raises(ValueError, match="duplicate"):
        run_jobs([job, job], backend="serial", progress=False)
    grid = make_grid(get_methods(["brake"]), ["perpendicular", "parking-v0"], [0, 1],
                     select(default_suite(), ["nominal", "drag_mild", "obs_noise_mild"]))
    keys = {j.key for j in grid}
    assert ("brake", "parking-v0", 1, "obs_noise_mild") in keys
    assert ("brake", "parking-v0", 0, "drag_mild") not in keys  # highway: no dynamics changes
    assert len(grid) == 2 * 3 + 2 * 2


def test_planner_seed_changes_only_the_policys_own_draws():
    """``Job.planner_seed`` re-seeds the policy's sampling (a cell re-run with another planner
    seed measures the planner's own chance) and nothing else: same episodes, same prepare key."""
    from torchrl_park.evaluation.adaptive_methods import _cem
    from torchrl_park.evaluation.experiment import ExperimentSpec, build_policy

    factory = make_env_factory(SHORT, NOMINAL)

    def first_actions(job):
        assert job.context().sampling_seed == (job.seed if job.planner_seed is None else job.planner_seed)
        _, rollouts = evaluate_policy(factory, METHODS["random"].build(job.context()), 2, seed=EVAL_SEED_BASE,
                                      progress=False)
        return [r["action"][0] for r in rollouts], _starts(rollouts)

    base = Job(METHODS["random"], "perpendicular", 0)
    other = dataclasses.replace(base, planner_seed=5)
    (a, starts_a), (b, starts_b) = first_actions(base), first_actions(other)
    (again, _) = first_actions(dataclasses.replace(base, planner_seed=5))
    assert not torch.equal(a[0], b[0]) and all(torch.equal(x, y) for x, y in zip(b, again, strict=True))
    assert all(torch.equal(x[0], y[0]) for x, y in zip(starts_a, starts_b, strict=True))  # same episodes
    assert other.prepare_key == base.prepare_key and other.context().seed == 0
    # The planners' samplers follow it: the adaptive builders' CEM and the experiment builder's.
    assert _cem(other.context()).seed == 5 and _cem(base.context()).seed == 0
    spec = env_spec("perpendicular")
    assert build_policy(ExperimentSpec(model="oracle", planner="cem"), spec, 0, planner_seed=7).config.seed == 7
    for bad in (-1, True, 1.5):
        with pytest.raises(ValueError, match="Job.planner_seed"):
            dataclasses.replace(base, planner_seed=bad)


def build_random_twin(context):
    return build_brake(context)


# A method with a prepare phase, defined at module level so it pickles into worker processes.
PREPARED: list = []


def prepare_gain(context):
    PREPARED.append((context.env_name, context.seed))
    return 0.5 + torch.rand(()).item()  # from the prepare seed: same on every backend


def build_prepared_brake(context):
    return BrakePolicy(gain=context.artifact)


def report_gain(context, policy):
    assert context.eval_env_factory is not None and context.artifact == policy.gain
    return {"reported_gain": policy.gain}


PREPARED_BRAKE = Method("prepared-brake", "brake with a gain drawn in prepare",
                        build=build_prepared_brake, prepare=prepare_gain, report=report_gain)


def _tiny_grid():
    perturbations = select(default_suite(), ["nominal", "action_noise_severe"])
    methods = [METHODS["random"], PREPARED_BRAKE]
    return make_grid(methods, ["perpendicular"], [0, 1], perturbations, num_episodes=2,
                     max_steps=8)


def test_prepare_runs_once_per_method_env_seed():
    PREPARED.clear()
    results = run_jobs(_tiny_grid(), backend="serial", progress=False)
    assert sorted(PREPARED) == [("perpendicular", 0), ("perpendicular", 1)]
    assert [r.job.key for r in results] == sorted(r.job.key for r in results)
    gains = {r.job.seed: r.job.artifact for r in results if r.job.method is PREPARED_BRAKE}
    assert gains[0] != gains[1]
    rows = {r.job.key: r.row() for r in results}
    assert rows[("prepared-brake", "perpendicular", 1, "nominal")]["reported_gain"] == gains[1]
    pooled = [r for r in pooled_rows(results) if r["method"] == "prepared-brake"]
    assert pooled[0]["reported_gain"] == pytest.approx((gains[0] + gains[1]) / 2)


@pytest.fixture(scope="module")
def serial_results():
    return run_jobs(_tiny_grid(), backend="serial", progress=False)


def test_process_backend_gives_identical_results(serial_results):
    process = run_jobs(_tiny_grid(), backend="process", workers=2, progress=False)
    assert fingerprint(process) == fingerprint(serial_results)
    # Not trivially equal: the random method's seeds drove differently.
    by_key = {r.job.key: r for r in serial_results}
    a = by_key[("random", "perpendicular", 0, "nominal")].episodes[0].path_length
    b = by_key[("random", "perpendicular", 1, "nominal")].episodes[0].path_length
    assert a != b


@pytest.mark.skipif(not HAS_RAY, reason="the optional ray extra is not installed")
def test_ray_backend_gives_identical_results(serial_results):
    jobs = [j for j in _tiny_grid() if j.method.name == "random"]  # workers cannot import tests/
    ray_results = run_jobs(jobs, backend="ray", workers=2, progress=False)
    expected = [r for r in serial_results if r.job.method.name == "random"]
    assert fingerprint(ray_results) == fingerprint(expected)


def test_ray_backend_without_ray_is_a_clear_error(monkeypatch):
    if HAS_RAY:
        monkeypatch.setitem(sys.modules, "ray", None)  # makes `import ray` fail
    with pytest.raises(ValueError, match="ray extra"):
        run_jobs([], backend="ray")


def test_process_workers_get_single_threaded_math_libraries(monkeypatch):
    import os

    from torchrl_park.evaluation.runner import WORKER_ENV, _Executor

    monkeypatch.setenv("MKL_NUM_THREADS", "7")
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    with _Executor("process", 1, None, progress=False) as executor:
        seen = executor.map(os.getenv, list(WORKER_ENV), desc="env")
    assert seen == list(WORKER_ENV.values())
    assert os.environ["MKL_NUM_THREADS"] == "7" and "OMP_NUM_THREADS" not in os.environ  # restored


def test_pooled_and_robustness_rows(serial_results):
    rows = pooled_rows(serial_results)
    assert len(rows) == 4  # 2 methods x 2 perturbations, pooled over 2 seeds
    assert all(r["episodes"] == 4 and r["seeds"] == 2 for r in rows)
    assert rows[0]["perturbation"] == "nominal"
    robust = robustness_rows(rows)
    assert len(robust) == 2
    for row in robust:
        group = [r for r in rows if r["method"] == row["method"]]
        assert row["worst_success"] == min(r["success_rate"] for r in group)
        assert row["worst_collision"] == max(r["collision_rate"] for r in group)
        assert row["mean_near_miss"] == pytest.approx(np.mean([r["near_miss_rate"] for r in group]))
        assert row["mean_near_miss"] >= row["mean_collision"]  # a contact is a near miss too


def test_job_is_picklable_and_results_equal_after_replace():
    import pickle

    job = _tiny_grid()[0]
    clone = pickle.loads(pickle.dumps(job))
    assert clone == job and clone.key == job.key
    assert dataclasses.replace(job, artifact=1.0) == job  # artifact is not part of identity


# ---- the recipe ----------------------------------------------------------------------------
@pytest.mark.slow
def test_benchmark_recipe_quick_end_to_end(tmp_path):
    out = tmp_path / "bench"
    subprocess.run([sys.executable, str(REPO / "recipes" / "benchmark.py"), "--quick",
                    "--out", str(out), "--workers", "2", "--no-progress"],
                   check=True, cwd=REPO, timeout=900)
    names = {p.name for p in out.iterdir()}
    assert {"results.md", "results.csv", "results_per_seed.csv",
            "success_vs_mismatch_perpendicular.png"} <= names
    for method in ("brake", "random"):
        assert f"trajectories_perpendicular_{method}.png" in names
    with open(out / "results.csv", newline="") as handle:
        rows = list(csv.DictReader(handle))
    assert {r["method"] for r in rows} >= {"brake", "random"}
    assert {r["perturbation"] for r in rows if r["env"] == "perpendicular"} == {
        p.name for p in default_suite(quick=True)}
    text = (out / "results.md").read_text()
    assert "worst success" in text and "## perpendicular" in text
