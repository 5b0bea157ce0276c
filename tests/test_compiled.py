"""The compiled hot loop (``planning.compiled``): same predictions and plans as eager, one graph
per model class and rollout layout, and a clear error for a bad ``compile`` option."""

from __future__ import annotations

import functools
import shutil

import pytest
import torch
from tensordict import TensorDict

from torchrl_park.envs.dynamics import CarDynamics
from torchrl_park.models.ensemble import make_ensemble
from torchrl_park.models.greybox import GreyBoxConfig, GreyBoxModelSet, theta_from_dynamics
from torchrl_park.models.world_models import PriorResidualModel
from torchrl_park.planning.cem import CEMConfig, CEMPlanner
from torchrl_park.planning.compiled import compile_backend, step_function
from torchrl_park.planning.objectives import SafeNominal, WorstCase
from torchrl_park.planning.rollout import rollout_mean, rollout_members


def _start(b: int, seed: int = 0) -> torch.Tensor:
    gen = torch.Generator().manual_seed(seed)
    obs = torch.randn(b, 6, generator=gen)
    obs[:, 4:] = torch.nn.functional.normalize(obs[:, 4:], dim=-1)
    return obs


def _actions(b: int, n: int, h: int, seed: int = 1) -> torch.Tensor:
    return torch.rand(b, n, h, 2, generator=torch.Generator().manual_seed(seed)) * 2 - 1


def _ensemble(seed: int):
    model = make_ensemble(PriorResidualModel, 3, seed=seed, hidden_size=8)
    with torch.no_grad():  # a residual that is not zero, so the network is part of the graph
        model.stacked.fc3.weight.normal_(0.0, 0.3, generator=torch.Generator().manual_seed(seed))
    return model.eval()


def _greybox_set(b: int, scale: float) -> GreyBoxModelSet:
    theta = theta_from_dynamics(CarDynamics(), GreyBoxConfig())[None, None].expand(3, b, -1).clone()
    theta[1] *= scale
    theta[2] /= scale
    return GreyBoxModelSet(theta, GreyBoxConfig(), actuator=torch.full((b, 2), 0.3, dtype=torch.float64))


@pytest.mark.parametrize("value, backend", [(False, None), (None, None), (True, "inductor"),
                                            ("inductor", "inductor"), ("aot_eager", "aot_eager")])
def test_compile_option_names_a_backend(value, backend):
    assert compile_backend(value) == backend


@pytest.mark.parametrize("value", ["cuda", "yes", 1])
def test_bad_compile_option_names_the_allowed_values(value):
    with pytest.raises(ValueError, match="compile must be a bool or one of"):
        compile_backend(value)
    with pytest.raises(ValueError, match="inductor"):
        CEMPlanner(_ensemble(0), objective=WorstCase(), compile=value)


def _lot(b: int, m: int = 3, seed: int = 4):
    """Obstacle boxes ``[B, M, 6]`` scattered where the test rollouts drive, and a mask with one
    padded row."""
    gen = torch.Generator().manual_seed(seed)
    obstacles = torch.rand(b, m, 6, generator=gen) * 4 - 2
    obstacles[..., 2:4] = obstacles[..., 2:4].abs() + 0.3
    obstacles[..., 4:] = torch.nn.functional.normalize(obstacles[..., 4:], dim=-1)
    mask = torch.ones(b, m, dtype=torch.bool)
    mask[:, -1] = False
    return obstacles, mask


def test_branch_free_scores_equal_the_eager_scores():
    """The compiled path scores with the branch-free forms (every state-obstacle pair through
    the exact test, the crash mask always applied): the same returns as the eager form, on
    trajectories that do and do not touch obstacles."""
    from torchrl_park.planning.cost import CostConfig, trajectory_return, trajectory_return_dense

    cost = CostConfig(cost_to_go_weight=1.5)
    b = 3
    states = rollout_members(_ensemble(0), _start(b), _actions(b, 6, 5) * 3)  # [K, B, N, H, 6]
    states[..., :2] *= 2.0
    goal, (obstacles, mask) = torch.zeros(b, 6), _lot(b)
    goal[:, 4] = 1.0
    terminal = torch.rand(states.shape[:3])
    args = (states, goal[:, None, :], obstacles[:, None], mask[:, None], cost)
    eager = trajectory_return(*args, terminal_cost=terminal)
    assert torch.isfinite(eager).all() and (eager < cost.crash_threshold(5)).any()  # some crash, some not
    assert (eager > cost.crash_threshold(5)).any()
    torch.testing.assert_close(trajectory_return_dense(*args, terminal_cost=terminal), eager)


