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
MAX_MEMBERS = 1024
"""Largest ensemble a checkpoint may declare; checked before anything is built."""
MAX_SIZE = 1 << 16
"""Largest int constructor argument (hidden size, block count, sub-steps) a checkpoint may
declare; checked before anything is built, so a small hostile header cannot make the loader
build a huge model."""
_PLAIN_KWARG_TYPES = (bool, int, float, str, type(None))


class Checkpoint(NamedTuple):
    model: nn.Module
    metadata: dict[str, Any]


def torch_load_error_reason(err: BaseException) -> str:
    """One line saying why ``torch.load(..., weights_only=True)`` failed, for a user.

    torch's own messages are empty (``EOFError``), cryptic (``[Errno 22]``, ``KeyError: 101``) or
    advise retrying with ``weights_only=False``, which would run whatever code a hostile file
    holds; none of that reaches the user.
    """
    message = str(err)
    if isinstance(err, EOFError):
        return "the file is empty or ends early (truncated)"
    if "Weights only load failed" in message:
        detail = ""
        marker = "WeightsUnpickler error:"
        if marker in message:
            detail = message.split(marker, 1)[1].strip().splitlines()[0].strip()
        detail = f" ({detail})" if detail and "weights_only" not in detail else ""
        return ("it is not a torch file of tensors and plain values, or it is corrupted: the "
                f"safe loader refused its content{detail}; such a file is never loaded unsafely")
    if isinstance(err, (OSError, KeyError, IndexError, RuntimeError, ValueError)) or \
            "PytorchStreamReader" in message:
        return "not a readable torch archive (truncated or corrupted, or another kind of file)"
    return f"unreadable ({type(err).__name__})"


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


def _fail(path: Path, what: str) -> ValueError:
    return ValueError(f"{path}: not a torchrl_park checkpoint, or a damaged one: {what}")


def _field(payload: dict, name: str, types, path: Path):
    if name not in payload:
        raise _fail(path, f"field {name!r} is missing")
    value = payload[name]
    if isinstance(value, bool) and bool not in (types if isinstance(types, tuple) else (types,)):
        raise _fail(path, f"field {name!r} must be {_type_names(types)}, got bool")
    if not isinstance(value, types):
        raise _fail(path, f"field {name!r} must be {_type_names(types)}, got {type(value).__name__}")
    return value


def _type_names(types) -> str:
    types = types if isinstance(types, tuple) else (types,)
    return " or ".join(t.__name__ for t in types)


def _check_kwargs(kwargs: dict, path: Path) -> None:
    """Plain values only, and every int bounded by ``MAX_SIZE`` (before anything is built)."""
    for key, value in kwargs.items():
        if not isinstance(key, str):
            raise _fail(path, f"kwargs key {key!r} is not a string")
        if not isinstance(value, _PLAIN_KWARG_TYPES):
            raise _fail(path, f"kwargs[{key!r}] must be a number, bool, str or None, got "
                              f"{type(value).__name__}")
        if isinstance(value, int) and not isinstance(value, bool) and not -MAX_SIZE <= value <= MAX_SIZE:
            raise _fail(path, f"kwargs[{key!r}] = {value} is out of range (|value| <= {MAX_SIZE})")


def _expected_shapes(cls, kwargs: dict, num_members: int | None, path: Path) -> dict[str, tuple]:
    """State-dict names and shapes the header implies, from a weightless (meta) build."""
    try:
        with torch.device("meta"):
            member = cls(**kwargs)
    except Exception as err:  # TypeError for an unknown/mistyped kwarg, ValueError for a bad value
        raise _fail(path, f"kwargs {kwargs} do not build a {cls.__name__}: {err}") from err
    shapes = {name: tuple(t.shape) for name, t in member.state_dict().items()}
    if num_members is None:
        return shapes
    return {f"stacked.{name}": (num_members, *shape) for name, shape in shapes.items()}


