"""The cross-entropy method (CEM) planner: one optimiser, an explicit objective.

``CEMConfig.notebook()`` is the highway-env notebook's ``cem_planner``; ``CEMConfig.improved()``
adds a warm start from the shifted previous plan, a std floor, momentum, coloured noise (iCEM,
Pinneri et al. 2020), kept elites and a longer horizon. What a candidate is worth is the
objective's business (:mod:`torchrl_park.planning.objectives`).

Warm start (improved CEM): the shifted previous plan of each env-batch element is the next
initial mean. It is dropped for an element when a new episode is detected (``is_init`` set,
``step_count == 0``, a ``desired_goal`` different from the previous call's, or a batch-shape
change); ``reset()`` drops all of it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import torch
from torch import nn

from torchrl_park import contract as K
from torchrl_park.planning.base import PlannerBase
from torchrl_park.planning.cost import CostConfig
from torchrl_park.planning.fallback import BrakePolicy
from torchrl_park.planning.objectives import Nominal, Objective


@dataclass(frozen=True)
class CEMConfig:
    """Cross-entropy method settings. ``notebook()`` is the highway-env baseline, ``improved()`` ours."""

    horizon: int = 10
    """Predicted steps per candidate (H)."""
    population: int = 100
    """Candidates sampled per iteration (N)."""
    top_k: int = 10
    """Elites refitted per iteration; >= 2 so the elite std is defined."""
    iterations: int = 5
    """Sample-score-refit rounds per decision."""
    init_std: float = 1.0
    """Std of the sampling distribution at an episode start (mean 0)."""
    min_std: float = 0.0
    """Floor on the std after each refit (keeps exploring; 0 = none, as in the notebook)."""
    momentum: float = 0.0
    """Weight of the old mean/std in each refit (0 = replace, as in the notebook)."""
    warm_start: bool = False
    """Start from the previous plan shifted by one step instead of mean 0."""
    warm_start_std: float = 0.5
    """Initial std when warm-started."""
    noise_beta: float = 0.0
    """Power-law exponent of the sampling noise over time (iCEM; 0 = white, 2 = smooth)."""
    action_repeat: int = 1
    """Each sampled noise value is held for this many steps (coarser, smoother search)."""
    keep_elites: bool = False
    """Re-inject the current mean and best-so-far plan as candidates each iteration (iCEM)."""
    return_best: bool = False
    """Act on the best candidate seen (True) or on the final mean (False, notebook)."""
    stop_when_boxed: bool = False
    """Where every candidate scored crashes, score the fallback's brake-to-stop sequence too
    (``BrakePolicy.plan``) and act on it if it scores better (no crash, or a later one). Why:
    near an obstacle the sampled candidates may all crash while braking would not (a car with
    weak brakes or noisy actuators on a 5 cm margin); the least bad sampled plan then drives on.
    Only boxed-in rows are touched: elsewhere the plans are those without it. Needs
    ``return_best`` (the stop replaces the best candidate, not the mean)."""
    seed: int = 0
    """Seed of the planner's own generator (same seed, same actions)."""

    def __post_init__(self):
        for name in ("horizon", "population", "iterations", "action_repeat"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"CEMConfig.{name} must be >= 1, got {getattr(self, name)}")
        if self.top_k < 2:
            raise ValueError(
                f"CEMConfig.top_k must be >= 2 (the std of a single elite is undefined / zero), got {self.top_k}"
            )
        if self.top_k > self.population:
            raise ValueError(f"CEMConfig.top_k ({self.top_k}) must be <= population ({self.population})")
        if self.stop_when_boxed and not self.return_best:
            raise ValueError("CEMConfig.stop_when_boxed needs return_best=True (the stop replaces the best "
                             "candidate the planner acts on)")
        if not 0.0 <= self.momentum < 1.0:
            raise ValueError(f"CEMConfig.momentum must be in [0, 1), got {self.momentum}")
        if self.init_std <= 0 or self.warm_start_std <= 0 or self.min_std < 0:
            raise ValueError("CEMConfig.init_std / warm_start_std must be > 0 and min_std >= 0")
        if not math.isfinite(self.noise_beta) or self.noise_beta < 0:
            raise ValueError(f"CEMConfig.noise_beta must be finite and >= 0, got {self.noise_beta}")

    @classmethod
    def notebook(cls, **overrides) -> CEMConfig:
        """highway-env's ``parking_model_based.ipynb`` ``cem_planner``, exactly: 5 action knots
        each held for 5 model steps (``predict_trajectory(..., action_repeat=5)``: 25 predicted
        steps, 5 s on parking-v0), population 100, selection (top_k) 10, iterations 5, N(0, 1)
        restart every decision, elite std with ``unbiased=False``, act on the final mean's first
        action; the notebook scores with the plain goal reward summed undiscounted (the cost's
        business: ``experiment.planning_cost`` with ``cost="goal"``)."""
        return replace(cls(horizon=25, action_repeat=5, population=100, top_k=10, iterations=5), **overrides)

    @classmethod
    def improved(cls, **overrides) -> CEMConfig:
        """Our default: a 4 s look-ahead searched in 0.4 s knots (action repeat 4), warm start,
        std floor, momentum, coloured noise, elites kept, act on the best candidate.

        The long horizon matters more than anything else on ParkingEnv: with a 0.5 s look-ahead
        (5 unheld steps) the car lines up with the slot but stalls beside it (a lateral offset
        is a local minimum of the goal reward over a short horizon)."""
        base = cls(horizon=40, population=100, top_k=10, iterations=3, init_std=1.0,
                   min_std=0.05, momentum=0.1, warm_start=True, warm_start_std=0.5,
                   noise_beta=2.0, action_repeat=4, keep_elites=True, return_best=True)
        return replace(base, **overrides)