def test_traced_rollouts_match_eager_and_reuse_one_graph_per_layout():
    """``aot_eager`` traces exactly what inductor compiles (no code generation): the traced
    rollouts of an ensemble (members and mean) and of the robust-adaptive planner's grey-box
    set (its unrolled, packed kernel) equal the eager ones. The graphs stop growing: once two
    instances and batch sizes have run (a shared-state and a per-member layout each, and the
    stride patterns of a rollout's first and later steps), a third instance with a third batch
    size compiles nothing new."""
    from torch._dynamo.utils import counters

    step = step_function("aot_eager")
    torch._dynamo.reset()
    with torch.inference_mode():
        for seed, b in ((0, 2), (1, 3), (2, 5)):
            model, obs, actions = _ensemble(seed), _start(b), _actions(b, 5, 4)
            torch.testing.assert_close(rollout_members(model, obs, actions, step), rollout_members(model, obs, actions))
            torch.testing.assert_close(rollout_mean(model, obs, actions, step), rollout_mean(model, obs, actions))
            eager, traced = _greybox_set(b, 1.0 + 0.1 * b), _greybox_set(b, 1.0 + 0.1 * b)
            torch.testing.assert_close(rollout_members(traced, obs, actions, step), rollout_members(eager, obs, actions))
            if seed == 1:
                graphs = counters["stats"]["unique_graphs"]
    # the ensemble: a shared-state and a per-member graph; the grey-box set: one (its whole
    # horizon as one scan over channel-major per-member rows, the shared start state copied)
    assert graphs >= 3
    assert counters["stats"]["unique_graphs"] == graphs


def test_whole_horizon_kernel_is_its_steps_and_carries_the_actuator_on():
    """The grey-box set's compiled rollout is one scan of its packed step: eager, the scan
    equals H packed steps exactly; traced, the set rolled out in one call and then stepped
    once more from per-member states predicts what H + 1 eager calls predict (the actuator
    state after the horizon is carried, as a stepwise rollout leaves it)."""
    from torchrl_park.models.greybox import (
        PACKED_COEFFICIENTS,
        greybox_rollout_packed,
        greybox_step_packed,
    )

    b, n, h = 2, 4, 6
    model, obs, actions = _greybox_set(b, 1.3), _start(b), _actions(b, n, h + 1)
    flat = actions.permute(2, 0, 1, 3).reshape(h + 1, b * n, 2)
    shared = obs[:, None].expand(b, n, 6).reshape(b * n, 6)
    co = model._step_coefficients(b * n)
    packed = torch.stack([co[k] for k in PACKED_COEFFICIENTS])
    start = shared.expand(3, b * n, 6).contiguous()
    memory = torch.full((3, b * n, 2), 0.3)
    states, last = greybox_rollout_packed(packed, start, memory, flat[:h].transpose(1, 2).contiguous())
    state, mem = start, memory
    for t in range(h):
        state, mem = greybox_step_packed(packed, state, flat[t].expand(3, b * n, 2), mem)
        assert torch.equal(states[t], state)
    assert torch.equal(last, mem)

    step = step_function("aot_eager")
    with torch.inference_mode():
        traced, eager = _greybox_set(b, 1.3), _greybox_set(b, 1.3)
        whole = step.rollout(traced, shared, flat[:h])
        stepwise = [eager(shared, flat[0])]
        for t in range(1, h + 1):
            stepwise.append(eager(stepwise[-1], flat[t]))
        torch.testing.assert_close(whole, torch.stack(stepwise[:h]))
        torch.testing.assert_close(traced(whole[-1], flat[h]), stepwise[h])
        with pytest.raises(ValueError, match="actions must be"):
            step.rollout(traced, shared, flat[:h, :3])
        with pytest.raises(ValueError, match="shared"):
            step.rollout(traced, whole[-1], flat[:h])
    assert not hasattr(step_function(False), "rollout")  # eager rollouts stay stepwise


