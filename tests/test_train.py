"""Fitting, evaluation and checkpoints of world models, on data rolled from the bicycle model."""

import math
import re

import pytest
import torch

from torchrl_park.data import synthetic_bicycle_dataset
from torchrl_park.models.bicycle import KinematicBicycleModel
from torchrl_park.models.checkpoint import load_checkpoint, load_into, save_checkpoint
from torchrl_park.models.ensemble import make_ensemble
from torchrl_park.models.noise import BoundedGaussianNoise, NoiseAugmentation
from torchrl_park.models.train import TrainConfig, fit_world_model, one_step_mse, open_loop_error
from torchrl_park.models.world_models import PriorResidualModel, ResidualModel, StructuredModel


def bicycle_dataset(num_episodes=20, steps=30, action_repeat=2, seed=0):
    """Episodes of the env's free-space dynamics under random repeated actions."""
    return synthetic_bicycle_dataset(num_episodes, steps, action_repeat, seed)


@pytest.fixture(scope="module")
def data():
    train = bicycle_dataset(24, 30, seed=0)
    val = bicycle_dataset(8, 30, seed=1)
    return train, val


FAST = TrainConfig(epochs=25, batch_size=128, patience=None, seed=0)


@pytest.mark.parametrize("make", [StructuredModel, ResidualModel,
                                  # A wrong prior (true: wheelbase 2.8, acceleration 3, drag 0.1).
                                  lambda: PriorResidualModel(wheelbase=2.0, max_acceleration=2.0, drag=0.5)])
def test_training_reduces_validation_loss(make, data):
    train, val = data
    torch.manual_seed(0)
    model = make()
    before = one_step_mse(model, val)
    history = fit_world_model(model, train, val, FAST, progress=False)
    after = one_step_mse(model, val)
    assert len(history.train_loss) == len(history.val_loss) == FAST.epochs
    assert after < 0.5 * before
    assert after == pytest.approx(history.best_val_loss, rel=1e-5)  # best weights restored
    assert all(math.isfinite(v) for v in history.train_loss)
    if isinstance(model, PriorResidualModel):  # the physical parameters moved towards the truth
        params = model.physical_params()
        assert abs(params["wheelbase"] - 2.8) < 0.8 and abs(params["max_acceleration"] - 3.0) < 1.0


def test_residual_normalisation_fitted_on_train(data):
    train, val = data
    model = ResidualModel()
    fit_world_model(model, train, val, TrainConfig(epochs=1, seed=0), progress=False)
    assert not torch.allclose(model.output_std, torch.ones(6))
    assert torch.all(model.output_std > 0)


def test_same_seed_same_weights(data):
    train, val = data

    def fit(seed):
        torch.manual_seed(0)
        model = ResidualModel(hidden_size=16, num_blocks=1)
        noise = NoiseAugmentation(BoundedGaussianNoise(0.05, 0.1), BoundedGaussianNoise(0.05, 0.1), seed=seed)
        fit_world_model(model, train, val, TrainConfig(epochs=3, seed=seed), noise=noise, progress=False)
        return model.state_dict()

    a, b, c = fit(1), fit(1), fit(2)
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert not all(torch.equal(a[k], c[k]) for k in a)


def test_zero_noise_training_is_bitwise_noiseless(data):
    train, val = data

    def fit(noise):
        torch.manual_seed(0)
        model = StructuredModel(hidden_size=8)
        fit_world_model(model, train, val, TrainConfig(epochs=3, seed=0), noise=noise, progress=False)
        return model.state_dict()

    plain = fit(None)
    zero = fit(NoiseAugmentation(BoundedGaussianNoise(0.0, 0.1), BoundedGaussianNoise(0.1, 0.0)))
    noisy = fit(NoiseAugmentation(BoundedGaussianNoise(0.1, 0.1)))
    assert all(torch.equal(plain[k], zero[k]) for k in plain)
    assert not all(torch.equal(plain[k], noisy[k]) for k in plain)