def _check_state_dict(state: dict, expected: dict[str, tuple], found: str, path: Path) -> None:
    for name, value in state.items():
        if not isinstance(name, str) or not isinstance(value, torch.Tensor):
            raise _fail(path, f"state_dict entry {name!r} is not a named tensor "
                              f"({type(value).__name__})")
    missing = sorted(set(expected) - set(state))
    extra = sorted(set(state) - set(expected))
    if missing or extra:
        raise _fail(path, f"weights do not fit {found}: missing {missing[:5]}, unexpected "
                          f"{extra[:5]}")
    for name, shape in expected.items():
        value = state[name]
        if tuple(value.shape) != shape:
            raise _fail(path, f"weights do not fit {found}: {name!r} has shape "
                              f"{list(value.shape)}, the header implies {list(shape)}")
        if value.is_floating_point() and not bool(torch.isfinite(value).all()):
            count = int((~torch.isfinite(value)).sum())
            raise _fail(path, f"weights are damaged: {name!r} holds {count} NaN/inf values")


def load_checkpoint(path: str | os.PathLike, expected_type=None, map_location="cpu") -> Checkpoint:
    """Rebuild the saved model; returns ``Checkpoint(model, metadata)``.

    ``expected_type`` (a class or its name; for ensembles "Ensemble" or the member class) makes a
    checkpoint of another type fail with a ValueError instead of loading silently.

    Every damaged or foreign file (empty, truncated, random bytes, a pickle of arbitrary objects,
    missing or mistyped fields, weights that do not fit) raises ``ValueError`` naming the file
    and what is wrong. The header is checked first (ensemble size <= ``MAX_MEMBERS``, int
    kwargs <= ``MAX_SIZE``, names and shapes of the weights equal to what the header implies,
    worked out on the meta device), so a small file cannot make the loader build a huge model.
    """
    expected = _expected_name(expected_type)
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no checkpoint at {path}")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # EOFError, OSError, UnpicklingError, RuntimeError, KeyError, ...
        raise _fail(path, torch_load_error_reason(err)) from None
    if not isinstance(payload, dict) or "format_version" not in payload:
        raise _fail(path, f"no format_version field (expected a dict with format_version "
                          f"{FORMAT_VERSION}, got {type(payload).__name__})")
    version = payload["format_version"]
    if version != FORMAT_VERSION or isinstance(version, bool):
        raise _fail(path, f"format_version {version!r} is not supported; this code reads "
                          f"version {FORMAT_VERSION}")
    model_type = _field(payload, "model_type", str, path)
    kwargs = _field(payload, "kwargs", dict, path)
    state = _field(payload, "state_dict", dict, path)
    metadata = _field(payload, "metadata", dict, path)
    known = sorted(MODEL_TYPES) + ["Ensemble"]
    member_type, num_members = None, None
    if model_type == "Ensemble":
        member_type = _field(payload, "member_type", str, path)
        num_members = _field(payload, "num_members", int, path)
        if not 1 <= num_members <= MAX_MEMBERS:
            raise _fail(path, f"num_members = {num_members} is out of range [1, {MAX_MEMBERS}]")
        cls = MODEL_TYPES.get(member_type)
        if cls is None:
            raise _fail(path, f"unknown member type {member_type[:80]!r}; known: {sorted(MODEL_TYPES)}")
        found = f"Ensemble of {member_type}"
    else:
        cls = MODEL_TYPES.get(model_type)
        if cls is None:
            raise _fail(path, f"unknown model type {model_type[:80]!r}; known: {known}")
        found = model_type
    if expected is not None and expected not in (model_type, member_type):
        raise ValueError(f"{path} holds a {found}, expected {expected}")
    _check_kwargs(kwargs, path)
    _check_state_dict(state, _expected_shapes(cls, kwargs, num_members, path), found, path)
    try:
        if num_members is None:
            model = cls(**kwargs)
        else:
            model = Ensemble([cls(**kwargs) for _ in range(num_members)])
        model.load_state_dict(state, strict=True)
    except (RuntimeError, TypeError, ValueError) as err:
        raise _fail(path, f"weights do not fit {found}({kwargs}): {err}") from err
    return Checkpoint(model.to(map_location), metadata)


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
