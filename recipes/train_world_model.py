"""Fit the notebook baseline, the residual model and the residual model with bounded noise.

All three see the same transitions (random repeated actions in ParkingEnv, split by episode).
Writes, under ``--output-dir``:

* ``loss_curves.png`` — train and validation loss per epoch for the three models;
* ``errors.md`` — one-step validation MSE and open-loop errors over 10/25/50 steps;
* ``metrics.json`` — the same numbers plus the loss histories;
* ``<model>.pt`` — checkpoints (``torchrl_park.models.checkpoint.load_checkpoint``).

    python recipes/train_world_model.py --num-transitions 4000 --output-dir runs/world_model

Every option is checked before torch/TorchRL are imported: a bad value answers one line
``error: ...`` with exit code 2, and no folder is created; a run that fails removes the
output folder if it created it.
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from torchrl_park import validation as V
from torchrl_park.envs.scenarios import SCENARIOS  # NumPy + pymunk: no torch

if TYPE_CHECKING:  # pragma: no cover
    from tensordict import TensorDict

NOISE_NORMS = ("l2", "linf")
"""= ``torchrl_park.envs.noise.NORMS``."""


@dataclass
class Args:
    seed: int = 0
    """Seed of everything: data collection, model initialisation, shuffling, noise."""
    scenario: str = "empty"
    """ParkingEnv scenario the transitions are collected in."""
    num_envs: int = 8
    """Sub-environments collecting in parallel (one batched ParkingEnv)."""
    num_transitions: int = 4000
    """Transitions collected (train + validation)."""
    action_repeat: int = 2
    """Each random action is held for this many steps (as in the notebook)."""
    synthetic: bool = False
    """Roll the env's free-space bicycle model instead of the simulator (no walls; fast)."""
    val_fraction: float = 0.2
    """Fraction of the episodes held out for validation and open-loop evaluation."""
    epochs: int = 300
    """Maximum epochs of the residual models (the baseline keeps the notebook's 1500 full-batch steps)."""
    batch_size: int = 256
    """Minibatch size of the residual models."""
    lr: float = 0.01
    """Adam learning rate of every model (the report's 0.01)."""
    patience: int = 30
    """Early-stopping patience (epochs) of the residual models."""
    hidden_size: int = 64
    """Width of the residual network."""
    num_blocks: int = 2
    """Residual blocks of the residual network."""
    state_noise_sigma: float = 0.02
    """Bounded-noise sigma on the input state (metres, m/s, unit heading components)."""
    state_noise_epsilon: float = 0.05
    """Bound on the state noise norm."""
    action_noise_sigma: float = 0.02
    """Bounded-noise sigma on the input action."""
    action_noise_epsilon: float = 0.05
    """Bound on the action noise norm."""
    noise_norm: str = "l2"
    """Norm of the noise bound: l2 or linf."""
    horizons: str = "10,25,50"
    """Open-loop horizons (steps), comma-separated."""
    output_dir: str = "runs/train_world_model"
    """Where figures, tables and checkpoints go (relative paths are relative to the cwd)."""
    progress: bool = True
    """Show progress bars."""
    threads: int = 0
    """torch CPU threads (0 = torch's default; 1 is often faster for these small models)."""


def check_args(args: Args) -> list[int]:
    """Every option, cheaply (no torch): ``validation.OptionError`` naming the option; the horizons."""
    V.seed("seed", args.seed)
    V.choice("scenario", args.scenario, SCENARIOS)
    V.positive_int("num_envs", args.num_envs)
    V.integer("num_transitions", args.num_transitions, 2)
    V.positive_int("action_repeat", args.action_repeat)
    V.real("val_fraction", args.val_fraction, 0.0, 1.0, low_open=True, high_open=True)
    for name in ("epochs", "batch_size", "patience", "hidden_size"):
        V.positive_int(name, getattr(args, name))
    V.integer("num_blocks", args.num_blocks, 0)
    V.real("lr", args.lr, 0.0, low_open=True)
    for name in ("state_noise_sigma", "state_noise_epsilon", "action_noise_sigma", "action_noise_epsilon"):
        V.real(name, getattr(args, name), 0.0)
    V.choice("noise_norm", args.noise_norm, NOISE_NORMS)
    horizons = V.int_list("horizons", args.horizons, 1)
    V.integer("threads", args.threads, 0)
    V.output_folder("output_dir", args.output_dir)
    return horizons


def parse_args(argv: list[str] | None = None) -> Args:
    """The options of ``argv``, checked; ValueError (``OptionError``) naming a bad one."""
    args = V.parse_cli(Args, argv, description=__doc__.splitlines()[0])
    check_args(args)
    return args


def bicycle_transitions(num_transitions: int, action_repeat: int, seed: int, steps: int = 100) -> TensorDict:
    """Free-space episodes of ``KinematicBicycleModel`` in the dataset layout of ``torchrl_park.data``."""
    from torchrl_park.data import synthetic_bicycle_dataset

    episodes = math.ceil(num_transitions / steps)
    return synthetic_bicycle_dataset(episodes, steps, action_repeat, seed)[:num_transitions]


