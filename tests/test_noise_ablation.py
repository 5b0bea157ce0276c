"""The observation-noise ablation (``recipes/noise_ablation.py``): every intervention still
reaches what it names in the planner, and the classes are restored after it."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest
import torch

from torchrl_park import contract as K
from torchrl_park import validation as V
from torchrl_park.envs.dynamics import CarDynamics
from torchrl_park.envs.registry import env_spec
from torchrl_park.evaluation.episodes import TUNING_SEED_BASE
from torchrl_park.evaluation.mismatch import default_suite, select
from torchrl_park.evaluation.seeds import RANGE_WIDTH
from torchrl_park.models.greybox import dataset_from_rollouts, fit_greybox, simulate_free_motion
from torchrl_park.planning import adaptive as A
from torchrl_park.planning import robust_adaptive as R
from torchrl_park.planning.cem import CEMConfig
from torchrl_park.planning.cost import CostConfig

RECIPES = Path(__file__).resolve().parents[1] / "recipes"


def _load(name):
    spec = importlib.util.spec_from_file_location(f"{name}_recipe_ablation", RECIPES / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses resolve their module through sys.modules
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def recipe():
    return _load("noise_ablation")


@pytest.fixture(scope="module")
def prior(_one_thread):
    g = torch.Generator().manual_seed(0)
    actions = (torch.rand(12, 14, 2, generator=g, dtype=torch.float64) * 2 - 1).repeat_interleave(3, 1)[:, :40]
    obs = simulate_free_motion(CarDynamics(), torch.zeros(12, 3, dtype=torch.float64), actions)
    return fit_greybox(dataset_from_rollouts(obs, actions))


def _drive(recipe, prior, parts, rms=None, decisions=20):
    """A small planner for 2 lots of perpendicular under observation noise 0.15, ``decisions``
    decisions inside the variant; returns (planner, last tensordict seen, record)."""
    spec = env_spec("perpendicular")
    planner = R.RobustAdaptivePlanner(prior, CEMConfig.improved(population=16, top_k=4, iterations=1, horizon=8),
                                      CostConfig.for_env(spec, cost_to_go_weight=0.0), noisy_speed_limit=1.5)
    env = spec.factory(select(default_suite(), "obs_noise_severe")[0], seed=TUNING_SEED_BASE + 3, batch_size=2)()
    record: list = []
    td = env.reset()
    with recipe.interventions(parts, record, rms):
        for _ in range(decisions):
            seen = td.clone()
            out = planner(td)
            td = env.step(out)["next"].clone()
        filtered = planner.adaptive.filtered(seen[K.OBSERVATION].double())
        margin = planner.cost.safety_margin - planner.base_cost.safety_margin
        width = torch.sub(*reversed(planner.adaptive.parameter_box())).clone()
        std = planner.adaptive.position_std().clone()
    return dict(planner=planner, seen=seen, filtered=filtered, margin=margin, width=width, std=std, record=record)


def test_constants_are_the_projects(recipe):
    assert recipe.DEFAULT_METHOD == _load("robust_mpc").DEFAULT_METHODS["parking"]
    assert recipe.TUNING_END == TUNING_SEED_BASE + RANGE_WIDTH


@pytest.mark.parametrize("text, words", [
    ("told-pose+teleport", ["teleport", "told-pose", "rms-process"]),
    ("deviation=abc", ["deviation=abc"]), ("deviation=-1", ["deviation=-1"]), ("deviation=nan", ["nan"]),
    ("quiet=1", ["quiet"]), ("quiet+deviation=0.1", ["quiet", "deviation"]), ("no-margin+no-margin", ["twice"]),
])
def test_a_bad_variant_names_the_allowed_ones(recipe, text, words):
    with pytest.raises(V.OptionError) as error:
        recipe.parse_variant(text)
    for word in words:
        assert word in str(error.value)


def test_variants_parse_and_bad_options_are_refused(recipe):
    assert recipe.parse_variant("default") == {}
    assert recipe.parse_variant("told-pose+deviation=0.04") == {"told-pose": None, "deviation": 0.04}
    assert [n for n, _ in recipe.AblationOptions().variant_list()] == recipe.DEFAULT_VARIANTS.split(",")
    for bad in (dict(first_seed=1_000_000), dict(first_seed=999_990, episodes=30), dict(variants="default,default"),
                dict(env="parking-v0"), dict(condition="windy"), dict(variants=",")):
        with pytest.raises(V.OptionError):
            recipe.AblationOptions(**bad)


def test_each_intervention_reaches_what_it_names_and_is_undone(recipe, prior):
    patched = [(A.AdaptiveCarSet, name) for name in ("filtered", "position_std", "_filter")]
    patched += [(R.RobustAdaptivePlanner, name) for name in ("forward", "_margin_factor")]
    originals = {(owner, name): getattr(owner, name) for owner, name in patched}
    features = A.transition_features
    base = _drive(recipe, prior, {})
    assert base["margin"] > 0.05 and float(base["std"].max()) > 0.02  # the noise test fired: a grown margin
    assert not torch.equal(base["filtered"], base["seen"][K.ACHIEVED_GOAL].double())
    assert base["record"] and all(e.shape[-1] == 2 and e.shape[0] > 0 for e, _ in base["record"])

    told = _drive(recipe, prior, {"told-pose": None})
    assert torch.equal(told["filtered"], told["seen"][K.ACHIEVED_GOAL].double())
    assert told["margin"] > 0.05  # the margin still follows the filter

    flat = _drive(recipe, prior, {"no-margin": None})
    assert flat["margin"] == 0.0 and float(flat["std"].max()) > 0.02

    fixed = _drive(recipe, prior, {"deviation": 0.07})
    assert torch.equal(fixed["std"], torch.full((2,), 0.07, dtype=torch.float64))
    assert fixed["margin"] == pytest.approx(R.MARGIN_SIGMAS * 0.07)
    assert fixed["planner"].cost.speed_limit == 1.5
    quiet = _drive(recipe, prior, {"quiet": None})
    assert quiet["margin"] == 0.0 and quiet["planner"].cost is quiet["planner"].base_cost
    assert quiet["record"]  # the filter's own deviation is still recorded

    clean = _drive(recipe, prior, {"clean-set": None})  # noiseless rows shrink the set far faster
    assert float((clean["width"] / base["width"]).max()) < 0.5

    rms = torch.full((6,), 1e-4, dtype=torch.float64)
    sharp = _drive(recipe, prior, {"rms-process": None}, rms=rms)
    assert not torch.equal(sharp["std"], base["std"])
    with pytest.raises(ValueError, match="rms"), recipe.interventions({"rms-process": None}, [], None):
        pass

    for (owner, name), value in originals.items():
        assert getattr(owner, name) is value, name
    assert A.transition_features is features
