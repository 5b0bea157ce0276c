"""Learned world models ``next_observation = f(observation, action)`` for the 6-d car state.

Three models, all plain ``nn.Module`` with a tensor API (planners call ``forward`` on hot paths)
and any leading batch shape; ``as_tensordict_module`` wraps one for the TensorDict contract.

* ``StructuredModel`` — the highway-env model-based notebook's model, kept faithful: it is the
  baseline every result is compared to.
* ``ResidualModel`` — residual blocks predicting the state change in the car's own frame, with
  input/output normalisation fitted on the training data.
* ``PriorResidualModel`` — a kinematic bicycle with fitted physical parameters plus a small
  network for what the prior misses; it extrapolates where data is thin.

Every model also has ``forward_interval(obs_lo, obs_hi, act_lo, act_hi) -> (lo, hi)``, a sound
box around every next state reachable from the input box (for the interval-hull planner).

A model may split ``forward`` into weight-free ``features``/``head`` and a weight-carrying
``core`` that accepts member-stacked weights; ``Ensemble`` then skips vmap (see ensemble.py).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from tensordict.nn import TensorDictModule
from torch import nn

from torchrl_park.contract import ACTION, ACTION_DIM, OBSERVATION, STATE_DIM
from torchrl_park.envs.dynamics import CarDynamics
from torchrl_park.models import interval as iv
from torchrl_park.models.bicycle import bicycle_step


def _broadcast(observation: torch.Tensor, action: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    if observation.shape[-1] != STATE_DIM:
        raise ValueError(f"observation must end in {STATE_DIM}, got shape {tuple(observation.shape)}")
    if action.shape[-1] != ACTION_DIM:
        raise ValueError(f"action must end in {ACTION_DIM}, got shape {tuple(action.shape)}")
    batch = torch.broadcast_shapes(observation.shape[:-1], action.shape[:-1])
    return observation.expand(*batch, STATE_DIM), action.expand(*batch, ACTION_DIM)


def _interval_inputs(obs_lo, obs_hi, act_lo, act_hi):
    """Checked, mutually broadcast interval inputs of ``forward_interval``."""
    iv.check_interval(obs_lo, obs_hi, "observation")
    iv.check_interval(act_lo, act_hi, "action")
    obs_lo, act_lo = _broadcast(obs_lo, act_lo)
    obs_hi, act_hi = _broadcast(obs_hi, act_hi)
    return obs_lo, obs_hi, act_lo, act_hi


class Linear(nn.Linear):
    """``nn.Linear`` that also runs with member-stacked weights ``[K, out, in]`` on ``[K, ..., in]``
    (one ``baddbmm``), so an Ensemble can evaluate the weight-carrying ``core`` without vmap."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        w = self.weight
        if w.dim() == 2:
            return F.linear(x, w, self.bias)
        k = w.shape[0]
        flat = x.reshape(k, -1, x.shape[-1])
        out = torch.baddbmm(self.bias.unsqueeze(1), flat, w.transpose(1, 2))
        return out.reshape(*x.shape[:-1], w.shape[1])


def _member_view(buffer: torch.Tensor, x: torch.Tensor, natural_dims: int = 1) -> torch.Tensor:
    """A per-feature buffer, reshaped to broadcast against ``x [K, ..., F]`` when it is stacked
    ``[K, F]`` (Ensemble); unchanged otherwise."""
    if buffer.dim() == natural_dims:
        return buffer
    k = buffer.shape[0]
    return buffer.reshape(k, *([1] * (x.dim() - 1 - natural_dims)), *buffer.shape[1:])


def _ibp_mlp(a: iv.Interval, layers: list[nn.Linear]) -> iv.Interval:
    """IBP through Linear -> ReLU -> ... -> Linear."""
    for i, layer in enumerate(layers):
        a = iv.linear_module(a, layer)
        if i < len(layers) - 1:
            a = iv.monotone(F.relu, a)
    return a


