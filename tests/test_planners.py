"""Planners: CEM (notebook / improved), robust CEM over a model set, interval hull, DROP."""

from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict
from torch import nn

from torchrl_park.envs.dynamics import CarDynamics
from torchrl_park.models.bicycle import KinematicBicycleModel, speed_from_observation
from torchrl_park.planning.cem import CEMConfig, CEMPlanner, powerlaw_noise
from torchrl_park.planning.cost import CostConfig, collides, trajectory_return
from torchrl_park.planning.drop import DROPConfig, DROPPlanner
from torchrl_park.planning.objectives import IntervalLowerBound, Nominal, WorstCase
from torchrl_park.planning.rollout import (
    IntervalConfig,
    rollout_interval,
    rollout_mean,
    rollout_members,
)


def RobustCEMPlanner(model_set, config=None, cost=None, **kwargs):  # noqa: N802  (reads like the class it was)
    """CEM with the worst-case objective over ``model_set``."""
    return CEMPlanner(model_set, config, cost, objective=WorstCase(), **kwargs)


def IntervalPlanner(model, config=None, interval=None, cost=None, **kwargs):  # noqa: N802
    """CEM with the interval lower-bound objective."""
    return CEMPlanner(model, config, cost, objective=IntervalLowerBound(interval), **kwargs)


def score(planner, obs, goal, obstacles, mask, actions):
    """The planner's objective on candidate action sequences ``[B, N, H, 2]``."""
    return planner.objective.score(planner, obs, goal, obstacles, mask, actions)

# ---------------------------------------------------------------------------------------------
# test models


class BicycleSet(KinematicBicycleModel):
    """K bicycles with different CarDynamics in one call: the buffers get shape [K, 1].

    Follows the Ensemble convention: shared ``[X, 6]`` input -> ``[K, X, 6]``; per-member
    ``[K, X, 6]`` states with shared ``[X, 2]`` actions -> ``[K, X, 6]``.
    """

    def __init__(self, dynamics: list[CarDynamics]):
        super().__init__(dynamics[0])
        self.num_members = len(dynamics)
        for name, _ in list(self.named_buffers()):
            values = [float(getattr(d, name)) for d in dynamics]
            setattr(self, name, torch.tensor(values, dtype=torch.float64)[:, None])


class LinearSet(nn.Module):
    """``s' = A_k s + B_k a + c_k`` for K members, with an exact ``forward_interval``."""

    def __init__(self, a: torch.Tensor, b: torch.Tensor, c: torch.Tensor):
        super().__init__()
        self.num_members = a.shape[0]
        self.register_buffer("a", a)
        self.register_buffer("b", b)
        self.register_buffer("c", c)

    def forward(self, obs, act):
        # obs [X, 6] (shared) or [K, X, 6]; act [X, 2] shared.
        out = torch.einsum("kij,...j->k...i", self.a, obs) if obs.dim() == 2 else torch.einsum("kij,k...j->k...i", self.a, obs)
        return out + torch.einsum("kij,...j->k...i", self.b, act) + self.c[:, None, :]

    def forward_interval(self, obs_lo, obs_hi, act_lo, act_hi):
        mid_s, rad_s = 0.5 * (obs_lo + obs_hi), 0.5 * (obs_hi - obs_lo)
        mid_a, rad_a = 0.5 * (act_lo + act_hi), 0.5 * (act_hi - act_lo)
        centre = self.forward(mid_s, mid_a)
        radius = torch.einsum("kij,...j->k...i", self.a.abs(), rad_s) + torch.einsum("kij,...j->k...i", self.b.abs(), rad_a)
        return centre - radius, centre + radius


def random_linear_set(members: int, seed: int) -> LinearSet:
    gen = torch.Generator().manual_seed(seed)
    a = torch.eye(6) + 0.05 * torch.randn(members, 6, 6, generator=gen)
    b = 0.1 * torch.randn(members, 6, 2, generator=gen)
    c = 0.05 * torch.randn(members, 6, generator=gen)
    return LinearSet(a, b, c)


class ConstantVelocitySet(nn.Module):
    """Member k moves x by ``speeds[k]`` per step whatever the action."""

    def __init__(self, speeds):
        super().__init__()
        self.num_members = len(speeds)
        self.register_buffer("speeds", torch.tensor(speeds, dtype=torch.float32))

    def forward(self, obs, act):
        if obs.dim() == act.dim():
            obs = obs.expand(self.num_members, *obs.shape)
        step = torch.zeros_like(obs)
        step[..., 0] = self.speeds[:, None]
        return obs + step


class NaNModel(nn.Module):
    """A bicycle that returns NaN where ``bad(action)`` holds (or everywhere)."""

    def __init__(self, everywhere: bool = False, members: int = 0):
        super().__init__()
        self.inner = KinematicBicycleModel()
        self.everywhere = everywhere
        if members:
            self.num_members = members

    def forward(self, obs, act):
        out = self.inner(obs, act)
        if getattr(self, "num_members", 0) and out.dim() == act.dim():
            out = out.expand(self.num_members, *out.shape)
        bad = torch.ones_like(act[..., 1], dtype=torch.bool) if self.everywhere else act[..., 1] > 0
        return torch.where(bad[..., None], torch.full_like(out, float("nan")), out)

    def forward_interval(self, lo, hi, alo, ahi):
        nan = torch.full_like(lo, float("nan"))
        return nan, nan


def state(x=0.0, y=0.0, speed=0.0, heading=0.0):
    return torch.tensor([[x, y, speed * math.cos(heading), speed * math.sin(heading), math.cos(heading), math.sin(heading)]])


def inputs(obs, goal, obstacles=None):
    b = obs.shape[0]
    data = {"observation": obs, "desired_goal": goal}
    if obstacles is not None:
        data["obstacles"] = obstacles
        data["obstacles_mask"] = torch.ones(obstacles.shape[:2], dtype=torch.bool)
    return TensorDict(data, [b])


