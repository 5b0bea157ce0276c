"""The benchmark's real methods: each prepares and builds on a tiny budget, acts, pickles, is seeded."""

from __future__ import annotations

import pickle
import sys

import pytest
import torch

from torchrl_park.evaluation import catalogue as bm
from torchrl_park.evaluation import experiment as ex
from torchrl_park.evaluation.methods import METHODS
from torchrl_park.evaluation.runner import Job, prepare_job

NAMES = [m.name for m in bm.METHOD_SPECS]
LEARNED = [m.name for m in bm.METHOD_SPECS if m.prepare is not None]


@pytest.fixture(autouse=True)
def tiny_budget(monkeypatch):
    """Quick mode with even smaller budgets, so every method prepares in well under a second."""
    monkeypatch.setattr(ex, "QUICK_TRANSITIONS", 160)
    monkeypatch.setattr(ex, "QUICK_EPOCHS", 2)
    monkeypatch.setattr(ex, "QUICK_NOTEBOOK_EPOCHS", 2)
    monkeypatch.setattr(bm, "QUICK_REPORT_TRANSITIONS", 150)
    monkeypatch.setattr(ex, "QUICK_CEM", {"population": 12, "iterations": 1, "top_k": 4, "horizon": 8})
    monkeypatch.setattr(ex, "QUICK_DROP_BUDGET", 4)
    torch.set_num_threads(1)


def job(name, env="perpendicular", seed=0, **kwargs):
    return Job(METHODS[name], env, seed, quick=True, **kwargs)


def test_all_issue_methods_registered():
    expected = {"notebook", "residual+cem", "residual+noise+cem", "prior+cem", "ensemble+robust", "interval", "drop",
                "oracle+cem", "oracle+robust"}
    assert expected <= set(METHODS)
    assert METHODS["oracle+cem"].supports("highway") and METHODS["oracle+cem"].supports("parking")


@pytest.mark.parametrize("name", NAMES)
def test_method_prepares_builds_and_acts_in_parking_env(name):
    from torchrl_park.envs.parking import ParkingEnv

    j = job(name)
    artifact = prepare_job(j) if METHODS[name].prepare else None
    if artifact is not None:
        assert pickle.loads(pickle.dumps(artifact))["model"] == artifact["model"]
        assert artifact["transitions"] == ex.QUICK_TRANSITIONS
    policy = METHODS[name].build(j.context(artifact))
    pickle.dumps(policy.state_dict())
    env = ParkingEnv("perpendicular", batch_size=(2,), seed=3)
    td = env.reset()
    with torch.no_grad():
        for _ in range(3):
            td = policy(td)
            action = td.get("action")
            assert action.shape == (2, 2)
            assert torch.isfinite(action).all() and action.abs().max() <= 1.0
            td = env.step(td).get("next")


@pytest.mark.parametrize("name", ["residual+cem", "ensemble+robust", "notebook"])
def test_same_seed_same_artifact(name):
    a, b = prepare_job(job(name)), prepare_job(job(name))
    assert a["state_dict"].keys() == b["state_dict"].keys()
    for key in a["state_dict"]:
        assert torch.equal(a["state_dict"][key], b["state_dict"][key]), key
    c = prepare_job(job(name, seed=1))
    assert any(not torch.equal(a["state_dict"][k], c["state_dict"][k]) for k in a["state_dict"])


def test_learned_methods_share_one_data_budget():
    """Same (env, seed) -> the very same transitions, whichever method collects them."""
    first = ex.collect(job("residual+cem").context().env, 0, quick=True)
    second = ex.collect(job("drop").context().env, 0, quick=True)
    assert torch.equal(first.get("observation"), second.get("observation"))
    assert torch.equal(first.get("action"), second.get("action"))


def test_ensemble_methods_are_model_sets():
    from torchrl_park.models.ensemble import Ensemble

    j = job("ensemble+robust")
    artifact = prepare_job(j)
    ctx = j.context(artifact)
    model = ex.load_model(ctx.experiment, ctx.env, ctx.seed, artifact)
    assert isinstance(model, Ensemble) and model.num_members == bm.ENSEMBLE_SIZE
    assert len(artifact["state_epsilon"]) == 6 and min(artifact["state_epsilon"]) > 0


def test_oracle_set_brackets_nominal():
    from torchrl_park.envs.dynamics import CarDynamics
    from torchrl_park.models.bicycle import KinematicBicycleModel
    from torchrl_park.models.factory import exact_model_set

    car = CarDynamics()
    models = exact_model_set(car, ex.ORACLE_SET, dt=0.1)
    obs = torch.tensor([[0.0, 0.0, 2.0, 0.0, 1.0, 0.0]])
    act = torch.tensor([[0.5, 0.8]])
    nxt = models(obs, act)
    assert nxt.shape == (len(ex.ORACLE_SET), 1, 6)
    assert torch.allclose(nxt[0], KinematicBicycleModel(car, dt=0.1)(obs, act), atol=1e-6)
    assert (nxt[1:] - nxt[0]).abs().amax() > 1e-4  # the perturbed members really differ


