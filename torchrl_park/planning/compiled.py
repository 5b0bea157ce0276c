"""The compiled hot loop: ``torch.compile`` of the one model call a rollout makes per predicted
step, and of the scoring of the predicted trajectories.

A decision of the main job's planner is ~120 model calls (40 predicted steps x 3 CEM
iterations), each a few dozen small elementwise kernels in eager mode (~10,000 dispatches per
decision, most of its time on a CPU). Compiled, one model call is a handful of fused loops.

What is compiled is the model class's own ``forward`` as a free function of ``(model, state,
action)``: one graph serves every instance of a class (the robust-adaptive planner builds a new
model set every decision) and, with dynamic shapes, every batch size (``evaluate_policy`` hands
the planner only the episodes still running). A class gets two graphs, one for a rollout's
shared start state ``[N, 6]`` and one for per-member states ``[K, N, 6]``; the grey-box set of
the robust-adaptive planner compiles its own kernel instead (``GreyBoxModelSet.compiled_forward``:
one graph, the sub-step loop unrolled on channel-major rows in float64 as the eager step, which
Inductor vectorises across the candidates; the stacked eager step would vectorise over its 5 sub-steps
only), and rolls a whole horizon out in one call (``GreyBoxModelSet.compiled_rollout``, reached
through ``step.rollout``: that kernel inside a ``scan``, which Inductor turns into one loop in
its C++ wrapper). A compiled call costs ~40-60 us of fixed overhead on a CPU, more than a
grey-box step's arithmetic for one lot, so one call per horizon instead of one per step halves
a rollout for one lot; unrolling several steps into one graph instead multiplies the compile
time (4 steps: 90 s cold on 2 cores), the scan's body is compiled once. The first decision
pays the compile (tens of seconds on 2 cores; Inductor's on-disk cache shortens later runs);
``benchmarks/planner_latency.py --compile`` reports it apart from the per-decision time.

The point scores of ``Nominal`` / ``WorstCase`` are compiled in a branch-free form
(``score_functions``), and the cost-to-go lookup's arithmetic (``cost_to_go.interpolate_values``,
a free function of the tables: one graph for every table and batch size; 0.15 against 0.9 ms a
call for one lot, 0.26 against 1.3 ms for 10) through ``CostToGo(compile=...)``. The
robust-adaptive planner's safe-nominal rewards stay eager; their crash test is compiled
(``member_crashes``, since 0.25: booleans, the same crashes as eager bit for bit, tested; ~1.5x
on a decision for 10 lots side by side, as fast as eager for one). The obstacle culling and the
interval objective's boxes stay eager.

Off by default (``compile=False`` on every planner, ``--compile`` in the recipes): it wins
where one lot decides many times (the robust-adaptive planner 15 against 44 ms a decision),
while the main job's 10 batched episodes do not earn back the compile (47 s against 46 s:
the rollout scan is not kept in Inductor's disk cache, which refuses higher-order operators,
so each process compiles it, 13-19 s on 2 cores). The network models' compiled predictions
agree with eager to float rounding, not bit for bit, so their episodes can differ from an
eager run's; the robust-adaptive planner's grey-box kernel computes in float64 as eager does,
and its compiled runs drove the same episodes as eager (``--quick``, the main job).
"""

from __future__ import annotations

import functools

import torch
from torch import nn

COMPILE_BACKENDS = ("inductor", "aot_eager")
"""``inductor``: fused C++ loops (the fast path; needs a C++ compiler). ``aot_eager``: the same
tracing without code generation (checks that a model compiles, in seconds; no speed-up)."""


def compile_backend(compile) -> str | None:
    """The backend a planner's ``compile`` option names: False / None -> None (eager),
    True -> ``"inductor"``, or one of ``COMPILE_BACKENDS``."""
    if compile is None or compile is False:
        return None
    if compile is True:
        return "inductor"
    if isinstance(compile, str) and compile in COMPILE_BACKENDS:
        return compile
    raise ValueError(f"compile must be a bool or one of {list(COMPILE_BACKENDS)}, got {compile!r}")


