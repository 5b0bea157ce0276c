"""What the results table's numbers rest on: the notebook baseline is the notebook, the seed
ranges of training, tuning, evaluation, calibration and reporting are disjoint, pooled episodes
are unique, and the physics prior does not start at the simulator's car."""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch

from torchrl_park.envs.registry import env_spec
from torchrl_park.evaluation import catalogue  # noqa: F401  (registers the methods)
from torchrl_park.evaluation import experiment as ex
from torchrl_park.evaluation import seeds as S
from torchrl_park.evaluation.methods import METHODS


# ---- the notebook ------------------------------------------------------------------------------
def test_the_notebook_method_has_the_notebooks_settings():
    """highway-env's scripts/parking_model_based.ipynb: 1000 random actions x repeat 2, a
    structured model in its normalised units trained full batch for 1500 epochs on every
    transition (last epoch), CEM of 5 knots held 5 steps, population 100, top 10, 5 iterations,
    N(0, 1) restart, final mean, the plain goal reward summed undiscounted."""
    from torchrl_park.models.train import NOTEBOOK_STATE_SCALE, TrainConfig
    from torchrl_park.planning.cem import CEMConfig

    spec = METHODS["notebook"].experiment
    assert (spec.model, spec.training, spec.cem, spec.cost, spec.planner) == (
        "structured", "notebook", "notebook", "goal", "cem")
    assert ex.NUM_TRANSITIONS == 2000 and ex.ACTION_REPEAT == 2
    train = TrainConfig.notebook()
    assert (train.epochs, train.batch_size, train.lr, train.patience, train.keep_best) == (1500, None, 0.01, None, False)
    assert train.loss_scale == NOTEBOOK_STATE_SCALE == (100.0, 100.0, 5.0, 5.0, 1.0, 1.0)
    cem = CEMConfig.notebook()
    assert (cem.horizon, cem.action_repeat, cem.population, cem.top_k, cem.iterations) == (25, 5, 100, 10, 5)
    assert (cem.init_std, cem.min_std, cem.momentum, cem.noise_beta) == (1.0, 0.0, 0.0, 0.0)
    assert not (cem.warm_start or cem.keep_elites or cem.return_best)
    for name in ("parking-v0", "perpendicular"):
        env = env_spec(name)
        cost = ex.planning_cost(spec, env, ex.new_model(spec, env, 0))
        assert not cost.collision and cost.cost_to_go_weight == 0 and cost.gamma == 1.0
        assert math.isinf(cost.reward_floor) and cost.reward_power == 0.5
    # on parking-v0 the weights are highway-env's [1, .3, 0, 0, .02, .02] on x/100, y/100, ...
    cost = ex.planning_cost(spec, env_spec("parking-v0"), None)
    assert cost.reward_weights == pytest.approx((0.01, 0.003, 0.0, 0.0, 0.02, 0.02))


def test_the_notebook_model_works_in_normalised_units():
    """With the notebook's scale the A/B networks see x/100, v/5 and the module still speaks metres:
    a state in metres and its normalised image give the same prediction up to the scale."""
    from torchrl_park.models.world_models import StructuredModel

    torch.manual_seed(0)
    scale = torch.tensor((100.0, 100.0, 5.0, 5.0, 1.0, 1.0))
    plain = StructuredModel(dt=0.2)
    scaled = StructuredModel(dt=0.2, state_scale=tuple(scale.tolist()))
    scaled.load_state_dict(plain.state_dict())
    obs = torch.tensor([[12.0, -4.0, 2.0, 0.5, 0.8, 0.6]])
    act = torch.tensor([[0.3, -0.7]])
    assert torch.allclose(scaled(obs, act), plain(obs / scale, act) * scale, atol=1e-5)
    lo, hi = scaled.forward_interval(obs - 0.1, obs + 0.1, act, act)
    assert (lo <= scaled(obs, act) + 1e-5).all() and (scaled(obs, act) <= hi + 1e-5).all()


def test_notebook_training_uses_every_transition_and_keeps_the_last_epoch(monkeypatch):
    from torchrl_park.models import train as T

    monkeypatch.setattr(ex, "QUICK_TRANSITIONS", 120)
    monkeypatch.setattr(ex, "QUICK_NOTEBOOK_EPOCHS", 3)
    seen = {}
    real_fit = T.fit_world_model

    def spy(model, train, val, config=None, **kwargs):
        seen["train"], seen["val"], seen["config"] = len(train), len(val), config
        return real_fit(model, train, val, config, **kwargs)

    monkeypatch.setattr(T, "fit_world_model", spy)
    artifact = ex.prepare(METHODS["notebook"].experiment, env_spec("perpendicular"), 0, quick=True)
    assert seen["train"] == seen["val"] == artifact["transitions"] == 120
    assert seen["config"].keep_best is False and artifact["epochs"] == 3


# ---- seeds ----------------------------------------------------------------------------------
def test_seed_ranges_are_disjoint_and_every_derived_seed_stays_in_its_range():
    bases = sorted(S.RANGES.values())
    assert all(b - a >= S.RANGE_WIDTH for a, b in zip(bases, bases[1:], strict=False))
    last = S.MAX_TRAINING_SEEDS - 1
    for fn, name in ((S.eval_seed, "evaluation"), (S.training_data_seed, "training"),
                     (S.report_seed, "report"), (S.calibration_seed, "calibration")):
        assert S.range_of(fn(0)) == name and S.range_of(fn(last) + S.EVAL_STRIDE - 1) == name
    assert S.eval_seed(0) == S.EVAL_SEED_BASE
    with pytest.raises(ValueError, match="training seed"):
        S.eval_seed(S.MAX_TRAINING_SEEDS)