def drive(planner, model, obs, goal, steps, obstacles=None):
    for _ in range(steps):
        td = planner(inputs(obs, goal, obstacles))
        assert td["action"].shape == (obs.shape[0], 2)
        assert torch.isfinite(td["action"]).all() and td["action"].abs().max() <= 1.0
        obs = model(obs, td["action"])
    return obs, td


def distance(obs, goal):
    return (obs[:, :2] - goal[:, :2]).norm(dim=-1)


# ---------------------------------------------------------------------------------------------
# config


def test_top_k_one_is_rejected():
    with pytest.raises(ValueError, match="top_k"):
        CEMConfig(top_k=1)
    with pytest.raises(ValueError, match="top_k"):
        CEMConfig.notebook(top_k=1)
    with pytest.raises(ValueError, match="momentum"):
        CEMConfig(momentum=1.0)


def test_notebook_preset_matches_highway_env_notebook():
    cfg = CEMConfig.notebook()  # 5 knots, each held 5 model steps
    assert (cfg.horizon, cfg.action_repeat, cfg.population, cfg.top_k, cfg.iterations) == (25, 5, 100, 10, 5)
    assert not cfg.warm_start and cfg.noise_beta == 0 and cfg.min_std == 0 and cfg.momentum == 0
    assert not cfg.return_best and cfg.init_std == 1.0


def test_coloured_noise_is_unit_variance_and_smoother():
    gen = torch.Generator().manual_seed(0)
    white = powerlaw_noise((4000,), 16, 0.0, gen)
    red = powerlaw_noise((4000,), 16, 2.0, gen)
    assert abs(red.std().item() - 1.0) < 0.15
    step_white = (white[:, 1:] - white[:, :-1]).abs().mean()
    step_red = (red[:, 1:] - red[:, :-1]).abs().mean()
    assert step_red < 0.6 * step_white


# ---------------------------------------------------------------------------------------------
# CEM


@pytest.mark.parametrize("config", [CEMConfig.notebook(), CEMConfig.improved(population=60, iterations=3)])
def test_cem_on_the_oracle_drives_towards_the_goal(config):
    model = KinematicBicycleModel()
    obs, goal = state(), state(x=8.0)
    planner = CEMPlanner(model, config)
    final, _ = drive(planner, model, obs, goal, steps=40)
    assert distance(final, goal) < 0.25 * distance(obs, goal)


def test_same_seed_same_actions_and_seed_matters():
    model = KinematicBicycleModel()
    obs, goal = state(speed=1.0), state(x=5.0, y=2.0, heading=0.5)
    runs = []
    for seed in (3, 3, 4):
        planner = CEMPlanner(model, CEMConfig.improved(population=40, iterations=2, seed=seed))
        runs.append(torch.cat([planner(inputs(obs, goal))["action"] for _ in range(3)]))
    assert torch.equal(runs[0], runs[1])
    assert not torch.equal(runs[0], runs[2])


def test_warm_start_is_per_element_and_resets_on_new_episode():
    model = KinematicBicycleModel()
    planner = CEMPlanner(model, CEMConfig.improved(population=30, iterations=2, horizon=6))
    obs = torch.cat([state(), state(x=1.0)])
    goal = torch.cat([state(x=6.0), state(x=-6.0)])
    td = planner(inputs(obs, goal))
    plan = td["plan"]
    no_reset = torch.zeros(2, dtype=torch.bool)
    mean, std = planner._initial_distribution(obs, goal, no_reset)
    assert torch.allclose(mean[:, :-1], plan[:, 1:])  # shifted previous plan
    assert (std == planner.config.warm_start_std).all()
    # is_init on element 1 only: element 1 restarts from N(0, init_std), element 0 keeps its plan.
    mean, std = planner._initial_distribution(obs, goal, torch.tensor([False, True]))
    assert torch.allclose(mean[0, :-1], plan[0, 1:]) and (mean[1] == 0).all()
    assert (std[1] == planner.config.init_std).all()
    # A new goal for element 0 (a new episode without InitTracker) also restarts it.
    new_goal = goal.clone()
    new_goal[0, 0] = 9.0
    mean, _ = planner._initial_distribution(obs, new_goal, no_reset)
    assert (mean[0] == 0).all() and torch.allclose(mean[1, :-1], plan[1, 1:])
    # The is_init key of the input TensorDict is what the module reads.
    data = inputs(obs, goal)
    data["is_init"] = torch.tensor([[True], [False]])
    assert planner._episode_starts(data, 2).tolist() == [True, False]
    planner.reset()
    mean, _ = planner._initial_distribution(obs, goal, no_reset)
    assert (mean == 0).all()


def test_cem_batched_over_env_dims_and_writes_keys():
    model = KinematicBicycleModel()
    planner = CEMPlanner(model, CEMConfig.notebook(population=20, iterations=2, horizon=5, action_repeat=1))
    obs = state().expand(2, 3, 6).clone()
    goal = state(x=4.0).expand(2, 3, 6).clone()
    td = TensorDict({"observation": obs, "desired_goal": goal}, [2, 3])
    planner(td)
    assert td["action"].shape == (2, 3, 2) and td["plan"].shape == (2, 3, 5, 2)
    assert td["planning_ms"].shape == (2, 3, 1) and (td["planning_ms"] > 0).all()
    assert td["planner_fallback"].shape == (2, 3, 1) and not td["planner_fallback"].any()


