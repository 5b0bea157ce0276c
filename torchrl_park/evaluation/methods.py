"""The registry of benchmark methods: how each one turns a (env, training seed) into a policy.

A ``Method`` has an optional ``prepare(context) -> artifact`` (collect data, fit the world
models: run once per (method, env, training seed), whatever the number of perturbations) and
``build(context) -> policy`` (a TensorDict module writing ``action``; ``context.artifact``
holds what ``prepare`` returned). Both must be module-level functions, so the method pickles
by reference into worker processes and Ray tasks, and both must derive every random draw from
``context.seed``, so any backend reproduces the same numbers.

Registering a method (e.g. in ``torchrl_park/benchmark_methods.py`` or a recipe module that
workers can import)::

    def prepare_residual(ctx):           # runs once per (env, seed)
        data = collect_transitions(ctx.env_factory, 2000, seed=ctx.seed)
        model = ResidualModel(); fit_world_model(model, ...)
        return model.state_dict()        # picklable: tensors, numbers, dicts

    def build_residual_cem(ctx):
        model = ResidualModel(); model.load_state_dict(ctx.artifact)
        return CEMPlanner(model, CEMConfig(seed=ctx.seed), device=ctx.device)

    register_method(Method("residual+cem", "residual model, nominal CEM",
                           build=build_residual_cem, prepare=prepare_residual))

The recipe runs every registered method unless ``--methods`` names some, so adding one needs
no change to ``recipes/benchmark.py``; the module that registers it must be imported there
(``METHOD_MODULES``) or by the caller.
"""

from __future__ import annotations

import inspect
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from torchrl_park import contract as K


@dataclass(frozen=True)
class MethodContext:
    """Everything a method may use to build its policy for one job."""

    env_name: str
    """Benchmark env name (``parking-v0``, ``perpendicular``, ...)."""
    env_kind: str
    """``"parking"`` (ParkingEnv) or ``"highway"`` (highway-env)."""
    seed: int
    """Training seed: data collection, model init, planner sampling all derive from it."""
    dt: float
    """Decision period (s)."""
    env_factory: Callable
    """Picklable ``() -> EnvBase`` of the *nominal* env (for data collection)."""
    nominal_dynamics: Any = None
    """The nominal ``CarDynamics`` where the env has exact dynamics (ParkingEnv), else None;
    what an oracle model uses."""
    quick: bool = False
    """Quick benchmark mode: methods should shrink their budgets (data, epochs, samples)."""
    device: str = "cpu"
    """Where models and planners run."""
    artifact: Any = None
    """What ``prepare`` returned for this (method, env, seed); None without ``prepare``."""
    eval_env_factory: Callable | None = None
    """The job's *perturbed* env factory (None in ``prepare``): for ``report`` diagnostics such
    as the model's multi-step error under the mismatch. Collect from it with tuning seeds
    (``torchrl_park.evaluation.episodes.TUNING_SEED_BASE``), never the evaluation seeds."""


@dataclass(frozen=True)
class Method:
    """A named way to get a policy; see the module docstring."""

    name: str
    """Unique name, used on the command line and in the results table."""
    description: str
    """One line for the results table's legend."""
    build: Callable[[MethodContext], TensorDictModuleBase]
    """``context -> policy`` (module-level function)."""
    prepare: Callable[[MethodContext], Any] | None = None
    """Optional ``context -> artifact`` run once per (env, training seed)."""
    env_kinds: tuple[str, ...] = ("parking", "highway")
    """Env kinds the method runs on (an oracle needs the exact dynamics: ``("parking",)``)."""
    report: Callable[[MethodContext, Any], dict] | None = None
    """Optional ``(context, policy) -> {name: number}`` added to the job's result row (and
    averaged over seeds in the pooled table), e.g. ``model_error_h10`` from
    ``torchrl_park.models.train.open_loop_error`` on transitions of ``context.eval_env_factory``."""

    def __post_init__(self):
        if not isinstance(self.name, str) or not self.name or "," in self.name:
            raise ValueError(f"Method.name must be a non-empty string without commas, got {self.name!r}")
        for attr in ("build", "prepare", "report"):
            fn = getattr(self, attr)
            if fn is None and attr != "build":
                continue
            if not callable(fn):
                raise TypeError(f"Method.{attr} must be callable, got {type(fn).__name__}")
            if getattr(fn, "__name__", "") == "<lambda>" or "<locals>" in getattr(fn, "__qualname__", ""):
                raise ValueError(f"Method.{attr} of {self.name!r} must be a module-level function "
                                 "(lambdas and nested functions do not pickle into worker processes)")
        bad = sorted(set(self.env_kinds) - {"parking", "highway"})
        if bad:
            raise ValueError(f"Method.env_kinds has unknown kind(s) {bad}; allowed: ['parking', 'highway']")

    def supports(self, env_kind: str) -> bool:
        return env_kind in self.env_kinds


METHODS: dict[str, Method] = {}
"""name -> Method. Filled at import time by the modules that define methods."""


def register_method(method: Method, overwrite: bool = False) -> Method:
    """Add ``method`` to ``METHODS`` (ValueError if the name is taken, unless ``overwrite``)."""
    if not isinstance(method, Method):
        raise TypeError(f"register_method needs a Method, got {type(method).__name__}")
    if method.name in METHODS and not overwrite and METHODS[method.name] != method:
        raise ValueError(f"a method called {method.name!r} is already registered "
                         f"({inspect.getmodule(METHODS[method.name].build).__name__}); pass overwrite=True")
    METHODS[method.name] = method
    return method


def get_methods(names=None) -> list[Method]:
    """Registered methods by name (all, in registration order, when ``names`` is None)."""
    if names is None:
        return list(METHODS.values())
    names = [names] if isinstance(names, str) else list(names)
    unknown = [n for n in names if n not in METHODS]
    if unknown:
        raise ValueError(f"unknown method(s) {unknown}; registered: {list(METHODS)}")
    return [METHODS[n] for n in names]


# ---- baselines for tests and for the floor of the results table -----------------------------
class BrakePolicy(TensorDictModuleBase):
    """Steering straight and braking to a standstill: the "do nothing safely" floor."""

    def __init__(self, gain: float = 1.0):
        super().__init__()
        self.in_keys = [K.OBSERVATION]
        self.out_keys = [K.ACTION]
        self.gain = float(gain)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        from torchrl_park.models.bicycle import speed_from_observation

        obs = tensordict.get(K.OBSERVATION)
        accel = (-self.gain * speed_from_observation(obs)).clamp(-1.0, 1.0)
        action = torch.stack([accel, torch.zeros_like(accel)], dim=-1)
        tensordict.set(K.ACTION, action.to(torch.float32))
        return tensordict


def build_brake(context: MethodContext) -> TensorDictModuleBase:
    return BrakePolicy()


def build_random(context: MethodContext) -> TensorDictModuleBase:
    """Uniform actions in [-1, 1] (no repeat) from a generator seeded by the training seed."""
    from torchrl_park.data import RandomActionRepeat

    return RandomActionRepeat(-torch.ones(K.ACTION_DIM), torch.ones(K.ACTION_DIM),
                              action_repeat=1, seed=context.seed)


register_method(Method("brake", "scripted: straight wheels, brake to a stop", build=build_brake))
register_method(Method("random", "uniform random actions", build=build_random))
