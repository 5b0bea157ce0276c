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
one graph, the sub-step loop unrolled on channel-major rows in the states' dtype, which Inductor
vectorises across the candidates; the stacked eager step would vectorise over its 5 sub-steps
only). A compiled call still costs ~60 us of fixed overhead on a CPU, about a third of a
grey-box step for one lot; compiling several steps per call would cut it but multiplies the
compile time (4 steps: 90 s cold on 2 cores). The first decision
pays the compile (tens of seconds on 2 cores; Inductor's on-disk cache shortens later runs);
``benchmarks/planner_latency.py --compile`` reports it apart from the per-decision time.

The scores of point rollouts are compiled in branch-free forms (``score_functions``); the
obstacle culling, the cost-to-go lookup and the interval objective's boxes stay eager.

Off by default (``compile=False`` on every planner, ``--compile`` in the recipes): compiled
and eager predictions agree to float rounding, not bit for bit, so a run's episodes can
differ from the eager run's that the README quotes; and it wins most where one lot decides
many times: the main job's 10 batched lots gain little (its run 66 s against 77 s with
Inductor's cache warm, which a cold compile of 15-35 s eats; there the dense compiled scores
are no faster than the eager culled ones).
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

    def step(model: nn.Module, state: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        own = getattr(model, "compiled_forward", None)
        if own is not None:
            return own(state, action, compile_fn)
        return compiled_function(type(model).forward, backend)(model, state, action)

    return step


def step_function(compile):
    """The per-step model call of a planner's rollouts for its ``compile`` option."""
    backend = compile_backend(compile)
    return eager_step if backend is None else compiled_step(backend)


def score_functions(compile) -> dict:
    """The scoring of point rollouts for a planner's ``compile`` option: ``trajectory_score``
    (``Nominal`` / ``WorstCase``) and ``safe_nominal_score`` (``SafeNominal``). Compiled, they
    are the branch-free forms (every state-obstacle pair through the exact overlap test: the
    same values, one fused graph); the obstacle culling and the cost-to-go lookup before them
    stay eager."""
    from torchrl_park.planning.cost import footprint, trajectory_return, trajectory_return_dense
    from torchrl_park.planning.objectives import safe_nominal_return, safe_nominal_return_dense

    backend = compile_backend(compile)
    if backend is None:
        return {"trajectory_score": trajectory_return, "safe_nominal_score": safe_nominal_return}
    point, safe = compiled_function(trajectory_return_dense, backend), compiled_function(safe_nominal_return_dense, backend)

    # The footprint goes in as tensors and the obstacles padded to >= 2 rows: no recompile when
    # a planner grows its margin or one obstacle is in reach.
    def trajectory_score(states, goal, obstacles, mask, config, terminal_cost=None):
        obstacles, mask = _at_least_two(obstacles, mask)
        return point(states, goal, obstacles, mask, config, terminal_cost, size=footprint(config, states))

    def safe_nominal_score(states, goal, obstacles, mask, cost, terminal=None, hull_crash=None):
        obstacles, mask = _at_least_two(obstacles, mask)
        return safe(states, goal, obstacles, mask, cost, terminal, hull_crash, size=footprint(cost, states))

    return {"trajectory_score": trajectory_score, "safe_nominal_score": safe_nominal_score}