def test_cem_avoids_an_obstacle_on_the_straight_line():
    model = KinematicBicycleModel()
    obs, goal = state(speed=2.0), state(x=14.0)
    wall = torch.tensor([[[7.0, 0.0, 0.3, 1.2, 1.0, 0.0]]])  # a post right on the straight path
    outcomes = {}
    for collision in (True, False):
        planner = CEMPlanner(model, CEMConfig.improved(population=100, iterations=3, horizon=15),
                             # blind = no collision test and no obstacle-aware cost-to-go
                             cost=CostConfig(safety_margin=0.1, collision=collision,
                                             cost_to_go_weight=CostConfig().cost_to_go_weight if collision else 0.0))
        state_now, crashed = obs, False
        for _ in range(25):
            td = planner(inputs(state_now, goal, wall))
            state_now = model(state_now, td["action"])
            crashed |= bool(collides(state_now, wall, None, CostConfig()).any())
        outcomes[collision] = (crashed, float(state_now[0, 0]))
    assert outcomes[False][0]  # blind to the post, the planner drives into it ...
    assert not outcomes[True][0]  # ... with the collision cost it does not
    assert outcomes[True][1] > 2.0  # and it still made progress towards the goal


# ---------------------------------------------------------------------------------------------
# robust CEM


def test_robust_score_is_min_over_whole_member_trajectories():
    # Member 0 moves fast (passes the goal at x=2), member 1 slowly (reaches it at the end):
    # each is worse at different steps, so the per-step minimum is strictly below the minimum
    # of the whole-trajectory returns.
    model_set = ConstantVelocitySet([1.0, 0.5])
    cost = CostConfig(reward_weights=(1, 0, 0, 0, 0, 0), reward_floor=100.0)
    planner = RobustCEMPlanner(model_set, CEMConfig(horizon=4, population=3, top_k=2), cost=cost)
    obs, goal = state(), state(x=2.0)
    actions = torch.zeros(1, 3, 4, 2)
    robust = score(planner, obs, goal, None, None, actions)
    per_member = []
    for speed in (1.0, 0.5):
        traj = rollout_members(ConstantVelocitySet([speed]), obs, actions)[0]
        per_member.append(trajectory_return(traj, goal[:, None], None, None, cost))
    whole_min = torch.minimum(*per_member)
    assert torch.allclose(robust, whole_min)
    states = rollout_members(model_set, obs, actions)  # [K, B, N, H, 6]
    step_rewards = -(states[..., 0] - 2.0).abs().sqrt()
    per_step_min = step_rewards.amin(0).sum(-1)
    assert (per_step_min < whole_min - 0.5).all()


def test_robust_cem_respects_the_worst_member():
    # Two bicycles that disagree on the steering gain; a post sits where the weak-steering
    # member would go if the plan were tuned for the nominal one.
    members = [CarDynamics(), CarDynamics(steering_gain=0.5)]
    model_set = BicycleSet(members)
    obs, goal = state(speed=1.5), state(x=12.0)
    post = torch.tensor([[[6.0, 0.0, 0.3, 1.0, 1.0, 0.0]]])
    planner = RobustCEMPlanner(model_set, CEMConfig.improved(population=100, iterations=4, horizon=12),
                               cost=CostConfig(safety_margin=0.1))
    td = planner(inputs(obs, goal, post))
    plan = td["plan"]
    states = rollout_members(model_set, obs, plan[:, None])  # [K, 1, 1, H, 6]
    crash_any = collides(states, post[:, None, None], None, CostConfig()).any()
    assert not crash_any  # the chosen plan is safe under *every* member
    assert not td["planner_fallback"].any()


def test_bicycle_set_members_differ_and_match_single_models():
    members = [CarDynamics(), CarDynamics(steering_gain=0.6, max_acceleration=2.0)]
    model_set = BicycleSet(members)
    obs = state(speed=1.0).expand(5, 6)
    act = torch.tensor([[0.5, 0.8]]).expand(5, 2)
    out = model_set(obs, act)
    for k, dyn in enumerate(members):
        assert torch.allclose(out[k], KinematicBicycleModel(dyn)(obs, act), atol=1e-6)
    assert not torch.allclose(out[0], out[1])


# ---------------------------------------------------------------------------------------------
# interval hull


@pytest.mark.parametrize("norm", ["linf", "l2"])
def test_interval_boxes_contain_sampled_noisy_member_trajectories(norm):
    model_set = random_linear_set(members=3, seed=1)
    eps = IntervalConfig(state_epsilon=0.05, action_epsilon=0.1)
    gen = torch.Generator().manual_seed(2)
    obs = torch.randn(2, 6, generator=gen)
    actions = (torch.rand(2, 4, 6, 2, generator=gen) * 2 - 1)
    lo, hi = rollout_interval(model_set, obs, actions, eps)  # [B, N, H, 6]
    samples = 200

    def bounded(shape, radius):
        d = torch.randn(*shape, generator=gen)
        if norm == "l2":
            d = d / d.norm(dim=-1, keepdim=True) * radius * torch.rand(*shape[:-1], 1, generator=gen)
        else:
            d = (torch.rand(*shape, generator=gen) * 2 - 1) * radius
        return d

    for k in range(3):
        member = LinearSet(model_set.a[k:k + 1], model_set.b[k:k + 1], model_set.c[k:k + 1])
        s = obs[:, None, None].expand(2, 4, samples, 6).reshape(-1, 6)
        for t in range(actions.shape[2]):
            a = actions[:, :, None, t].expand(2, 4, samples, 2).reshape(-1, 2)
            s = member(s, a + bounded(a.shape, eps.action_epsilon))[0] + bounded(s.shape, eps.state_epsilon)
            view = s.view(2, 4, samples, 6)
            assert (view >= lo[:, :, None, t] - 1e-5).all() and (view <= hi[:, :, None, t] + 1e-5).all()
    assert ((hi - lo)[:, :, 1:] >= (hi - lo)[:, :, :-1] - 1e-6).all()  # boxes grow over time


