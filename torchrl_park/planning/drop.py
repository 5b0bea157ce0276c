"""DROP: deterministic robust optimistic planning over a discrete action grid (Leurent et al.
2019, after Hren & Munos 2008).

DROP keeps its own search: its value is the worst case over the model set (``u^r = min_k R_k``)
by construction, so it does not take an objective. With the cost-to-go on, the lattice value
enters as a [0, 1] progress reward mixed into every edge reward (so the optimistic bound stays
valid), which makes the searched value a *heuristic* one. The two parts are kept apart: the
planner writes ``robust_value``, the worst case over the set of the chosen path's plain
discounted return (goal reward in [0, 1], 0 once crashed) -- a guaranteed value for the model
set, with no cost-to-go in it -- next to the search that ranks by plain + heuristic.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import nn

from torchrl_park import contract as K
from torchrl_park.planning.base import PlannerBase
from torchrl_park.planning.cost import CostConfig, collides, step_reward
from torchrl_park.planning.fallback import BrakePolicy
from torchrl_park.planning.rollout import num_members

DROP_COST_TO_GO_SCALE = 40.0
"""DROP maps the cost-to-go to a [0, 1] progress reward ``1 - min(V, scale) / scale`` (metres)."""
DROP_COST_TO_GO_MIX = 0.5
"""Share of that progress reward in DROP's per-step reward (when the cost-to-go is on)."""


def _unsq(x):
    return None if x is None else x[:, None]


@dataclass(frozen=True)
class DROPConfig:
    """Deterministic robust optimistic planning over a discrete action grid."""

    accelerations: tuple[float, ...] = (-1.0, 0.0, 1.0)
    """Acceleration values of the grid (each in [-1, 1])."""
    steerings: tuple[float, ...] = (-1.0, 0.0, 1.0)
    """Steering values of the grid (each in [-1, 1])."""
    budget: int = 64
    """Leaf expansions per decision."""
    leaves_per_call: int = 8
    """Leaves expanded together in one batched model call."""
    gamma: float = 0.9
    """Discount; the optimistic bound is ``u + gamma^d / (1 - gamma)``."""
    action_repeat: int = 2
    """Env steps per tree edge (the action is held; the edge reward is the mean over them)."""
    plan_length: int = 10
    """Length of the ``plan`` output (the best path, padded with zeros)."""

    def __post_init__(self):
        values = tuple(self.accelerations) + tuple(self.steerings)
        if not self.accelerations or not self.steerings or any(abs(v) > 1 for v in values):
            raise ValueError("DROPConfig.accelerations / steerings must be non-empty values in [-1, 1]")
        for name in ("budget", "leaves_per_call", "action_repeat", "plan_length"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"DROPConfig.{name} must be >= 1, got {getattr(self, name)}")
        if not 0 < self.gamma < 1:
            raise ValueError(f"DROPConfig.gamma must be in (0, 1), got {self.gamma}")