def test_oracle_set_on_highway_scales_the_highway_car():
    from torchrl_park.models.factory import exact_model_set
    from torchrl_park.models.highway_vehicle import HighwayVehicleModel, HighwayVehicleParams

    car = HighwayVehicleParams()
    models = exact_model_set(car, ex.ORACLE_SET, dt=car.dt)
    obs = torch.tensor([[0.0, 0.0, 3.0, 0.0, 1.0, 0.0]])
    act = torch.tensor([[0.5, 0.8]])
    nxt = models(obs, act)
    assert nxt.shape == (len(ex.ORACLE_SET), 1, 6)
    assert torch.allclose(nxt[0], HighwayVehicleModel(car)(obs, act), atol=1e-6)
    assert (nxt[1:] - nxt[0]).abs().amax() > 1e-4


@pytest.mark.parametrize("name", ["oracle+cem", "oracle+robust"])
def test_oracle_methods_use_the_exact_car_on_highway(name):
    from torchrl_park.envs.highway import HighwayParkingEnv

    ctx = job(name, env="parking-v0").context()
    policy = METHODS[name].build(ctx)
    env = HighwayParkingEnv({"vehicles_count": 2}, seed=1)
    td = policy(env.reset())
    assert td["action"].shape == (2,) and torch.isfinite(td["action"]).all()
    env.close()


def test_report_gives_multi_step_error_on_the_perturbed_env():
    from torchrl_park.evaluation.mismatch import default_suite, select

    perturbation = select(default_suite(), ["steering_gain_severe"])[0]
    j = job("residual+cem", perturbation=perturbation)
    context = j.context(prepare_job(j), with_eval_env=True)
    extra = METHODS["residual+cem"].report(context, None)
    assert set(extra) == {f"{name}{h}{unit}" for h in bm.REPORT_HORIZONS
                          for name, unit in (("pos_err_h", "_m"), ("diverged_h", ""))}
    assert 0 < extra["pos_err_h10_m"] < extra["pos_err_h25_m"]  # errors compound open-loop
    assert all(0 <= extra[f"diverged_h{h}"] <= 1 for h in bm.REPORT_HORIZONS)
    assert METHODS["residual+cem"].report(j.context(context.artifact), None) == {}  # prepare: no eval env


@pytest.mark.slow
def test_highway_methods_act_and_the_set_has_highway_prior_structure():
    from torchrl_park.envs import HighwayParkingEnv

    env = HighwayParkingEnv(seed=0)
    td = env.reset()
    for name, kind in (("residual+cem", "residual"), ("ensemble+robust", "prior_residual")):
        j = job(name, env="parking-v0")
        artifact = prepare_job(j)
        assert artifact["model"] == kind
        ctx = j.context(artifact)
        model = ex.load_model(ctx.experiment, ctx.env, ctx.seed, artifact)
        if kind == "prior_residual":  # highway-env's structure: 0.2 s in 3 sub-steps, velocity along heading
            member = model.stacked
            assert member.velocity_along_heading and member.substeps == 3 and member.dt == pytest.approx(0.2)
        out = METHODS[name].build(j.context(artifact))(td.clone())
        assert torch.isfinite(out.get("action")).all() and out.get("action").abs().max() <= 1.0
    env.close()