def collect(args: Args) -> TensorDict:
    """The transitions: the env's free-space bicycle (``--synthetic``) or the simulator."""
    if args.synthetic:
        return bicycle_transitions(args.num_transitions, args.action_repeat, args.seed)
    from torchrl_park.data import collect_transitions
    from torchrl_park.envs.parking import ParkingEnv

    env = ParkingEnv(scenario=args.scenario, batch_size=(args.num_envs,), seed=args.seed)
    return collect_transitions(env, args.num_transitions, seed=args.seed,
                               action_repeat=args.action_repeat, progress=args.progress)


def error_table(results: dict, horizons: list[int]) -> str:
    head = ["model", "epochs", "fit s", "one-step MSE"] + [f"MSE@{h}" for h in horizons] \
        + [f"pos. err @{h} (m)" for h in horizons]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for name, r in results.items():
        cells = [name, str(r["epochs"]), f"{r['seconds']:.1f}", f"{r['one_step_mse']:.3e}"]
        cells += [f"{r['open_loop'][h]['mse']:.3e}" for h in horizons]
        cells += [f"{r['open_loop'][h]['position_error']:.3f}" for h in horizons]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def main(args: Args) -> dict:
    """Check ``args`` (ValueError naming a bad option), then fit and report into ``output_dir``
    (created now; removed again, with what it holds, when this run created it and fails)."""
    horizons = check_args(args)
    out = Path(args.output_dir)
    created = V.missing_folders(out)
    out.mkdir(parents=True, exist_ok=True)
    try:
        return run(args, out, horizons)
    except BaseException:
        V.remove_created(created, whole=True)
        raise


def run(args: Args, out: Path, horizons: list[int]) -> dict:
    import torch

    from torchrl_park.data import split_by_episode
    from torchrl_park.evaluation.metrics import write_text_atomic
    from torchrl_park.models.checkpoint import save_checkpoint
    from torchrl_park.models.noise import BoundedGaussianNoise, NoiseAugmentation
    from torchrl_park.models.train import (
        TrainConfig,
        fit_world_model,
        one_step_mse,
        open_loop_error,
    )
    from torchrl_park.models.world_models import ResidualModel, StructuredModel
    from torchrl_park.seeding import seed_everything
    from torchrl_park.viz.figures import plot_loss_curves

    seed_everything(args.seed)
    if args.threads:
        torch.set_num_threads(args.threads)
    data = collect(args)
    train, val = split_by_episode(data, args.val_fraction, seed=args.seed)
    print(f"{len(train)} training / {len(val)} validation transitions "
          f"({train['episode'].unique().numel()} / {val['episode'].unique().numel()} episodes)")

    ours = TrainConfig(epochs=args.epochs, batch_size=args.batch_size, lr=args.lr,
                       patience=args.patience, seed=args.seed)
    noise = NoiseAugmentation(
        observation=BoundedGaussianNoise(args.state_noise_sigma, args.state_noise_epsilon, args.noise_norm),
        action=BoundedGaussianNoise(args.action_noise_sigma, args.action_noise_epsilon, args.noise_norm),
        seed=args.seed,
    )
    runs = {
        "baseline (notebook)": (StructuredModel, {}, TrainConfig.notebook(lr=args.lr, seed=args.seed), None),
        "residual": (ResidualModel, {"hidden_size": args.hidden_size, "num_blocks": args.num_blocks}, ours, None),
        "residual + noise": (ResidualModel, {"hidden_size": args.hidden_size, "num_blocks": args.num_blocks},
                             ours, noise),
    }
    histories, results = {}, {}
    for name, (cls, kwargs, config, run_noise) in runs.items():
        torch.manual_seed(args.seed)  # same initialisation for the two residual runs
        model = cls(**kwargs)
        history = fit_world_model(model, train, val, config, noise=run_noise, progress=args.progress)
        histories[name] = history
        results[name] = {
            "epochs": len(history.val_loss),
            "seconds": history.seconds,
            "one_step_mse": one_step_mse(model, val),
            "open_loop": open_loop_error(model, val, horizons=horizons),
        }
        slug = name.split(" (")[0].replace(" + ", "_").replace(" ", "_")
        save_checkpoint(model, out / f"{slug}.pt", {"run": name, "seed": args.seed,
                                                    "best_val_loss": history.best_val_loss})
        print(f"{name}: one-step MSE {results[name]['one_step_mse']:.3e}, "
              f"{len(history.val_loss)} epochs in {history.seconds:.1f} s")
    plot_loss_curves({name: {"train": h.train_loss, "val": h.val_loss} for name, h in histories.items()},
                     out / "loss_curves.png")
    table = error_table(results, horizons)
    write_text_atomic(table, out / "errors.md")
    metrics = {"args": dataclasses.asdict(args), "results": results,
               "histories": {k: h.to_dict() for k, h in histories.items()}}
    write_text_atomic(json.dumps(metrics, indent=1, default=float), out / "metrics.json")
    print(table)
    return metrics


def cli(argv: list[str] | None = None) -> dict:
    try:
        args = parse_args(argv)
    except ValueError as error:
        V.fail(error)
    return main(args)


if __name__ == "__main__":
    cli()
