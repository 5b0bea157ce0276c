"""World-model checkpoints: atomic writes, ``weights_only`` loads, rebuildable from the file alone.

A checkpoint records the model type and its constructor kwargs (plain Python values) next to
the state dict, so ``load_checkpoint`` can rebuild the model without the caller knowing what
was saved; an ``Ensemble`` records its member type and size.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, NamedTuple

import torch
from torch import nn

from torchrl_park.io import atomic_open
from torchrl_park.models.ensemble import Ensemble
from torchrl_park.models.world_models import MODEL_TYPES

FORMAT_VERSION = 1


class Checkpoint(NamedTuple):
    model: nn.Module
    metadata: dict[str, Any]


def _describe(model: nn.Module) -> dict[str, Any]:
    if isinstance(model, Ensemble):
        member = model.member_type.__name__
        if member not in MODEL_TYPES:
            raise TypeError(f"cannot checkpoint an Ensemble of {member}; known types: {sorted(MODEL_TYPES)}")
        return {"model_type": "Ensemble", "member_type": member, "num_members": model.num_members,
                "kwargs": model.member_config()}
    name = type(model).__name__
    if name not in MODEL_TYPES or not hasattr(model, "config_kwargs"):
        raise TypeError(f"cannot checkpoint {name}; known types: {sorted(MODEL_TYPES) + ['Ensemble']}")
    return {"model_type": name, "kwargs": model.config_kwargs()}


def save_checkpoint(model: nn.Module, path: str | os.PathLike, metadata: dict[str, Any] | None = None) -> Path:
    """Write ``model`` to ``path`` atomically (temp file in the same folder, then ``os.replace``).

    ``metadata`` must hold plain values (numbers, strings, lists, dicts, tensors) so it loads
    under ``weights_only=True``.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {
        "format_version": FORMAT_VERSION,
        **_describe(model),
        "state_dict": {k: v.detach().cpu() for k, v in model.state_dict().items()},
        "metadata": dict(metadata or {}),
    }
    with atomic_open(path, "wb") as f:
        torch.save(payload, f)
    return path


def _expected_name(expected_type) -> str | None:
    if expected_type is None:
        return None
    if isinstance(expected_type, str):
        return expected_type
    if isinstance(expected_type, type):
        return expected_type.__name__
    raise TypeError(f"expected_type must be a class, a class name or None, got {expected_type!r}")


def load_checkpoint(path: str | os.PathLike, expected_type=None, map_location="cpu") -> Checkpoint:
    """Rebuild the saved model; returns ``Checkpoint(model, metadata)``.

    ``expected_type`` (a class or its name; for ensembles "Ensemble" or the member class) makes a
    checkpoint of another type fail with a ValueError instead of loading silently.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no checkpoint at {path}")
    payload = torch.load(path, map_location=map_location, weights_only=True)
    if not isinstance(payload, dict) or payload.get("format_version") != FORMAT_VERSION:
        raise ValueError(f"{path} is not a torchrl_park checkpoint (format {FORMAT_VERSION})")
    model_type = payload["model_type"]
    member_type = payload.get("member_type")
    expected = _expected_name(expected_type)
    if expected is not None and expected not in (model_type, member_type):
        found = f"Ensemble of {member_type}" if member_type else model_type
        raise ValueError(f"{path} holds a {found}, expected {expected}")
    kwargs = payload["kwargs"]
    if model_type == "Ensemble":
        cls = MODEL_TYPES.get(member_type)
        if cls is None:
            raise ValueError(f"{path}: unknown member type {member_type!r}; known: {sorted(MODEL_TYPES)}")
        model = Ensemble([cls(**kwargs) for _ in range(int(payload["num_members"]))])
    else:
        cls = MODEL_TYPES.get(model_type)
        if cls is None:
            raise ValueError(f"{path}: unknown model type {model_type!r}; known: {sorted(MODEL_TYPES)}")
        model = cls(**kwargs)
    try:
        model.load_state_dict(payload["state_dict"], strict=True)
    except RuntimeError as err:
        raise ValueError(f"{path}: weights do not fit {model_type}({kwargs}): {err}") from err
    return Checkpoint(model.to(map_location), payload["metadata"])


def load_into(model: nn.Module, path: str | os.PathLike) -> dict[str, Any]:
    """Load a checkpoint's weights into an existing ``model``; ValueError on a type/shape mismatch."""
    description = _describe(model)
    checkpoint = load_checkpoint(path, expected_type=description["model_type"])
    if checkpoint.model.__class__ is not model.__class__ or (
        isinstance(model, Ensemble) and checkpoint.model.member_type is not model.member_type
    ):
        raise ValueError(f"{path} holds a different model type than {type(model).__name__}")
    try:
        model.load_state_dict(checkpoint.model.state_dict(), strict=True)
    except RuntimeError as err:
        raise ValueError(f"{path}: weights do not fit the given {type(model).__name__}: {err}") from err
    return checkpoint.metadata