def load_recipe():
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "recipes" / "benchmark.py"
    spec = importlib.util.spec_from_file_location("benchmark_recipe", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


def test_full_mode_grid_is_the_planned_one():
    """Headline: nominal parking-v0, every seed, headline episodes; the rest: first seed only."""
    recipe = load_recipe()
    options = recipe.parse_options([]).resolved()
    jobs = recipe.build_jobs(options)
    headline = [j for j in jobs if j.env in recipe.HEADLINE_ENVS and j.perturbation.name == "nominal"]
    others = [j for j in jobs if j not in headline]
    assert {j.seed for j in headline} == set(range(options.seeds)) and options.seeds >= 3
    assert all(j.num_episodes == options.headline_episodes for j in headline)
    assert options.headline_episodes * options.seeds >= 100  # unique: each seed has its own episodes
    assert len({(j.env, j.method.name, j.eval_seed) for j in headline}) == len(headline)
    assert {j.seed for j in others} == {0} and all(j.num_episodes == options.episodes >= 30 for j in others)
    available = {m for m in recipe.FULL_METHODS.split(",") if not METHODS[m].missing()}
    assert {j.method.name for j in jobs} == available
    ablations = [j for j in jobs if j.method.name.endswith("/no-ctg")]
    assert ablations and all(j.env in recipe.ABLATION_ENVS and j.perturbation.name == "nominal" for j in ablations)
    assert not any(j.env == "parking-v0" and j.perturbation.dynamics_changes for j in jobs)
    names = {j.perturbation.name for j in jobs if j.env == "perpendicular"}
    assert {"nominal", "combined_severe", "steering_gain_severe", "obs_noise_severe"} <= names
    assert {j.perturbation.name for j in jobs if j.env in ("pillars", "parallel")} == {"nominal"}
    assert {j.max_steps for j in jobs if j.env == "perpendicular"} == {300}  # 30 s at 10 Hz
    assert {j.max_steps for j in jobs if j.env == "parking-v0"} == {150}  # 30 s at 5 Hz
    quick = recipe.build_jobs(recipe.parse_options(["--quick"]).resolved())
    assert all(j.quick for j in quick) and not any(j.quick for j in jobs)
    assert len({j.num_episodes for j in quick}) == 1
    # Tuning runs: every job on the tuning episodes asked for, none on the evaluation range.
    from torchrl_park.evaluation.seeds import range_of

    tuning = recipe.build_jobs(recipe.parse_options(["--tuning-seed", "500000", "--seeds", "2", "--suite-seeds", "0", "--episodes", "8",
                                                     "--methods", "brake", "--envs", "perpendicular"]).resolved())
    assert {j.eval_seed for j in tuning} == {500000} and {j.seed for j in tuning} == {0, 1}
    assert {range_of(j.eval_seed + j.num_episodes - 1) for j in tuning} == {"tuning"}
    # A planner seed reaches every job and changes neither the episodes nor the training seeds.
    reseeded = recipe.build_jobs(recipe.parse_options(["--planner-seed", "3", "--seeds", "2", "--suite-seeds", "0",
                                                       "--methods", "brake", "--envs", "perpendicular"]).resolved())
    plain = recipe.build_jobs(recipe.parse_options(["--seeds", "2", "--suite-seeds", "0", "--methods", "brake",
                                                    "--envs", "perpendicular"]).resolved())
    assert {j.planner_seed for j in reseeded} == {3} and {j.planner_seed for j in plain} == {None}
    assert [(j.key, j.eval_seed) for j in reseeded] == [(j.key, j.eval_seed) for j in plain]


def test_a_variant_s_trajectory_figure_lands_in_the_output_folder(tmp_path):
    recipe = load_recipe()
    path = recipe.trajectory_figure_path(tmp_path, "perpendicular", "adaptive+robust/half-radius")
    assert path.parent == tmp_path and path.name == "trajectories_perpendicular_adaptive+robust-half-radius.png"


def test_the_main_recipe_runs_the_benchmark_job():
    """The main job's world-model methods are catalogue methods, built by the same builder: its
    policy is the one the benchmark's job builds (same objective, presets, interval bound)."""
    from torchrl_park.evaluation.experiment import ExperimentSpec
    from torchrl_park.planning.objectives import IntervalLowerBound, WorstCase

    assert METHODS["ensemble+robust"].experiment == ExperimentSpec(ensemble_size=5, planner="robust")
    j = job("interval")
    artifact = prepare_job(j)
    policy = METHODS["interval"].build(j.context(artifact))
    assert isinstance(policy.objective, IntervalLowerBound)
    assert policy.objective.interval.state_epsilon == tuple(artifact["state_epsilon"])
    robust = METHODS["oracle+robust"].build(job("oracle+robust").context())
    assert isinstance(robust.objective, WorstCase) and robust.model.num_members == len(ex.ORACLE_SET)


@pytest.mark.parametrize("changes, option", [
    ({"planner": "drop", "ensemble_size": 2, "horizon": 10}, "horizon"),
    ({"model": "oracle", "ensemble_size": 5}, "ensemble_size"),
    ({"planner": "robust", "ensemble_size": 1}, "ensemble_size"),
    ({"cem": "notebook", "planner": "robust", "ensemble_size": 2}, "cem"),
    ({"cost": "goal", "cost_to_go_weight": 0.0}, "cost_to_go_weight"),
    ({"training": "weekly"}, "training"),
    ({"obs_noise": (0.1, 0.0)}, "obs_noise"),
])
def test_ignored_option_combinations_are_refused(changes, option):
    from torchrl_park.evaluation.experiment import ExperimentSpec

    with pytest.raises(ValueError, match=option):
        ExperimentSpec(**changes)
