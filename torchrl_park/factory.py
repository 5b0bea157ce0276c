"""World models and planners by name: the one place the recipes and benchmark methods share.

Names are validated before any work so a typo fails at once with the allowed values.
"""

from __future__ import annotations

import torch
from torch import nn

from torchrl_park.envs.dynamics import CarDynamics
from torchrl_park.models.bicycle import KinematicBicycleModel
from torchrl_park.planning.cost import CostConfig
from torchrl_park.models.ensemble import make_ensemble
from torchrl_park.models.highway_vehicle import (
    HighwayVehicleModel,
    HighwayVehicleParams,
    highway_prior,
)
from torchrl_park.planning.planners import (
    CEMConfig,
    CEMPlanner,
    DROPConfig,
    DROPPlanner,
    IntervalConfig,
    IntervalPlanner,
    RobustCEMPlanner,
)
from torchrl_park.models.world_models import PriorResidualModel, ResidualModel, StructuredModel

MODEL_KINDS = ("structured", "residual", "prior_residual", "oracle")
"""``oracle`` is the env's exact free-space dynamics (ParkingEnv's bicycle for a ``CarDynamics``,
highway-env's vehicle for a ``HighwayVehicleParams``); the others are learned."""
PLANNER_KINDS = ("cem", "robust", "interval", "drop")
"""Nominal CEM, worst case over a model set, interval-hull lower bound, DROP tree search."""
ROBUST_PLANNERS = ("robust", "drop")
"""Planners whose guarantee is over a finite model set (they want ensemble_size >= 2)."""
INTERVAL_LOOKAHEAD_S = 1.6
"""The interval planner's default look-ahead in seconds (16 decisions on ParkingEnv, 8 on
parking-v0): its sound hull grows with every predicted step, and over the improved preset's
4 s every candidate "may crash", so the car stops moving."""


def default_cem(kind: str, seed: int = 0, dt: float = 0.1, **overrides) -> CEMConfig:
    """``CEMConfig.improved()`` for planner ``kind``; for ``interval`` the horizon is
    ``INTERVAL_LOOKAHEAD_S`` at the env's decision period ``dt``."""
    check_choice("planner", kind, PLANNER_KINDS)
    if not dt > 0:
        raise ValueError(f"dt must be > 0, got {dt!r}")
    if kind == "interval":
        overrides.setdefault("horizon", max(1, round(INTERVAL_LOOKAHEAD_S / dt)))
    return CEMConfig.improved(seed=seed, **overrides)


DROP_EDGE_S = 0.6
"""Seconds one DROP tree edge holds its action (6 decisions on ParkingEnv, 3 on parking-v0).
With 0.2 s edges the 64-leaf tree looks < 1 s ahead and the car stalls beside the slot
(perpendicular, 10 tuning-seed episodes: 3/10 parked with 0.2 s edges, 7/10 with 0.4 s,
9/10 with 0.6 s)."""


def default_drop(dt: float = 0.1, **overrides) -> DROPConfig:
    """``DROPConfig`` whose edges last ``DROP_EDGE_S`` at the env's decision period ``dt``."""
    if not dt > 0:
        raise ValueError(f"dt must be > 0, got {dt!r}")
    overrides.setdefault("action_repeat", max(1, round(DROP_EDGE_S / dt)))
    return DROPConfig(**overrides)


def check_choice(name: str, value: str, allowed) -> str:
    if value not in allowed:
        raise ValueError(f"unknown {name} {value!r}; allowed: {list(allowed)}")
    return value


def make_world_model(kind: str, *, ensemble_size: int = 1, seed: int = 0, dt: float = 0.1,
                     substeps: int = 5, dynamics: CarDynamics | HighwayVehicleParams | None = None) -> nn.Module:
    """An unfitted world model (or an ``Ensemble`` of ``ensemble_size`` members, seeds seed..seed+K-1).

    ``dt`` is the env's decision period (ParkingEnv 0.1 s, highway-env parking 0.2 s). The
    oracle ignores ``ensemble_size``, ``dt`` and ``substeps`` for a ``HighwayVehicleParams``
    (which carries its own frequencies), and ``ensemble_size`` always (one exact model).
    ``prior_residual`` with a ``HighwayVehicleParams`` gets highway-env's prior structure
    (``highway_prior``: its period, sub-steps, velocity convention and documented limits).
    """
    check_choice("model", kind, MODEL_KINDS)
    if not (isinstance(ensemble_size, int) and ensemble_size >= 1):
        raise ValueError(f"ensemble_size must be an int >= 1, got {ensemble_size!r}")
    if kind == "oracle":
        if isinstance(dynamics, HighwayVehicleParams):
            return HighwayVehicleModel(dynamics)
        return KinematicBicycleModel(dynamics or CarDynamics(), dt=dt, substeps=substeps)
    cls, kwargs = {
        "structured": (StructuredModel, {"dt": dt}),
        "residual": (ResidualModel, {}),
        "prior_residual": (PriorResidualModel, {"dt": dt, "substeps": substeps}),
    }[kind]
    if kind == "prior_residual" and isinstance(dynamics, HighwayVehicleParams):
        kwargs = highway_prior(dynamics)
    if ensemble_size > 1:
        return make_ensemble(cls, ensemble_size, seed=seed, **kwargs)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        return cls(**kwargs)


def needs_fitting(kind: str) -> bool:
    return check_choice("model", kind, MODEL_KINDS) != "oracle"


def make_planner(kind: str, model: nn.Module, *, cem: CEMConfig | None = None,
                 cost: CostConfig | None = None, interval: IntervalConfig | None = None,
                 drop: DROPConfig | None = None, device="cpu",
                 dynamics: CarDynamics | None = None):
    """The planner ``kind`` over ``model`` (a single model or an Ensemble)."""
    check_choice("planner", kind, PLANNER_KINDS)
    if kind == "cem":
        return CEMPlanner(model, cem, cost, device=device, dynamics=dynamics)
    if kind == "robust":
        return RobustCEMPlanner(model, cem, cost, device=device, dynamics=dynamics)
    if kind == "interval":
        return IntervalPlanner(model, cem, interval, cost, device=device, dynamics=dynamics)
    return DROPPlanner(model, drop, cost, device=device, dynamics=dynamics)
