"""Bounded Gaussian noise: the bound, exactness at zero, seeding, and the env transform."""

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs import EnvBase, TransformedEnv

from torchrl_park.models.noise import (
    BoundedGaussianNoise,
    BoundedNoiseTransform,
    NoiseAugmentation,
    make_generator,
)


class RecordingEnv(EnvBase):
    """Tiny env: observation = running sum of the actions it received; records every action."""

    def __init__(self):
        super().__init__(batch_size=())
        self.observation_spec = Composite(observation=Unbounded(shape=(6,)))
        self.action_spec = Bounded(low=-1.0, high=1.0, shape=(2,))
        self.reward_spec = Unbounded(shape=(1,))
        self.received = []
        self.state = torch.zeros(6)

    def _reset(self, tensordict):
        self.state = torch.arange(6, dtype=torch.float32)
        return TensorDict({"observation": self.state.clone()}, batch_size=())

    def _step(self, tensordict):
        action = tensordict["action"]
        self.received.append(action.clone())
        self.state = self.state + torch.cat([action, torch.zeros(4)])
        return TensorDict({"observation": self.state.clone(), "reward": torch.zeros(1),
                           "done": torch.zeros(1, dtype=torch.bool)}, batch_size=())

    def _set_seed(self, seed):
        return None


@pytest.mark.parametrize("norm", ["l2", "linf"])
def test_bound_holds(norm):
    noise = BoundedGaussianNoise(sigma=2.0, epsilon=0.3, norm=norm)
    delta = noise.sample(torch.zeros(5000, 6), make_generator(0))
    size = delta.norm(dim=-1) if norm == "l2" else delta.abs().amax(-1)
    assert torch.all(size <= 0.3 + 1e-6)
    assert size.max() > 0.29  # large sigma: the projection is active
    # Small sigma: draws inside the ball are left alone (Gaussian, not uniform on the sphere).
    small = BoundedGaussianNoise(sigma=0.01, epsilon=1.0, norm=norm)
    raw = torch.randn(2000, 6, generator=make_generator(1)) * 0.01
    torch.testing.assert_close(small.sample(torch.zeros(2000, 6), make_generator(1)), raw)


def test_zero_noise_is_exact():
    x = torch.randn(100, 6)
    for noise in (BoundedGaussianNoise(0.0, 1.0), BoundedGaussianNoise(1.0, 0.0), BoundedGaussianNoise()):
        g = make_generator(0)
        state = g.get_state()
        out = noise.perturb(x, g)
        assert out is x
        assert torch.equal(g.get_state(), state)  # nothing drawn


def test_same_seed_same_noise():
    noise = BoundedGaussianNoise(sigma=0.1, epsilon=0.2)
    x = torch.zeros(50, 6)
    a = noise.perturb(x, make_generator(3))
    b = noise.perturb(x, make_generator(3))
    c = noise.perturb(x, make_generator(4))
    assert torch.equal(a, b) and not torch.equal(a, c)


def test_config_validation():
    with pytest.raises(ValueError, match="norm"):
        BoundedGaussianNoise(0.1, 0.1, norm="l1")
    with pytest.raises(ValueError, match="sigma"):
        BoundedGaussianNoise(-0.1, 0.1)
    with pytest.raises(TypeError, match="epsilon"):
        BoundedGaussianNoise(0.1, "0.1")
    with pytest.raises(TypeError, match="observation"):
        NoiseAugmentation(observation=0.1)


def test_augmentation_perturbs_both_within_bounds():
    aug = NoiseAugmentation(BoundedGaussianNoise(0.5, 0.1), BoundedGaussianNoise(0.5, 0.05, "linf"), seed=1)
    obs, act = torch.zeros(300, 6), torch.zeros(300, 2)
    o, a = aug.perturb(obs, act, aug.generator())
    assert torch.all(o.norm(dim=-1) <= 0.1 + 1e-6) and torch.all(a.abs() <= 0.05 + 1e-7)
    assert o.abs().sum() > 0 and a.abs().sum() > 0
    o0, a0 = NoiseAugmentation().perturb(obs, act, aug.generator())
    assert o0 is obs and a0 is act


