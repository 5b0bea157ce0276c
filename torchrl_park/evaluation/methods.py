"""The method registry: how each named method turns an (env, training seed) into a policy.

A ``Method`` is either an :class:`~torchrl_park.evaluation.experiment.ExperimentSpec` (a world
model, its training and a planner, built by the one experiment builder, which the main recipe
uses too) or a pair of module-level functions ``prepare(context) -> artifact`` (run once per
(method, env, training seed), whatever the number of perturbations) and
``build(context) -> policy`` (a TensorDict module writing ``action``; ``context.artifact`` holds
what ``prepare`` returned). Functions must be module-level, so the method pickles by reference
into worker processes and Ray tasks, and must derive every random draw from ``context.seed`` (the
policy's own sampling from ``context.sampling_seed``), so any backend reproduces the same numbers.

The named methods of the benchmark are registered by ``torchrl_park.evaluation.catalogue``,
which ``recipes/benchmark.py`` imports explicitly. Registering one of your own::

    def build_mine(ctx):
        return MyPolicy(seed=ctx.sampling_seed)

    register_method(Method("mine", "my policy", build=build_mine))
"""

from __future__ import annotations

import inspect
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from torchrl_park.envs.registry import ENV_KINDS, EnvFactory, EnvSpec
from torchrl_park.evaluation.experiment import ExperimentSpec, build_method, prepare_method

if TYPE_CHECKING:  # pragma: no cover
    from tensordict.nn import TensorDictModuleBase


@dataclass(frozen=True)
class MethodContext:
    """Everything a method may use to build its policy for one job."""

    env: EnvSpec
    """The nominal env (registry spec: name, kind, decision period, car, factory)."""
    seed: int
    """Training seed: data collection, model init and (without ``planner_seed``) planner sampling
    derive from it."""
    experiment: ExperimentSpec | None = None
    """The method's experiment, when it is one."""
    quick: bool = False
    """Quick benchmark mode: methods should shrink their budgets (data, epochs, samples)."""
    device: str = "cpu"
    """Where models and planners run."""
    compile: bool = False
    """Run the planner's rollouts through ``torch.compile`` (``planning.compiled``)."""
    artifact: Any = None
    """What ``prepare`` returned for this (method, env, seed); None without ``prepare``."""
    planner_seed: int | None = None
    """Seed of the policy's own sampling (the planner's draws) instead of the training seed;
    None: the training seed. The fitted models and the episodes stay those of ``seed``, so a cell
    re-run with another planner seed shows how much of its count is the planner's own chance
    (docs/RESULTS.md, 0.18.2: one cell moves by several episodes of 30)."""
    eval_env_factory: EnvFactory | None = None
    """The job's *perturbed* env factory (None in ``prepare``): for ``report`` diagnostics such
    as the model's multi-step error under the mismatch. Collect from it with the report seeds
    (``torchrl_park.evaluation.seeds``), never the evaluation or training seeds."""

    @property
    def env_name(self) -> str:
        return self.env.name

    @property
    def env_kind(self) -> str:
        return self.env.kind

    @property
    def dt(self) -> float:
        return self.env.dt

    @property
    def sampling_seed(self) -> int:
        """Seed of the policy's own random draws: ``planner_seed``, else the training seed."""
        return self.seed if self.planner_seed is None else self.planner_seed

    @property
    def env_factory(self) -> EnvFactory:
        """Picklable ``() -> EnvBase`` of the *nominal* env, seeded with the training seed."""
        return self.env.factory(seed=self.seed)


@dataclass(frozen=True)
class Method:
    """A named way to get a policy; see the module docstring."""

    name: str
    """Unique name, used on the command line and in the results table."""
    description: str
    """One line for the results table's legend."""
    build: Callable[[MethodContext], TensorDictModuleBase] | None = None
    """``context -> policy`` (module-level function); None with ``experiment`` (the builder's)."""
    prepare: Callable[[MethodContext], Any] | None = None
    """Optional ``context -> artifact`` run once per (env, training seed); with ``experiment``,
    the builder's fitting step for learned models."""
    env_kinds: tuple[str, ...] = ENV_KINDS
    """Env kinds the method runs on."""
    report: Callable[[MethodContext, Any], dict] | None = None
    """Optional ``(context, policy) -> {name: number}`` added to the job's result row (and
    averaged over seeds in the pooled table), e.g. ``model_error_h10`` from
    ``torchrl_park.models.train.open_loop_error`` on transitions of ``context.eval_env_factory``."""
    experiment: ExperimentSpec | None = None
    """The experiment this method is (model, training, planner); see the module docstring."""
    requires: tuple[str, ...] = ()
    """Optional packages the method imports (e.g. ``("ompl",)``); ``missing()`` names the absent ones."""
    extra: str = ""
    """The optional extra that installs them (``pip install "torchrl_park[<extra>]"``)."""
    env_changes: tuple[tuple[str, object], ...] = ()
    """Changes to the evaluation env's config for this method's jobs, as (field, value) pairs,
    e.g. ``(("expose_car", True),)`` for a privileged oracle that reads the episode's true car;
    they must change no draw (the same lots, cars and seeds as every other method's)."""

    def __post_init__(self):
        if not isinstance(self.name, str) or not self.name or "," in self.name:
            raise ValueError(f"Method.name must be a non-empty string without commas, got {self.name!r}")
        if self.experiment is not None:
            if not isinstance(self.experiment, ExperimentSpec):
                raise TypeError(f"Method.experiment must be an ExperimentSpec, got {type(self.experiment).__name__}")
            if self.build is not None or self.prepare is not None:
                raise ValueError(f"method {self.name!r}: give an experiment or build/prepare functions, not both")
            object.__setattr__(self, "build", build_method)
            object.__setattr__(self, "prepare", prepare_method if self.experiment.learned else None)
        elif self.build is None:
            raise ValueError(f"method {self.name!r} needs an experiment or a build function")
        for attr in ("build", "prepare", "report"):
            fn = getattr(self, attr)
            if fn is None and attr != "build":
                continue
            if not callable(fn):
                raise TypeError(f"Method.{attr} must be callable, got {type(fn).__name__}")
            if getattr(fn, "__name__", "") == "<lambda>" or "<locals>" in getattr(fn, "__qualname__", ""):
                raise ValueError(f"Method.{attr} of {self.name!r} must be a module-level function "
                                 "(lambdas and nested functions do not pickle into worker processes)")
        bad = sorted(set(self.env_kinds) - set(ENV_KINDS))
        if bad:
            raise ValueError(f"Method.env_kinds has unknown kind(s) {bad}; allowed: {list(ENV_KINDS)}")

    def supports(self, env_kind: str) -> bool:
        return env_kind in self.env_kinds

    def missing(self) -> list[str]:
        """The packages of ``requires`` that are not installed (nothing is imported)."""
        import importlib.util

        return [name for name in self.requires if importlib.util.find_spec(name) is None]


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