def test_traced_tracking_rollout_matches_eager():
    """Members that follow member 0 (``tracking``): the traced whole-horizon scan and the traced
    per-step kernel predict what the eager set predicts."""
    b, n, h = 2, 4, 6
    obs, actions = _start(b), _actions(b, n, h)
    step = step_function("aot_eager")
    with torch.inference_mode():
        sets = []
        for _ in range(3):
            model = _greybox_set(b, 1.3)
            model.tracking = (0.5, 0.5, 1.0)
            sets.append(model)
        eager = rollout_members(sets[0], obs, actions)
        torch.testing.assert_close(rollout_members(sets[1], obs, actions, step), eager)
        stepwise = functools.partial(step)  # the per-step path: a step without its whole-horizon hook
        torch.testing.assert_close(rollout_members(sets[2], obs, actions, stepwise), eager)
        assert not torch.allclose(eager, rollout_members(_greybox_set(b, 1.3), obs, actions))  # feedback acts
        held = []
        for _ in range(2):  # and with the later acceleration commands held inside the range
            model = _greybox_set(b, 1.3)
            model.tracking, model.reserve = (0.5, 0.5, 1.0), 0.3
            held.append(model)
        eager_held = rollout_members(held[0], obs, actions)
        torch.testing.assert_close(rollout_members(held[1], obs, actions, step), eager_held)
        assert not torch.allclose(eager_held, eager)


def _lot_state(b: int) -> TensorDict:
    obstacles, mask = _lot(b)
    state = TensorDict({"observation": _start(b, seed=3), "desired_goal": torch.zeros(b, 6),
                        "obstacles": obstacles, "obstacles_mask": mask}, [b])
    state["desired_goal"][:, 4] = 1.0
    return state


PLAN_CONFIG = CEMConfig.improved(horizon=8, population=24, top_k=4, iterations=2, action_repeat=2)


@pytest.mark.parametrize("backend", ["aot_eager", pytest.param("inductor", marks=pytest.mark.skipif(
    not (shutil.which("c++") or shutil.which("g++")), reason="inductor generates C++: no compiler on this machine"))])
def test_compiled_lattice_lookup_equals_eager(backend):
    """The cost-to-go lookup compiled (``CostToGo(compile=...)``) reads the same values as eager
    (interpolation weights, feasible corners, gear by speed, the cheaper gear without speed,
    unreachable for non-finite states), for 2 lots and then for 1 (the running episodes shrink):
    traced, bit for bit; inductor's fused C++ rounds the weighted sums differently (a few ulp)."""
    from torchrl_park.planning.cost_to_go import CostToGo, CostToGoConfig

    config = CostToGoConfig(extent=8.0)
    obstacles, mask = _lot(2)
    goal = torch.zeros(2, 6)
    goal[:, 4] = 1.0
    tables = [CostToGo(config, compile=compile) for compile in (False, backend)]
    for table in tables:
        table.update(goal, obstacles, mask)
    gen = torch.Generator().manual_seed(4)
    states = torch.randn(2, 30, 6, generator=gen) * 4.0
    states[:, :, 4:] = torch.nn.functional.normalize(states[:, :, 4:], dim=-1)
    states[0, 3] = float("nan")
    speed = torch.randn(2, 30, generator=gen)
    for rows in (2, 1):
        if rows == 1:
            for table in tables:
                table.keep_rows(torch.tensor([0]))
        for sp in (speed[:rows], None):
            eager, compiled = (table.lookup(states[:rows], sp) for table in tables)
            if backend == "aot_eager":
                assert torch.equal(compiled, eager)
            torch.testing.assert_close(compiled, eager, rtol=1e-6, atol=1e-4)
    assert float(eager[0, 3]) == config.unreachable and bool((eager < config.unreachable).any())