class DROPPlanner(PlannerBase):
    """Deterministic robust optimistic planning (Leurent et al. 2019, after Hren & Munos 2008).

    A look-ahead tree over the discrete action grid; each node keeps the state and return of
    every member of the model set. Rewards are mapped to [0, 1] (``1 + r / reward_floor``, and
    0 in the absorbing crash state), so ``u^r = min_k R_k`` is a robust value and
    ``b^r = u^r + gamma^d / (1 - gamma)`` an optimistic bound on any continuation. Each round
    expands the ``leaves_per_call`` leaves of largest ``b^r`` in one model call; after
    ``budget`` expansions the first action of the node with the best ``u^r`` (deepest on ties)
    is taken. Candidates with non-finite predictions get ``u = -inf``. ``compile``: the model
    call of each expansion through ``torch.compile`` (``planning.compiled``).
    """

    def __init__(self, model_set: nn.Module, config: DROPConfig | None = None, cost: CostConfig | None = None,
                 device="cpu", fallback: BrakePolicy | None = None, compile=False):
        super().__init__(model_set, cost, device, fallback, compile=compile)
        self.config = config or DROPConfig()
        grid = torch.cartesian_prod(torch.tensor(self.config.accelerations, dtype=torch.float32),
                                    torch.tensor(self.config.steerings, dtype=torch.float32))
        self.register_buffer("action_grid", grid.to(self.device), persistent=False)
        self.out_keys = [*self.out_keys, K.ROBUST_VALUE]
        self._robust_value: torch.Tensor | None = None

    def _step_reward(self, states, goal, obstacles, mask):
        """Per-member search reward in [0, 1], the plain goal reward in [0, 1], and the crash
        flag, for ``states [K, B, X, 6]``."""
        plain = (1.0 + step_reward(states, goal[:, None, :], self.cost) / self.cost.reward_floor).clamp(0.0, 1.0)
        reward = plain
        terminal = self._terminal_cost(states)
        if terminal is not None:
            # cost-to-go mixed in as a [0, 1] progress reward, so the optimistic bound stays valid
            scale = DROP_COST_TO_GO_SCALE
            progress = 1.0 - terminal.clamp(0.0, scale) / scale
            reward = (1.0 - DROP_COST_TO_GO_MIX) * plain + DROP_COST_TO_GO_MIX * progress
        crash = collides(states, _unsq(obstacles), _unsq(mask), self.cost)
        return reward, plain, crash

    def forward(self, tensordict):
        self._robust_value = None
        out = super().forward(tensordict)
        if self._robust_value is not None:
            batch = tensordict.get(K.OBSERVATION).shape[:-1]
            out.set(K.ROBUST_VALUE, self._robust_value.reshape(*batch, 1).to(tensordict.device or self.device,
                                                                             torch.float32))
        return out

    def _plan(self, obs, goal, obstacles, mask, new_episode):
        cfg = self.config
        b, dev, dtype = obs.shape[0], obs.device, obs.dtype
        grid = self.action_grid.to(dtype)
        n_actions = grid.shape[0]
        members = num_members(self.model)
        kk = max(members, 1)
        capacity = 1 + cfg.budget * n_actions
        states = obs.new_zeros(b, capacity, kk, K.STATE_DIM)
        states[:, 0] = obs[:, None, :]
        returns = obs.new_zeros(b, capacity, kk)
        plain_returns = obs.new_zeros(b, capacity, kk)
        crashed = torch.zeros(b, capacity, kk, dtype=torch.bool, device=dev)
        bad = torch.zeros(b, capacity, dtype=torch.bool, device=dev)
        depth = torch.zeros(b, capacity, dtype=torch.long, device=dev)
        path = torch.full((b, capacity, cfg.plan_length), -1, dtype=torch.long, device=dev)
        valid = torch.zeros(b, capacity, dtype=torch.bool, device=dev)
        valid[:, 0] = True
        expanded = torch.zeros_like(valid)
        batch_idx = torch.arange(b, device=dev)[:, None]
        n_nodes = 1
        gamma = cfg.gamma
        spent = 0
        while spent < cfg.budget:
            # as many leaves as are open (the root alone at first), never past the budget
            leaves = min(cfg.leaves_per_call, cfg.budget - spent, n_nodes - spent)
            spent += leaves
            u = returns[:, :n_nodes].amin(-1)
            bound = u + gamma ** depth[:, :n_nodes].to(dtype) / (1.0 - gamma)
            open_leaf = valid[:, :n_nodes] & ~expanded[:, :n_nodes] & ~bad[:, :n_nodes]
            bound = torch.where(open_leaf, bound, torch.full_like(bound, -math.inf))
            top_b, top_i = bound.topk(leaves, dim=1)  # [B, L]
            ok_leaf = torch.isfinite(top_b)
            expanded[batch_idx, top_i] |= ok_leaf
            parent_states = states[batch_idx, top_i]  # [B, L, K, 6]
            child = parent_states[:, :, None].expand(b, leaves, n_actions, kk, K.STATE_DIM)
            child = child.permute(3, 0, 1, 2, 4).reshape(kk, b * leaves * n_actions, K.STATE_DIM)
            act = grid[None, None].expand(b, leaves, n_actions, 2).reshape(-1, 2)
            reward_sum = obs.new_zeros(kk, b, leaves * n_actions)
            plain_sum = obs.new_zeros(kk, b, leaves * n_actions)
            parent_crash = crashed[batch_idx, top_i]  # [B, L, K]
            crash = parent_crash[:, :, None].expand(b, leaves, n_actions, kk).permute(3, 0, 1, 2)
            crash = crash.reshape(kk, b, leaves * n_actions)
            for _ in range(cfg.action_repeat):
                child = (self.model_step(self.model, child, act) if members
                         else self.model_step(self.model, child[0], act)[None])
                view = child.view(kk, b, leaves * n_actions, K.STATE_DIM)
                r, r_plain, c = self._step_reward(view, goal, obstacles, mask)
                crash = crash | c
                reward_sum = reward_sum + torch.where(crash, torch.zeros_like(r), r)
                plain_sum = plain_sum + torch.where(crash, torch.zeros_like(r_plain), r_plain)
            child_states = child.view(kk, b, leaves, n_actions, K.STATE_DIM).permute(1, 2, 3, 0, 4)
            edge_reward = (reward_sum / cfg.action_repeat).view(kk, b, leaves, n_actions).permute(1, 2, 3, 0)
            parent_depth = depth[batch_idx, top_i]  # [B, L]
            discount = gamma ** parent_depth.to(dtype)
            child_returns = returns[batch_idx, top_i][:, :, None] + discount[:, :, None, None] * edge_reward
            edge_plain = (plain_sum / cfg.action_repeat).view(kk, b, leaves, n_actions).permute(1, 2, 3, 0)
            child_plain = plain_returns[batch_idx, top_i][:, :, None] + discount[:, :, None, None] * edge_plain
            finite = torch.isfinite(child_states).all(-1).all(-1) & torch.isfinite(child_returns).all(-1)
            sl = slice(n_nodes, n_nodes + leaves * n_actions)
            states[:, sl] = torch.nan_to_num(child_states, nan=0.0, posinf=0.0, neginf=0.0).reshape(b, -1, kk, K.STATE_DIM)
            returns[:, sl] = torch.nan_to_num(child_returns, nan=0.0, posinf=0.0, neginf=0.0).reshape(b, -1, kk)
            plain_returns[:, sl] = torch.nan_to_num(child_plain, nan=0.0, posinf=0.0, neginf=0.0).reshape(b, -1, kk)
            crashed[:, sl] = crash.view(kk, b, leaves, n_actions).permute(1, 2, 3, 0).reshape(b, -1, kk)
            bad[:, sl] = (~finite).reshape(b, -1)
            depth[:, sl] = (parent_depth + 1)[:, :, None].expand(b, leaves, n_actions).reshape(b, -1)
            valid[:, sl] = ok_leaf[:, :, None].expand(b, leaves, n_actions).reshape(b, -1)
            child_path = path[batch_idx, top_i][:, :, None].expand(b, leaves, n_actions, cfg.plan_length)
            action_ids = torch.arange(n_actions, device=dev)[None, None, :, None]
            at_depth = torch.arange(cfg.plan_length, device=dev) == parent_depth[:, :, None, None]
            child_path = torch.where(at_depth, action_ids, child_path)
            path[:, sl] = child_path.reshape(b, -1, cfg.plan_length)
            n_nodes += leaves * n_actions
        self.last_expansions = expanded.sum(dim=1)  # [B], for tests and diagnostics
        u = returns[:, :n_nodes].amin(-1)
        usable = valid[:, :n_nodes] & ~bad[:, :n_nodes]
        usable[:, 0] = False
        score = torch.where(usable, u + 1e-9 * depth[:, :n_nodes].to(dtype), torch.full_like(u, -math.inf))
        best_score, best = score.max(dim=1)
        ok = torch.isfinite(best_score)
        rows = torch.arange(b, device=dev)
        best_path = path[rows, best]  # [B, P]
        # The guaranteed part of the chosen path's value: worst member, plain reward only.
        self._robust_value = torch.where(ok, plain_returns[rows, best].amin(-1), torch.full_like(best_score, math.nan))
        plan = torch.where((best_path >= 0)[..., None], grid[best_path.clamp_min(0)], torch.zeros(1, dtype=dtype, device=dev))
        return plan, ok