def test_interval_planner_with_zero_noise_single_member_equals_nominal():
    model_set = random_linear_set(members=1, seed=3)
    cost = CostConfig(gamma=0.9)
    planner = IntervalPlanner(model_set, CEMConfig(horizon=5, population=8, top_k=2), IntervalConfig(), cost)
    obs = torch.randn(1, 6)
    goal = torch.randn(1, 6)
    actions = torch.rand(1, 8, 5, 2) * 2 - 1
    surrogate = score(planner, obs, goal, None, None, actions)
    nominal = score(RobustCEMPlanner(model_set, CEMConfig(horizon=5, population=8, top_k=2), cost), obs, goal, None, None, actions)
    assert torch.allclose(surrogate, nominal, atol=1e-5)
    noisy = score(IntervalPlanner(model_set, CEMConfig(horizon=5, population=8, top_k=2),
                                  IntervalConfig(state_epsilon=0.1), cost), obs, goal, None, None, actions)
    assert (noisy < surrogate).all()


def test_interval_planner_drives_linear_point_mass_to_goal():
    # 2-d point mass: x += 0.5 a0, y += 0.5 a1; heading fixed at (1, 0).
    a = torch.eye(6)[None]
    b = torch.zeros(1, 6, 2)
    b[0, 0, 0] = b[0, 1, 1] = 0.5
    model = LinearSet(a, b, torch.zeros(1, 6))
    planner = IntervalPlanner(model, CEMConfig.improved(population=50, iterations=3, horizon=6),
                              IntervalConfig(state_epsilon=0.02, action_epsilon=0.05))
    obs = state()
    goal = state(x=3.0, y=-2.0)
    for _ in range(15):
        td = planner(inputs(obs, goal))
        obs = model(obs, td["action"])[0]
    assert distance(obs, goal) < 0.5


def test_interval_planner_needs_forward_interval():
    with pytest.raises(TypeError, match="forward_interval"):
        IntervalPlanner(ConstantVelocitySet([1.0]))


def test_bicycle_interval_soundness_if_available():
    from torchrl_park.models import interval as iv

    if not hasattr(iv, "kinematic_bicycle_interval"):
        pytest.skip("no bicycle forward_interval yet")
    model = KinematicBicycleModel()

    class WithInterval(nn.Module):
        def forward(self, obs, act):
            return model(obs, act)

        def forward_interval(self, lo, hi, alo, ahi):
            return iv.kinematic_bicycle_interval(model, lo, hi, alo, ahi)

    eps = IntervalConfig(state_epsilon=0.01, action_epsilon=0.05)
    gen = torch.Generator().manual_seed(7)
    obs = state(speed=1.0, heading=0.3)
    actions = torch.rand(1, 3, 5, 2, generator=gen) * 2 - 1
    lo, hi = rollout_interval(WithInterval(), obs, actions, eps)
    s = obs.expand(3 * 100, 6)
    for t in range(5):
        a = actions[0, :, None, t].expand(3, 100, 2).reshape(-1, 2)
        s = model(s, a + (torch.rand(a.shape, generator=gen) * 2 - 1) * eps.action_epsilon)
        s = s + (torch.rand(s.shape, generator=gen) * 2 - 1) * eps.state_epsilon
        view = s.view(3, 100, 6)
        assert (view >= lo[0, :, None, t] - 1e-5).all() and (view <= hi[0, :, None, t] + 1e-5).all()


# ---------------------------------------------------------------------------------------------
# DROP


def test_drop_drives_towards_the_goal_and_plans_a_path():
    members = [CarDynamics(), CarDynamics(max_acceleration=2.5)]
    model_set = BicycleSet(members)
    oracle = KinematicBicycleModel()
    planner = DROPPlanner(model_set, DROPConfig(budget=32, leaves_per_call=8))
    obs, goal = state(), state(x=6.0)
    final, td = drive(planner, oracle, obs, goal, steps=20)
    assert distance(final, goal) < 0.4 * distance(obs, goal)
    assert td["plan"].shape == (1, planner.config.plan_length, 2)
    assert planner.last_expansions.tolist() == [32]
    odd = DROPPlanner(model_set, DROPConfig(budget=5, leaves_per_call=2))
    odd(inputs(torch.cat([obs, obs]), torch.cat([goal, goal])))
    assert odd.last_expansions.tolist() == [5, 5]  # exactly the budget, per env element


def test_drop_reports_a_robust_value_without_the_heuristic():
    # robust_value is the worst member's plain discounted return of the chosen path: replaying
    # the plan (padded with more steps, which only add rewards >= 0) with every member gives at
    # least that much -- a lower bound with no cost-to-go in it.
    from torchrl_park.planning.cost import goal_reward

    members = [CarDynamics(), CarDynamics(max_acceleration=2.0, wheelbase=3.0)]
    config = DROPConfig(budget=16, leaves_per_call=4)
    planner = DROPPlanner(BicycleSet(members), config)
    obs, goal = state(), state(x=5.0, y=1.0)
    out = planner(inputs(obs, goal))
    value = out["robust_value"]
    assert value.shape == (1, 1) and torch.isfinite(value).all()
    assert 0.0 <= float(value) <= 1.0 / (1.0 - config.gamma)
    cost = planner.cost
    replayed = []
    for car in members:
        model, x, total = KinematicBicycleModel(car), obs, 0.0
        for depth, action in enumerate(out["plan"][0]):
            edge = 0.0
            for _ in range(config.action_repeat):
                x = model(x, action[None])
                edge += float((1.0 + goal_reward(x, goal, cost) / cost.reward_floor).clamp(0.0, 1.0))
            total += config.gamma ** depth * edge / config.action_repeat
        replayed.append(total)
    assert float(value) <= min(replayed) + 1e-5