def test_transform_noisy_observation_and_action_clean_log():
    noise = BoundedNoiseTransform(observation_noise=BoundedGaussianNoise(1.0, 0.5),
                                  action_noise=BoundedGaussianNoise(1.0, 0.2), seed=0)
    base = RecordingEnv()
    env = TransformedEnv(base, noise)
    td = env.reset()
    clean_reset = torch.arange(6, dtype=torch.float32)
    assert not torch.equal(td["observation"], clean_reset)  # noise also at reset
    assert (td["observation"] - clean_reset).norm() <= 0.5 + 1e-6
    action = torch.tensor([0.3, -0.4])
    td["action"] = action.clone()
    out = env.step(td)
    assert torch.equal(out["action"], action)  # logged action is the clean one
    received = base.received[-1]
    assert not torch.equal(received, action)  # the simulator got the noisy one
    assert (received - action).norm() <= 0.2 + 1e-6
    expected_next = clean_reset + torch.cat([received, torch.zeros(4)])
    assert (out["next", "observation"] - expected_next).norm() <= 0.5 + 1e-6
    assert not torch.equal(out["next", "observation"], expected_next)


def test_transform_rollout_and_reseed_reproducible():
    def run():
        base = RecordingEnv()
        env = TransformedEnv(base, BoundedNoiseTransform(BoundedGaussianNoise(0.2, 0.3),
                                                         BoundedGaussianNoise(0.2, 0.3), seed=7))
        policy_actions = torch.linspace(-0.5, 0.5, 8).view(4, 2)
        it = iter(policy_actions)

        def policy(td):
            td["action"] = next(it).clone()
            return td

        rollout = env.rollout(4, policy)
        return rollout, torch.stack(base.received), policy_actions

    r1, received1, actions = run()
    r2, received2, _ = run()
    assert torch.equal(r1["action"], actions)
    assert torch.equal(received1, received2)
    assert torch.equal(r1["next", "observation"], r2["next", "observation"])


def test_zero_noise_transform_is_exact():
    base_plain = RecordingEnv()
    base_noisy = RecordingEnv()
    env = TransformedEnv(base_noisy, BoundedNoiseTransform(BoundedGaussianNoise(0.0, 1.0),
                                                           BoundedGaussianNoise(1.0, 0.0)))
    td_a, td_b = base_plain.reset(), env.reset()
    assert torch.equal(td_a["observation"], td_b["observation"])
    for t in range(3):
        action = torch.tensor([0.1 * t, -0.2])
        td_a["action"], td_b["action"] = action.clone(), action.clone()
        out_a, out_b = base_plain.step(td_a), env.step(td_b)
        assert torch.equal(out_a["next", "observation"], out_b["next", "observation"])
        assert torch.equal(base_noisy.received[-1], action)


def test_transform_keys_configurable():
    class TwoKeyEnv(RecordingEnv):
        def __init__(self):
            super().__init__()
            self.observation_spec = Composite(observation=Unbounded(shape=(6,)), goal=Unbounded(shape=(6,)))

        def _reset(self, tensordict):
            out = super()._reset(tensordict)
            out["goal"] = torch.zeros(6)
            return out

        def _step(self, tensordict):
            out = super()._step(tensordict)
            out["goal"] = torch.zeros(6)
            return out

    env = TransformedEnv(TwoKeyEnv(), BoundedNoiseTransform(BoundedGaussianNoise(1.0, 0.1),
                                                            observation_keys=["goal"]))
    td = env.reset()
    assert torch.equal(td["observation"], torch.arange(6, dtype=torch.float32))
    assert td["goal"].abs().sum() > 0