def powerlaw_noise(shape: tuple[int, ...], steps: int, beta: float, generator: torch.Generator,
                   device=None, dtype=torch.float32) -> torch.Tensor:
    """Gaussian noise ``[*shape, steps]`` with power spectrum ``1/f^beta``, unit variance (iCEM).

    Same construction as the ``colorednoise`` package used by Pinneri et al. 2020 (shape white
    complex noise in the frequency domain, transform back), normalised by the exact variance.
    """
    if beta == 0:
        return torch.randn(*shape, steps, generator=generator, device=device, dtype=dtype)
    freqs = torch.fft.rfftfreq(steps, device=device, dtype=torch.float64)
    freqs[0] = 1.0 / steps
    scales = freqs.pow(-beta / 2.0)
    # Exact variance of the irfft output (DC and, for even lengths, Nyquist are real, scaled by
    # sqrt 2; every other bin counts twice), so the result has unit variance.
    weight = torch.full_like(scales, 4.0)
    weight[0] = 2.0
    if steps % 2 == 0:
        weight[-1] = 2.0
    sigma = torch.sqrt((weight * scales * scales).sum()) / steps
    real = torch.randn(*shape, freqs.numel(), generator=generator, device=device, dtype=torch.float64)
    imag = torch.randn(*shape, freqs.numel(), generator=generator, device=device, dtype=torch.float64)
    real = real * scales
    imag = imag * scales
    if steps % 2 == 0:
        imag[..., -1] = 0.0
        real[..., -1] = real[..., -1] * math.sqrt(2.0)
    imag[..., 0] = 0.0
    real[..., 0] = real[..., 0] * math.sqrt(2.0)
    noise = torch.fft.irfft(torch.complex(real, imag), n=steps) / sigma
    return noise.to(dtype)