class PessimistSet(nn.Module):
    """Member 0: the bicycle. Member 1: the same, except that accelerating hard lands the car on
    the point ``crash_xy`` (a member that predicts a crash for one action only)."""

    num_members = 2

    def __init__(self, crash_xy):
        super().__init__()
        self.inner = KinematicBicycleModel()
        self.crash_xy = crash_xy

    def forward(self, obs, act):
        out = self.inner(obs, act)
        if out.dim() == act.dim():
            out = out.expand(2, *out.shape)
        hard = (act[..., 0] > 0.5)[None, ..., None] & (torch.arange(2)[:, None, None] == 1)
        teleported = out.clone()
        teleported[..., 0], teleported[..., 1] = self.crash_xy
        return torch.where(hard, teleported, out)


def test_drop_acts_on_the_worst_case_over_members():
    obs, goal = state(), state(x=20.0)
    post = torch.tensor([[[-30.0, -30.0, 1.0, 1.0, 1.0, 0.0]]])
    config = DROPConfig(budget=24, leaves_per_call=6, steerings=(0.0,))
    pessimist = PessimistSet((-30.0, -30.0))
    robust = DROPPlanner(pessimist, config)(inputs(obs, goal, post))
    optimist = DROPPlanner(BicycleSet([CarDynamics()]), config)(inputs(obs, goal, post))
    assert optimist["action"][0, 0] == 1.0  # full throttle towards the goal under member 0 alone
    assert robust["action"][0, 0] < 1.0  # member 1 says throttle crashes: the worst case rules it out
    assert (robust["plan"][0, :, 0] <= 0.5).all()
    # The robust value of the chosen plan is the min over members of the whole-path returns.
    assert not robust["planner_fallback"].any()


# ---------------------------------------------------------------------------------------------
# faults


def _planners(model, members=0):
    small = CEMConfig.improved(population=20, iterations=2, horizon=4)
    out = [CEMPlanner(model, small), CEMPlanner(model, CEMConfig.notebook(population=20, iterations=2)),
           IntervalPlanner(model, small)]
    if members:
        out += [RobustCEMPlanner(model, small), DROPPlanner(model, DROPConfig(budget=8))]
    return out


@pytest.mark.parametrize("members", [0, 3])
def test_all_nan_model_gives_brake_and_fallback_flag(members):
    obs = torch.cat([state(speed=2.0), state(speed=-1.0, heading=1.0)])
    goal = torch.cat([state(x=5.0), state(x=-5.0)])
    for planner in _planners(NaNModel(everywhere=True, members=members), members):
        td = planner(inputs(obs, goal))
        assert td["planner_fallback"].all(), type(planner).__name__
        action = td["action"]
        assert torch.isfinite(action).all() and torch.isfinite(td["plan"]).all()
        assert action[0, 0] < 0 and action[1, 0] > 0  # brake against the motion
        assert (action[:, 1] == 0).all()  # wheels straight
        speed = speed_from_observation(obs)
        assert (action[:, 0] * speed < 0).all()


@pytest.mark.parametrize("members", [0, 3])
def test_partial_nan_candidates_lose(members):
    obs, goal = state(), state(x=5.0, y=3.0)  # steering left (positive) would help, but is NaN
    model = NaNModel(everywhere=False, members=members)
    for planner in _planners(model, members)[:2] + (_planners(model, members)[3:] if members else []):
        td = planner(inputs(obs, goal))
        assert not td["planner_fallback"].any(), type(planner).__name__
        assert torch.isfinite(td["action"]).all()
        if isinstance(planner, DROPPlanner) or planner.config.return_best:
            assert (td["plan"][..., 1] <= 0).all()  # the chosen sequence never touched the NaN region


# ---------------------------------------------------------------------------------------------
# as a TorchRL policy


@pytest.fixture(scope="module")
def parking_env_cls():
    try:
        from torchrl_park.envs.parking import ParkingEnv
    except ImportError as error:  # pragma: no cover
        pytest.skip(f"ParkingEnv not importable: {error}")
    return ParkingEnv


@pytest.mark.parametrize("kind", ["cem", "robust", "drop"])
def test_planners_as_env_rollout_policy(parking_env_cls, kind):
    env = parking_env_cls(scenario="perpendicular", batch_size=(2,), seed=0)
    small = CEMConfig.improved(population=20, iterations=2, horizon=5)
    model_set = BicycleSet([CarDynamics(), CarDynamics(steering_gain=0.9)])
    planner = {
        "cem": lambda: CEMPlanner(KinematicBicycleModel(), small),
        "robust": lambda: RobustCEMPlanner(model_set, small),
        "drop": lambda: DROPPlanner(model_set, DROPConfig(budget=8)),
    }[kind]()
    rollout = env.rollout(4, policy=planner, break_when_any_done=False)
    assert rollout.batch_size == (2, 4)
    assert rollout["action"].shape == (2, 4, 2) and torch.isfinite(rollout["action"]).all()
    assert rollout["plan"].shape[:2] == (2, 4) and rollout["planner_fallback"].shape == (2, 4, 1)
    env.close()


def test_planner_in_a_torchrl_collector(parking_env_cls):
    from torchrl.collectors import Collector

    env = parking_env_cls(scenario="empty", batch_size=(), seed=1)
    planner = CEMPlanner(KinematicBicycleModel(), CEMConfig.notebook(population=20, iterations=2))
    collector = Collector(env, planner, frames_per_batch=4, total_frames=4, auto_register_policy_transforms=True)
    batch = next(iter(collector))
    assert batch["action"].shape == (4, 2) and torch.isfinite(batch["action"]).all()
    collector.shutdown()


# ---------------------------------------------------------------------------------------------
# ecosystem check: our world model under TorchRL's ModelBasedEnvBase and CEMPlanner


