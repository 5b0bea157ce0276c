"""The main job: one method of the catalogue on one env: collect, fit, plan, park, report.

    python recipes/robust_mpc.py                      # defaults: ensemble+robust on perpendicular
    python recipes/robust_mpc.py --method interval --ensemble-size 3
    python recipes/robust_mpc.py --env parking-v0 --method notebook
    python recipes/robust_mpc.py --help

The run is exactly one job of ``recipes/benchmark.py`` (same env construction, data, fitting,
planner presets and evaluation episodes: the same numbers for the same method, env, seed and
episodes); ``--model/--planner/--ensemble-size/--noise-*/--horizon/...`` change fields of the
method, and a combination in which one of them would be ignored is refused.

Writes to the output folder: rollouts.rrd (open with ``rerun <folder>/rollouts.rrd``),
loss_curves.png, trajectories.png, results.md, results.csv (one row per evaluation episode),
model_errors.md, config.json and the fitted model (model.pt).
"""

from __future__ import annotations

import dataclasses
import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import torch

import torchrl_park.evaluation.catalogue  # noqa: F401  (registers the catalogue methods)
from torchrl_park.cli import check_choice, parse_dataclass
from torchrl_park.envs.registry import ENV_NAMES
from torchrl_park.evaluation.experiment import ExperimentSpec
from torchrl_park.evaluation.methods import METHODS, Method
from torchrl_park.models.factory import MODEL_KINDS
from torchrl_park.planning.factory import PLANNER_KINDS

DEFAULT_METHOD = "ensemble+robust"


@dataclass
class Options:
    method: str = DEFAULT_METHOD
    """A method of the catalogue (torchrl_park.evaluation.catalogue): notebook, residual+cem,
    residual+noise+cem, prior+cem, ensemble+robust, interval, drop, oracle+cem, oracle+robust."""
    env: str = "perpendicular"
    """Where to park: a ParkingEnv scenario (empty, parallel, perpendicular, pillars) or
    parking-v0 (highway-env's parking task through HighwayParkingEnv)."""
    planner: str | None = None
    """Change the method's planner: cem (nominal objective), robust (worst case over the model
    set), interval (interval-hull lower bound), drop (optimistic tree search). None = the method's."""
    model: str | None = None
    """Change the method's world model: structured (the highway-env notebook baseline), residual,
    prior_residual (kinematic bicycle + learned residual) or oracle (the env's exact free-space car).
    None = the method's."""
    ensemble_size: int | None = None
    """Members of the learned model set (bootstrapped); None = the method's (1 for the oracle)."""
    noise_sigma: float = 0.0
    """Std of the bounded Gaussian training noise on state and action (0 = the method's training)."""
    noise_epsilon: float = 0.0
    """L2 bound ||delta|| <= epsilon of that noise (set both or neither)."""
    num_transitions: int | None = None
    """Random transitions to fit the model on (action repeat 2, as in the notebook); None = 2000."""
    episodes: int = 10
    """Evaluation episodes (fixed seeds from EVAL_SEED_BASE: the same lots for every run)."""
    max_steps: int | None = None
    """Decisions per episode at most; None = the env's own time limit."""
    horizon: int | None = None
    """CEM planning horizon in decisions; None = the preset's (40; a 1.6 s look-ahead for
    interval: 16 decisions on ParkingEnv, 8 on parking-v0)."""
    population: int | None = None
    """CEM candidates per iteration; None = the preset's."""
    iterations: int | None = None
    """CEM iterations per decision; None = the preset's."""
    batch_episodes: int = 10
    """Evaluation episodes run side by side in one batched env (one planner call plans them all)."""
    seed: int = 0
    """Training seed: collection, model initialisation, training and the planner's sampling."""
    out: str = "runs/robust_mpc"
    """Output folder; if it exists and is not empty a new sibling (``<out>-2``, ...) is used
    unless --overwrite."""
    overwrite: bool = False
    """Write into --out even if it already holds results."""
    device: str = "cpu"
    """Torch device for the models and planners (the simulators run on the CPU)."""
    threads: int = 2
    """torch.set_num_threads for this process."""
    rerun: bool = True
    """Log every evaluation episode to rollouts.rrd (headless)."""
    progress: bool = True
    """Progress bars for collection, fitting and episodes."""


