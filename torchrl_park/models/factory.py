"""World models by name, and sets of exact car models: what the experiment builder, the recipes
and the tests share. Names are validated before any work (a typo fails with the allowed values).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from torchrl_park.cli import check_choice
from torchrl_park.envs.dynamics import CarDynamics

if TYPE_CHECKING:  # pragma: no cover
    from torch import nn

    from torchrl_park.models.ensemble import Ensemble
    from torchrl_park.models.highway_vehicle import HighwayVehicleParams

# The names are importable without torch (the recipes validate options before torch loads);
# the models are imported when one is made.

MODEL_KINDS = ("structured", "residual", "prior_residual", "oracle")
"""``oracle`` is the env's exact free-space dynamics (ParkingEnv's bicycle for a ``CarDynamics``,
highway-env's vehicle for a ``HighwayVehicleParams``); the others are learned."""


def make_world_model(kind: str, *, ensemble_size: int = 1, seed: int = 0, dt: float = 0.1,
                     substeps: int = 5, dynamics: CarDynamics | HighwayVehicleParams | None = None,
                     **model_kwargs) -> nn.Module:
    """An unfitted world model (or an ``Ensemble`` of ``ensemble_size`` members, seeds seed..seed+K-1).

    ``dt`` is the env's decision period (ParkingEnv 0.1 s, highway-env parking 0.2 s). The
    oracle is one exact model: it refuses ``ensemble_size > 1`` (use ``exact_model_set``) and
    ignores ``dt``/``substeps`` for a ``HighwayVehicleParams`` (which carries its own
    frequencies). ``prior_residual`` with a ``HighwayVehicleParams`` gets highway-env's prior
    structure (``highway_prior``: its period, sub-steps, velocity convention and documented limits).
    ``model_kwargs`` go to the learned model's constructor (e.g. ``state_scale`` of the structured model).
    """
    import torch

    from torchrl_park.models.bicycle import KinematicBicycleModel
    from torchrl_park.models.ensemble import make_ensemble
    from torchrl_park.models.highway_vehicle import (
        HighwayVehicleModel,
        HighwayVehicleParams,
        highway_prior,
    )
    from torchrl_park.models.world_models import PriorResidualModel, ResidualModel, StructuredModel

    check_choice("model", kind, MODEL_KINDS)
    if isinstance(ensemble_size, bool) or not isinstance(ensemble_size, int) or ensemble_size < 1:
        raise ValueError(f"ensemble_size must be an int >= 1, got {ensemble_size!r}")
    if kind == "oracle":
        if ensemble_size > 1:
            raise ValueError("model 'oracle' is one exact car: ensemble_size must be 1 (a set of exact "
                             f"cars is exact_model_set), got {ensemble_size}")
        if model_kwargs:
            raise ValueError(f"model 'oracle' takes no model options, got {sorted(model_kwargs)}")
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
    kwargs = {**kwargs, **model_kwargs}
    if ensemble_size > 1:
        return make_ensemble(cls, ensemble_size, seed=seed, **kwargs)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        return cls(**kwargs)


def needs_fitting(kind: str) -> bool:
    return check_choice("model", kind, MODEL_KINDS) != "oracle"


HIGHWAY_FIELDS = {"wheelbase": "length", "steering_gain": "max_steering",
                  "max_acceleration": "max_acceleration"}
"""``CarDynamics`` names -> the ``HighwayVehicleParams`` fields they scale (it has no drag)."""


def exact_model_set(dynamics: CarDynamics | HighwayVehicleParams, changes, dt: float) -> Ensemble:
    """An ``Ensemble`` of exact car models, one per entry of ``changes`` (dicts of multiplicative
    factors on ``CarDynamics`` fields; ``drag`` multiplies ``drag + 0.1`` so a zero drag still
    varies; on highway-env the factors act through ``HIGHWAY_FIELDS``)."""
    from torchrl_park.models.ensemble import Ensemble
    from torchrl_park.models.highway_vehicle import HighwayVehicleParams

    members = []
    for change in changes:
        values = {}
        for name, factor in change.items():
            if isinstance(dynamics, HighwayVehicleParams):
                if name in HIGHWAY_FIELDS:
                    values[HIGHWAY_FIELDS[name]] = getattr(dynamics, HIGHWAY_FIELDS[name]) * factor
            else:
                values[name] = (getattr(dynamics, name) + (0.1 if name == "drag" else 0.0)) * factor
        members.append(make_world_model("oracle", dt=dt, dynamics=dynamics.replace(**values)))
    return Ensemble(members)
