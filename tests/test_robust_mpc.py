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
    ("--perturbation", "icy_road", "unknown_car"),
    ("--method", "mppi", "adaptive+robust"),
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
        recipe.validate(recipe.Options(method="ensemble+robust", planner="robust", model="residual",
                                       ensemble_size=1))
    assert recipe.validate(recipe.Options(env="parking-v0", model="oracle")).model == "oracle"
    # the default run: adaptive+robust/.../mid-step/consistent-members on a ParkingEnv lot (not an experiment),
    # ensemble+robust on parking-v0 (highway-env does not expose the car the grey-box set needs)
    assert recipe.validate(recipe.Options()) is None
    default = ("adaptive+robust/half-radius/wide-margin/safe-stop/staged/fine-lattice/lag-limit/own-noise/mid-step/"
               "consistent-members")
    assert recipe.method_of(recipe.Options(), None) is METHODS[default]
    assert recipe.validate(recipe.Options(env="parking-v0")) == METHODS["ensemble+robust"].experiment
    assert recipe.validate(recipe.Options(method="interval")) == METHODS["interval"].experiment
    assert recipe.validate(recipe.Options(method="rs+tracker")) is None  # a baseline runs here too


@pytest.mark.parametrize("changes, option", [
    ({"planner": "drop", "horizon": 10}, "horizon"),
    ({"method": "drop", "population": 50}, "population"),
    ({"method": "oracle+cem", "ensemble_size": 3}, "ensemble_size"),
    ({"noise_sigma": 0.1}, "noise_epsilon"),
    ({"noise_epsilon": 0.1}, "noise_sigma"),
    ({"method": "oracle+cem", "num_transitions": 500}, "num_transitions"),
    ({"horizon": 10}, "horizon"),  # the default adaptive+robust is not a world-model experiment
    ({"method": "adaptive+robust", "noise_sigma": 0.1, "noise_epsilon": 0.2}, "noise-sigma"),
    ({"env": "parking-v0", "method": "adaptive+robust"}, "parking-v0"),
    ({"env": "parking-v0", "perturbation": "wheelbase_severe"}, "obs_noise_severe"),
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
    out = recipe.main(["--env", "empty", "--method", "ensemble+robust", "--model", "oracle", "--planner", "cem", "--episodes", "2",
                       "--max-steps", "8", "--population", "20", "--iterations", "1", "--horizon", "10",
                       "--out", str(tmp_path / "run"), "--no-progress", "--threads", "1"])
    for name in ("results.md", "results.csv", "trajectories.png", "config.json", "rollouts.rrd"):
        assert (out / name).is_file(), name
    assert not (out / "loss_curves.png").exists()  # the oracle is not fitted
    assert json.loads((out / "config.json").read_text())["planner"] == "cem"
    rows = (out / "results.csv").read_text().strip().splitlines()
    assert len(rows) == 3  # header + one row per episode
    clearances = [float(row["least_clearance"]) for row in rows_of(out)]
    assert all(0.0 <= c < 40.0 for c in clearances), clearances  # the walls are obstacles
    assert "near miss" in (out / "results.md").read_text()
    rerun = shutil.which("rerun", path=os.path.dirname(sys.executable)) or shutil.which("rerun")
    if rerun:
        check = subprocess.run([rerun, "rrd", "verify", str(out / "rollouts.rrd")],
                               capture_output=True, env={**os.environ, "CI": "1"}, timeout=120)
        assert check.returncode == 0, check.stderr


# ---- results survive: interruptions, full disks, resume --------------------------------------
TINY = ["--env", "empty", "--method", "ensemble+robust", "--model", "oracle", "--planner", "cem", "--max-steps", "8", "--population", "20",
        "--iterations", "1", "--horizon", "10", "--no-progress", "--threads", "1"]


def rows_of(folder: Path) -> list[dict]:
    """results.csv's rows without the machine-speed columns."""
    import csv

    from torchrl_park.evaluation.metrics import TIMING_FIELDS

    with open(folder / "results.csv", newline="") as handle:
        return [{k: v for k, v in row.items() if k not in TIMING_FIELDS} for row in csv.DictReader(handle)]


def test_sigint_keeps_the_finished_episodes_and_says_where(tmp_path):
    """Ctrl-C after the first episode row: exit 130, one line naming what was kept, the rows on
    disk, a summary of them, and the Rerun file final only if it holds them. Ctrl-C is pressed
    again every 2 s until the process ends, as a user would (once, CI saw a run exit 0 after one
    SIGINT, with nothing on stderr; the cause was not found): repeats must not change the outcome."""
    import signal
    import time

    out = tmp_path / "run"
    argv = [sys.executable, str(RECIPE), *TINY, "--max-steps", "20", "--episodes", "40", "--batch-episodes", "1",
            "--out", str(out)]
    process = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 180
    while time.monotonic() < deadline and process.poll() is None:
        if (out / "results.csv").is_file() and len((out / "results.csv").read_text().splitlines()) >= 2:
            break
        time.sleep(0.05)
    assert process.poll() is None, process.communicate()
    for _ in range(60):
        process.send_signal(signal.SIGINT)
        try:
            stdout, stderr = process.communicate(timeout=2)
            break
        except subprocess.TimeoutExpired:
            continue
    else:
        process.kill()
        raise AssertionError("the run did not stop within 120 s of Ctrl-C")
    assert process.returncode == 130, stderr
    lines = stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in stderr, stderr
    rows = rows_of(out)
    kept = len(rows)
    assert 1 <= kept < 40 and [int(r["episode"]) for r in rows] == list(range(kept))
    assert lines[0].startswith("error: interrupted (SIGINT)") and f"kept {kept} of 40 episodes" in lines[0]
    assert str(out) in lines[0] and "--resume" in lines[0]
    assert f"{kept} of 40 evaluation episodes" in (out / "results.md").read_text()
    if (out / "rollouts.rrd").exists():  # every kept episode reached the file
        assert "rollouts.rrd" in lines[0] and not (out / "rollouts.rrd.partial").exists()
    else:
        assert (out / "rollouts.rrd.partial").exists() and "rollouts.rrd.partial" in lines[0]


def test_a_stop_is_held_back_while_an_episode_is_recorded_and_raised_after(recipe):
    """A signal inside the recorded block raises only when the block ends; one whose exception a
    library swallowed is raised at the next episode boundary; repeats change nothing; outside a
    run nothing is raised."""
    import os
    import signal

    with recipe.signals_interrupt():
        done = []
        with pytest.raises(recipe.Interrupted) as stop:
            with recipe.signals_deferred():
                os.kill(os.getpid(), signal.SIGTERM)
                os.kill(os.getpid(), signal.SIGINT)
                done.append("the rest of the block")
        assert done == ["the rest of the block"] and stop.value.signal_name == "SIGTERM"

    with recipe.signals_interrupt():
        try:  # a C callback, say, swallows the exception
            os.kill(os.getpid(), signal.SIGINT)
            for _ in range(1000):
                pass
        except recipe.Interrupted:
            pass
        with pytest.raises(recipe.Interrupted):
            with recipe.signals_deferred():
                pass
    with recipe.signals_deferred():  # no run, no stop
        pass


def test_a_full_disk_stops_cleanly_with_the_rows_written_so_far(recipe, tmp_path, capsys, monkeypatch):
    """ENOSPC while appending episode 2's row: one line saying so, rows 0-1 kept, their summary,
    and rollouts.rrd (which holds both) under its final name."""
    import errno

    real = recipe.EpisodeLog.write_row

    def write_row(self, index, metrics):
        if index == 2:
            raise OSError(errno.ENOSPC, "No space left on device", str(self.rows_path))
        real(self, index, metrics)

    monkeypatch.setattr(recipe.EpisodeLog, "write_row", write_row)
    out = tmp_path / "run"
    with pytest.raises(SystemExit) as stop:
        recipe.main([*TINY, "--episodes", "4", "--batch-episodes", "1", "--out", str(out)])
    assert stop.value.code == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no space left on device" in err[0] and "kept 2 of 4 episodes" in err[0]
    assert [r["episode"] for r in rows_of(out)] == ["0", "1"]
    assert "2 of 4 evaluation episodes" in (out / "results.md").read_text()
    assert (out / "rollouts.rrd").is_file() and not (out / "rollouts.rrd.partial").exists()


def test_a_dead_rerun_writer_keeps_the_rows_and_leaves_the_partial_file(recipe, tmp_path, capsys, monkeypatch):
    from torchrl_park.viz.rerun_logger import RolloutLogger

    real = RolloutLogger.log_rollout

    def log_rollout(self, rollout, episode_index=None, episodes="all"):
        if episode_index == 1:
            raise RuntimeError("File-writer thread shut down prematurely")
        return real(self, rollout, episode_index, episodes)

    monkeypatch.setattr(RolloutLogger, "log_rollout", log_rollout)
    out = tmp_path / "run"
    with pytest.raises(SystemExit) as stop:
        recipe.main([*TINY, "--episodes", "3", "--batch-episodes", "1", "--out", str(out)])
    assert stop.value.code == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "File-writer thread" in err[0] and "rollouts.rrd.partial" in err[0]
    assert len(rows_of(out)) == 2  # episode 1's row was written before its recording failed
    assert (out / "rollouts.rrd.partial").is_file() and not (out / "rollouts.rrd").exists()


def test_an_interrupt_before_any_result_leaves_no_folder(recipe, tmp_path, capsys, monkeypatch):
    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr("torchrl_park.evaluation.runner.build_job_policy", interrupted)
    out = tmp_path / "new" / "run"
    with pytest.raises(SystemExit) as stop:
        recipe.main([*TINY, "--episodes", "2", "--out", str(out)])
    assert stop.value.code == 130
    assert "nothing was kept" in capsys.readouterr().err
    assert not (tmp_path / "new").exists()  # next run gets --out itself, not <out>-2


def interrupted_run(recipe, monkeypatch, capsys, argv, at: int, of: int) -> None:
    """Run the recipe with a SIGTERM as episode ``at`` is logged: exit 143, ``at`` of ``of`` kept."""
    real = recipe.EpisodeLog.log_rollout

    def stop(self, rollout, episode_index):
        if self.first + episode_index == at:
            raise recipe.Interrupted("SIGTERM")
        return real(self, rollout, episode_index)

    monkeypatch.setattr(recipe.EpisodeLog, "log_rollout", stop)
    with pytest.raises(SystemExit) as stopped:
        recipe.main(argv)
    assert stopped.value.code == 143 and f"kept {at} of {of} episodes" in capsys.readouterr().err
    monkeypatch.setattr(recipe.EpisodeLog, "log_rollout", real)


def test_resume_refuses_an_older_results_file_naming_the_missing_columns(recipe, tmp_path):
    import csv

    from torchrl_park.evaluation.metrics import METRIC_FIELDS

    old = [f for f in METRIC_FIELDS if f not in ("near_miss", "least_clearance")]
    with open(tmp_path / "results.csv", "w", newline="") as handle:
        csv.writer(handle).writerow(["episode", *old])
    with pytest.raises(ValueError, match="'near_miss', 'least_clearance'.*older version"):
        recipe.read_rows(tmp_path / "results.csv", 1)


def test_resume_gives_the_rows_of_an_uninterrupted_run(recipe, tmp_path, capsys, monkeypatch):
    """A learned model, 5 episodes in batches of 2, stopped while the second batch is being
    written: --resume reuses model.pt (no new fit) and the first batch; its rows equal an
    uninterrupted run's."""
    argv = ["--env", "empty", "--method", "residual+cem", "--num-transitions", "200", "--max-steps", "8",
            "--population", "20", "--iterations", "1", "--horizon", "10", "--no-progress", "--threads", "1",
            "--episodes", "5", "--batch-episodes", "2"]
    whole = recipe.main([*argv, "--out", str(tmp_path / "whole")])

    part = tmp_path / "part"
    interrupted_run(recipe, monkeypatch, capsys, [*argv, "--out", str(part)], at=3, of=5)

    def no_fit(*args, **kwargs):
        raise AssertionError("--resume fitted the model again")

    monkeypatch.setattr("torchrl_park.evaluation.experiment.prepare", no_fit)
    recipe.main([*argv, "--out", str(part), "--resume"])
    assert rows_of(part) == rows_of(whole)
    assert "Resuming: 2 of 5 episodes kept" in capsys.readouterr().out  # the last full batch
    assert (part / "rollouts-from-2.rrd").is_file() and (part / "rollouts.rrd").is_file()
    assert "5 evaluation episodes" in (part / "results.md").read_text()
    # nothing left to do: the summary is rewritten, the rows stay
    recipe.main([*argv, "--out", str(part), "--resume"])
    assert rows_of(part) == rows_of(whole)


def test_the_default_robust_adaptive_run_on_an_unknown_car_resumes_with_its_prepared_prior(
        recipe, tmp_path, capsys, monkeypatch):
    """The default method (not a world-model experiment): its prepare step's grey-box prior is
    kept in prepared.pt and summarised in results.md, the online set reaches the Rerun file, and
    --resume reuses the prior and the finished episodes: the rows of an uninterrupted run."""
    argv = ["--env", "empty", "--perturbation", "unknown_car", "--max-steps", "6", "--no-progress",
            "--threads", "1", "--episodes", "2", "--batch-episodes", "1"]
    whole = recipe.main([*argv, "--out", str(tmp_path / "whole")])
    assert (whole / "prepared.pt").is_file() and not (whole / "model.pt").exists()
    report = (whole / "results.md").read_text()
    assert "# robust_mpc: adaptive+robust/half-radius/wide-margin/safe-stop/staged/fine-lattice/lag-limit/own-noise/mid-step/consistent-members on empty" in report and "What the prepare step fitted" in report
    assert "wheelbase" in report
    from rerun.chunk import RrdReader

    entities = {chunk.entity_path for chunk in RrdReader(whole / "rollouts.rrd").stream()}
    for name in ("metrics/set/yaw_cmd/estimate", "metrics/set/yaw_cmd/lo", "plan/hull", "plan/chosen"):
        assert f"/episodes/0/{name}" in entities, (name, sorted(entities))

    part = tmp_path / "part"
    interrupted_run(recipe, monkeypatch, capsys, [*argv, "--out", str(part)], at=1, of=2)

    def no_prepare(*args, **kwargs):
        raise AssertionError("--resume prepared the prior again")

    monkeypatch.setattr("torchrl_park.evaluation.runner.prepare_job", no_prepare)
    recipe.main([*argv, "--out", str(part), "--resume"])
    assert "reusing the prepared artifact" in capsys.readouterr().out
    assert rows_of(part) == rows_of(whole)
    (part / "prepared.pt").write_bytes(b"not a checkpoint")
    (part / "results.csv").write_text((part / "results.csv").read_text().splitlines()[0] + "\n")
    with pytest.raises(SystemExit) as stop:
        recipe.main([*argv, "--out", str(part), "--resume"])
    assert stop.value.code == 2 and "prepared.pt cannot be loaded safely" in capsys.readouterr().err


def test_resume_refuses_other_options_naming_them(recipe, tmp_path, capsys):
    out = tmp_path / "run"
    out.mkdir()
    (out / "config.json").write_text(json.dumps(
        {**__import__("dataclasses").asdict(recipe.Options(out=str(out))), "episodes": 4, "seed": 3}))
    with pytest.raises(SystemExit) as stop:
        recipe.main(["--out", str(out), "--resume", "--episodes", "4", "--seed", "1", "--no-progress"])
    assert stop.value.code == 2
    message = capsys.readouterr().err.strip()
    assert len(message.splitlines()) == 1
    assert "seed (was 3, now 1)" in message and "episodes" not in message.replace("--episodes", "")