def experiment_of(options: Options) -> ExperimentSpec:
    """The method's experiment with the options' changes; ValueError naming an ignored option."""
    base = METHODS[options.method].experiment
    changes = {k: getattr(options, k) for k in ("model", "planner", "ensemble_size", "num_transitions",
                                                 "horizon", "population", "iterations")
               if getattr(options, k) is not None}
    if options.model == "oracle" and options.ensemble_size is None:
        changes["ensemble_size"] = 1
    if (options.noise_sigma > 0) != (options.noise_epsilon > 0):
        raise ValueError(f"noise_sigma ({options.noise_sigma}) and noise_epsilon ({options.noise_epsilon}) "
                         "work together: set both > 0, or neither (the one set alone would be ignored)")
    if options.noise_sigma > 0:
        changes["obs_noise"] = changes["action_noise"] = (options.noise_sigma, options.noise_epsilon)
    return base.replace(**changes)


def validate(options: Options) -> ExperimentSpec:
    """Fail before any work, naming the option and its allowed values; the run's experiment."""
    check_choice("env", options.env, ENV_NAMES)
    experiments = [name for name, m in METHODS.items() if m.experiment is not None]
    check_choice("method", options.method, experiments)
    if options.planner is not None:
        check_choice("planner", options.planner, PLANNER_KINDS)
    if options.model is not None:
        check_choice("model", options.model, MODEL_KINDS)
    positive = {"episodes": 1, "batch_episodes": 1, "threads": 1}
    for name, low in positive.items():
        if getattr(options, name) < low:
            raise ValueError(f"{name} must be >= {low}, got {getattr(options, name)}")
    for name in ("noise_sigma", "noise_epsilon"):
        value = getattr(options, name)
        if not (value >= 0 and value != float("inf")):
            raise ValueError(f"{name} must be finite and >= 0, got {value}")
    if options.max_steps is not None and options.max_steps < 1:
        raise ValueError(f"max_steps must be None or >= 1, got {options.max_steps}")
    torch.device(options.device)  # raises on an unknown device string
    return experiment_of(options)


def method_of(options: Options, experiment: ExperimentSpec) -> Method:
    """The catalogue's method, or a renamed copy when an option changed its experiment."""
    method = METHODS[options.method]
    if experiment == method.experiment:
        return method
    changed = [f"{f.name}={getattr(experiment, f.name)}" for f in dataclasses.fields(experiment)
               if getattr(experiment, f.name) != getattr(method.experiment, f.name)]
    return Method(f"{method.name} ({'; '.join(changed)})", method.description, experiment=experiment)


def output_folder(out: str, overwrite: bool) -> Path:
    """``out`` if free (or --overwrite), else the first free ``out-2``, ``out-3``, ..."""
    path = Path(out)
    if overwrite or not path.exists() or not any(path.iterdir()):
        path.mkdir(parents=True, exist_ok=True)
        return path
    for k in range(2, 10_000):
        candidate = path.with_name(f"{path.name}-{k}")
        if not candidate.exists():
            candidate.mkdir(parents=True)
            return candidate
    raise RuntimeError(f"no free output folder next to {out!r}")  # pragma: no cover


def main(argv: list[str] | None = None) -> Path:
    options = parse_dataclass(Options, argv, description=__doc__.splitlines()[0])
    try:
        experiment = validate(options)
    except ValueError as error:  # a bad option: one clear line, no traceback, no work done
        print(f"error: {error}", file=sys.stderr)
        sys.exit(2)
    return run(options, experiment)


