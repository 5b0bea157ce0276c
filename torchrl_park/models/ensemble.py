"""An ensemble of K world models of one type, evaluated in ONE vectorised call.

The members' parameters are stacked along a leading member dimension
(``torch.func.stack_module_state``) into one member-shaped module, ``stacked``. Models with a
``features``/``core``/``head`` split (StructuredModel, ResidualModel) run ``core`` directly on
the stacked weights (batched matmuls, fewer dispatches than vmap); other models
(PriorResidualModel) and every ``forward_interval`` run under ``torch.vmap`` with
``torch.func.functional_call``. Either way there is no Python loop over members. The ensemble
is the finite ambiguity set of the robust planner (worst case over members).

Input convention (both ``forward`` and ``forward_interval``):

* ``observation [..., 6]`` and ``action [..., 2]``: shared by every member -> ``[K, ..., 6]``;
* ``observation [K, ..., 6]`` with ``action [..., 2]`` (one more leading dim): per-member states,
  shared actions (open-loop rollouts of every member along one plan);
* ``per_member=True``: both inputs carry the leading K (training on bootstrapped batches).
"""

from __future__ import annotations

import copy

import torch
from torch import nn
from torch.func import functional_call, stack_module_state

from torchrl_park.contract import STATE_DIM
from torchrl_park.models.interval import check_interval


def _set(module: nn.Module, name: str, value: torch.Tensor, parameter: bool) -> None:
    """Replace the parameter/buffer at dotted ``name`` (shapes may change)."""
    *path, leaf = name.split(".")
    for part in path:
        module = getattr(module, part)
    delattr(module, leaf)
    if parameter:
        module.register_parameter(leaf, value)
    else:
        module.register_buffer(leaf, value)


class _Call(nn.Module):
    """Runs one method of the template model, so functional_call can reach ``forward_interval``."""

    def __init__(self, model: nn.Module, method: str):
        super().__init__()
        self.model = model
        self.method = method

    def forward(self, *args):
        return getattr(self.model, self.method)(*args)


