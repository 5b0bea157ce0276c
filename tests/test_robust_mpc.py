"""The main job: options fail fast with the allowed values, outputs are never overwritten
silently, and a tiny end-to-end run writes every promised file (the .rrd verified)."""

from __future__ import annotations

import importlib.util
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

RECIPE = Path(__file__).resolve().parents[1] / "recipes" / "robust_mpc.py"


@pytest.fixture(scope="module")
def recipe():
    spec = importlib.util.spec_from_file_location("robust_mpc_recipe", RECIPE)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses resolve their module through sys.modules
    spec.loader.exec_module(module)
    yield module
    sys.modules.pop(spec.name, None)


@pytest.mark.parametrize("flag, value, allowed", [
    ("--env", "garage", "perpendicular"),
    ("--planner", "mppi", "interval"),
    ("--model", "transformer", "prior_residual"),
])
def test_unknown_option_values_fail_before_any_work(recipe, tmp_path, capsys, flag, value, allowed):
    out = tmp_path / "run"
    with pytest.raises(SystemExit) as exit_info:
        recipe.main([flag, value, "--out", str(out)])
    assert exit_info.value.code == 2
    message = capsys.readouterr().err
    assert value in message and allowed in message
    assert not out.exists()  # nothing was created


def test_impossible_combinations_are_refused(recipe):
    from torchrl_park.evaluation.methods import METHODS

    with pytest.raises(ValueError, match="ensemble_size"):
        recipe.validate(recipe.Options(planner="robust", model="residual", ensemble_size=1))
    assert recipe.validate(recipe.Options(env="parking-v0", model="oracle")).model == "oracle"
    assert recipe.validate(recipe.Options(env="parking-v0")).model == "prior_residual"
    # the default run is the catalogue's ensemble+robust, unchanged
    assert recipe.validate(recipe.Options()) == METHODS["ensemble+robust"].experiment
    assert recipe.validate(recipe.Options(method="interval")) == METHODS["interval"].experiment


@pytest.mark.parametrize("changes, option", [
    ({"planner": "drop", "horizon": 10}, "horizon"),
    ({"method": "drop", "population": 50}, "population"),
    ({"method": "oracle+cem", "ensemble_size": 3}, "ensemble_size"),
    ({"noise_sigma": 0.1}, "noise_epsilon"),
    ({"noise_epsilon": 0.1}, "noise_sigma"),
    ({"method": "oracle+cem", "num_transitions": 500}, "num_transitions"),
])
def test_options_a_method_would_ignore_are_refused(recipe, tmp_path, capsys, changes, option):
    argv = [item for key, value in changes.items() for item in (f"--{key.replace('_', '-')}", str(value))]
    out = tmp_path / "run"
    with pytest.raises(SystemExit) as exit_info:
        recipe.main([*argv, "--out", str(out)])
    assert exit_info.value.code == 2
    message = capsys.readouterr().err.strip()
    assert option in message and len(message.splitlines()) == 1
    assert not out.exists()


def test_an_existing_output_folder_is_not_overwritten(recipe, tmp_path):
    first = tmp_path / "run"
    assert recipe.output_folder(str(first), overwrite=False) == first
    (first / "results.md").write_text("earlier results")
    second = recipe.output_folder(str(first), overwrite=False)
    assert second == tmp_path / "run-2" and second.is_dir()
    assert (first / "results.md").read_text() == "earlier results"
    assert recipe.output_folder(str(first), overwrite=True) == first


def test_tiny_end_to_end_run_writes_every_output(recipe, tmp_path):
    out = recipe.main(["--env", "empty", "--model", "oracle", "--planner", "cem", "--episodes", "2",
                       "--max-steps", "8", "--population", "20", "--iterations", "1", "--horizon", "10",
                       "--out", str(tmp_path / "run"), "--no-progress", "--threads", "1"])
    for name in ("results.md", "results.csv", "trajectories.png", "config.json", "rollouts.rrd"):
        assert (out / name).is_file(), name
    assert not (out / "loss_curves.png").exists()  # the oracle is not fitted
    assert json.loads((out / "config.json").read_text())["planner"] == "cem"
    rows = (out / "results.csv").read_text().strip().splitlines()
    assert len(rows) == 3  # header + one row per episode
    rerun = shutil.which("rerun", path=os.path.dirname(sys.executable)) or shutil.which("rerun")
    if rerun:
        check = subprocess.run([rerun, "rrd", "verify", str(out / "rollouts.rrd")],
                               capture_output=True, env={**os.environ, "CI": "1"}, timeout=120)
        assert check.returncode == 0, check.stderr
