"""Planner latency per decision, measured in one run on one machine.

Rows, all at equal settings (population N, horizon H, iterations I, ensemble size K, one env):

* floor     -- only the model forwards a planner must make: I rollouts of H chained calls
  (the first on the shared [N, 6] start, then [K, N, 6] states);
* ours      -- ``CEMPlanner`` with the ``WorstCase`` objective (K > 1) / ``Nominal`` (K = 1) on an open road;
* ours+obst -- the same with the obstacles of a parking lot (walls + parked cars);
* torchrl   -- TorchRL's ``CEMPlanner`` on a ``ModelBasedEnvBase`` running the same ensemble
  (per-step min over members as its reward: TorchRL cannot express the whole-trajectory min,
  but the model work is identical);
* loop      -- a plain-loop, notebook-style CEM (Python loop over members and steps).

Then ``ensemble+robust``, the main job's default until 0.6 (``CEMPlanner(objective=WorstCase())`` + ``CEMConfig.improved()``, K=5 ResidualModel
ensemble, parking-lot obstacles). ``--quality`` adds success rates of the notebook CEM vs the
improved CEM on fixed ParkingEnv episodes (oracle bicycle model).

    python benchmarks/planner_latency.py                    # issue settings: K5 N400 H25 I5
    python benchmarks/planner_latency.py --quality --episodes 20
    python benchmarks/planner_latency.py --adaptive-only --threads 1   # robust-adaptive rows
    python benchmarks/planner_latency.py --compile --threads 1         # eager vs torch.compile

``--adaptive`` adds the robust-adaptive planner (issue 13) on one ParkingEnv lot at the main
job's CEM settings (``CEMConfig.improved()``): per model-set size K (``AdaptiveCarSet`` kinds),
the online update alone (``observe``), building the model set, the model floor (I rollouts of
H chained grey-box calls on [K, N, 6]) and the whole decision (update + planning with the
``SafeNominal`` objective): the episode's ``planning_ms`` after 5 warm-up decisions, and the
same decision timed interleaved with ``ensemble+robust``'s planner (0.6's main job: K=5 worst
case CEM) on the same lot state, whose ratio survives a loaded machine; and the cost of one
cost-to-go rebuild for a learned turning circle (``adapt_cost_to_go``), which the decision
that rebuilds pays on top (the episode's max).

``--compile`` times each planner (nominal CEM, ``ensemble+robust``'s worst case, DROP, the
robust-adaptive planner with its online update, at the main job's settings, and again with
members that follow the estimate's plan (``.../staged/tracking``'s feedback) and with the
footprint also checked half-way through each step (``.../own-noise/mid-step``), that with
members the data does not refute (``.../mid-step/consistent-members``; again with its crash
test eager, as the compiled path had it before 0.25), and that with the
footprint grown with speed by the lot's own one-step error (``.../step-margin``, 0.22, not
adopted; on these clean lots the residuals stay at the offline scale, so it plans as
``/consistent-members`` and pays only the gate), the interval
planner, whose boxes are not compiled) eager and compiled (``planning.compiled``: rollouts and
scores), interleaved on the same real lots, for one lot and 10 side by side, beside the eager
and compiled model floors (the 0.6 ensemble's and the robust-adaptive planner's grey-box set's,
whose ratio to that planner is printed); the first compiled call's time (the compile) is
reported apart.
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch
from tensordict import TensorDict
from torch import nn

from torchrl_park.planning.cem import CEMConfig, CEMPlanner
from torchrl_park.planning.compiled import eager_step
from torchrl_park.planning.cost import CostConfig, goal_reward
from torchrl_park.planning.objectives import Nominal, WorstCase


class StandInMLPEnsemble(nn.Module):
    """K independent 64-wide MLPs evaluated with batched matmuls (used with ``--model mlp``)."""

    def __init__(self, members: int, hidden: int = 64, seed: int = 0):
        super().__init__()
        gen = torch.Generator().manual_seed(seed)
        self.num_members = members
        self.w1 = nn.Parameter(torch.randn(members, 8, hidden, generator=gen) * 0.3)
        self.b1 = nn.Parameter(torch.zeros(members, 1, hidden))
        self.w2 = nn.Parameter(torch.randn(members, hidden, hidden, generator=gen) * 0.1)
        self.b2 = nn.Parameter(torch.zeros(members, 1, hidden))
        self.w3 = nn.Parameter(torch.randn(members, hidden, 6, generator=gen) * 0.01)

    def forward(self, obs, act):
        if obs.dim() == act.dim():
            obs = obs.expand(self.num_members, *obs.shape)
        act = act.expand(self.num_members, *act.shape)
        x = torch.cat([obs, act], -1)
        h = torch.relu(torch.baddbmm(self.b1, x, self.w1))
        h = torch.relu(torch.baddbmm(self.b2, h, self.w2))
        return obs + torch.bmm(h, self.w3)


def make_model(kind: str, members: int) -> nn.Module:
    if kind == "mlp":
        return StandInMLPEnsemble(members)
    from torchrl_park.models.ensemble import make_ensemble
    from torchrl_park.models.world_models import ResidualModel

    ensemble = make_ensemble(ResidualModel, members, hidden_size=64, num_blocks=2)
    # Latency only, no training: a damped output layer keeps the untrained members' predicted
    # changes small, so rollouts stay finite and near the start (an untrained net drifts off to
    # NaN within a horizon, which would make the collision rows meaningless).
    with torch.no_grad():
        for name, value in ensemble.named_parameters():
            if "output_layer" in name:
                value.mul_(0.05)
    return ensemble


def parking_obstacles(count: int = 12) -> tuple[torch.Tensor, torch.Tensor]:
    """Four walls of a 40 x 30 m lot plus a row of parked cars."""
    rows = [[0.0, 15.0, 20.0, 0.1, 1.0, 0.0], [0.0, -15.0, 20.0, 0.1, 1.0, 0.0],
            [20.0, 0.0, 15.0, 0.1, 0.0, 1.0], [-20.0, 0.0, 15.0, 0.1, 0.0, 1.0]]
    for i in range(count - 4):
        rows.append([-14.0 + 3.0 * i, 10.0, 2.35, 0.95, 0.0, 1.0])
    obstacles = torch.tensor(rows)[None]
    return obstacles, torch.ones(obstacles.shape[:2], dtype=torch.bool)


def inputs(with_obstacles: bool) -> TensorDict:
    data = {"observation": torch.tensor([[0.0, 0.0, 1.0, 0.0, 1.0, 0.0]]),
            "desired_goal": torch.tensor([[5.0, 8.0, 0.0, 0.0, 0.0, 1.0]])}
    if with_obstacles:
        data["obstacles"], data["obstacles_mask"] = parking_obstacles()
    return TensorDict(data, [1])


def timed_rows(fns: dict, repeats: int) -> dict[str, tuple[float, float]]:
    """``{name: (min ms, median ms)}``, the rows measured round-robin after one warm-up each.

    Interleaving means a burst of load from another process hits every row alike, and the
    minimum is the least-disturbed estimate on a shared machine (ratios use the minimum).
    """
    samples = {name: [] for name in fns}
    for fn in fns.values():
        fn()
    for _ in range(repeats):
        for name, fn in fns.items():
            start = time.perf_counter()
            fn()
            samples[name].append((time.perf_counter() - start) * 1e3)
    return {name: (min(v), statistics.median(v)) for name, v in samples.items()}


def floor_fn(model, members, n, h, iters, step=None):
    """The model work alone: I rollouts of H chained forwards, shared start then [K, N, 6] states;
    ``step(model, state, action)``: how each forward is made (default: eager), or, where the
    step has a whole-horizon call for the model (``step.rollout``, as the planners' rollouts
    use it), one call per rollout."""
    start = torch.zeros(n, 6)
    start[..., 4] = 1.0
    actions = torch.rand(h, n, 2) * 2 - 1
    step = step or eager_step
    whole = getattr(step, "rollout", None)

    def run():
        with torch.inference_mode():
            for _ in range(iters):
                if whole is not None and whole(model, start, actions) is not None:
                    continue
                state = start
                for t in range(h):
                    state = step(model, state, actions[t])
    return run


def loop_cem_fn(member_models, n, h, iters, top_k, cost):
    """Notebook-style CEM: Python loops over iterations, members and steps."""
    obs = inputs(False)["observation"][0]
    goal = inputs(False)["desired_goal"][0]

    def run():
        with torch.inference_mode():
            mean, std = torch.zeros(h, 1, 2), torch.ones(h, 1, 2)
            for _ in range(iters):
                actions = torch.normal(mean.repeat(1, n, 1), std.repeat(1, n, 1)).clamp(-1, 1)
                returns = []
                for model in member_models:
                    states = obs.expand(n, 6)
                    total = torch.zeros(n)
                    for t in range(h):
                        states = model(states, actions[t])
                        total = total + goal_reward(states, goal, cost)
                    returns.append(total)
                returns = torch.stack(returns).amin(0)
                best = returns.topk(top_k).indices
                mean = actions[:, best].mean(1, keepdim=True)
                std = actions[:, best].std(1, unbiased=False, keepdim=True)
            return mean[0, 0]
    return run


def torchrl_cem_fn(model, members, n, h, iters, top_k, cost):
    from tensordict.nn import TensorDictModule
    from torchrl.data import Bounded, Composite, Unbounded
    from torchrl.envs.model_based import ModelBasedEnvBase
    from torchrl.modules import WorldModelWrapper
    from torchrl.modules.planners import CEMPlanner as TorchRLCEMPlanner

    class MemberStep(nn.Module):
        def forward(self, observation, action):  # [N, K, 6], [N, 2] -> [N, K, 6]
            return model(observation.movedim(-2, 0), action).movedim(0, -2)

    class WorstStepReward(nn.Module):
        def forward(self, observation, desired_goal):
            return goal_reward(observation, desired_goal.unsqueeze(-2), cost).amin(-1, keepdim=True)

    class EnsembleEnv(ModelBasedEnvBase):
        def __init__(self, world_model):
            super().__init__(world_model)
            self.observation_spec = Composite(observation=Unbounded((members, 6)), desired_goal=Unbounded((6,)))
            self.state_spec = self.observation_spec.clone()
            self.action_spec = Bounded(-1.0, 1.0, (2,))
            self.reward_spec = Unbounded((1,))

        def _reset(self, tensordict):
            return tensordict.select("observation", "desired_goal").clone()

    env = EnsembleEnv(WorldModelWrapper(
        TensorDictModule(MemberStep(), in_keys=["observation", "action"], out_keys=["observation"]),
        TensorDictModule(WorstStepReward(), in_keys=["observation", "desired_goal"], out_keys=["reward"]),
    ))
    planner = TorchRLCEMPlanner(env, planning_horizon=h, optim_steps=iters, num_candidates=n, top_k=top_k)
    data = inputs(False)
    td = TensorDict({"observation": data["observation"][0].expand(members, 6).clone(),
                     "desired_goal": data["desired_goal"][0]}, [])

    def run():
        with torch.inference_mode():
            planner(td.clone())
    return run


def latency(args) -> None:
    torch.manual_seed(0)
    k, n, h, iters, top_k = args.members, args.population, args.horizon, args.iterations, args.top_k
    model = make_model(args.model, k)
    cost = CostConfig()
    config = CEMConfig(horizon=h, population=n, top_k=top_k, iterations=iters)
    ours = CEMPlanner(model, config, cost, objective=WorstCase() if k > 1 else Nominal())
    open_road, lot = inputs(False), inputs(True)
    fns = {
        "floor": floor_fn(model, k, n, h, iters),
        "ours": lambda: ours(open_road.clone()),
        "ours+obst": lambda: ours(lot.clone()),
        "torchrl": torchrl_cem_fn(model, k, n, h, iters, top_k, cost),
    }
    if args.model == "residual":
        fns["loop"] = loop_cem_fn([model.member(i) for i in range(k)], n, h, iters, top_k, cost)
    main_job = CEMPlanner(make_model(args.model, 5), CEMConfig.improved(), cost, objective=WorstCase())
    fns["main job"] = lambda: main_job(lot.clone())
    rows = timed_rows(fns, args.repeats)
    best = {name: v[0] for name, v in rows.items()}
    print(f"settings: K={k} N={n} H={h} I={iters} top_k={top_k} model={args.model} "
          f"threads={torch.get_num_threads()} ({args.repeats} interleaved repeats)")
    for name, (low, median) in rows.items():
        print(f"  {name:10s} min {low:8.1f} ms/decision   median {median:8.1f}")
    print(f"  ratio ours/floor       = {best['ours'] / best['floor']:.2f}  (target <= 1.25)")
    print(f"  ratio ours+obst/floor  = {best['ours+obst'] / best['floor']:.2f}")
    print(f"  ratio torchrl/ours     = {best['torchrl'] / best['ours']:.2f}  (target >= 1.5)")
    if "loop" in best:
        print(f"  ratio loop/ours        = {best['loop'] / best['ours']:.2f}")
    collision_cost_rows(k, n, h, args.repeats)
    cfg = main_job.config
    print(f"ensemble+robust (the main job until 0.6): worst-case CEM K=5 N={cfg.population} H={cfg.horizon} I={cfg.iterations} "
          f"with obstacles: {best['main job']:.1f} ms/decision (target <= 100)")


def collision_cost_rows(k: int, n: int, h: int, repeats: int) -> None:
    """Cost of scoring one iteration's [K, N, H] predicted states on realistic (bicycle) motion,
    with and without the lot's obstacles (culling + broad phase + exact test included)."""
    from torchrl_park.envs.dynamics import CarDynamics
    from torchrl_park.models.bicycle import KinematicBicycleModel
    from torchrl_park.planning.cost import cull_obstacles, footprint_reach, trajectory_return
    from torchrl_park.planning.rollout import centre_region, rollout_members

    gen = torch.Generator().manual_seed(0)
    members = [CarDynamics(steering_gain=0.8 + 0.1 * i) for i in range(k)]
    states = torch.stack([
        rollout_members(KinematicBicycleModel(d), inputs(False)["observation"] * torch.tensor([1, 1, 2.5, 1, 1, 1]),
                        torch.rand(1, n, h, 2, generator=gen) * 2 - 1)[0]
        for d in members
    ])
    goal = inputs(False)["desired_goal"][:, None]
    obstacles, mask = parking_obstacles()
    cost = CostConfig()

    def with_obstacles():
        kept, kept_mask = cull_obstacles(*centre_region(states[..., :2], (0, 2, 3)), footprint_reach(cost), obstacles, mask)
        return trajectory_return(states, goal, None if kept is None else kept[:, None],
                                 None if kept_mask is None else kept_mask[:, None], cost)

    rows = timed_rows({"free": lambda: trajectory_return(states, goal, None, None, cost),
                       "lot": with_obstacles}, repeats)
    print(f"  scoring one iteration on bicycle motion (K={k} N={n} H={h}, 12 obstacles): "
          f"free {rows['free'][0]:.2f} ms, with obstacles {rows['lot'][0]:.2f} ms")


