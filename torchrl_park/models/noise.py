"""Training-side bounded noise: the perturbation of the modified loss
``E||T(s + ds, a + da) - s'||^2`` (the report's eq. 7 noise on the model's inputs; targets stay
clean), drawn from its own seeded generator. The noise itself and the env-side transform live in
``torchrl_park.envs.noise``.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from torchrl_park.envs.noise import BoundedGaussianNoise, BoundedNoiseTransform, make_generator

__all__ = ["BoundedGaussianNoise", "BoundedNoiseTransform", "NoiseAugmentation"]


@dataclass(frozen=True)
class NoiseAugmentation:
    """Training-time perturbation of the inputs of the modified loss."""

    observation: BoundedGaussianNoise = BoundedGaussianNoise()
    """Noise added to the input state ``s`` (targets ``s'`` stay clean)."""
    action: BoundedGaussianNoise = BoundedGaussianNoise()
    """Noise added to the input action ``a``."""
    seed: int = 0
    """Seed of the augmentation's own generator."""

    def __post_init__(self):
        for name in ("observation", "action"):
            if not isinstance(getattr(self, name), BoundedGaussianNoise):
                raise TypeError(f"NoiseAugmentation.{name} must be a BoundedGaussianNoise")

    @property
    def active(self) -> bool:
        return self.observation.active or self.action.active

    def generator(self, device: torch.device | str = "cpu") -> torch.Generator:
        return make_generator(self.seed, device)

    def perturb(self, observation: torch.Tensor, action: torch.Tensor,
                generator: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
        return self.observation.perturb(observation, generator), self.action.perturb(action, generator)
