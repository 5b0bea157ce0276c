"""Every recipe answers a bad option with one line and exit 2, fast, before any import of torch
and before creating anything; the validator's light name lists equal the real registries."""

from __future__ import annotations

import dataclasses
import importlib.util
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from torchrl_park import validation as V

REPO = Path(__file__).resolve().parents[1]
RECIPES = REPO / "recipes"
LATENCY_S = 2.0


def load_recipe(name: str):
    spec = importlib.util.spec_from_file_location(f"{name}_recipe_cli", RECIPES / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


# ---- the command lines --------------------------------------------------------------------------
# (recipe, extra args); {out} is a fresh folder path, {file} an existing file, {ro} a folder
# nobody may write in (sysfs: read-only even for root).
READ_ONLY = "/sys/torchrl_park_cli_test"
BAD = {
    "robust_mpc": [
        "--device nope", "--device cuda", "--device cuda:7", "--device cpu:1", "--population 1",
        "--seed -1", "--out {file}", "--out {file}/run", "--out " + READ_ONLY, "--noise-sigma inf",
        "--noise-sigma nan --noise-epsilon 0.1", "--noise-sigma 0.1", "--noise-epsilon -1",
        "--env garage", "--method ''", "--planner mppi", "--model transformer",
        "--ensemble-size 0", "--num-transitions 50", "--episodes 0", "--max-steps 0", "--horizon 0",
        "--iterations 0", "--batch-episodes 0", "--threads 0", "--population 9", "--population 0",
        "--resume", "--resume --overwrite", "--seed abc", "--bogus", "--episodes 1.5",
        "--perturbation windy", "--env parking-v0 --perturbation wheelbase_severe",
    ],
    "collect": [
        "--env carla", "--num-transitions 0", "--seed -1", "--action-repeat 0", "--num-envs 0",
        "--vehicles-count -1", "--duration nan", "--duration 0", "--env empty --vehicles-count 2",
        "--out {file}/x.pt", "--out {out}", "--out " + READ_ONLY + "/x.pt", "--seed x",
    ],
    "train_world_model": [
        "--seed -1", "--scenario garage", "--num-envs 0", "--num-transitions 1", "--action-repeat 0",
        "--val-fraction 0", "--val-fraction 1", "--val-fraction nan", "--epochs 0", "--batch-size 0",
        "--lr 0", "--lr inf", "--patience 0", "--hidden-size 0", "--num-blocks -1",
        "--state-noise-sigma -0.1", "--action-noise-epsilon inf", "--noise-norm l3", "--horizons ''",
        "--horizons 0,10", "--horizons ten", "--threads -1", "--output-dir {file}",
        "--output-dir {file}/sub", "--output-dir " + READ_ONLY,
    ],
    "coverage": [
        "--env parking-v0", "--env garage", "--seed -1", "--episodes 0", "--steps 0", "--delta 1",
        "--delta nan", "--radius-scale 0", "--radius-scale 1.5", "--horizons 0,16", "--horizons ten", "--out {file}/x.json", "--out " + READ_ONLY + "/x.json",
    ],
    "noise_ablation": [
        "--env parking-v0", "--env garage", "--condition windy", "--variants teleport", "--variants default,default",
        "--variants deviation=x", "--variants quiet+deviation=0.1", "--episodes 0", "--first-seed -1",
        "--first-seed 999990", "--seed -1", "--out {file}/x.json", "--out " + READ_ONLY + "/x.json",
    ],
    "benchmark": [
        "--seeds -1", "--seeds 0", "--max-seconds nan", "--max-seconds -1", "--max-seconds inf",
        "--episodes 0", "--headline-episodes -3", "--episodes-per-batch 0", "--suite-seeds -1",
        "--first-seed -1", "--tuning-seed -1", "--tuning-seed 999999", "--tuning-seed 1000000",
        "--planner-seed -1", "--planner-seed two", "--trajectories -1", "--backend threads", "--workers 0",
        "--methods brake,brake", "--envs garage", "--envs ,", "--perturbations windy",
        "--suite-envs pillars --envs empty", "--ray-address auto", "--method-modules no.such.module",
        "--out {file}", "--out {file}/bench", "--out " + READ_ONLY,
    ],
}
CATALOGUE = {
    "robust_mpc": [("--method nope", "nope"), ("--env parking-v0 --method adaptive+robust", "parking-v0"),
                   ("--horizon 10", "adaptive+robust"),
                   ("--planner drop --horizon 10", "horizon"), ("--method drop --population 50", "population"),
                   ("--method oracle+cem --ensemble-size 3", "ensemble_size"),
                   ("--method ensemble+robust --planner robust --model residual --ensemble-size 1", "ensemble_size"),
                   ("--method oracle+cem --num-transitions 500", "num_transitions")],
    "benchmark": [("--methods nope", "nope"), ("--methods nope --method-modules json", "nope")],
}
"""Refused by the catalogue / ExperimentSpec (importable without torch): one line, exit 2,
before any work and before creating anything, under LATENCY_S too."""
OUT_FLAG = {"robust_mpc": "--out", "collect": "--out", "train_world_model": "--output-dir", "benchmark": "--out",
            "coverage": "--out", "noise_ablation": "--out"}
CASES = [(recipe, args) for recipe, cases in BAD.items() for args in cases]
SLOW_CASES = [(recipe, args, word) for recipe, cases in CATALOGUE.items() for args, word in cases]


def _sysfs_read_only() -> bool:
    try:
        os.mkdir(READ_ONLY)
    except OSError:
        return True
    os.rmdir(READ_ONLY)
    return False


def run_bad(tmp_path, recipe, args):
    """Run ``recipe`` with ``args`` in a fresh folder; (result, seconds), after checking that
    nothing was created."""
    work = tmp_path / "work"
    work.mkdir()
    afile = work / "afile"
    afile.write_text("not a folder")
    out = work / {"collect": "run.pt", "coverage": "run.json", "noise_ablation": "run.json"}.get(recipe, "run")
    argv = [a.replace("{file}", str(afile)).replace("{out}", str(work)) for a in args.split()]
    argv = ["" if a == "''" else a for a in argv]
    if OUT_FLAG[recipe] not in argv:
        argv = [OUT_FLAG[recipe], str(out), *argv]
    if recipe == "robust_mpc" and args == "--resume":
        out.mkdir()  # a folder without a run in it
    before = sorted(p.name for p in work.iterdir())
    started = time.perf_counter()
    result = subprocess.run([sys.executable, str(RECIPES / f"{recipe}.py"), *argv], capture_output=True,
                            text=True, cwd=work, timeout=120, env={**os.environ, "PYTHONWARNINGS": "ignore"})
    elapsed = time.perf_counter() - started
    lines = result.stderr.strip().splitlines()
    assert result.returncode == 2, (result.returncode, result.stderr[-2000:])
    assert len(lines) == 1 and lines[0].startswith("error: "), result.stderr
    assert "Traceback" not in result.stderr and not result.stdout.strip()
    assert sorted(p.name for p in work.iterdir()) == before  # no folder or file left behind
    assert not list(work.glob(".torchrl_park-probe-*"))
    return result, elapsed


@pytest.mark.parametrize("recipe, args", CASES, ids=[f"{r}:{a}" for r, a in CASES])
def test_a_bad_option_is_one_line_exit_2_fast_and_creates_nothing(tmp_path, recipe, args):
    if READ_ONLY in args and not _sysfs_read_only():
        pytest.skip("sysfs is writable here")
    if args.startswith("--device cuda") and V.cuda_devices()[0] > int(args.partition(":")[2] or 0):
        pytest.skip("this machine has that GPU")
    _, elapsed = run_bad(tmp_path, recipe, args)
    assert elapsed < LATENCY_S, f"{elapsed:.2f} s"


@pytest.mark.parametrize("recipe, args, word", SLOW_CASES, ids=[f"{r}:{a}" for r, a, _ in SLOW_CASES])
def test_a_bad_method_or_combination_is_one_line_exit_2_and_creates_nothing(tmp_path, recipe, args, word):
    result, elapsed = run_bad(tmp_path, recipe, args)
    assert word in result.stderr
    assert elapsed < LATENCY_S, f"{elapsed:.2f} s"


@pytest.mark.parametrize("recipe", list(BAD))
def test_validation_imports_no_heavy_module(recipe, tmp_path):
    """A refused command line never loads torch, TorchRL or tensordict."""
    script = (f"import runpy, sys; sys.argv = ['{recipe}', '{OUT_FLAG[recipe]}', {str(tmp_path / 'x')!r}, "
              "'--seed', '-1']\n"
              f"try:\n    runpy.run_path({str(RECIPES / f'{recipe}.py')!r}, run_name='__main__')\n"
              "except SystemExit as e:\n    assert e.code == 2, e.code\n"
              "heavy = [m for m in ('torch', 'torchrl', 'tensordict') if m in sys.modules]\n"
              "assert not heavy, heavy\n")
    if recipe == "benchmark":
        script = script.replace("'--seed', '-1'", "'--seeds', '-1'")
    result = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stderr


@pytest.mark.parametrize("recipe", sorted(BAD))
def test_help_prints_every_option_as_written(recipe):
    """``--help`` shows each field's text verbatim: argparse %-formats help strings, so an
    unescaped "8% slower" (robust_mpc's --threads) printed argparse's parameter dict instead."""
    module = load_recipe(recipe)
    options = {"robust_mpc": "Options", "benchmark": "BenchmarkOptions", "collect": "CollectOptions",
               "coverage": "CoverageOptions", "train_world_model": "Args", "noise_ablation": "AblationOptions"}[recipe]
    options = getattr(module, options)
    result = subprocess.run([sys.executable, str(RECIPES / f"{recipe}.py"), "--help"], capture_output=True,
                            text=True, timeout=60, cwd=REPO)
    assert result.returncode == 0, result.stderr
    assert "option_strings" not in result.stdout
    flat = " ".join(result.stdout.split())
    for f in dataclasses.fields(options):
        assert "--" + f.name.replace("_", "-") in flat
    if recipe == "robust_mpc":
        assert "2 threads were 8% slower" in flat


def test_good_options_pass_every_recipe(tmp_path):
    robust = load_recipe("robust_mpc")
    robust.check_options(robust.Options(out=str(tmp_path / "run")))
    collect = load_recipe("collect")
    collect.parse_options(["--out", str(tmp_path / "d" / "x.pt"), "--env", "empty"])
    train = load_recipe("train_world_model")
    assert train.check_args(train.Args(output_dir=str(tmp_path / "w"), horizons="5, 10")) == [5, 10]
    bench = load_recipe("benchmark")
    bench.check_options(bench.BenchmarkOptions(out=str(tmp_path / "b"), quick=True))
    ablation = load_recipe("noise_ablation")
    assert len(ablation.AblationOptions(out=str(tmp_path / "a" / "x.json")).variant_list()) == 8
    assert not any(tmp_path.iterdir())  # checking creates nothing


def test_a_non_root_read_only_folder_is_refused(tmp_path):
    folder = tmp_path / "ro"
    folder.mkdir()
    folder.chmod(0o555)
    try:
        if os.geteuid() == 0:  # root writes anyway: the probe says what is true
            assert V.output_folder("out", folder / "run") == folder / "run"
        else:
            with pytest.raises(V.OptionError, match="cannot write"):
                V.output_folder("out", folder / "run")
    finally:
        folder.chmod(0o755)


def test_probe_failure_is_a_read_only_folder(tmp_path, monkeypatch):
    monkeypatch.setattr(V, "_probe_writable", lambda folder: False)
    with pytest.raises(V.OptionError, match=r"--out .*cannot write in .*read-only"):
        V.output_folder("out", tmp_path / "a" / "b")
    with pytest.raises(V.OptionError, match=r"--out .*cannot write"):
        V.output_file("out", tmp_path / "x.pt")


def test_validator_messages_name_the_option():
    with pytest.raises(V.OptionError, match=r"^--num-envs must be an integer >= 1, got 0$"):
        V.positive_int("num_envs", 0)
    with pytest.raises(V.OptionError, match="--lr must be a finite number"):
        V.real("lr", float("nan"), 0.0)
    with pytest.raises(V.OptionError, match="--seed must be an integer >= 0"):
        V.seed("seed", True)
    assert V.real("x", None, none=True) is None and V.integer("x", 3, 1, 5) == 3
    with pytest.raises(V.OptionError, match="'b'.*allowed: a"):
        V.names("items", "a,b", ["a"])
    assert V.names("items", " a , ,c", None) == ["a", "c"] and V.int_list("h", "1, 2") == [1, 2]
    assert V.device("device", "cpu") == "cpu"
    assert V.one_line("a\nb   c") == "a b c"


def test_created_folders_are_removed_only_when_empty(tmp_path):
    target = tmp_path / "a" / "b" / "c"
    created = V.missing_folders(target)
    assert created == [tmp_path / "a", tmp_path / "a" / "b", target]
    target.mkdir(parents=True)
    (target / "kept.txt").write_text("x")
    V.remove_created(created)  # c is not empty: everything stays
    assert (target / "kept.txt").exists()
    V.remove_created(created, whole=True)
    assert not (tmp_path / "a").exists()


# ---- the light lists are the real ones -----------------------------------------------------------
def test_light_names_equal_the_registries():
    from torchrl_park.envs.noise import NORMS
    from torchrl_park.evaluation.runner import BACKENDS
    from torchrl_park.models.factory import MODEL_KINDS
    from torchrl_park.planning.cem import CEMConfig
    from torchrl_park.planning.factory import PLANNER_KINDS

    assert V.MODEL_KINDS == tuple(MODEL_KINDS) and V.PLANNER_KINDS == tuple(PLANNER_KINDS)
    assert V.CEM_TOP_K == CEMConfig.improved().top_k == CEMConfig.notebook().top_k
    assert load_recipe("benchmark").BACKENDS == tuple(BACKENDS)
    assert load_recipe("train_world_model").NOISE_NORMS == tuple(NORMS)


class _FakeDriver:
    """libcuda stand-in: cuInit status and a device count."""

    def __init__(self, status: int, count: int):
        self.status, self.count = status, count

    def cuInit(self, flags):  # noqa: N802 (the driver's name)
        return self.status

    def cuDeviceGetCount(self, pointer):  # noqa: N802
        pointer._obj.value = self.count
        return 0


@pytest.mark.parametrize("build, driver, device, message", [
    ({"cuda": None, "hip": None}, None, "cuda", "no CUDA support"),
    ({"cuda": "12.4", "hip": None}, OSError, "cuda", "no NVIDIA driver"),
    ({"cuda": "12.4", "hip": None}, _FakeDriver(100, 0), "cuda", "cuInit error 100"),
    ({"cuda": "12.4", "hip": None}, _FakeDriver(0, 2), "cuda:2", "has 2 CUDA GPU"),
    ({"cuda": "12.4", "hip": None}, _FakeDriver(0, 2), "cuda:1", None),
])
def test_the_cuda_check_needs_a_cuda_torch_a_driver_and_the_gpu(monkeypatch, build, driver, device, message):
    def cdll(name):
        if driver is OSError or driver is None:
            raise OSError(name)
        return driver

    monkeypatch.setattr(V, "_torch_build", lambda: build)
    monkeypatch.setattr(V.ctypes, "CDLL", cdll)
    if message is None:
        assert V.device("device", device) == device
    else:
        with pytest.raises(V.OptionError, match=message):
            V.device("device", device)


def test_this_torch_build_is_read_without_importing_torch():
    script = ("import sys; from torchrl_park import validation as V; b = V._torch_build(); "
              "assert set(b) == {'cuda', 'hip'}, b; assert 'torch' not in sys.modules")
    subprocess.run([sys.executable, "-c", script], check=True, timeout=60)


# ---- a run that fails later leaves no folder behind -------------------------------------------------
def _boom(*args, **kwargs):
    raise RuntimeError("failed later")


def test_train_removes_the_folder_it_created_when_the_run_fails(tmp_path, monkeypatch):
    recipe = load_recipe("train_world_model")
    monkeypatch.setattr(recipe, "collect", _boom)
    with pytest.raises(RuntimeError, match="failed later"):
        recipe.main(recipe.Args(synthetic=True, output_dir=str(tmp_path / "new" / "w"), progress=False))
    assert not (tmp_path / "new").exists()
    kept = tmp_path / "mine"
    kept.mkdir()
    with pytest.raises(RuntimeError):
        recipe.main(recipe.Args(synthetic=True, output_dir=str(kept), progress=False))
    assert kept.is_dir()  # a folder the user made stays


def test_collect_removes_the_folders_it_created_when_the_run_fails(tmp_path, monkeypatch):
    recipe = load_recipe("collect")
    monkeypatch.setattr(recipe, "make_env_factory", _boom)
    with pytest.raises(RuntimeError, match="failed later"):
        recipe.main(["--env", "empty", "--out", str(tmp_path / "a" / "b" / "x.pt")])
    assert not (tmp_path / "a").exists()


def test_benchmark_removes_the_folder_it_created_when_the_run_fails(tmp_path, monkeypatch):
    recipe = load_recipe("benchmark")
    monkeypatch.setattr("torchrl_park.evaluation.runner.run_jobs", _boom)
    with pytest.raises(RuntimeError, match="failed later"):
        recipe.main(["--methods", "brake", "--envs", "empty", "--perturbations", "nominal", "--episodes", "1",
                     "--backend", "serial", "--no-progress", "--out", str(tmp_path / "bench")])
    assert not (tmp_path / "bench").exists()


def test_a_report_lands_in_folders_made_for_it_and_a_failed_one_leaves_nothing(tmp_path):
    # coverage.py and noise_ablation.py write their JSON only after minutes of work: a missing
    # folder is made then (it used to fail there), and a write that fails takes it away again.
    path = V.write_json("out", str(tmp_path / "new" / "deeper" / "r.json"), {"rows": [1, 2]})
    assert path.read_text().startswith("{") and "rows" in path.read_text()
    with pytest.raises(TypeError):
        V.write_json("out", str(tmp_path / "other" / "r.json"), {"rows": object()})
    assert sorted(p.name for p in tmp_path.iterdir()) == ["new"]