def _torchrl_model_env():
    from tensordict.nn import TensorDictModule
    from torchrl.data import Bounded, Composite, Unbounded
    from torchrl.envs.model_based import ModelBasedEnvBase
    from torchrl.modules import WorldModelWrapper

    class GoalReward(nn.Module):
        def forward(self, observation, desired_goal):
            return -(((observation - desired_goal).abs() * torch.tensor(CostConfig().reward_weights)).sum(-1, keepdim=True)).sqrt()

    class BicycleModelEnv(ModelBasedEnvBase):
        def __init__(self, world_model):
            super().__init__(world_model)
            self.observation_spec = Composite(observation=Unbounded((6,)), desired_goal=Unbounded((6,)))
            self.state_spec = Composite(observation=Unbounded((6,)), desired_goal=Unbounded((6,)))
            self.action_spec = Bounded(-1.0, 1.0, (2,))
            self.reward_spec = Unbounded((1,))

        def _reset(self, tensordict):
            return tensordict.select("observation", "desired_goal").clone()

    world_model = WorldModelWrapper(
        TensorDictModule(KinematicBicycleModel(), in_keys=["observation", "action"], out_keys=["observation"]),
        TensorDictModule(GoalReward(), in_keys=["observation", "desired_goal"], out_keys=["reward"]),
    )
    return BicycleModelEnv(world_model)


def test_world_model_runs_under_torchrl_model_based_env_and_cem_planner():
    from torchrl.modules.planners import CEMPlanner as TorchRLCEMPlanner

    env = _torchrl_model_env()
    assert not env.batch_locked
    torch.manual_seed(0)
    planner = TorchRLCEMPlanner(env, planning_horizon=5, optim_steps=3, num_candidates=50, top_k=5)
    model = KinematicBicycleModel()
    obs, goal = state(), state(x=6.0)
    for _ in range(30):
        td = TensorDict({"observation": obs[0], "desired_goal": goal[0]}, [])
        action = planner(td)["action"]
        assert action.shape == (2,) and torch.isfinite(action).all()
        obs = model(obs, action[None])
    assert distance(obs, goal) < 0.6 * distance(state(), goal)
    # TorchRL's CEM refits with an unbiased std: top_k=1 gives NaN (why ours enforces top_k >= 2).
    bad = TorchRLCEMPlanner(env, planning_horizon=3, optim_steps=2, num_candidates=10, top_k=1)
    assert torch.isnan(bad(TensorDict({"observation": obs[0], "desired_goal": goal[0]}, []))["action"]).all()


# ---------------------------------------------------------------------------------------------
# with the project's own learned-model ensemble


def test_planners_run_on_the_project_ensemble():
    from torchrl_park.models.ensemble import make_ensemble
    from torchrl_park.models.world_models import ResidualModel

    ensemble = make_ensemble(ResidualModel, 3, seed=0, hidden_size=16, num_blocks=1)
    obs = torch.cat([state(speed=1.0), state(x=2.0)])
    goal = torch.cat([state(x=5.0), state(y=4.0)])
    small = CEMConfig.improved(population=16, iterations=2, horizon=4)
    robust = RobustCEMPlanner(ensemble, small)
    actions = torch.rand(2, 16, 4, 2) * 2 - 1
    scores = score(robust, obs, goal, None, None, actions)
    members = []
    for k in range(3):
        traj = rollout_members(ensemble.member(k), obs, actions)
        members.append(trajectory_return(traj, goal[:, None], None, None, robust.cost)[0])
    assert torch.allclose(scores, torch.stack(members).amin(0), atol=1e-5)
    for planner in (robust, IntervalPlanner(ensemble, small, IntervalConfig(state_epsilon=0.01)),
                    DROPPlanner(ensemble, DROPConfig(budget=6))):
        td = planner(inputs(obs, goal))
        assert torch.isfinite(td["action"]).all() and not td["planner_fallback"].any()


def test_nan_candidates_do_not_switch_off_collision_checks():
    # One NaN candidate must not poison the culling region and hide the post from the others.
    post = torch.tensor([[[3.0, 0.0, 0.5, 2.0, 1.0, 0.0]]])
    obs, goal = state(speed=3.0), state(x=10.0)
    actions = torch.zeros(1, 4, 6, 2)
    actions[:, :, :, 0] = 1.0
    actions[:, 0, :, 1] = 0.5  # NaN region of the model
    cost = CostConfig()
    for model in (NaNModel(), NaNModel(members=2)):
        planner = (RobustCEMPlanner if num_members_of(model) else CEMPlanner)(model, CEMConfig(horizon=6, population=4, top_k=2), cost)
        scores = score(planner, obs, goal, post, torch.ones(1, 1, dtype=torch.bool), actions)
        assert scores[0, 0] == -math.inf
        assert (scores[0, 1:] < cost.crash_reward(6) * cost.gamma ** 5).all()  # all scored as crashes


def num_members_of(model):
    return getattr(model, "num_members", 0)


# ---------------------------------------------------------------------------------------------
# cost-to-go in every planner


def lot_inputs(goal_x=0.0):
    """A goal in a walled 24 x 24 m box with one parked car beside the goal (and the slot box)."""
    walls = torch.tensor([[0.0, 12.5, 13.0, 0.5, 1.0, 0.0], [0.0, -12.5, 13.0, 0.5, 1.0, 0.0],
                          [12.5, 0.0, 13.0, 0.5, 0.0, 1.0], [-12.5, 0.0, 13.0, 0.5, 0.0, 1.0],
                          [goal_x, 2.8, 2.35, 0.95, 1.0, 0.0]])
    data = inputs(state(x=-6.0, y=-4.0, heading=math.pi), state(x=goal_x), walls[None])
    data["goal_slot"] = torch.tensor([[goal_x, 0.0, 2.75, 1.4, 1.0, 0.0]])
    return data