def quality(args) -> None:
    """Success rate of notebook vs improved CEM on the same fixed episodes (oracle bicycle)."""
    from tqdm import tqdm

    from torchrl_park.envs.parking import ParkingEnv
    from torchrl_park.models.bicycle import KinematicBicycleModel

    model = KinematicBicycleModel()
    print(f"quality: scenario={args.scenario} episodes={args.episodes} max_steps={args.max_steps} (oracle model)")
    for population in args.populations:
        for name, preset in (("notebook", CEMConfig.notebook), ("improved", CEMConfig.improved)):
            config = preset(population=population, top_k=max(2, population // 10))
            planner = CEMPlanner(model, config)
            successes = 0
            for episode in tqdm(range(args.episodes), desc=f"{name} N={population}", leave=False):
                env = ParkingEnv(scenario=args.scenario, seed=1000 + episode)
                planner.reset(seed=episode)
                rollout = env.rollout(args.max_steps, policy=planner)
                successes += int(rollout["next", "is_success"].any())
                env.close()
            print(f"  {name:8s} N={population:4d}: success {successes}/{args.episodes}")


ADAPTIVE_SETS = (("centre", 1), ("axes", 1), ("axes", 2), ("axes", 3), ("vertices", 7))
"""(kind, num_axes) of the robust-adaptive rows: K = 1, 3, 5, 7, 15 members."""


def adaptive_latency(args) -> None:
    """Robust-adaptive planner rows (see the module docstring)."""
    from torchrl_park.envs.dynamics import CarDynamics
    from torchrl_park.envs.registry import env_spec
    from torchrl_park.evaluation.adaptive_methods import (
        FILTER_STATE,
        ONLINE_NOISE,
        PHYSICAL_MEMBERS,
        PRIOR_WEIGHT,
        greybox_config,
    )
    from torchrl_park.evaluation.episodes import TUNING_SEED_BASE, evaluate_policy
    from torchrl_park.evaluation.mismatch import unknown_car
    from torchrl_park.models.greybox import dataset_from_rollouts, fit_greybox, simulate_free_motion
    from torchrl_park.planning.adaptive import AdaptiveCarSet
    from torchrl_park.planning.fallback import BrakePolicy
    from torchrl_park.planning.robust_adaptive import RobustAdaptivePlanner

    spec = env_spec(args.scenario)
    gen = torch.Generator().manual_seed(0)
    actions = (torch.rand(40, 17, 2, generator=gen, dtype=torch.float64) * 2 - 1).repeat_interleave(3, 1)[:, :50]
    obs = simulate_free_motion(CarDynamics(), torch.zeros(40, 3, dtype=torch.float64), actions)
    fit = fit_greybox(dataset_from_rollouts(obs, actions), greybox_config(spec))
    cfg = CEMConfig.improved()
    n, h, iters = cfg.population, cfg.horizon, cfg.iterations
    print(f"robust-adaptive (SafeNominal) on one {args.scenario} lot, unknown car, N={n} H={h} I={iters}, "
          f"threads={torch.get_num_threads()}")
    fallback = BrakePolicy.to_stop(spec.dynamics.max_acceleration, spec.dt)
    # The main job's planner (ensemble+robust: K=5 ResidualModel ensemble, WorstCase) as the reference.
    reference = CEMPlanner(make_model("residual", 5), cfg, CostConfig.for_env(spec), objective=WorstCase(),
                           fallback=fallback)
    for kind, axes in ADAPTIVE_SETS:
        # adaptive+robust's set: noise scales estimated online, the state filter on
        online = AdaptiveCarSet(fit, 1, prior_weight=PRIOR_WEIGHT, kind=kind, num_axes=min(axes, 7), recentre=True,
                                online_noise=ONLINE_NOISE, filter_state=FILTER_STATE,
                                physical_members=PHYSICAL_MEMBERS)
        for t in range(20):  # a set that has seen 2 s of data
            online.observe(obs[:1, t], actions[:1, t], obs[:1, t + 1])
        model = online.model_set()
        k = model.num_members
        rows = timed_rows({
            "observe": lambda online=online: online.observe(obs[:1, 20], actions[:1, 20], obs[:1, 21]),
            "model_set": online.model_set,
            "floor": floor_fn(model, k, n, h, iters),
        }, args.repeats)
        planner = RobustAdaptivePlanner(fit, cfg, CostConfig.for_env(spec), prior_weight=PRIOR_WEIGHT, kind=kind,
                                        num_axes=min(axes, 7), fallback=fallback)
        _, rollouts = evaluate_policy(spec.factory(unknown_car(), seed=TUNING_SEED_BASE), planner, 1,
                                      TUNING_SEED_BASE, max_steps=5 + args.adaptive_decisions, progress=False)
        ms = rollouts[0]["planning_ms"].reshape(-1)[5:].tolist()
        decision = (min(ms), statistics.median(ms)) if ms else (float("nan"), float("nan"))
        # The same decision interleaved with the main job's planner on the same lot state (a
        # shared machine's load hits both alike): the ratio is the comparable number.
        state = rollouts[0][-1].exclude("next").clone()
        planner(state.clone())
        pair = timed_rows({"adaptive": lambda p=planner, s=state: p(s.clone()),
                           "main job": lambda s=state: reference(s.clone())}, args.repeats)
        rebuild = lattice_rebuild_fn(planner, state)
        print(f"  K={k:2d} ({kind}{'' if kind != 'axes' else f' x{axes}'}): observe {rows['observe'][0]:.2f} ms, "
              f"model_set {rows['model_set'][0]:.2f} ms, floor {rows['floor'][0]:.1f} ms, "
              f"decision (update + plan) in the episode min {decision[0]:.1f} / median {decision[1]:.1f} / "
              f"max {max(ms) if ms else float('nan'):.1f} ms over {len(ms)} decisions "
              f"({planner.cost_to_go.recomputed} lattice builds in the episode, the first included); interleaved: "
              f"{pair['adaptive'][0]:.1f} ms vs ensemble+robust {pair['main job'][0]:.1f} ms "
              f"(ratio {pair['adaptive'][0] / pair['main job'][0]:.2f}; target <= 100 ms)")
        if rebuild is not None:
            built = timed_rows({"lattice": rebuild}, max(1, args.repeats // 3))
            print(f"    one lattice rebuild for a learned turning circle (one row, adapt_cost_to_go): "
                  f"{built['lattice'][0]:.0f} ms (a decision that rebuilds pays it on top)")


def _eager_crash_test(planner):
    """``planner`` with the safe-nominal crash test eager (``objectives.member_crashes``), as
    the compiled path had it before 0.25."""
    from torchrl_park.planning.objectives import member_crashes

    planner.member_crashes = member_crashes
    return planner


def compiled_latency(args) -> None:
    """Eager vs compiled rollouts (``planning.compiled``), per planner, on real ParkingEnv lots."""
    from torchrl_park.envs.dynamics import CarDynamics
    from torchrl_park.envs.registry import NOMINAL, env_spec
    from torchrl_park.evaluation.adaptive_methods import (
        DELTA,
        HALF_RADIUS,
        MID_STEP_CHECKS,
        NOISY_SPEED_LIMIT,
        NUM_AXES,
        PRIOR_WEIGHT,
        SET_KIND,
        STEP_NOISE_SIGMAS,
        TRACKING_GAINS,
        greybox_config,
    )
    from torchrl_park.evaluation.episodes import TUNING_SEED_BASE
    from torchrl_park.models.ensemble import make_ensemble
    from torchrl_park.models.greybox import (
        GreyBoxModelSet,
        dataset_from_rollouts,
        fit_greybox,
        simulate_free_motion,
    )
    from torchrl_park.models.world_models import PriorResidualModel
    from torchrl_park.planning.compiled import step_function
    from torchrl_park.planning.factory import default_cem, default_drop, make_planner
    from torchrl_park.planning.fallback import BrakePolicy
    from torchrl_park.planning.objectives import SafeNominal
    from torchrl_park.planning.robust_adaptive import RobustAdaptivePlanner
    from torchrl_park.planning.rollout import IntervalConfig

    spec = env_spec(args.scenario)
    cost, fallback = CostConfig.for_env(spec), BrakePolicy.to_stop(spec.dynamics.max_acceleration, spec.dt)
    gen = torch.Generator().manual_seed(0)
    actions = (torch.rand(40, 17, 2, generator=gen, dtype=torch.float64) * 2 - 1).repeat_interleave(3, 1)[:, :50]
    obs = simulate_free_motion(CarDynamics(), torch.zeros(40, 3, dtype=torch.float64), actions)
    fit = fit_greybox(dataset_from_rollouts(obs, actions), greybox_config(spec))

    def ensemble(k):  # the main job's model kind (untrained: latency does not depend on the weights)
        return make_ensemble(PriorResidualModel, k, dt=spec.dt, substeps=int(spec.config.physics_substeps)).eval()

    def robust_adaptive(c, **options):  # the catalogue's adaptive+robust/half-radius settings
        return RobustAdaptivePlanner(
            fit, CEMConfig.improved(), cost, delta=DELTA, prior_weight=PRIOR_WEIGHT, kind=SET_KIND,
            num_axes=NUM_AXES, radius_scale=HALF_RADIUS, noisy_speed_limit=NOISY_SPEED_LIMIT, fallback=fallback,
            compile=c, **options)

    planners = {  # name -> factory(compile)
        "cem (nominal, K=1)": lambda c: make_planner("cem", ensemble(1).member(0), cem=default_cem("cem", dt=spec.dt),
                                                     cost=cost, fallback=fallback, compile=c),
        "robust (0.6 main job, K=5)": lambda c: make_planner(
            "robust", ensemble(5), cem=default_cem("robust", dt=spec.dt), cost=cost, fallback=fallback, compile=c),
        "drop (K=5)": lambda c: make_planner("drop", ensemble(5), drop=default_drop(spec.dt), cost=cost,
                                             fallback=fallback, compile=c),
        # the main job's planner on clean observations
        "robust-adaptive (K=5, update incl.)": robust_adaptive,
        # the same with members that follow the estimate's plan (.../staged/tracking's feedback)
        "robust-adaptive tracking (K=5)": lambda c: robust_adaptive(c, tracking=TRACKING_GAINS),
        # the same with each footprint also checked half-way through a step (.../own-noise/mid-step)
        "robust-adaptive mid-step (K=5)": lambda c: robust_adaptive(
            c, objective=SafeNominal(collision_substeps=MID_STEP_CHECKS)),
        # the same with members the data does not refute (.../mid-step/consistent-members)
        "robust-adaptive mid-step consistent (K=5)": lambda c: robust_adaptive(
            c, objective=SafeNominal(collision_substeps=MID_STEP_CHECKS), lag_profile=True, metric_projection=True),
        # the same with 0.24's compiled path: its crash test eager (0.25 compiles it; the same plans)
        "robust-adaptive mid-step consistent, 0.24's eager crash test": lambda c: _eager_crash_test(robust_adaptive(
            c, objective=SafeNominal(collision_substeps=MID_STEP_CHECKS), lag_profile=True, metric_projection=True)),
        # the same with the footprint grown with speed by the lot's own one-step error (.../step-margin,
        # 0.22, not adopted; on these clean lots its residuals stay at the offline scale)
        "robust-adaptive step-margin (K=5)": lambda c: robust_adaptive(
            c, objective=SafeNominal(collision_substeps=MID_STEP_CHECKS), lag_profile=True, metric_projection=True,
            step_noise_margin=STEP_NOISE_SIGMAS),
        "interval (K=5; boxes not compiled)": lambda c: make_planner(
            "interval", ensemble(5), cem=default_cem("interval", dt=spec.dt), cost=cost,
            interval=IntervalConfig(state_epsilon=0.01), fallback=fallback, compile=c),
    }
    cfg = CEMConfig.improved()
    print(f"compiled vs eager rollouts on {args.scenario} lots (N={cfg.population} H={cfg.horizon} "
          f"I={cfg.iterations}), threads={torch.get_num_threads()}, {args.repeats} interleaved repeats")
    model = ensemble(5)

    def floor_row(lots, label, model_set) -> float:
        """Eager vs compiled model floor of one model set; prints the row, returns the compiled ms."""
        n = lots * cfg.population
        floors = {"eager": floor_fn(model_set, 5, n, cfg.horizon, cfg.iterations),
                  "compiled": floor_fn(model_set, 5, n, cfg.horizon, cfg.iterations, step=step_function(True))}
        start = time.perf_counter()
        floors["compiled"]()
        compile_s = time.perf_counter() - start
        rows = timed_rows(floors, args.repeats)
        name = f"model floor ({label})"
        print(f"  {lots:2d} lot(s) {name:36s} eager {rows['eager'][0]:7.1f} ms  compiled "
              f"{rows['compiled'][0]:7.1f} ms  (x{rows['eager'][0] / rows['compiled'][0]:.2f}; first call {compile_s:.1f} s)")
        return rows["compiled"][0]

    for lots in args.lots:
        floor_row(lots, "K=5 0.6 ensemble", model)
        # the robust-adaptive planner's floor: its 5-member grey-box set (the prior's car, spread)
        spread = 1.0 + 0.05 * torch.arange(5, dtype=torch.float64)[:, None, None]
        cars = GreyBoxModelSet(fit.theta.reshape(1, 1, -1).expand(5, lots, -1) * spread, greybox_config(spec))
        floor = floor_row(lots, "K=5 grey-box set", cars)
        state = spec.factory(NOMINAL, seed=TUNING_SEED_BASE, batch_size=lots if lots > 1 else 0)().reset()
        for name, make in planners.items():
            eager, compiled = make(False), make(True)
            eager(state.clone())
            start = time.perf_counter()
            compiled(state.clone())  # the first call compiles (once per model class and process)
            first = time.perf_counter() - start
            pair = timed_rows({"eager": lambda p=eager, s=state: p(s.clone()),
                               "compiled": lambda p=compiled, s=state: p(s.clone())}, args.repeats)
            versus = (f"; {pair['compiled'][0] / floor:.2f}x the compiled grey-box floor, median "
                      f"{pair['compiled'][1]:.1f} ms" if name.startswith("robust-adaptive") else "")
            print(f"  {lots:2d} lot(s) {name:36s} eager {pair['eager'][0]:7.1f} ms  compiled "
                  f"{pair['compiled'][0]:7.1f} ms  (x{pair['eager'][0] / pair['compiled'][0]:.2f}; "
                  f"first compiled call {first:.1f} s{versus})")


def lattice_rebuild_fn(planner, state):
    """A callable rebuilding the lot's cost-to-go table for another lattice car on every call
    (what ``adapt_cost_to_go`` does when the estimate's turning circle moves), or None."""
    from torchrl_park import contract as K

    ctg = planner.cost_to_go
    if ctg is None or ctg.wheelbase is None:
        return None
    goal, obstacles = state[K.DESIRED_GOAL].reshape(1, 6).double(), state[K.OBSTACLES].reshape(1, -1, 6).double()
    mask, slot = state[K.OBSTACLES_MASK].reshape(1, -1), state.get(K.GOAL_SLOT).reshape(1, 6).double()
    cars = [ctg.wheelbase.clone() * 1.1, ctg.wheelbase.clone()]

    def run():
        cars.reverse()
        ctg.update(goal.to(ctg.dtype), obstacles.to(ctg.dtype), mask, slot.to(ctg.dtype), wheelbase=cars[0])

    return run


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--members", type=int, default=5)
    parser.add_argument("--population", type=int, default=400)
    parser.add_argument("--horizon", type=int, default=25)
    parser.add_argument("--iterations", type=int, default=5)
    parser.add_argument("--top-k", type=int, default=40)
    parser.add_argument("--model", choices=["residual", "mlp"], default="residual")
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--threads", type=int, default=None, help="torch intra-op threads (default: torch's choice)")
    parser.add_argument("--quality", action="store_true", help="also run the ParkingEnv success-rate comparison")
    parser.add_argument("--quality-only", action="store_true", help="skip the latency rows")
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--max-steps", type=int, default=150)
    parser.add_argument("--populations", type=int, nargs="+", default=[50, 100, 400])
    parser.add_argument("--scenario", default="perpendicular")
    parser.add_argument("--adaptive", action="store_true", help="also run the robust-adaptive planner rows")
    parser.add_argument("--adaptive-only", action="store_true", help="only the robust-adaptive planner rows")
    parser.add_argument("--adaptive-decisions", type=int, default=30, help="decisions timed per set size")
    parser.add_argument("--compile", action="store_true",
                        help="only the eager vs compiled rows (planning.compiled), per planner")
    parser.add_argument("--lots", type=int, nargs="+", default=[1, 10], help="lots side by side (--compile)")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.compile:
        compiled_latency(args)
        return
    if args.adaptive_only:
        adaptive_latency(args)
        return
    if not args.quality_only:
        latency(args)
    if args.adaptive:
        adaptive_latency(args)
    if args.quality or args.quality_only:
        quality(args)


if __name__ == "__main__":
    main()