def test_early_stopping(data):
    train, val = data
    torch.manual_seed(0)
    model = ResidualModel(hidden_size=16, num_blocks=1)
    # With a huge min_delta no epoch after the first counts as an improvement.
    config = TrainConfig(epochs=200, patience=3, min_delta=1e9)
    history = fit_world_model(model, train, val, config, progress=False)
    assert history.stopped_early and history.best_epoch == 0
    assert len(history.val_loss) == 1 + 3
    # The kept weights are those of epoch 0.
    assert one_step_mse(model, val) == pytest.approx(history.val_loss[0], rel=1e-5)


def test_ensemble_fit_bootstrap_and_members(data):
    train, val = data
    ensemble = make_ensemble(ResidualModel, 3, seed=0, hidden_size=16, num_blocks=1)
    before = one_step_mse(ensemble, val)
    history = fit_world_model(ensemble, train, val, TrainConfig(epochs=15, seed=0, patience=None), progress=False)
    assert len(history.val_loss_members) == 15 and len(history.val_loss_members[0]) == 3
    assert one_step_mse(ensemble, val) < 0.5 * before
    # Bootstrap + different init: members end up different.
    obs = val["observation"][:50]
    act = val["action"][:50]
    out = ensemble(obs, act)
    assert not torch.allclose(out[0], out[1])
    # Normalisation statistics are shared (fitted on the whole training split).
    torch.testing.assert_close(ensemble.member(0).output_std, ensemble.member(2).output_std)


def test_open_loop_error(data):
    train, val = data
    oracle = KinematicBicycleModel()
    result = open_loop_error(oracle, val, horizons=(5, 10, 31))
    assert result[5]["mse"] < 1e-10 and result[10]["windows"] > 0
    assert result[31]["windows"] == 0 and math.isnan(result[31]["mse"])  # episodes have 30 steps
    torch.manual_seed(0)
    model = StructuredModel()
    result = open_loop_error(model, val, horizons=(1, 10))
    assert result[10]["mse"] > result[1]["mse"] > 0
    assert result[1]["mse"] == pytest.approx(one_step_mse(model, val), rel=1e-4)
    # Interleaved episodes give the same answer (grouped by the episode key).
    perm = torch.argsort(val["episode"] * 0 + torch.arange(len(val)) % 30, stable=True)
    assert open_loop_error(model, val[perm], horizons=(10,))[10]["mse"] == pytest.approx(result[10]["mse"])
    ensemble = make_ensemble(StructuredModel, 2, seed=0)
    out = open_loop_error(ensemble, val, horizons=(10,))
    assert out[10]["windows"] == result[10]["windows"]

    class Exploding(torch.nn.Module):
        def forward(self, obs, act):
            return obs * 1e30

    blown = open_loop_error(Exploding(), val, horizons=(10,))[10]
    assert blown["mse"] == math.inf and blown["diverged"] == blown["windows"] > 0


@pytest.mark.parametrize("make", [lambda: ResidualModel(hidden_size=16, num_blocks=3),
                                  lambda: PriorResidualModel(wheelbase=2.5),
                                  lambda: StructuredModel(hidden_size=8),
                                  lambda: make_ensemble(ResidualModel, 2, seed=1, hidden_size=8)])
def test_checkpoint_round_trip_exact(make, tmp_path):
    model = make()
    with torch.no_grad():
        for p in model.parameters():
            p.add_(torch.randn_like(p) * 0.1)
    if hasattr(model, "output_std"):
        model.output_std.fill_(0.37)
    path = save_checkpoint(model, tmp_path / "sub" / "model.pt", {"epochs": 3, "note": "x"})
    loaded, meta = load_checkpoint(path)
    assert type(loaded) is type(model) and meta == {"epochs": 3, "note": "x"}
    a, b = model.state_dict(), loaded.state_dict()
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    obs, act = torch.randn(7, 6), torch.rand(7, 2)
    assert torch.equal(model(obs, act), loaded(obs, act))
    assert list(tmp_path.joinpath("sub").iterdir()) == [path]  # no temp file left behind