def test_compiled_crash_test_equals_eager():
    """The safe-nominal objective's compiled crash test (``member_crashes_dense``) flags exactly
    the steps the eager test does: member states laid out as a compiled rollout's (steps first)
    and contiguous, with the cost's margin, per-row margins, margins grown with speed and both,
    with 1-3 poses per step, for 1 obstacle (padded) and 3 (the last masked), and for poses a
    few micrometres either side of an obstacle's edge (the same operations in the same order:
    bit for bit, not to a tolerance). Inductor's C++ (the tracer's graph where no compiler is
    found); each case is a graph of its own to generate and build, so four across the options."""
    from torchrl_park.planning.compiled import score_functions
    from torchrl_park.planning.cost import CostConfig
    from torchrl_park.planning.objectives import member_crashes

    cost = CostConfig()
    k, b, n, h = 2, 3, 16, 5
    gen = torch.Generator().manual_seed(7)
    states = (torch.randn(h, k, b, n, 6, generator=gen) * 1.5).permute(1, 2, 3, 0, 4)  # [K, B, N, H, 6]
    states[..., 4:] = torch.nn.functional.normalize(states[..., 4:], dim=-1)
    # Candidate 0 of every row stands beside each lot's first obstacle: its footprint's side a
    # few micrometres inside or outside the box's edge.
    obstacles, mask = _lot(b)
    obstacles[:, 0] = torch.tensor([0.0, 0.0, 1.0, 0.5, 1.0, 0.0])
    side = 0.5 + cost.car_width / 2 + cost.safety_margin
    states[:, :, 0, :, :] = torch.tensor([0.0, side, 1.0, 0.0, 1.0, 0.0])
    states[:, :, 0, :, 1] += torch.tensor([-4e-6, -1e-6, 0.0, 1e-6, 4e-6])
    start = states[0, :, 0, 0].clone()
    row_margin = torch.tensor([0.0, 0.05, 0.2], dtype=torch.float64)
    row_speed_margin = torch.tensor([0.02, 0.0, 0.05], dtype=torch.float64)
    backend = "inductor" if shutil.which("c++") or shutil.which("g++") else "aot_eager"
    compiled = score_functions(backend)["member_crashes"]
    both = (row_margin, row_speed_margin)
    cases = [(states, 1, (None, None), 2), (states, 3, (row_margin, None), 2),
             (states.contiguous(), 1, (None, row_speed_margin), 3), (states.contiguous(), 3, both, 2)]
    seen = set()
    for layout, m, (margin, speed), substeps in cases:
        args = (layout, obstacles[:, :m], mask[:, :m], cost, margin, speed, start, substeps)
        eager = member_crashes(*args)
        assert eager.shape == (b, n, h)
        assert torch.equal(compiled(*args), eager)
        seen.update(eager.flatten().tolist())
        if m == 1 and margin is None and speed is None:  # the edge candidate: touching counts
            assert eager[:, 0].any() and not eager[:, 0].all()
    assert seen == {True, False}


def test_traced_planners_plan_as_eager():
    """Through the tracer (``aot_eager``), the robust-adaptive planner's objective over a
    grey-box set and the worst case over an ensemble plan the same actions as eager, in a lot
    with obstacles (compiled rollouts, scores and cost-to-go lookup, eager culling)."""
    b = 2
    state = _lot_state(b)
    for make, objective in ((lambda: _greybox_set(b, 1.2), SafeNominal()), (lambda: _ensemble(0), WorstCase())):
        plans = [CEMPlanner(make(), PLAN_CONFIG, objective=objective, compile=compile)(state.clone())["plan"]
                 for compile in (False, "aot_eager")]
        torch.testing.assert_close(plans[1], plans[0], atol=1e-5, rtol=1e-5)


@pytest.mark.skipif(not (shutil.which("c++") or shutil.which("g++")),
                    reason="inductor generates C++: no compiler on this machine")
def test_inductor_plans_match_eager_to_float_tolerance():
    """The fast path itself (fused C++ loops for the rollouts and the scores): the main job's
    planner kind, a safe-nominal CEM over the robust-adaptive planner's grey-box set (its
    vectorised unrolled kernel), and 0.6's, a worst-case CEM over an ensemble, plan the same
    actions as eager from the same lot state and seed, to float tolerance."""
    b = 2
    state = _lot_state(b)
    for make, objective in ((lambda: _greybox_set(b, 1.2), SafeNominal()), (lambda: _ensemble(0), WorstCase())):
        plans = [CEMPlanner(make(), PLAN_CONFIG, objective=objective, compile=compile)(state.clone())["plan"]
                 for compile in (False, True)]
        torch.testing.assert_close(plans[1], plans[0], atol=1e-4, rtol=1e-4)


def test_compile_reaches_the_planner_from_a_job():
    """``--compile`` of the recipes travels Job -> MethodContext -> the built planner."""
    from torchrl_park.envs.registry import env_spec
    from torchrl_park.evaluation.experiment import ExperimentSpec, build_policy
    from torchrl_park.evaluation.methods import get_methods
    from torchrl_park.evaluation.runner import Job

    spec = env_spec("perpendicular")
    for compile, backend in ((True, "inductor"), (False, None)):
        planner = build_policy(ExperimentSpec(model="oracle", planner="robust"), spec, 0, compile=compile)
        assert planner.rollout_compile == backend
    import torchrl_park.evaluation.catalogue  # noqa: F401  (registers the methods)

    job = Job(get_methods(["oracle+cem"])[0], "perpendicular", 0, compile=True)
    assert job.context().compile is True
    with pytest.raises(TypeError, match="Job.compile must be a bool"):
        Job(get_methods(["oracle+cem"])[0], "perpendicular", 0, compile="inductor")