@pytest.mark.parametrize("kind", ["cem", "robust", "interval", "drop"])
def test_every_planner_uses_the_cost_to_go_once_per_episode(kind):
    members = [CarDynamics(), CarDynamics(steering_gain=0.9)]
    small = CEMConfig.improved(population=20, iterations=2, horizon=8)
    if kind == "cem":
        planner = CEMPlanner(KinematicBicycleModel(), small)
    elif kind == "robust":
        planner = RobustCEMPlanner(BicycleSet(members), small)
    elif kind == "interval":
        planner = IntervalPlanner(KinematicBicycleModel(), small)
    else:
        planner = DROPPlanner(BicycleSet(members), DROPConfig(budget=8))
    assert planner.cost_to_go is not None  # on by default
    for _ in range(2):
        td = planner(lot_inputs())
        assert torch.isfinite(td["action"]).all() and not td["planner_fallback"].any()
    assert planner.cost_to_go.recomputed == 1  # same goal and lot: computed once
    planner(lot_inputs(goal_x=1.0))
    assert planner.cost_to_go.recomputed == 2  # a new goal is a new episode
    # the table sees the parked car: poses overlapping it are infeasible
    assert planner.cost_to_go.lookup(state(x=1.0, y=2.8)[None]).item() >= planner.cost.cost_to_go.unreachable - 1e-3


def test_cost_to_go_ranks_nose_in_above_nose_out_at_the_horizon_end():
    planner = CEMPlanner(KinematicBicycleModel(), CEMConfig.improved(population=20, iterations=1, horizon=4))
    planner(lot_inputs())
    nose_in = state(x=-3.0, heading=0.0)
    nose_out = state(x=-3.0, heading=math.pi)
    terminal = planner._terminal_cost(torch.cat([nose_in, nose_out])[None, None])  # [1, 1, 2]
    assert terminal[0, 0, 0] + 1.0 < terminal[0, 0, 1]


def test_keep_rows_carries_warm_start_and_cost_to_go_of_the_kept_rows():
    from tensordict import TensorDict

    planner = CEMPlanner(KinematicBicycleModel(), CEMConfig.improved(population=20, iterations=1, horizon=8))
    rows = [lot_inputs(goal_x=float(g)) for g in (0.0, 1.0, 2.0)]
    batch = TensorDict({k: torch.cat([r[k] for r in rows]) for k in rows[0].keys()}, batch_size=[3])
    planner(batch.clone())
    assert planner.cost_to_go.recomputed == 3
    plan = planner._prev_plan.clone()
    planner.keep_rows(torch.tensor([0, 2]))
    torch.testing.assert_close(planner._prev_plan, plan[[0, 2]])
    td = planner(batch[torch.tensor([0, 2])].clone())
    assert planner.cost_to_go.recomputed == 3  # the kept rows' tables were reused, not recomputed
    assert td["action"].shape == (2, 2) and torch.isfinite(td["action"]).all()


def test_lookahead_presets_scale_with_the_decision_period_and_per_dim_epsilon():
    from torchrl_park.planning.factory import (
        DROP_EDGE_S,
        INTERVAL_LOOKAHEAD_S,
        default_cem,
        default_drop,
    )

    assert default_cem("interval", dt=0.1).horizon == round(INTERVAL_LOOKAHEAD_S / 0.1)
    assert default_cem("interval", dt=0.2).horizon == round(INTERVAL_LOOKAHEAD_S / 0.2)
    assert default_cem("cem", dt=0.2).horizon == CEMConfig.improved().horizon
    assert default_drop(0.1).action_repeat == round(DROP_EDGE_S / 0.1)
    assert default_drop(0.2, budget=8).action_repeat == round(DROP_EDGE_S / 0.2)
    with pytest.raises(ValueError, match="dt"):
        default_drop(0.0)
    eps = IntervalConfig(state_epsilon=[0.0, 0.0, 0.1, 0.1, 0.0, 0.0])
    assert eps.state_epsilon == (0.0, 0.0, 0.1, 0.1, 0.0, 0.0)
    with pytest.raises(ValueError, match="6 values"):
        IntervalConfig(state_epsilon=(0.1, 0.1))
    with pytest.raises(ValueError, match=">= 0"):
        IntervalConfig(state_epsilon=(0.1, -0.1, 0, 0, 0, 0))
    # a per-dim bound grows only the dims it names
    lo, hi = rollout_interval(KinematicBicycleModel(), state(x=0.0), torch.zeros(1, 1, 1, 2), eps)
    width = (hi - lo)[0, 0, 0]
    assert float(width[2]) >= 0.2 - 1e-6 and float(width[0]) < 1e-6


def test_cem_on_a_model_set_is_nominal_unless_the_worst_case_is_asked_for():
    """An ensemble under the default objective plans on its mean model; only ``WorstCase``
    takes the minimum over members (the old CEMPlanner silently did the latter)."""
    model_set = BicycleSet([CarDynamics(steering_gain=g) for g in (0.6, 1.0, 1.4)])
    cost = CostConfig(collision=False, cost_to_go_weight=0.0)
    config = CEMConfig(horizon=6, population=16, top_k=2)
    obs = torch.tensor([[0.0, 0.0, 1.5, 0.0, 1.0, 0.0]])
    goal = torch.tensor([[6.0, 3.0, 0.0, 0.0, 0.0, 1.0]])
    actions = torch.rand(1, 16, 6, 2, generator=torch.Generator().manual_seed(0)) * 2 - 1
    nominal_planner = CEMPlanner(model_set, config, cost)
    assert isinstance(nominal_planner.objective, Nominal)
    nominal = score(nominal_planner, obs, goal, None, None, actions)
    worst = score(RobustCEMPlanner(model_set, config, cost), obs, goal, None, None, actions)
    mean_states = rollout_mean(model_set, obs, actions)
    expected = trajectory_return(mean_states, goal[:, None, :], None, None, cost)[0]
    assert torch.allclose(nominal, expected)
    assert (worst <= nominal + 1e-6).all() and (worst < nominal - 1e-4).any()
    with pytest.raises(TypeError, match="model set"):
        CEMPlanner(KinematicBicycleModel(), config, cost, objective=WorstCase())


