"""The main job: collect random transitions, fit world models, plan robustly, park, report.

    python recipes/robust_mpc.py                      # defaults: perpendicular lot, robust CEM
    python recipes/robust_mpc.py --planner interval --model prior_residual --ensemble-size 3
    python recipes/robust_mpc.py --env highway --model structured --planner cem
    python recipes/robust_mpc.py --help

Writes to the output folder: rollouts.rrd (open with ``rerun <folder>/rollouts.rrd``),
loss_curves.png, trajectories.png, results.md, results.csv (one row per evaluation episode),
model_errors.md, config.json and the fitted model (model.pt).
"""

from __future__ import annotations

import dataclasses
import functools
import json
import random
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from torchrl_park.cli import parse_dataclass
from torchrl_park.envs.scenarios import SCENARIOS
from torchrl_park.factory import MODEL_KINDS, PLANNER_KINDS, ROBUST_PLANNERS, check_choice

ENVS = (*sorted(SCENARIOS), "highway")


@dataclass
class Options:
    env: str = "perpendicular"
    """Where to park: a ParkingEnv scenario (empty, parallel, perpendicular, pillars) or highway
    (highway-env parking-v0 through HighwayParkingEnv)."""
    planner: str = "robust"
    """cem (nominal), robust (worst case over the ensemble), interval (interval-hull lower
    bound), drop (optimistic tree search over a discrete action grid)."""
    model: str | None = None
    """World model: structured (the highway-env notebook baseline), residual, prior_residual
    (kinematic bicycle + learned residual) or oracle (the env's exact free-space dynamics: ParkingEnv's
    bicycle, or highway-env's own vehicle kinematics).
    None = prior_residual (on highway with highway-env's prior structure: its velocity convention,
    5 Hz x 3 sub-steps and documented limits; the car's values are fitted)."""
    ensemble_size: int = 5
    """Members of the model set (the robust planners' ambiguity set); 1 = a single model."""
    noise_sigma: float = 0.0
    """Std of the bounded Gaussian training noise on state and action (0 = the plain MSE loss)."""
    noise_epsilon: float = 0.0
    """Bound ||delta|| <= epsilon of that noise; the interval planner also uses it as its
    state/action noise bound."""
    num_transitions: int = 2000
    """Random transitions collected to fit the model (action repeat 2, as in the notebook)."""
    episodes: int = 10
    """Evaluation episodes (fixed seeds from EVAL_SEED_BASE: the same lots for every run)."""
    max_steps: int | None = None
    """Decisions per episode at most; None = the env's own time limit."""
    horizon: int | None = None
    """Planning horizon in decisions; None = the improved CEM preset's (40; a 1.6 s look-ahead
    for interval, 16 decisions on ParkingEnv and 8 on highway, as its sound hull grows with
    every step)."""
    population: int | None = None
    """CEM candidates per iteration; None = the preset's."""
    iterations: int | None = None
    """CEM iterations per decision; None = the preset's."""
    batch_episodes: int = 10
    """Evaluation episodes run side by side in one batched ParkingEnv (one planner call plans them all)."""
    seed: int = 0
    """Seeds collection, model initialisation, training and the planner's sampling."""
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


def validate(options: Options) -> Options:
    """Fail before any work, naming the option and its allowed values; fill env-dependent defaults."""
    check_choice("env", options.env, ENVS)
    if options.model is None:
        options = dataclasses.replace(options, model="prior_residual")
    check_choice("planner", options.planner, PLANNER_KINDS)
    check_choice("model", options.model, MODEL_KINDS)
    if options.planner in ROBUST_PLANNERS and options.ensemble_size < 2 and options.model != "oracle":
        raise ValueError(f"planner {options.planner!r} is robust over a model set: ensemble_size must "
                         f"be >= 2, got {options.ensemble_size}")
    positive = {"ensemble_size": 1, "num_transitions": 100, "episodes": 1, "batch_episodes": 1, "threads": 1}
    for name, low in positive.items():
        if getattr(options, name) < low:
            raise ValueError(f"{name} must be >= {low}, got {getattr(options, name)}")
    for name in ("noise_sigma", "noise_epsilon"):
        if not getattr(options, name) >= 0:
            raise ValueError(f"{name} must be >= 0, got {getattr(options, name)}")
    for name in ("max_steps", "horizon", "population", "iterations"):
        value = getattr(options, name)
        if value is not None and value < 1:
            raise ValueError(f"{name} must be None or >= 1, got {value}")
    torch.device(options.device)  # raises on an unknown device string
    return options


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
        options = validate(options)
    except ValueError as error:  # a bad option: one clear line, no traceback, no work done
        print(f"error: {error}", file=sys.stderr)
        sys.exit(2)
    return run(options)


