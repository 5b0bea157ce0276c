"""Bounded Gaussian noise (the report's eq. 7): ``delta ~ N(0, sigma^2)`` projected to ``||delta|| <= epsilon``.

Two uses, both drawing from their own seeded ``torch.Generator`` (``TransformedEnv.set_seed``
seeds only the base env):

* ``BoundedNoiseTransform`` — a TorchRL ``Transform``: noisy observations (at step *and* reset)
  and noisy actions sent to the simulator, while the action logged in the rollout stays clean;
* ``NoiseAugmentation`` (``torchrl_park.models.noise``) — the training-side perturbation of
  the modified loss ``E||T(s + ds, a + da) - s'||^2`` used by ``fit_world_model``.

``sigma == 0`` or ``epsilon == 0`` returns the input tensor itself and draws nothing, so the
noiseless path is reproduced bit for bit.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from torchrl.envs.transforms import Transform

from torchrl_park.contract import ACTION, OBSERVATION

NORMS = ("l2", "linf")


@dataclass(frozen=True)
class BoundedGaussianNoise:
    """Gaussian noise whose every draw is projected into a norm ball."""

    sigma: float = 0.0
    """Standard deviation of each component before projection (same units as the key)."""
    epsilon: float = 0.0
    """Radius of the ball ``||delta|| <= epsilon`` the draw is projected onto."""
    norm: str = "l2"
    """Ball norm over the last dimension: ``"l2"`` (rescale onto the sphere) or ``"linf"`` (clip)."""

    def __post_init__(self):
        for name in ("sigma", "epsilon"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise TypeError(f"BoundedGaussianNoise.{name} must be a number, got {type(value).__name__}")
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"BoundedGaussianNoise.{name} must be finite and >= 0, got {value!r}")
        if self.norm not in NORMS:
            raise ValueError(f"BoundedGaussianNoise.norm must be one of {NORMS}, got {self.norm!r}")

    @property
    def active(self) -> bool:
        return self.sigma > 0 and self.epsilon > 0

    def project(self, delta: torch.Tensor) -> torch.Tensor:
        """Project onto ``||delta|| <= epsilon`` along the last dimension."""
        if self.norm == "linf":
            return delta.clamp(-self.epsilon, self.epsilon)
        length = delta.norm(dim=-1, keepdim=True)
        factor = torch.clamp(self.epsilon / length.clamp_min(torch.finfo(delta.dtype).tiny), max=1.0)
        return delta * factor

    def sample(self, like: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        """A projected draw with the shape, dtype and device of ``like``."""
        if not self.active:
            return torch.zeros_like(like)
        raw = torch.randn(like.shape, generator=generator, dtype=like.dtype, device=like.device)
        return self.project(raw * self.sigma)

    def perturb(self, x: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        """``x + delta``; the very same tensor ``x`` when the noise is inactive."""
        if not self.active:
            return x
        return x + self.sample(x, generator)


def make_generator(seed: int, device: torch.device | str = "cpu") -> torch.Generator:
    generator = torch.Generator(device=device)
    generator.manual_seed(int(seed))
    return generator


class BoundedNoiseTransform(Transform):
    """Bounded Gaussian noise on observations (step and reset) and on the simulator's actions.

    Action noise goes through the inverse pass: ``TransformedEnv`` hands ``inv`` a shallow copy
    of the rollout's TensorDict, so the noisy action replaces the entry only in what the base
    env receives; the ``action`` stored in the rollout is the policy's clean one. Noisy actions
    are clipped to ``action_bounds`` (the env's box) when given.
    """

    def __init__(
        self,
        observation_noise: BoundedGaussianNoise | None = None,
        action_noise: BoundedGaussianNoise | None = None,
        observation_keys: Sequence = (OBSERVATION,),
        action_key=ACTION,
        action_bounds: tuple[float, float] | None = (-1.0, 1.0),
        seed: int = 0,
    ):
        observation_noise = observation_noise or BoundedGaussianNoise()
        action_noise = action_noise or BoundedGaussianNoise()
        for name, value in (("observation_noise", observation_noise), ("action_noise", action_noise)):
            if not isinstance(value, BoundedGaussianNoise):
                raise TypeError(f"{name} must be a BoundedGaussianNoise, got {type(value).__name__}")
        observation_keys = list(observation_keys)
        super().__init__(in_keys=observation_keys, out_keys=observation_keys,
                         in_keys_inv=[action_key], out_keys_inv=[action_key])
        self.observation_noise = observation_noise
        self.action_noise = action_noise
        self.action_bounds = action_bounds
        self.seed = int(seed)
        self.generator = make_generator(self.seed)

    def reseed(self, seed: int | None = None) -> None:
        """Restart the noise stream (``TransformedEnv.set_seed`` does not reach it)."""
        self.seed = self.seed if seed is None else int(seed)
        self.generator.manual_seed(self.seed)

    def _generator_for(self, x: torch.Tensor) -> torch.Generator:
        if self.generator.device != x.device:
            self.generator = make_generator(self.seed, x.device)
        return self.generator

    def _apply_transform(self, obs: torch.Tensor) -> torch.Tensor:
        return self.observation_noise.perturb(obs, self._generator_for(obs))

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return self._call(tensordict_reset)

    def _inv_apply_transform(self, action: torch.Tensor) -> torch.Tensor:
        noisy = self.action_noise.perturb(action, self._generator_for(action))
        if noisy is not action and self.action_bounds is not None:
            noisy = noisy.clamp(*self.action_bounds)
        return noisy

    def transform_observation_spec(self, observation_spec):
        return observation_spec  # same shapes and dtypes; values may leave the spec's box