class WorldModel(nn.Module):
    """Common base: records constructor kwargs so a checkpoint can rebuild the model."""

    def __init__(self, **config):
        super().__init__()
        self.config = dict(config)

    def config_kwargs(self) -> dict:
        return dict(self.config)

    def forward(self, observation: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        # Every model is head(core(features(...))): features/head carry no weights, so an
        # Ensemble can run ``core`` alone on member-stacked weights.
        observation, action = _broadcast(observation, action)
        return self.head(observation, self.core(self.features(observation, action)))

    def forward_interval(self, obs_lo, obs_hi, act_lo, act_hi):  # pragma: no cover - abstract
        raise NotImplementedError


# ----------------------------------------------------------------------------------------------
# Structured baseline (highway-env notebook)
# ----------------------------------------------------------------------------------------------


class StructuredModel(WorldModel):
    """``s' = s + dt * (A(s,a) s + B(s,a) a)``, A and B from one-hidden-layer ReLU MLPs.

    Faithful to highway-env's ``scripts/parking_model_based.ipynb``: hidden size 64, ReLU,
    the (x, y) inputs of the A/B networks zeroed ("Remove dependency in (x,y)"), no
    normalisation; trained there with MSE, Adam lr 0.01, full batch, 1500 epochs.
    The notebook's masking makes A and B independent of position, but ``A s`` still multiplies
    the position entries, so the model is only translation invariant once A's position columns
    are learned to be 0; ``exact_translation_invariance=True`` drops those columns (not in the
    notebook, off by default).

    ``state_scale``: the notebook works in highway-env's normalised units (``x/100, y/100,
    vx/5, vy/5, cos, sin``); with ``state_scale=(100, 100, 5, 5, 1, 1)`` the A/B networks see and
    predict normalised states (``A`` acts on the normalised state) while the module's inputs and
    outputs stay in the contract's metres: the notebook's model, exactly, behind our units.
    """

    def __init__(self, hidden_size: int = 64, dt: float = 0.1, exact_translation_invariance: bool = False,
                 state_scale: tuple[float, ...] | None = None):
        super().__init__(hidden_size=hidden_size, dt=dt,
                         exact_translation_invariance=exact_translation_invariance, state_scale=state_scale)
        if hidden_size < 1:
            raise ValueError(f"hidden_size must be >= 1, got {hidden_size}")
        if not dt > 0:
            raise ValueError(f"dt must be > 0, got {dt}")
        if state_scale is not None:
            state_scale = tuple(float(v) for v in state_scale)
            if len(state_scale) != STATE_DIM or not all(math.isfinite(v) and v > 0 for v in state_scale):
                raise ValueError(f"state_scale must be None or {STATE_DIM} finite values > 0, got {state_scale!r}")
        self.state_scale = state_scale
        n, m = STATE_DIM, ACTION_DIM
        self.dt = float(dt)
        self.A1 = Linear(n + m, hidden_size)
        self.A2 = Linear(hidden_size, n * n)
        self.B1 = Linear(n + m, hidden_size)
        self.B2 = Linear(hidden_size, n * m)
        input_mask = torch.ones(n + m)
        input_mask[:2] = 0.0
        self.register_buffer("input_mask", input_mask)
        state_mask = torch.ones(n)
        if exact_translation_invariance:
            state_mask[:2] = 0.0
        self.register_buffer("state_mask", state_mask)

    # forward = head(core(features(...))): only ``core`` touches weights, and it also runs with
    # member-stacked weights ``[K, ...]`` (``Linear``, ``_member_view``), so an Ensemble
    # evaluates all members with batched matmuls and no vmap on the hot path.
    def features(self, observation: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        if self.state_scale is not None:
            observation = observation / observation.new_tensor(self.state_scale)
        return torch.cat([observation, action], dim=-1)

    def core(self, xu: torch.Tensor) -> torch.Tensor:
        """``dt * (A s + B a)`` from the concatenated state-action."""
        masked = xu * _member_view(self.input_mask, xu)
        A = self.A2(F.relu(self.A1(masked))).unflatten(-1, (STATE_DIM, STATE_DIM))
        B = self.B2(F.relu(self.B1(masked))).unflatten(-1, (STATE_DIM, ACTION_DIM))
        state = xu[..., :STATE_DIM] * _member_view(self.state_mask, xu)
        action = xu[..., STATE_DIM:]
        dx = (A * state.unsqueeze(-2)).sum(-1) + (B * action.unsqueeze(-2)).sum(-1)
        return self.dt * dx

    def head(self, observation: torch.Tensor, out: torch.Tensor) -> torch.Tensor:
        if self.state_scale is not None:
            out = out * out.new_tensor(self.state_scale)
        return observation + out

    def matrices(self, observation: torch.Tensor, action: torch.Tensor):
        xu = torch.cat([observation, action], dim=-1) * self.input_mask
        A = self.A2(F.relu(self.A1(xu))).unflatten(-1, (STATE_DIM, STATE_DIM))
        B = self.B2(F.relu(self.B1(xu))).unflatten(-1, (STATE_DIM, ACTION_DIM))
        return A, B


    def forward_interval(self, obs_lo, obs_hi, act_lo, act_hi):
        obs_lo, obs_hi, act_lo, act_hi = _interval_inputs(obs_lo, obs_hi, act_lo, act_hi)
        if self.state_scale is not None:  # a positive per-dim scale maps boxes to boxes
            scale = obs_lo.new_tensor(self.state_scale)
            lo, hi = self._forward_interval(obs_lo / scale, obs_hi / scale, act_lo, act_hi)
            return lo * scale, hi * scale
        return self._forward_interval(obs_lo, obs_hi, act_lo, act_hi)

    def _forward_interval(self, obs_lo, obs_hi, act_lo, act_hi):
        xu = (torch.cat([obs_lo, act_lo], -1) * self.input_mask,
              torch.cat([obs_hi, act_hi], -1) * self.input_mask)
        A = _ibp_mlp(xu, [self.A1, self.A2])
        B = _ibp_mlp(xu, [self.B1, self.B2])
        A = (A[0].unflatten(-1, (STATE_DIM, STATE_DIM)), A[1].unflatten(-1, (STATE_DIM, STATE_DIM)))
        B = (B[0].unflatten(-1, (STATE_DIM, ACTION_DIM)), B[1].unflatten(-1, (STATE_DIM, ACTION_DIM)))
        state = ((obs_lo * self.state_mask).unsqueeze(-2), (obs_hi * self.state_mask).unsqueeze(-2))
        As = iv.mul(A, state)
        Bu = iv.mul(B, (act_lo.unsqueeze(-2), act_hi.unsqueeze(-2)))
        dx = (As[0].sum(-1) + Bu[0].sum(-1), As[1].sum(-1) + Bu[1].sum(-1))
        return iv.add((obs_lo, obs_hi), iv.scale(dx, self.dt))


# ----------------------------------------------------------------------------------------------
# Heading-relative features shared by the residual models
# ----------------------------------------------------------------------------------------------


def body_features(observation: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
    """Translation- and rotation-invariant inputs: velocity in the car frame and the action."""
    vx, vy, c, s = observation[..., 2], observation[..., 3], observation[..., 4], observation[..., 5]
    v_long = vx * c + vy * s
    v_lat = -vx * s + vy * c
    return torch.cat([torch.stack([v_long, v_lat], -1), action], -1)


def body_features_interval(obs: iv.Interval, act: iv.Interval) -> iv.Interval:
    vx = (obs[0][..., 2], obs[1][..., 2])
    vy = (obs[0][..., 3], obs[1][..., 3])
    c = (obs[0][..., 4], obs[1][..., 4])
    s = (obs[0][..., 5], obs[1][..., 5])
    v_long = iv.add(iv.mul(vx, c), iv.mul(vy, s))
    v_lat = iv.sub(iv.mul(vy, c), iv.mul(vx, s))
    lo = torch.cat([torch.stack([v_long[0], v_lat[0]], -1), act[0]], -1)
    hi = torch.cat([torch.stack([v_long[1], v_lat[1]], -1), act[1]], -1)
    return lo, hi


def encode_change(observation: torch.Tensor, next_observation: torch.Tensor) -> torch.Tensor:
    """The state change expressed in the car's frame at time t (the residual models' target).

    Position and velocity changes are rotated by -h; the next heading is stored as
    ``(cos dh - 1, sin dh)``, so a car that keeps its heading has target 0 there.
    """
    c, s = observation[..., 4], observation[..., 5]

    def to_body(dx, dy):
        return dx * c + dy * s, -dx * s + dy * c

    d = next_observation - observation
    p = to_body(d[..., 0], d[..., 1])
    v = to_body(d[..., 2], d[..., 3])
    h = to_body(next_observation[..., 4], next_observation[..., 5])
    return torch.stack([p[0], p[1], v[0], v[1], h[0] - 1.0, h[1]], -1)


def change_to_world(observation: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
    """Rotate a car-frame change ``z`` (layout of ``encode_change``) into a world-frame delta."""
    c, s = observation[..., 4], observation[..., 5]

    def to_world(bx, by):
        return bx * c - by * s, bx * s + by * c

    p = to_world(z[..., 0], z[..., 1])
    v = to_world(z[..., 2], z[..., 3])
    h = to_world(z[..., 4], z[..., 5])
    return torch.stack([p[0], p[1], v[0], v[1], h[0], h[1]], -1)


def decode_change(observation: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
    """Inverse of ``encode_change`` for a unit heading: returns the predicted next state."""
    return observation + change_to_world(observation, z)


def change_to_world_interval(obs: iv.Interval, z: iv.Interval) -> iv.Interval:
    c = (obs[0][..., 4], obs[1][..., 4])
    s = (obs[0][..., 5], obs[1][..., 5])
    parts = []
    for i in (0, 2, 4):
        bx = (z[0][..., i], z[1][..., i])
        by = (z[0][..., i + 1], z[1][..., i + 1])
        parts.append(iv.sub(iv.mul(bx, c), iv.mul(by, s)))
        parts.append(iv.add(iv.mul(bx, s), iv.mul(by, c)))
    return torch.stack([p[0] for p in parts], -1), torch.stack([p[1] for p in parts], -1)


def decode_change_interval(obs: iv.Interval, z: iv.Interval) -> iv.Interval:
    return iv.add(obs, change_to_world_interval(obs, z))


FEATURE_DIM = 2 + ACTION_DIM


# ----------------------------------------------------------------------------------------------
# Residual network model
# ----------------------------------------------------------------------------------------------


class ResidualBlock(nn.Module):
    """``x + W2 relu(W1 x)`` (He et al. 2016): the identity path keeps gradients flowing."""

    def __init__(self, width: int):
        super().__init__()
        self.fc1 = Linear(width, width)
        self.fc2 = Linear(width, width)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.fc2(F.relu(self.fc1(x)))

    def forward_interval(self, a: iv.Interval) -> iv.Interval:
        return iv.add(a, _ibp_mlp(a, [self.fc1, self.fc2]))


class ResidualModel(WorldModel):
    """Residual-block network predicting the normalised state change in the car's frame.

    Inputs are heading-relative (car-frame velocity and the action), so the model is exactly
    invariant to translations and rotations of the world, as the free-space physics is.
    ``fit_normalization`` sets the input/output scalings (buffers, saved with the weights)
    from training data; ``fit_world_model`` calls it on the training split.
    """

    def __init__(self, hidden_size: int = 64, num_blocks: int = 2):
        super().__init__(hidden_size=hidden_size, num_blocks=num_blocks)
        if hidden_size < 1 or num_blocks < 0:
            raise ValueError(f"need hidden_size >= 1 and num_blocks >= 0, got {hidden_size}, {num_blocks}")
        self.input_layer = Linear(FEATURE_DIM, hidden_size)
        self.blocks = nn.ModuleList(ResidualBlock(hidden_size) for _ in range(num_blocks))
        self.output_layer = Linear(hidden_size, STATE_DIM)
        self.register_buffer("input_mean", torch.zeros(FEATURE_DIM))
        self.register_buffer("input_std", torch.ones(FEATURE_DIM))
        self.register_buffer("output_mean", torch.zeros(STATE_DIM))
        self.register_buffer("output_std", torch.ones(STATE_DIM))

    @staticmethod
    def normalization_stats(observation, action, next_observation) -> dict[str, torch.Tensor]:
        """Per-feature mean/std of inputs and targets, std floored.

        The input floor is coarse (0.05, in m/s or action units): a feature that barely varies in
        the data (e.g. lateral speed when the data never turns hard) would otherwise be divided
        by ~0 and blow up as soon as a planner explores slightly outside the data.
        """
        feats = body_features(observation, action).reshape(-1, FEATURE_DIM)
        target = encode_change(observation, next_observation).reshape(-1, STATE_DIM)
        return {
            "input_mean": feats.mean(0), "input_std": feats.std(0, correction=0).clamp_min(0.05),
            "output_mean": target.mean(0), "output_std": target.std(0, correction=0).clamp_min(1e-6),
        }

    @torch.no_grad()
    def fit_normalization(self, observation, action, next_observation) -> None:
        for name, value in self.normalization_stats(observation, action, next_observation).items():
            getattr(self, name).copy_(value)

    # forward = head(core(features(...))), see StructuredModel.
    features = staticmethod(body_features)
    head = staticmethod(decode_change)

    def core(self, features: torch.Tensor) -> torch.Tensor:
        """Car-frame change ``z`` (layout of ``encode_change``) from the car-frame features."""
        def view(buffer):
            return _member_view(buffer, features)

        h = F.relu(self.input_layer((features - view(self.input_mean)) / view(self.input_std)))
        for block in self.blocks:
            h = block(h)
        return self.output_layer(F.relu(h)) * view(self.output_std) + view(self.output_mean)


    def forward_interval(self, obs_lo, obs_hi, act_lo, act_hi):
        obs_lo, obs_hi, act_lo, act_hi = _interval_inputs(obs_lo, obs_hi, act_lo, act_hi)
        f = body_features_interval((obs_lo, obs_hi), (act_lo, act_hi))
        h = ((f[0] - self.input_mean) / self.input_std, (f[1] - self.input_mean) / self.input_std)
        h = iv.monotone(F.relu, iv.linear_module(h, self.input_layer))
        for block in self.blocks:
            h = block.forward_interval(h)
        h = iv.linear_module(iv.monotone(F.relu, h), self.output_layer)
        z = (h[0] * self.output_std + self.output_mean, h[1] * self.output_std + self.output_mean)
        return decode_change_interval((obs_lo, obs_hi), z)


# ----------------------------------------------------------------------------------------------
# Physics prior + learned residual
# ----------------------------------------------------------------------------------------------

LEARNED_BICYCLE_PARAMS = ("wheelbase", "max_acceleration", "drag", "steering_gain", "max_speed", "max_reverse_speed")
FIXED_BICYCLE_PARAMS = ("max_steering", "rolling_resistance")
GENERIC_CAR = CarDynamics(length=4.3, width=1.8, wheelbase=2.3, max_steering=math.radians(40.0),
                          steering_gain=1.2, max_acceleration=2.2, max_speed=3.6, max_reverse_speed=2.5,
                          drag=0.13, rolling_resistance=0.0)
"""Where the physics prior starts: a generic compact car that is *not* ParkingEnv's
(``CarDynamics()``): wheelbase 2.3 m (-18%), acceleration 2.2 m/s^2 (-27%), drag 0.13 1/s
(+30%), steering gain 1.2 (+20%), speed limits 3.6 / 2.5 m/s (+20% / +25%); every one of these
is fitted. Fixed structure: the steering limit 40 deg (the gain scales into it) and no rolling
resistance."""


class PriorResidualModel(WorldModel):
    """Kinematic bicycle with fitted positive parameters plus a small car-frame residual network.

    The learned parameters (``LEARNED_BICYCLE_PARAMS``: wheelbase, acceleration, drag, steering
    gain, speed limits) are stored as logs so they stay positive; they start at ``GENERIC_CAR``
    (or the values given), not at the simulator's car. The residual's last layer starts at zero, so an untrained model *is* the
    prior; ``residual_scale`` bounds how far the network may move the prediction per step.
    ``velocity_along_heading`` picks how the car reports its velocity (see ``bicycle_step``):
    False for ParkingEnv, True for highway-env (``modules.highway_vehicle.highway_prior``).
    """

    def __init__(self, hidden_size: int = 32, dt: float = 0.1, substeps: int = 5,
                 residual_scale: float = 0.1, velocity_along_heading: bool = False,
                 **bicycle_params: float):
        defaults = GENERIC_CAR
        allowed = LEARNED_BICYCLE_PARAMS + FIXED_BICYCLE_PARAMS
        unknown = set(bicycle_params) - set(allowed)
        if unknown:
            raise ValueError(f"PriorResidualModel: unknown parameter(s) {sorted(unknown)}; allowed: {list(allowed)}")
        values = {name: float(bicycle_params.get(name, getattr(defaults, name))) for name in allowed}
        super().__init__(hidden_size=hidden_size, dt=dt, substeps=substeps,
                         residual_scale=residual_scale, velocity_along_heading=bool(velocity_along_heading),
                         **values)
        self.velocity_along_heading = bool(velocity_along_heading)
        if substeps < 1 or not dt > 0 or hidden_size < 1 or not residual_scale >= 0:
            raise ValueError("need substeps >= 1, dt > 0, hidden_size >= 1, residual_scale >= 0")
        self.dt, self.substeps = float(dt), int(substeps)
        for name in LEARNED_BICYCLE_PARAMS:
            if not values[name] > 0:
                raise ValueError(f"PriorResidualModel.{name} must be > 0, got {values[name]}")
            self.register_parameter(f"log_{name}", nn.Parameter(torch.tensor(math.log(values[name]))))
        for name in FIXED_BICYCLE_PARAMS:
            self.register_buffer(name, torch.tensor(values[name]))
        self.register_buffer("residual_scale", torch.tensor(float(residual_scale)))
        self.fc1 = Linear(FEATURE_DIM, hidden_size)
        self.fc2 = Linear(hidden_size, hidden_size)
        self.fc3 = Linear(hidden_size, STATE_DIM)
        nn.init.zeros_(self.fc3.weight)
        nn.init.zeros_(self.fc3.bias)

    def physical_params(self) -> dict[str, torch.Tensor]:
        params = {name: getattr(self, f"log_{name}").exp() for name in LEARNED_BICYCLE_PARAMS}
        params.update({name: getattr(self, name) for name in FIXED_BICYCLE_PARAMS})
        return params

    def turning_geometry(self) -> tuple[float, float]:
        """(wheelbase, full-lock steering angle) of the fitted car: the turning radius the
        cost-to-go plans with (the steering gain scales into the fixed limit)."""
        p = {k: float(v.detach().double().mean()) for k, v in self.physical_params().items()}
        return p["wheelbase"], min(p["steering_gain"], 1.0) * p["max_steering"]

    # forward = head(core(features(...))), as for the other models: an Ensemble runs ``core`` on
    # member-stacked weights and parameters (one batched computation, no vmap on the hot path).
    @staticmethod
    def features(observation: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return torch.cat([observation, action], -1)

    def core(self, features: torch.Tensor) -> torch.Tensor:
        """The bicycle's prediction and the car-frame residual, side by side ``[..., 12]``."""
        observation, action = features[..., :STATE_DIM], features[..., STATE_DIM:]
        ref = features[..., 0]
        params = {name: _member_view(value, ref, natural_dims=0)
                  for name, value in self.physical_params().items()}
        prior = bicycle_step(observation, action, params, self.dt, self.substeps, self.velocity_along_heading)
        h = F.relu(self.fc2(F.relu(self.fc1(body_features(observation, action)))))
        z = torch.tanh(self.fc3(h))
        z = z * _member_view(self.residual_scale, z, natural_dims=0)
        return torch.cat([prior, z], -1)

    @staticmethod
    def head(observation: torch.Tensor, core_out: torch.Tensor) -> torch.Tensor:
        return core_out[..., :STATE_DIM] + change_to_world(observation, core_out[..., STATE_DIM:])


    def forward_interval(self, obs_lo, obs_hi, act_lo, act_hi):
        obs_lo, obs_hi, act_lo, act_hi = _interval_inputs(obs_lo, obs_hi, act_lo, act_hi)
        params = {k: v.detach() for k, v in self.physical_params().items()}
        prior = iv.bicycle_interval((obs_lo, obs_hi), (act_lo, act_hi), params, self.dt, self.substeps,
                                    velocity_along_heading=self.velocity_along_heading)
        f = body_features_interval((obs_lo, obs_hi), (act_lo, act_hi))
        h = iv.monotone(F.relu, _ibp_mlp(f, [self.fc1, self.fc2]))
        z = iv.scale(iv.monotone(torch.tanh, iv.linear_module(h, self.fc3)), self.residual_scale)
        return iv.add(prior, change_to_world_interval((obs_lo, obs_hi), z))


# ----------------------------------------------------------------------------------------------

MODEL_TYPES: dict[str, type[WorldModel]] = {
    cls.__name__: cls for cls in (StructuredModel, ResidualModel, PriorResidualModel)
}


def as_tensordict_module(model: nn.Module, out_key=("next", OBSERVATION)) -> TensorDictModule:
    """Wrap a tensor-API model as a TensorDictModule reading ``observation`` and ``action``.

    ``out_key="observation"`` overwrites the observation in place, which is what TorchRL's
    ``ModelBasedEnvBase`` expects of its world model.
    """
    return TensorDictModule(model, in_keys=[OBSERVATION, ACTION], out_keys=[out_key])