class Ensemble(nn.Module):
    """K members of one model type with stacked weights (parameters ``[K, ...]``).

    Members keep their own initialisation; use ``make_ensemble`` to build K seeded members.
    """

    def __init__(self, members: list[nn.Module]):
        super().__init__()
        members = list(members)
        if len(members) < 1:
            raise ValueError("Ensemble needs at least one member")
        kinds = {type(m) for m in members}
        if len(kinds) != 1:
            raise TypeError(f"Ensemble members must share one type, got {sorted(k.__name__ for k in kinds)}")
        configs = [getattr(m, "config", None) for m in members]
        if any(c != configs[0] for c in configs):
            raise ValueError("Ensemble members must share constructor kwargs (the same shapes)")
        self.num_members = len(members)
        self.member_type = type(members[0])
        params, buffers = stack_module_state(members)
        self._param_names = list(params)
        self._buffer_names = list(buffers)
        # ``stacked`` is a member-shaped module whose weights carry a leading K: models with a
        # features/core/head split run ``core`` on it directly (batched matmuls, no vmap).
        stacked = copy.deepcopy(members[0])
        for name, value in params.items():
            _set(stacked, name, nn.Parameter(value.detach().clone()), parameter=True)
        for name, value in buffers.items():
            _set(stacked, name, value.detach().clone(), parameter=False)
        self.stacked = stacked
        # A weightless template for vmapped calls; functional_call supplies the member weights.
        template = copy.deepcopy(members[0]).to("meta")
        object.__setattr__(self, "_template", template)
        object.__setattr__(self, "_calls", {m: _Call(template, m) for m in ("forward", "forward_interval")})
        self._split = all(hasattr(template, name) for name in ("features", "core", "head"))

    # --- weights -----------------------------------------------------------------------------

    def _stacked_tensor(self, name: str) -> torch.Tensor:
        return self.stacked.get_parameter(name) if name in self._param_names else self.stacked.get_buffer(name)

    def _state(self) -> dict[str, torch.Tensor]:
        return {f"model.{n}": self._stacked_tensor(n) for n in self._param_names + self._buffer_names}

    def member_config(self) -> dict:
        return dict(getattr(self._template, "config", {}))

    def member(self, k: int) -> nn.Module:
        """A standalone copy of member ``k`` (for inspection, tests and checkpoints)."""
        if not 0 <= k < self.num_members:
            raise ValueError(f"member index must be in [0, {self.num_members}), got {k}")
        model = self.member_type(**self.member_config())
        state = {n: self._stacked_tensor(n)[k].detach().clone() for n in self._param_names + self._buffer_names}
        model.load_state_dict(state)
        return model.to(next(iter(self._state().values())).device)

    @torch.no_grad()
    def set_member_buffer(self, name: str, value: torch.Tensor) -> None:
        """Write one buffer (e.g. a normalisation statistic) into every member, or per member
        when ``value`` has a leading K."""
        if name not in self._buffer_names:
            raise ValueError(f"unknown buffer {name!r}; buffers: {self._buffer_names}")
        target = self._stacked_tensor(name)
        target.copy_(value.expand_as(target))

    @torch.no_grad()
    def fit_normalization(self, observation, action, next_observation) -> None:
        """Same normalisation statistics for every member (if the member type has any)."""
        stats_fn = getattr(self.member_type, "normalization_stats", None)
        if stats_fn is None:
            return
        for name, value in stats_fn(observation, action, next_observation).items():
            self.set_member_buffer(name, value)

    # --- evaluation --------------------------------------------------------------------------

    def _in_dims(self, observation: torch.Tensor, action: torch.Tensor, per_member: bool):
        K = self.num_members
        if per_member:
            dims = (0, 0)
        elif observation.dim() == action.dim() + 1:
            dims = (0, None)
        elif action.dim() == observation.dim() + 1:
            dims = (None, 0)
        elif observation.dim() == action.dim():
            dims = (None, None)
        else:
            raise ValueError(
                f"observation {tuple(observation.shape)} and action {tuple(action.shape)}: at most one "
                "of them may carry an extra leading member dim"
            )
        for tensor, dim, key in ((observation, dims[0], "observation"), (action, dims[1], "action")):
            if dim == 0 and (tensor.dim() < 2 or tensor.shape[0] != K):
                raise ValueError(f"per-member {key} must have leading dim K={K}, got {tuple(tensor.shape)}")
        return dims

    def _vmapped(self, method: str, args, in_dims):
        call = self._calls[method]

        def one(state, *a):
            return functional_call(call, state, a)

        return torch.vmap(one, in_dims=(0, *in_dims), randomness="error")(self._state(), *args)

    def forward(self, observation: torch.Tensor, action: torch.Tensor, per_member: bool = False) -> torch.Tensor:
        if observation.shape[-1] != STATE_DIM:
            raise ValueError(f"observation must end in {STATE_DIM}, got {tuple(observation.shape)}")
        dims = self._in_dims(observation, action, per_member)
        if self._split:
            # Weight-free features/head run once on the whole batch; the weight-carrying core
            # runs on the member-stacked weights (batched matmuls): no vmap on the hot path.
            lead = [self.num_members]
            batch = torch.broadcast_shapes(
                observation.shape[:-1] if dims[0] == 0 else (1, *observation.shape[:-1]),
                action.shape[:-1] if dims[1] == 0 else (1, *action.shape[:-1]),
            )
            batch = torch.Size(lead + list(batch[1:]))
            if dims[0] is None:
                observation = observation.unsqueeze(0)
            if dims[1] is None:
                action = action.unsqueeze(0)
            observation = observation.expand(*batch, STATE_DIM)
            action = action.expand(*batch, action.shape[-1])
            features = self.stacked.features(observation, action)
            return self.stacked.head(observation, self.stacked.core(features))
        return self._vmapped("forward", (observation, action), dims)

    def forward_interval(self, obs_lo, obs_hi, act_lo, act_hi, per_member: bool = False):
        """Per-member sound boxes ``([K, ..., 6], [K, ..., 6])``."""
        check_interval(obs_lo, obs_hi, "observation")
        check_interval(act_lo, act_hi, "action")
        dims = self._in_dims(obs_lo, act_lo, per_member)
        in_dims = (dims[0], dims[0], dims[1], dims[1])
        return self._vmapped("forward_interval", (obs_lo, obs_hi, act_lo, act_hi), in_dims)

    def disagreement(self, observation: torch.Tensor, action: torch.Tensor, per_member: bool = False) -> torch.Tensor:
        """Per-member spread ``[K, ...]``: distance of each member's prediction from the ensemble
        mean (the planner can take ``.max(0)`` or ``.mean(0)`` as an epistemic-uncertainty cost)."""
        prediction = self(observation, action, per_member=per_member)
        return (prediction - prediction.mean(0, keepdim=True)).norm(dim=-1)


def make_ensemble(model_cls: type[nn.Module], num_members: int, seed: int = 0, **kwargs) -> Ensemble:
    """K members of ``model_cls(**kwargs)``, member k initialised under ``torch.manual_seed(seed + k)``
    (inside a forked RNG, so the global generator is left as it was)."""
    if num_members < 1:
        raise ValueError(f"num_members must be >= 1, got {num_members}")
    members = []
    for k in range(num_members):
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed + k)
            members.append(model_cls(**kwargs))
    return Ensemble(members)