def run(options: Options, experiment: ExperimentSpec) -> Path:
    from torchrl_park.envs.registry import NOMINAL, env_spec
    from torchrl_park.evaluation.episodes import EVAL_SEED_BASE, evaluate_policy
    from torchrl_park.evaluation.experiment import load_model, prepare
    from torchrl_park.evaluation.metrics import (
        summarize,
        summary_cells,
        to_markdown,
        write_csv,
        write_text_atomic,
    )
    from torchrl_park.evaluation.rollouts import episodes_from_rollout
    from torchrl_park.evaluation.runner import Job, build_job_policy
    from torchrl_park.models.checkpoint import save_checkpoint
    from torchrl_park.planning.preview import PlanPreview
    from torchrl_park.seeding import seed_everything, stable_seed
    from torchrl_park.viz.figures import plot_loss_curves, plot_trajectories

    started = time.perf_counter()
    out = output_folder(options.out, options.overwrite)
    torch.set_num_threads(options.threads)
    write_text_atomic(json.dumps(dataclasses.asdict(options), indent=2) + "\n", out / "config.json")
    method = method_of(options, experiment)
    env = env_spec(options.env, options.max_steps)
    job = Job(method, options.env, options.seed, NOMINAL, num_episodes=options.episodes,
              eval_seed=EVAL_SEED_BASE, max_steps=options.max_steps,
              episodes_per_batch=options.batch_episodes, device=options.device)

    # 1-2. Data and world model(s): the benchmark's prepare step, seeded the same way.
    errors = []
    if experiment.learned:
        seed_everything(stable_seed("prepare", *job.prepare_key))
        artifact = prepare(experiment, env, options.seed, device=options.device, progress=options.progress)
        job = dataclasses.replace(job, artifact=artifact)
        kind = f"{experiment.model} x{experiment.ensemble_size}"
        plot_loss_curves({kind: {"train": artifact["train_loss"], "val": artifact["val_loss"]}},
                         out / "loss_curves.png", title=f"{kind} world model: MSE per epoch")
        save_checkpoint(load_model(experiment, env, options.seed, artifact), out / "model.pt",
                        metadata={"options": dataclasses.asdict(options)})
        errors.append({"model": kind, "one-step MSE": artifact["val_mse"],
                       **{f"MSE@{h}": e["mse"] for h, e in artifact["val_open_loop"].items()},
                       **{f"pos err@{h} (m)": e["position_error"] for h, e in artifact["val_open_loop"].items()}})
        write_text_atomic("# World-model error on held-out episodes\n\n" + to_markdown(errors),
                          out / "model_errors.md")

    # 3. The planner, as the env.rollout policy (PlanPreview adds its predicted plan for the logs).
    _, policy = build_job_policy(job)
    planner = PlanPreview(policy)

    # 4. Evaluation episodes (the benchmark job's), logged headlessly to Rerun.
    logger = None
    car_length, car_width = env.car_size
    if options.rerun:
        from torchrl_park.viz.rerun_logger import RolloutLogger

        logger = RolloutLogger(out / "rollouts.rrd", car_length=car_length, car_width=car_width)
    try:
        metrics, rollouts = evaluate_policy(job.eval_env_factory(), planner, options.episodes, seed=job.eval_seed,
                                            max_steps=options.max_steps, progress=options.progress,
                                            logger=logger)
    finally:
        if logger is not None:
            logger.close()

    # 5. Report.
    summary = summarize(metrics)
    table = to_markdown([{"method": method.name, "env": options.env, "episodes": summary["episodes"],
                          **summary_cells(summary)}])
    write_csv([{"episode": i, **dataclasses.asdict(m)} for i, m in enumerate(metrics)], out / "results.csv")
    episodes = [ep for rollout in rollouts for ep in episodes_from_rollout(rollout, "first")]
    plot_trajectories({method.name: episodes}, out / "trajectories.png",
                      title=f"{options.env}: {method.name}", car_length=car_length, car_width=car_width)
    wall = time.perf_counter() - started
    report = [f"# robust_mpc: {method.name} on {options.env}", "",
              f"{summary['episodes']} evaluation episodes (seeds {EVAL_SEED_BASE}..), wall time {wall:.0f} s. "
              "Rates: % [95% Wilson interval]; times and errors: median [IQR]; smoothness in "
              "normalised action units; planning ms is one planner call, which plans the "
              f"{min(options.batch_episodes, options.episodes)} episodes that run side by side.", "", table]
    if errors:
        report += ["## World model on held-out episodes", "", to_markdown(errors)]
    report += ["## Options", "", "```json", json.dumps(dataclasses.asdict(options), indent=2), "```", ""]
    write_text_atomic("\n".join(report), out / "results.md")

    print()
    print(table)
    print(f"Results in {out}/ (results.md, results.csv, trajectories.png"
          f"{', loss_curves.png' if errors else ''}, config.json).")
    if options.rerun:
        print(f"Rollouts: rerun {out / 'rollouts.rrd'}")
    print(f"Finished in {wall:.0f} s.")
    return out


if __name__ == "__main__":
    main()
