"""Free-motion episodes of a known car for the grey-box tests (the simulator's exact arithmetic)."""

import torch

from torchrl_park.models.greybox import simulate_free_motion


def random_actions(e, t, seed, repeat=3):
    g = torch.Generator().manual_seed(seed)
    knots = torch.rand(e, -(-t // repeat), 2, generator=g, dtype=torch.float64) * 2 - 1
    return knots.repeat_interleave(repeat, 1)[:, :t]


def drive(car, e, t, seed):
    actions = random_actions(e, t, seed)
    return simulate_free_motion(car, torch.zeros(e, 3, dtype=torch.float64), actions), actions
