"""Planners by name, with the presets every recipe and benchmark method uses.

=========  ==========================  ======================================================
kind       optimiser                   objective
=========  ==========================  ======================================================
cem        CEM                         ``Nominal`` (one model, or a set's mean model)
robust     CEM                         ``WorstCase`` over a model set (whole-trajectory min)
interval   CEM, 1.6 s look-ahead       ``IntervalLowerBound`` (sound hull of the model set)
drop       optimistic tree search      worst case over the set, built into DROP
=========  ==========================  ======================================================
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from torchrl_park.cli import check_choice

if TYPE_CHECKING:  # pragma: no cover
    from torch import nn

    from torchrl_park.planning.cem import CEMConfig
    from torchrl_park.planning.cost import CostConfig
    from torchrl_park.planning.drop import DROPConfig
    from torchrl_park.planning.fallback import BrakePolicy
    from torchrl_park.planning.rollout import IntervalConfig

# The names and presets' look-aheads are importable without torch (the recipes validate options
# before torch loads); the planners are imported when one is made.

PLANNER_KINDS = ("cem", "robust", "interval", "drop")
"""Nominal CEM, worst case over a model set, interval-hull lower bound, DROP tree search."""
SET_PLANNERS = ("robust", "drop")
"""Planners whose guarantee is over a finite model set (they need >= 2 members)."""
CEM_PLANNERS = ("cem", "robust", "interval")
"""Planners that take the CEM options (horizon, population, iterations)."""
INTERVAL_LOOKAHEAD_S = 1.6
"""The interval planner's default look-ahead in seconds (16 decisions on ParkingEnv, 8 on
parking-v0): its sound hull grows with every predicted step, and over the improved preset's
4 s every candidate "may crash", so the car stops moving."""
DROP_EDGE_S = 0.6
"""Seconds one DROP tree edge holds its action (6 decisions on ParkingEnv, 3 on parking-v0).
With 0.2 s edges the 64-leaf tree looks < 1 s ahead and the car stalls beside the slot
(perpendicular, 10 tuning-seed episodes: 3/10 parked with 0.2 s edges, 7/10 with 0.4 s,
9/10 with 0.6 s)."""


def default_cem(kind: str, seed: int = 0, dt: float = 0.1, **overrides) -> CEMConfig:
    """``CEMConfig.improved()`` for planner ``kind``; for ``interval`` the horizon is
    ``INTERVAL_LOOKAHEAD_S`` at the env's decision period ``dt``."""
    from torchrl_park.planning.cem import CEMConfig

    check_choice("planner", kind, CEM_PLANNERS)
    if not dt > 0:
        raise ValueError(f"dt must be > 0, got {dt!r}")
    if kind == "interval":
        overrides.setdefault("horizon", max(1, round(INTERVAL_LOOKAHEAD_S / dt)))
    return CEMConfig.improved(seed=seed, **overrides)


def default_drop(dt: float = 0.1, **overrides) -> DROPConfig:
    """``DROPConfig`` whose edges last ``DROP_EDGE_S`` at the env's decision period ``dt``."""
    from torchrl_park.planning.drop import DROPConfig

    if not dt > 0:
        raise ValueError(f"dt must be > 0, got {dt!r}")
    overrides.setdefault("action_repeat", max(1, round(DROP_EDGE_S / dt)))
    return DROPConfig(**overrides)


def make_planner(kind: str, model: nn.Module, *, cem: CEMConfig | None = None,
                 cost: CostConfig | None = None, interval: IntervalConfig | None = None,
                 drop: DROPConfig | None = None, device="cpu", fallback: BrakePolicy | None = None,
                 compile=False):
    """The planner ``kind`` over ``model`` (a single model or a model set); see the table above.
    ``compile``: the rollouts' model call through ``torch.compile`` (``planning.compiled``)."""
    from torchrl_park.planning.cem import CEMPlanner
    from torchrl_park.planning.drop import DROPPlanner
    from torchrl_park.planning.objectives import IntervalLowerBound, Nominal, WorstCase

    check_choice("planner", kind, PLANNER_KINDS)
    if kind == "drop":
        return DROPPlanner(model, drop, cost, device=device, fallback=fallback, compile=compile)
    objective = {"cem": Nominal, "robust": WorstCase}.get(kind)
    objective = objective() if objective is not None else IntervalLowerBound(interval)
    return CEMPlanner(model, cem, cost, objective=objective, device=device, fallback=fallback, compile=compile)
