"""World-model fit time on 2,000 transitions, in one run.

Rows:
  1. notebook baseline — StructuredModel with the highway-env notebook's schedule
     (full batch, 1500 epochs, Adam lr 0.01);
  2. ours — ResidualModel with TrainConfig() (minibatches of 256, early stopping on validation);
  3. one ResidualModel member for a fixed number of epochs;
  4. a K=5 ResidualModel ensemble (stacked weights, one optimiser, bootstrap) for the same
     epochs — target: <= 2x row 3.

Data: the env's free-space dynamics (KinematicBicycleModel) under random repeated actions,
so the script needs no simulator. Timings are wall-clock on this machine's CPU; they are noisy
when other jobs run.

    python benchmarks/model_fit.py [--transitions 2000] [--epochs 50] [--threads 0]
"""

from __future__ import annotations

import argparse
import math

import torch
from tensordict import TensorDict

from torchrl_park.data import synthetic_bicycle_dataset
from torchrl_park.models.ensemble import make_ensemble
from torchrl_park.models.train import TrainConfig, fit_world_model, one_step_mse
from torchrl_park.models.world_models import ResidualModel, StructuredModel


def bicycle_dataset(num_transitions: int, steps: int = 50, action_repeat: int = 2, seed: int = 0) -> TensorDict:
    episodes = math.ceil(num_transitions / steps)
    return synthetic_bicycle_dataset(episodes, steps, action_repeat, seed)[:num_transitions]


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--transitions", type=int, default=2000)
    parser.add_argument("--epochs", type=int, default=50, help="epochs of the member-vs-ensemble rows")
    parser.add_argument("--threads", type=int, default=1,
                        help="torch threads (0 = torch's default); 1 gives steadier timings on a shared machine")
    parser.add_argument("--repeats", type=int, default=3, help="member/ensemble fits are repeated; the minimum is printed")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    train = bicycle_dataset(args.transitions, seed=0)
    val = bicycle_dataset(args.transitions // 4, seed=1)
    print(f"fit time on {len(train)} transitions (val {len(val)}), torch threads {torch.get_num_threads()}")

    torch.manual_seed(0)
    baseline = StructuredModel()
    h_base = fit_world_model(baseline, train, val, TrainConfig.notebook(), progress=False)
    torch.manual_seed(0)
    ours = ResidualModel()
    h_ours = fit_world_model(ours, train, val, TrainConfig(), progress=False)
    print(f"notebook baseline (StructuredModel, full batch x1500 epochs): {h_base.seconds:7.2f} s  "
          f"val MSE {one_step_mse(baseline, val):.2e}")
    print(f"ours (ResidualModel, batch 256, early stop at epoch {len(h_ours.val_loss)}):   "
          f"{h_ours.seconds:7.2f} s  val MSE {one_step_mse(ours, val):.2e}")
    print(f"ratio ours / notebook: {h_ours.seconds / h_base.seconds:.2f}")

    fixed = TrainConfig(epochs=args.epochs, patience=None)
    # Warm-up so the first timed row does not pay one-off costs.
    fit_world_model(make_ensemble(ResidualModel, 5, seed=0), train, val, TrainConfig(epochs=1), progress=False)
    t_one, t_ens = [], []
    for _ in range(args.repeats):  # interleaved, so slow phases of a shared machine hit both
        torch.manual_seed(0)
        single = ResidualModel()
        h_one = fit_world_model(single, train, val, fixed, progress=False)
        ensemble = make_ensemble(ResidualModel, 5, seed=0)
        h_ens = fit_world_model(ensemble, train, val, fixed, progress=False)
        t_one.append(h_one.seconds)
        t_ens.append(h_ens.seconds)
    h_one.seconds, h_ens.seconds = min(t_one), min(t_ens)
    print(f"one ResidualModel member, {args.epochs} epochs (min of {args.repeats}): {h_one.seconds:7.2f} s  val MSE {h_one.best_val_loss:.2e}")
    print(f"K=5 ensemble (stacked weights, one optimiser), {args.epochs} epochs: {h_ens.seconds:7.2f} s  "
          f"val MSE {h_ens.best_val_loss:.2e}")
    ratio = h_ens.seconds / h_one.seconds
    print(f"ratio ensemble / member: {ratio:.2f} (target <= 2.00: {'met' if ratio <= 2.0 else 'NOT met'})")
    print(f"ratio ensemble / (5 x member), i.e. vs fitting the members one after another: "
          f"{h_ens.seconds / (5 * h_one.seconds):.2f}")


if __name__ == "__main__":
    main()