def test_a_real_obstacle_row_with_nan_is_refused_not_skipped():
    planner = CEMPlanner(KinematicBicycleModel(), CEMConfig(horizon=4, population=8, top_k=2),
                         CostConfig(cost_to_go_weight=0.0))
    obstacles = torch.tensor([[[3.0, 0.0, 1.0, 1.0, 1.0, 0.0], [float("nan"), 0.0, 1.0, 1.0, 1.0, 0.0]]])
    td = TensorDict({"observation": state()[None], "desired_goal": state(x=5.0)[None], "obstacles": obstacles,
                     "obstacles_mask": torch.tensor([[True, True]])}, [1])
    with pytest.raises(ValueError, match="obstacles.*NaN"):
        planner(td.clone())
    td["obstacles_mask"] = torch.tensor([[True, False]])  # a padding row may hold anything
    assert torch.isfinite(planner(td.clone())["action"]).all()


def test_a_boxed_in_car_sets_the_no_safe_plan_flag():
    """Every candidate crashes (walls on every side, touching the footprint): the planner still
    acts, and says it found no safe plan; in an open lot it does not."""
    planner = CEMPlanner(KinematicBicycleModel(), CEMConfig(horizon=6, population=16, top_k=2),
                         CostConfig(cost_to_go_weight=0.0))
    walls = torch.tensor([[2.5, 0.0, 0.2, 3.0, 1.0, 0.0], [-2.5, 0.0, 0.2, 3.0, 1.0, 0.0],
                          [0.0, 1.1, 3.0, 0.2, 1.0, 0.0], [0.0, -1.1, 3.0, 0.2, 1.0, 0.0]])[None]
    td = TensorDict({"observation": state(speed=1.0)[None], "desired_goal": state(x=8.0)[None],
                     "obstacles": walls, "obstacles_mask": torch.ones(1, 4, dtype=torch.bool)}, [1])
    out = planner(td.clone())
    assert out["planner_no_safe_plan"].all() and not out["planner_fallback"].any()
    assert torch.isfinite(out["action"]).all()
    far = walls.clone()
    far[..., :2] *= 20.0  # the same walls, far away
    out = planner(td.clone().set("obstacles", far))
    assert not out["planner_no_safe_plan"].any()


def test_the_brake_plan_stops_the_car_and_does_not_reverse():
    """``BrakePolicy.plan``: full braking for as many decisions as the car needs, then a
    fraction, then zero; its first step is the policy's action. Rolled out on a drag-free car
    of the acceleration it was sized for, the car stands still at the end without backing up;
    with drag (ParkingEnv's 0.1/s) it stops a little early and the last braking backs it up by
    a few cm/s, never more than 0.1 m/s."""
    from torchrl_park.planning.fallback import BrakePolicy

    brake = BrakePolicy.to_stop(CarDynamics().max_acceleration, 0.1)
    obs = torch.cat([state(speed=2.0), state(speed=-0.45), state(speed=0.0), state(speed=1.2, heading=2.0)])
    plan = brake.plan(obs, 12)
    assert plan.shape == (4, 12, 2) and torch.equal(plan[..., 1], torch.zeros(4, 12))
    assert torch.allclose(plan[:, 0], brake.action(obs))
    assert torch.equal(plan[0, :6, 0], -torch.ones(6)) and plan[0, 6, 0] == pytest.approx(-2 / 3, abs=1e-5)
    assert torch.equal(plan[0, 7:, 0], torch.zeros(5)) and torch.equal(plan[2], torch.zeros(12, 2))
    assert plan[1, 0, 0] == 1.0 and plan[1, 1, 0] == pytest.approx(0.5, abs=1e-5)
    direction = torch.sign(speed_from_observation(obs))[:, None]
    for car, tolerance in ((CarDynamics(drag=0.0), 1e-4), (CarDynamics(), 0.1)):
        model, states, x = KinematicBicycleModel(car), [], obs
        for t in range(plan.shape[1]):
            x = model(x, plan[:, t])
            states.append(x)
        speed = speed_from_observation(torch.stack(states, 1))
        assert speed[:, -1].abs().max() < tolerance
        assert (speed * direction >= -tolerance).all()
    with pytest.raises(ValueError, match="horizon"):
        brake.plan(obs, 0)


def test_a_boxed_in_planner_brakes_to_a_stop_where_that_is_safe():
    """A car running at a wall: every sampled candidate of a small population crashes within the
    horizon, braking does not. With ``stop_when_boxed`` the planner scores the stop too, acts on
    it and has a safe plan; without, it acts on a crashing one. Far from the wall both plan alike."""
    wall = torch.tensor([[[3.5, 0.0, 0.2, 6.0, 1.0, 0.0]]])
    td = TensorDict({"observation": state(speed=2.0)[None], "desired_goal": state(x=12.0)[None],
                     "obstacles": wall, "obstacles_mask": torch.ones(1, 1, dtype=torch.bool)}, [1])
    cost = CostConfig(cost_to_go_weight=0.0)
    config = CEMConfig(horizon=20, population=6, top_k=2, iterations=1, init_std=0.3, return_best=True, seed=3)
    stopping = CEMConfig(**{**config.__dict__, "stop_when_boxed": True})
    plain = CEMPlanner(KinematicBicycleModel(), config, cost)(td.clone())
    assert plain["planner_no_safe_plan"].all()
    out = CEMPlanner(KinematicBicycleModel(), stopping, cost)(td.clone())
    assert not out["planner_no_safe_plan"].any() and out["action"].reshape(-1).tolist() == [-1.0, 0.0]
    far = td.clone().set("obstacles", wall + torch.tensor([40.0, 0, 0, 0, 0, 0]))
    a, b = (CEMPlanner(KinematicBicycleModel(), c, cost)(far.clone()) for c in (config, stopping))
    assert torch.equal(a["plan"], b["plan"]) and not a["planner_no_safe_plan"].any()
    with pytest.raises(ValueError, match="stop_when_boxed needs return_best"):
        CEMConfig(stop_when_boxed=True)