class CEMPlanner(PlannerBase):
    """The cross-entropy method over action sequences, scoring candidates by ``objective``.

    Args:
        model: a world model (``forward(observation [N, 6], action [N, 2]) -> [N, 6]``) or a
            model set (``num_members``; ``[K, N, 6]``).
        config: :class:`CEMConfig` (``notebook()``: the highway-env notebook's; ``improved()``: ours).
        cost: :class:`CostConfig` (reward weights, discount, collision, cost-to-go).
        objective: what is maximised (:mod:`torchrl_park.planning.objectives`); default
            ``Nominal()``: a model set is then planned on by its mean model, not its worst case.
        device: where planning runs.
        fallback: the action when no candidate is finite (default: ParkingEnv's brake-to-stop).
        compile: run the rollouts' per-step model call through ``torch.compile`` (True or a
            backend of ``planning.compiled.COMPILE_BACKENDS``; False: eager). The interval
            objective's boxes stay eager.
    """

    def __init__(self, model: nn.Module, config: CEMConfig | None = None, cost: CostConfig | None = None,
                 objective: Objective | None = None, device="cpu", fallback: BrakePolicy | None = None,
                 compile=False):
        objective = objective or Nominal()
        if not isinstance(objective, Objective):
            raise TypeError(f"objective must be an Objective, got {type(objective).__name__}")
        objective.check_model(model)
        super().__init__(model, cost, device, fallback, compile=compile)
        self.objective = objective
        self.config = config or CEMConfig.improved()
        self._generator = torch.Generator(device=self.device)
        self._generator.manual_seed(self.config.seed)
        self._prev_plan: torch.Tensor | None = None
        self._prev_goal: torch.Tensor | None = None
        self.track_plan_states = False
        """Keep the predicted states of the plan a decision returns (``plan_states``), where the
        objective reports its rollouts (``scored_states``) and ``return_best`` is on: the plan
        is then a candidate already rolled out, so its prediction costs no second rollout."""
        self.plan_states: torch.Tensor | None = None
        self.scored_states: torch.Tensor | None = None

    def reset(self, seed: int | None = None) -> None:
        """Drop every warm start; with ``seed``, also re-seed the sampling generator."""
        self._prev_plan = None
        self._prev_goal = None
        if seed is not None:
            self._generator.manual_seed(int(seed))

    def keep_rows(self, index: torch.Tensor) -> None:
        super().keep_rows(index)
        if self._prev_plan is not None:
            self._prev_plan = self._prev_plan[index.to(self._prev_plan.device)]
            self._prev_goal = self._prev_goal[index.to(self._prev_goal.device)]

    def _initial_distribution(self, obs, goal, new_episode):
        cfg = self.config
        b = obs.shape[0]
        mean = obs.new_zeros(b, cfg.horizon, K.ACTION_DIM)
        std = torch.full_like(mean, cfg.init_std)
        if not cfg.warm_start:
            return mean, std
        prev = self._prev_plan
        if prev is None or prev.shape[0] != b or prev.shape[1] != cfg.horizon:
            return mean, std
        same_goal = (self._prev_goal - goal).abs().amax(-1) <= 1e-6
        keep = (~new_episode.to(obs.device)) & same_goal
        shifted = torch.cat([prev[:, 1:], prev[:, -1:]], dim=1)
        mean = torch.where(keep[:, None, None], shifted, mean)
        std = torch.where(keep[:, None, None], torch.full_like(std, cfg.warm_start_std), std)
        return mean, std

    def _stop_if_better(self, obs, goal, obstacles, mask, best_plan, best_score, best_states):
        """``stop_when_boxed``: the brake-to-stop sequence scored as one more candidate of every
        row; a boxed-in row acts on it where it beats the best (it may not crash at all)."""
        stop = self.fallback.plan(obs, self.config.horizon).to(best_plan.dtype)
        self.scored_states = None
        score = self.objective.score(self, obs, goal, obstacles, mask, stop[:, None])[:, 0]
        take = self._no_safe_plan & (score > best_score)
        best_plan = torch.where(take[:, None, None], stop, best_plan)
        safe = score >= self.cost.crash_threshold(self.config.horizon)
        self._no_safe_plan = self._no_safe_plan & ~(take & safe)
        if best_states is not None and self.scored_states is not None:
            best_states = torch.where(take[None, :, None, None], self.scored_states[:, :, 0], best_states)
        self.scored_states = None
        return best_plan, best_states

    def _noise(self, b: int) -> torch.Tensor:
        cfg = self.config
        knots = -(-cfg.horizon // cfg.action_repeat)
        noise = powerlaw_noise((b, cfg.population, K.ACTION_DIM), knots, cfg.noise_beta,
                               self._generator, device=self.device)
        noise = noise.transpose(-1, -2)  # [B, N, knots, 2]
        if cfg.action_repeat > 1:
            noise = noise.repeat_interleave(cfg.action_repeat, dim=2)[:, :, : cfg.horizon]
        return noise

    def _plan(self, obs, goal, obstacles, mask, new_episode):
        cfg = self.config
        b, h = obs.shape[0], cfg.horizon
        mean, std = self._initial_distribution(obs, goal, new_episode)
        best_plan = mean.clone()
        best_score = obs.new_full((b,), -math.inf)
        idx_shape = (b, cfg.top_k, h, K.ACTION_DIM)
        track = self.track_plan_states and cfg.return_best
        best_states, rows = None, torch.arange(b, device=obs.device)
        self.plan_states = None
        for iteration in range(cfg.iterations):
            noise = self._noise(b).to(obs.dtype)
            actions = (mean[:, None] + std[:, None] * noise).clamp_(-1.0, 1.0)
            if cfg.keep_elites:
                actions[:, 0] = mean.clamp(-1.0, 1.0)
                if iteration > 0:
                    actions[:, 1] = best_plan
            self.scored_states = None
            scores = self.objective.score(self, obs, goal, obstacles, mask, actions)
            scores = torch.where(torch.isnan(scores), torch.full_like(scores, -math.inf), scores)
            top_scores, top_idx = scores.topk(cfg.top_k, dim=1)
            elites = actions.gather(1, top_idx[:, :, None, None].expand(idx_shape))
            improved = top_scores[:, 0] > best_score
            best_plan = torch.where(improved[:, None, None], elites[:, 0], best_plan)
            if track and self.scored_states is not None:
                top_states = self.scored_states[:, rows, top_idx[:, 0]]  # [K', B, H, 6]
                best_states = top_states if best_states is None else torch.where(
                    improved[None, :, None, None], top_states, best_states)
            best_score = torch.where(improved, top_scores[:, 0], best_score)
            finite = torch.isfinite(top_scores)
            if bool(finite.all()):  # the common case: a plain refit (population std, as the notebook)
                elite_mean = elites.mean(1)
                elite_std = elites.std(1, correction=0)
            else:  # refit on the finite elites only; keep the old distribution where none is finite
                weight = finite.to(obs.dtype)[:, :, None, None]
                count = weight.sum(1)
                safe_count = count.clamp_min(1.0)
                elite_mean = (elites * weight).sum(1) / safe_count
                elite_std = torch.sqrt(((elites - elite_mean[:, None]) ** 2 * weight).sum(1) / safe_count)
                any_finite = count > 0
                elite_mean = torch.where(any_finite, elite_mean, mean)
                elite_std = torch.where(any_finite, elite_std, std)
            if cfg.momentum > 0:
                elite_mean = cfg.momentum * mean + (1.0 - cfg.momentum) * elite_mean
                elite_std = cfg.momentum * std + (1.0 - cfg.momentum) * elite_std
            mean = elite_mean
            std = elite_std.clamp_min_(cfg.min_std) if cfg.min_std > 0 else elite_std
        ok = torch.isfinite(best_score)
        if obstacles is not None and self.cost.collision and math.isfinite(self.cost.reward_floor):
            # every candidate it scored crashes: say so (the car acts on the least bad one)
            self._no_safe_plan = ok & (best_score < self.cost.crash_threshold(h))
            if cfg.stop_when_boxed and bool(self._no_safe_plan.any()):
                best_plan, best_states = self._stop_if_better(obs, goal, obstacles, mask, best_plan, best_score,
                                                              best_states if track else None)
        if track and best_states is not None and bool(ok.all()):
            self.plan_states = best_states  # every row's plan is a scored candidate
        self.scored_states = None
        plan = best_plan if cfg.return_best else mean.clamp(-1.0, 1.0)
        if cfg.warm_start:
            self._prev_plan = torch.where(ok[:, None, None], plan, torch.zeros_like(plan))
            self._prev_goal = goal.clone()
        return plan, ok