def run(options: Options) -> Path:
    # Heavy imports after validation, so a bad option fails in a fraction of a second.
    from torchrl_park.models.checkpoint import save_checkpoint
    from torchrl_park.data import collect_transitions, split_by_episode
    from torchrl_park.envs import HighwayParkingEnv, ParkingEnv
    from torchrl_park.evaluation.episodes import EVAL_SEED_BASE, env_dt, evaluate_policy
    from torchrl_park.factory import (
        default_cem,
        default_drop,
        make_planner,
        make_world_model,
        needs_fitting,
    )
    from torchrl_park.evaluation.metrics import (
        summarize,
        summary_cells,
        to_markdown,
        write_csv,
        write_text_atomic,
    )
    from torchrl_park.planning.cost import HIGHWAY_REWARD_WEIGHTS_METRES, CostConfig
    from torchrl_park.models.highway_vehicle import HighwayVehicleParams
    from torchrl_park.models.noise import BoundedGaussianNoise, NoiseAugmentation
    from torchrl_park.planning.planners import IntervalConfig
    from torchrl_park.planning.preview import PlanPreview
    from torchrl_park.models.train import TrainConfig, fit_world_model, one_step_mse, open_loop_error
    from torchrl_park.evaluation.rollouts import episodes_from_rollout
    from torchrl_park.viz.figures import plot_loss_curves, plot_trajectories

    started = time.perf_counter()
    out = output_folder(options.out, options.overwrite)
    random.seed(options.seed)
    np.random.seed(options.seed)
    torch.manual_seed(options.seed)
    torch.set_num_threads(options.threads)
    write_text_atomic(json.dumps(dataclasses.asdict(options), indent=2) + "\n", out / "config.json")

    # 1. The env: a batched ParkingEnv lot, or highway-env's parking-v0 (unbatched).
    if options.env == "highway":
        env_factory = functools.partial(HighwayParkingEnv, seed=options.seed)
        eval_factory = env_factory
        probe = env_factory()
        dt = env_dt(probe)
        probe.close()
        dynamics = None
        exact = HighwayVehicleParams.from_config(probe.config)
        cost = CostConfig(reward_weights=HIGHWAY_REWARD_WEIGHTS_METRES, car_length=5.0, car_width=2.0)
        car = (5.0, 2.0)
    else:
        env_factory = functools.partial(ParkingEnv, options.env, batch_size=(8,), seed=options.seed)
        eval_factory = functools.partial(ParkingEnv, options.env, seed=options.seed,
                                         batch_size=(min(options.batch_episodes, options.episodes),))
        config = ParkingEnv(options.env, seed=0).config
        dt, dynamics = config.dt, config.dynamics
        exact = dynamics
        cost = CostConfig.from_env_config(config)
        car = (dynamics.length, dynamics.width)

    # 2. World model(s): fit on random transitions, split train/validation by episode.
    model = make_world_model(options.model, ensemble_size=options.ensemble_size, seed=options.seed,
                             dt=dt, dynamics=exact)
    histories, errors = {}, []
    if needs_fitting(options.model):
        data = collect_transitions(env_factory, options.num_transitions, seed=options.seed,
                                   progress=options.progress)
        train, val = split_by_episode(data, 0.2, seed=options.seed)
        noise = None
        if options.noise_sigma > 0 and options.noise_epsilon > 0:
            bounded = BoundedGaussianNoise(sigma=options.noise_sigma, epsilon=options.noise_epsilon)
            noise = NoiseAugmentation(observation=bounded, action=bounded, seed=options.seed)
        history = fit_world_model(model, train, val, TrainConfig(seed=options.seed, device=options.device),
                                  noise=noise, progress=options.progress)
        histories[options.model] = {"train": history.train_loss, "val": history.val_loss}
        plot_loss_curves(histories, out / "loss_curves.png",
                         title=f"{options.model} world model (K={options.ensemble_size}): MSE per epoch")
        save_checkpoint(model, out / "model.pt", metadata={"options": dataclasses.asdict(options)})
        multi = open_loop_error(model, val, horizons=(10, 25, 50))
        errors.append({"model": options.model, "one-step MSE": one_step_mse(model, val),
                       **{f"MSE@{h}": multi[h]["mse"] for h in (10, 25, 50)},
                       **{f"pos err@{h} (m)": multi[h]["position_error"] for h in (10, 25, 50)}})
        write_text_atomic("# World-model error on held-out episodes\n\n" + to_markdown(errors),
                          out / "model_errors.md")
    model = model.to(options.device)

    # 3. The planner, as the env.rollout policy (PlanPreview adds its predicted plan for the logs).
    overrides = {k: v for k, v in (("horizon", options.horizon), ("population", options.population),
                                   ("iterations", options.iterations)) if v is not None}
    cem = default_cem(options.planner, seed=options.seed, dt=dt, **overrides)
    interval = IntervalConfig(state_epsilon=options.noise_epsilon, action_epsilon=options.noise_epsilon)
    planner = PlanPreview(make_planner(options.planner, model, cem=cem, cost=cost, interval=interval,
                                       drop=default_drop(dt), device=options.device, dynamics=dynamics))

    # 4. Evaluation episodes (fixed seeds), logged headlessly to Rerun.
    logger = None
    if options.rerun:
        from torchrl_park.viz.rerun_logger import RolloutLogger

        logger = RolloutLogger(out / "rollouts.rrd", car_length=car[0], car_width=car[1])
    try:
        metrics, rollouts = evaluate_policy(eval_factory, planner, options.episodes, seed=EVAL_SEED_BASE,
                                            max_steps=options.max_steps, progress=options.progress,
                                            logger=logger)
    finally:
        if logger is not None:
            logger.close()

    # 5. Report.
    summary = summarize(metrics)
    name = f"{options.model} x{options.ensemble_size} + {options.planner}"
    table = to_markdown([{"method": name, "env": options.env, "episodes": summary["episodes"],
                          **summary_cells(summary)}])
    write_csv([{"episode": i, **dataclasses.asdict(m)} for i, m in enumerate(metrics)], out / "results.csv")
    episodes = [ep for rollout in rollouts for ep in episodes_from_rollout(rollout, "first")]
    plot_trajectories({name: episodes}, out / "trajectories.png",
                      title=f"{options.env}: {name}", car_length=car[0], car_width=car[1])
    wall = time.perf_counter() - started
    report = [f"# robust_mpc: {name} on {options.env}", "",
              f"{summary['episodes']} evaluation episodes (seeds {EVAL_SEED_BASE}..), wall time {wall:.0f} s. "
              "Rates: % [95% Wilson interval]; times and errors: median [IQR]; smoothness in "
              "normalised action units; planning ms is one planner call, which plans the "
              f"{min(options.batch_episodes, options.episodes) if options.env != 'highway' else 1} "
              "episodes that run side by side.", "", table]
    if errors:
        report += ["## World model on held-out episodes", "", to_markdown(errors)]
    report += ["## Options", "", "```json", json.dumps(dataclasses.asdict(options), indent=2), "```", ""]
    write_text_atomic("\n".join(report), out / "results.md")

    print()
    print(table)
    print(f"Results in {out}/ (results.md, results.csv, trajectories.png"
          f"{', loss_curves.png' if histories else ''}, config.json).")
    if options.rerun:
        print(f"Rollouts: rerun {out / 'rollouts.rrd'}")
    print(f"Finished in {wall:.0f} s.")
    return out


if __name__ == "__main__":
    main()