def test_checkpoint_wrong_type_or_shape(tmp_path):
    path = save_checkpoint(ResidualModel(hidden_size=16), tmp_path / "m.pt")
    with pytest.raises(ValueError, match="expected StructuredModel"):
        load_checkpoint(path, expected_type=StructuredModel)
    assert isinstance(load_checkpoint(path, expected_type="ResidualModel").model, ResidualModel)
    with pytest.raises(ValueError, match="do not fit"):
        load_into(ResidualModel(hidden_size=32), path)
    with pytest.raises(ValueError, match="different model type|expected"):
        load_into(StructuredModel(), path)
    ens_path = save_checkpoint(make_ensemble(ResidualModel, 2, hidden_size=8), tmp_path / "e.pt")
    with pytest.raises(ValueError, match="Ensemble of ResidualModel"):
        load_checkpoint(ens_path, expected_type=StructuredModel)
    torch.save({"junk": 1}, tmp_path / "junk.pt")
    with pytest.raises(ValueError, match="not a torchrl_park checkpoint"):
        load_checkpoint(tmp_path / "junk.pt")


@pytest.mark.slow
def test_recipe_writes_figure_table_and_checkpoints(tmp_path):
    import importlib.util
    import sys
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "recipes" / "train_world_model.py"
    spec = importlib.util.spec_from_file_location("train_world_model_recipe", path)
    recipe = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = recipe  # dataclasses look their module up there
    spec.loader.exec_module(recipe)
    args = recipe.Args(synthetic=True, num_transitions=600, epochs=3, horizons="5,10",
                       output_dir=str(tmp_path), progress=False)
    metrics = recipe.main(args)
    for name in ("loss_curves.png", "errors.md", "metrics.json", "baseline.pt", "residual.pt",
                 "residual_noise.pt"):
        assert (tmp_path / name).stat().st_size > 0
    table = (tmp_path / "errors.md").read_text()
    assert "residual + noise" in table and "MSE@10" in table
    assert set(metrics["results"]) == {"baseline (notebook)", "residual", "residual + noise"}
    assert isinstance(load_checkpoint(tmp_path / "residual_noise.pt").model, ResidualModel)


@pytest.mark.parametrize("split, key, row", [("training", "observation", 11),
                                             ("training", "action", 0),
                                             ("validation", ("next", "observation"), 230)])
def test_fit_refuses_non_finite_data_naming_count_index_and_key(data, split, key, row):
    train, val = (t.clone() for t in data)
    target = train if split == "training" else val
    target.get(key)[row, 0] = float("nan")
    target.get(key)[row + 1, :] = float("inf")
    model = ResidualModel(hidden_size=8)
    before = {k: v.clone() for k, v in model.state_dict().items()}
    with pytest.raises(ValueError, match=rf"the {split} data holds \d+ non-finite .* in 2 of "
                                         rf"{len(target)} transitions; the first is transition "
                                         rf"{row}, key {re.escape(repr(key))}"):
        fit_world_model(model, train, val, FAST, progress=False)
    # refused before any work: not even the normalisation was fitted
    assert all(torch.equal(before[k], v) for k, v in model.state_dict().items())


class _Scale(torch.nn.Module):
    """``next = w * obs``: with huge (finite) states the squared error overflows float32."""

    def __init__(self):
        super().__init__()
        self.w = torch.nn.Parameter(torch.tensor(0.5))

    def forward(self, observation, action):
        return self.w * observation


def test_fit_stops_when_the_training_loss_becomes_non_finite(data):
    train, val = (t.clone() for t in data)
    for td in (train, val):
        td["next", "observation"] = td["next", "observation"] * 1e20  # finite, but (.)^2 = inf
    model = _Scale()
    with pytest.raises(ValueError, match=r"training loss became inf at epoch 0 \(0-based\); the "
                                         r"model keeps its initial weights.*lower TrainConfig.lr"):
        fit_world_model(model, train, val, FAST, progress=False)
    assert model.w.item() == 0.5



def test_fit_stops_when_the_validation_loss_becomes_non_finite(data):
    train, val = (t.clone() for t in data)
    val["next", "observation"] = val["next", "observation"] * 1e20
    model = _Scale()
    with pytest.raises(ValueError, match=r"validation loss became inf at epoch 0 \(0-based\); "
                                         r"the model keeps its initial weights"):
        fit_world_model(model, train, val, FAST, progress=False)
    assert model.w.item() == 0.5