def test_report_data_share_no_transition_with_the_training_data():
    env = env_spec("perpendicular")
    train = ex.collect(env, 0, num_transitions=400)
    report = ex.collect(env, 0, num_transitions=400, collection_seed=S.report_seed(0))
    a, b = train.get("observation"), report.get("observation")
    assert not (torch.cdist(a.double(), b.double()) < 1e-9).any()
    # ... while the same call twice gives the same data (the comparison could fail)
    assert torch.equal(a, ex.collect(env, 0, num_transitions=400).get("observation"))


def test_pooled_training_seeds_are_evaluated_on_unique_episodes():
    from torchrl_park.evaluation.mismatch import default_suite
    from torchrl_park.evaluation.runner import make_grid

    jobs = make_grid([METHODS["prior+cem"], METHODS["oracle+cem"]], ["perpendicular"], [0, 1, 2],
                     default_suite(quick=True), num_episodes=34)
    by_seed = {}
    for job in jobs:
        by_seed.setdefault(job.seed, set()).add(job.eval_seed)
    assert all(len(v) == 1 for v in by_seed.values())  # one episode set per training seed...
    starts = sorted(next(iter(v)) for v in by_seed.values())
    assert all(b - a >= 34 for a, b in zip(starts, starts[1:], strict=False))  # ... never shared


# ---- the physics prior ----------------------------------------------------------------------
def test_the_physics_prior_does_not_start_at_the_simulators_car():
    from torchrl_park.envs.dynamics import CarDynamics
    from torchrl_park.models.world_models import (
        GENERIC_CAR,
        LEARNED_BICYCLE_PARAMS,
        PriorResidualModel,
    )

    true, prior = CarDynamics(), PriorResidualModel().physical_params()
    for name in LEARNED_BICYCLE_PARAMS:
        off = abs(float(prior[name].detach()) / getattr(true, name) - 1.0)
        assert 0.15 <= off, (name, getattr(true, name))
        assert float(prior[name].detach()) == pytest.approx(getattr(GENERIC_CAR, name), rel=1e-6)


def test_the_cost_to_go_turns_with_the_models_car_not_the_envs():
    from torchrl_park.models.world_models import GENERIC_CAR

    env = env_spec("perpendicular")
    spec = METHODS["prior+cem"].experiment
    model = ex.new_model(spec, env, 0)
    wheelbase, steering = ex.turning_geometry(model, env)
    assert wheelbase == pytest.approx(GENERIC_CAR.wheelbase, rel=1e-5) != env.dynamics.wheelbase
    assert steering == pytest.approx(GENERIC_CAR.max_steering, rel=1e-5)  # gain 1.2 saturates at the limit
    oracle = METHODS["oracle+cem"].experiment
    assert ex.turning_geometry(ex.new_model(oracle, env, 0), env) == pytest.approx(
        (env.dynamics.wheelbase, env.dynamics.max_steering))
    ensemble = ex.new_model(METHODS["ensemble+robust"].experiment, env, 0)
    assert ex.turning_geometry(ensemble, env)[0] == pytest.approx(GENERIC_CAR.wheelbase, rel=1e-5)


# ---- highway-env's loose success -------------------------------------------------------------
def test_highway_env_can_run_on_to_the_strict_test():
    from torchrl_park.envs.highway import HighwayParkingConfig, HighwayParkingEnv

    config = HighwayParkingConfig(end_on_strict_success=True, duration=4.0)
    assert "end_on_strict_success" not in config.to_highway()
    with pytest.raises(ValueError, match="end_on_strict_success"):
        HighwayParkingConfig(end_on_strict_success="yes")
    assert env_spec("parking-v0-parked").config == dataclasses.replace(config, duration=100.0, vehicles_count=10)
    env = HighwayParkingEnv(config, seed=3)
    rollout = env.rollout(30, break_when_any_done=True)
    ended = rollout["next", "terminated"].squeeze(-1)
    strict = rollout["next", "is_success_strict"].squeeze(-1) | rollout["next", "crashed"].squeeze(-1)
    assert torch.equal(ended, strict)  # it ends on the strict test or a crash, not on highway's loose one
    env.close()


def test_the_fitted_prior_is_reported_against_the_true_car(monkeypatch):
    from torchrl_park.evaluation.runner import Job, prepare_job

    monkeypatch.setattr(ex, "QUICK_TRANSITIONS", 200)
    monkeypatch.setattr(ex, "QUICK_EPOCHS", 3)
    monkeypatch.setattr(catalogue, "QUICK_REPORT_TRANSITIONS", 150)
    job = Job(METHODS["prior+cem"], "perpendicular", 0, quick=True)
    artifact = prepare_job(job)
    assert set(artifact["fitted_car"]) >= {"wheelbase", "max_acceleration", "drag", "steering_gain"}
    extra = METHODS["prior+cem"].report(job.context(artifact, with_eval_env=True), None)
    true = env_spec("perpendicular").dynamics
    assert extra["fit_wheelbase_rel_err"] == pytest.approx(artifact["fitted_car"]["wheelbase"] / true.wheelbase - 1)
    assert "fit_full_lock_rel_err" in extra