def eager_step(model: nn.Module, state: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
    """One predicted step, eager: ``model(state, action)``."""
    return model(state, action)


RECOMPILE_LIMIT = 64
"""Graphs dynamo keeps per compiled function before it falls back to eager (its default, 8, is
reached in one benchmark worker: a model class meets several layouts, stride patterns and
cars over the jobs of a grid). Raised, never lowered, when a compiled function is made."""


@functools.cache
def compiled_function(fn, backend: str):
    """``torch.compile(fn)`` with dynamic shapes (the candidate-row count changes with the
    running episodes), made once per function and backend. A function (or a class's
    ``forward``) has its own code object, hence its own graph cache and recompile budget."""
    config = torch._dynamo.config
    config.recompile_limit = max(config.recompile_limit, RECOMPILE_LIMIT)
    return torch.compile(fn, dynamic=True, backend=backend)


@functools.cache
def compiled_loop(fn, backend: str):
    """``compiled_function`` for a function built on ``scan`` (a whole rollout in one graph).

    Inductor lowers the scan to a loop in the generated code; its C++ wrapper
    (``cpp_wrapper``) runs that loop without a Python call per iteration, and its lowering
    reads the loop counter as a scalar, which dynamo traces only with
    ``capture_scalar_outputs`` (set for these calls alone, not globally)."""
    config = torch._dynamo.config
    config.recompile_limit = max(config.recompile_limit, RECOMPILE_LIMIT)
    options = {"cpp_wrapper": True} if backend == "inductor" else None
    compiled = torch.compile(fn, dynamic=True, backend=backend, options=options)

    @functools.wraps(fn)
    def call(*args, **kwargs):
        with config.patch(capture_scalar_outputs=True):
            return compiled(*args, **kwargs)

    return call


def _at_least_two(obstacles, mask):
    """Pad culled obstacles ``[B, (1,) M', 6]`` to M' >= 2 with masked-out rows: a compiled
    graph specialises on a size of 1, and M' = 1 is common (one obstacle in reach)."""
    if obstacles is None or obstacles.shape[-2] >= 2:
        return obstacles, mask
    if mask is None:
        mask = torch.ones(obstacles.shape[:-1], dtype=torch.bool, device=obstacles.device)
    pad = 2 - obstacles.shape[-2]
    obstacles = torch.cat([obstacles, obstacles.new_zeros(*obstacles.shape[:-2], pad, obstacles.shape[-1])], -2)
    mask = torch.cat([mask, mask.new_zeros(*mask.shape[:-1], pad)], -1)
    return obstacles, mask


def compiled_step(backend: str):
    """A step function ``(model, state, action) -> next state`` running ``type(model).forward``
    compiled with ``backend``, or, for a model that carries state between calls (a
    ``compiled_forward(state, action, compile_fn)`` method, as ``GreyBoxModelSet``), its own
    pure kernel compiled."""
    compile_backend(backend)
    compile_fn = functools.partial(compiled_function, backend=backend)
    loop_fn = functools.partial(compiled_loop, backend=backend)

    def step(model: nn.Module, state: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        own = getattr(model, "compiled_forward", None)
        if own is not None:
            return own(state, action, compile_fn)
        return compiled_function(type(model).forward, backend)(model, state, action)

    def rollout(model: nn.Module, state: torch.Tensor, actions: torch.Tensor) -> torch.Tensor | None:
        """A whole rollout ``[H, K, N, 6]`` in one compiled call where the model has one
        (``compiled_rollout(state, actions, compile_fn)``, as ``GreyBoxModelSet``), else None."""
        own = getattr(model, "compiled_rollout", None)
        return None if own is None else own(state, actions, loop_fn)

    step.rollout = rollout
    return step


def step_function(compile):
    """The per-step model call of a planner's rollouts for its ``compile`` option."""
    backend = compile_backend(compile)
    return eager_step if backend is None else compiled_step(backend)


def score_functions(compile) -> dict:
    """The scoring of point rollouts for a planner's ``compile`` option: ``trajectory_score``
    (``Nominal`` / ``WorstCase``), ``safe_nominal_score`` (``SafeNominal``) and its crash test
    ``member_crashes``.

    Compiled, ``trajectory_score`` is the branch-free form (every state-obstacle pair through
    the exact overlap test: the same values to float rounding, one fused graph); the obstacle
    culling before it stays eager (the cost-to-go lookup is the ``CostToGo``'s own).
    ``safe_nominal_score`` (the robust-adaptive planner's) stays eager for its rewards: compiled,
    their rounding reordered the CEM's ranking where many candidates score alike, so compiled
    and eager episodes parted (one cell of 8 of ``--quick``). Its crash test, booleans only, is
    compiled (``objectives.member_crashes_dense``: every member, candidate, step and pose within
    a step against every culled obstacle in one fused loop, the same crashes as eager, tested):
    that test was most of a batched decision (on 10 lots side by side ~200 of ~310 ms, its
    broad phase and gathers over ~2.4 million pose-obstacle pairs per CEM iteration)."""
    from torchrl_park.planning.cost import footprint, trajectory_return, trajectory_return_dense
    from torchrl_park.planning.objectives import (
        member_crashes,
        member_crashes_dense,
        safe_nominal_return,
    )

    backend = compile_backend(compile)
    if backend is None:
        return {"trajectory_score": trajectory_return, "safe_nominal_score": safe_nominal_return,
                "member_crashes": member_crashes}
    point = compiled_function(trajectory_return_dense, backend)
    dense_crashes = compiled_function(member_crashes_dense, backend)

    # The footprint goes in as tensors and the obstacles padded to >= 2 rows: no recompile when
    # a planner grows its margin or one obstacle is in reach.
    def trajectory_score(states, goal, obstacles, mask, config, terminal_cost=None):
        obstacles, mask = _at_least_two(obstacles, mask)
        return point(states, goal, obstacles, mask, config, terminal_cost, size=footprint(config, states))

    def crashes(states, obstacles, mask, cost, row_margin=None, row_speed_margin=None, start=None, substeps=1):
        obstacles, mask = _at_least_two(obstacles, mask)
        if mask is None:
            mask = torch.ones(obstacles.shape[:-1], dtype=torch.bool, device=obstacles.device)
        margin = row_margin
        if margin is None and row_speed_margin is not None:
            margin = states.new_tensor(cost.safety_margin)
        car = (states.new_tensor(cost.car_length), states.new_tensor(cost.car_width))
        return dense_crashes(states, obstacles, mask, footprint(cost, states), car, margin, row_speed_margin,
                             start, int(substeps))

    return {"trajectory_score": trajectory_score, "safe_nominal_score": safe_nominal_return, "member_crashes": crashes}
