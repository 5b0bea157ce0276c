"""World models, ensembles and interval bounds: shapes, invariances, vectorisation, soundness."""

import math

import pytest
import torch

from torchrl_park.envs.dynamics import CarDynamics
from torchrl_park.models import interval as iv
from torchrl_park.models.bicycle import KinematicBicycleModel
from torchrl_park.models.ensemble import Ensemble, make_ensemble
from torchrl_park.models.world_models import (
    MODEL_TYPES,
    PriorResidualModel,
    ResidualModel,
    StructuredModel,
    as_tensordict_module,
    decode_change,
    encode_change,
)

MODELS = [StructuredModel, ResidualModel, PriorResidualModel]


def random_states(n, seed=0, dtype=torch.float32):
    g = torch.Generator().manual_seed(seed)
    obs = torch.empty(n, 6, dtype=dtype)
    obs[:, :2] = (torch.rand(n, 2, generator=g, dtype=dtype) - 0.5) * 40
    heading = (torch.rand(n, generator=g, dtype=dtype) - 0.5) * 2 * math.pi
    speed = (torch.rand(n, generator=g, dtype=dtype) - 0.4) * 5
    obs[:, 2] = speed * heading.cos()
    obs[:, 3] = speed * heading.sin()
    obs[:, 4] = heading.cos()
    obs[:, 5] = heading.sin()
    act = torch.rand(n, 2, generator=g, dtype=dtype) * 2 - 1
    return obs, act


def randomise_weights(model, seed=0):
    """Non-trivial weights everywhere (PriorResidual's residual starts at zero)."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, p in model.named_parameters():
            if not name.startswith("log_"):
                p.copy_(torch.randn(p.shape, generator=g) * 0.3)
    return model


@pytest.mark.parametrize("cls", MODELS)
def test_forward_any_batch_shape(cls):
    model = cls()
    obs, act = random_states(12)
    out = model(obs.reshape(3, 4, 6), act.reshape(3, 4, 2))
    assert out.shape == (3, 4, 6)
    flat = model(obs, act)
    torch.testing.assert_close(out.reshape(12, 6), flat)
    # Broadcasting one state against many actions.
    assert model(obs[0], act).shape == (12, 6)


@pytest.mark.parametrize("cls", MODELS)
def test_bad_shapes_raise(cls):
    with pytest.raises(ValueError, match="observation"):
        cls()(torch.zeros(4, 5), torch.zeros(4, 2))
    with pytest.raises(ValueError, match="action"):
        cls()(torch.zeros(4, 6), torch.zeros(4, 3))


@pytest.mark.parametrize("cls", [ResidualModel, PriorResidualModel])
def test_translation_invariance(cls):
    model = randomise_weights(cls())
    obs, act = random_states(64, dtype=torch.float64)
    model = model.double()
    shift = torch.tensor([7.25, -3.5, 0, 0, 0, 0], dtype=torch.float64)
    torch.testing.assert_close(model(obs + shift, act), model(obs, act) + shift, atol=1e-9, rtol=0)


def test_structured_model_is_faithful_and_position_masked():
    model = randomise_weights(StructuredModel()).double()
    assert model.A1.in_features == 8 and model.A1.out_features == 64  # notebook: hidden_size=64
    assert model.A2.out_features == 36 and model.B2.out_features == 12
    obs, act = random_states(32, dtype=torch.float64)
    shift = torch.tensor([5.0, -2.0, 0, 0, 0, 0], dtype=torch.float64)
    # The A/B networks ignore position ...
    A0, B0 = model.matrices(obs, act)
    A1, B1 = model.matrices(obs + shift, act)
    torch.testing.assert_close(A0, A1)
    torch.testing.assert_close(B0, B1)
    # ... but A s still multiplies x, y (the notebook's model), so the shift leaks linearly:
    expected = model(obs, act) + shift + model.dt * (A0 @ shift)
    torch.testing.assert_close(model(obs + shift, act), expected)
    assert not torch.allclose(model(obs + shift, act), model(obs, act) + shift)
    # The optional exact variant is invariant.
    exact = randomise_weights(StructuredModel(exact_translation_invariance=True)).double()
    torch.testing.assert_close(exact(obs + shift, act), exact(obs, act) + shift, atol=1e-9, rtol=0)


def test_residual_model_is_rotation_equivariant():
    model = randomise_weights(ResidualModel()).double()
    obs, act = random_states(16, dtype=torch.float64)
    angle = 0.7
    c, s = math.cos(angle), math.sin(angle)
    R = torch.tensor([[c, -s], [s, c]], dtype=torch.float64)

    def rotate(x):
        parts = [x[..., i:i + 2] @ R.T for i in (0, 2, 4)]
        return torch.cat(parts, -1)

    torch.testing.assert_close(model(rotate(obs), act), rotate(model(obs, act)), atol=1e-9, rtol=0)


def test_encode_decode_change_round_trip():
    bike = KinematicBicycleModel()
    obs, act = random_states(50, dtype=torch.float64)
    nxt = bike(obs, act)
    torch.testing.assert_close(decode_change(obs, encode_change(obs, nxt)), nxt)


def test_prior_residual_with_given_values_is_that_bicycle():
    dynamics = CarDynamics(wheelbase=2.5, drag=0.3, max_acceleration=2.0, steering_gain=0.8)
    bike = KinematicBicycleModel(dynamics)
    model = PriorResidualModel(wheelbase=2.5, drag=0.3, max_acceleration=2.0, steering_gain=0.8,
                               max_steering=dynamics.max_steering, max_speed=dynamics.max_speed,
                               max_reverse_speed=dynamics.max_reverse_speed).double()
    obs, act = random_states(200, dtype=torch.float64)
    # float32 log-parameters round the physical values by ~1e-7 relative.
    torch.testing.assert_close(model(obs, act), bike(obs, act), atol=1e-6, rtol=0)
    params = model.physical_params()
    assert all(params[k] > 0 for k in ("wheelbase", "max_acceleration", "drag", "steering_gain"))
    with pytest.raises(ValueError, match="unknown"):
        PriorResidualModel(mass=3.0)


@pytest.mark.parametrize("cls", MODELS)
def test_tensordict_module(cls):
    from tensordict import TensorDict

    obs, act = random_states(5)
    model = cls()
    td = TensorDict({"observation": obs, "action": act}, batch_size=[5])
    out = as_tensordict_module(model)(td)
    torch.testing.assert_close(out["next", "observation"], model(obs, act))
    td2 = as_tensordict_module(model, out_key="observation")(td.clone())
    torch.testing.assert_close(td2["observation"], model(obs, act))


def _check_sound(fn, forward, obs, act, radius_obs, radius_act, samples=64, seed=0):
    g = torch.Generator().manual_seed(seed)
    obs_lo, obs_hi = obs - radius_obs, obs + radius_obs
    act_lo, act_hi = act - radius_act, act + radius_act
    lo, hi = fn(obs_lo, obs_hi, act_lo, act_hi)
    assert lo.shape == hi.shape
    assert torch.all(lo <= hi)
    for _ in range(samples):
        o = obs_lo + (obs_hi - obs_lo) * torch.rand(obs.shape, generator=g, dtype=obs.dtype)
        a = act_lo + (act_hi - act_lo) * torch.rand(act.shape, generator=g, dtype=act.dtype)
        y = forward(o, a)
        tol = 1e-5 * (1 + y.abs())
        assert torch.all(y >= lo - tol) and torch.all(y <= hi + tol), "sample escaped the interval"
    # The box's corners are in the input box too.
    y = forward(obs_lo, act_hi)
    tol = 1e-5 * (1 + y.abs())
    assert torch.all(y >= lo - tol) and torch.all(y <= hi + tol)
    return lo, hi


@pytest.mark.parametrize("cls", MODELS)
@pytest.mark.parametrize("trained_like", [False, True])
def test_interval_soundness(cls, trained_like):
    model = cls()
    if trained_like:
        randomise_weights(model, seed=3)
    obs, act = random_states(40, seed=1)
    lo, hi = _check_sound(model.forward_interval, model, obs, act, 0.05, 0.05)
    # A point box collapses to (nearly) the point prediction.
    p_lo, p_hi = model.forward_interval(obs, obs, act, act)
    y = model(obs, act)
    assert torch.all(p_lo <= y + 1e-4) and torch.all(p_hi >= y - 1e-4)


def test_bicycle_interval_sound_including_heading_wrap_and_reverse():
    bike = KinematicBicycleModel()
    obs, act = random_states(100, seed=2, dtype=torch.float64)
    obs[:10, 4], obs[:10, 5] = -1.0, 0.0  # heading at the atan2 branch cut (pi)
    obs[10:20, 2:4] = 0.0  # standstill: speed sign ambiguous
    _check_sound(lambda *b: iv.kinematic_bicycle_interval(bike, *b), bike, obs, act, 0.03, 0.1)
    # Wider boxes: still sound.
    _check_sound(lambda *b: iv.kinematic_bicycle_interval(bike, *b), bike, obs, act, 0.5, 0.5)


def test_interval_primitives_sound():
    g = torch.Generator().manual_seed(0)
    lo = (torch.rand(500, generator=g) - 0.5) * 20
    hi = lo + torch.rand(500, generator=g) * 8
    a_lo = torch.rand(500, generator=g) - 0.5
    a_hi = a_lo + torch.rand(500, generator=g)
    for t in torch.linspace(0, 1, 11):
        x = lo + t * (hi - lo)
        y = a_lo + (1 - t) * (a_hi - a_lo)
        for fn, op in ((torch.cos, iv.cos), (torch.sin, iv.sin)):
            out_lo, out_hi = op((lo, hi))
            assert torch.all(fn(x) >= out_lo - 1e-6) and torch.all(fn(x) <= out_hi + 1e-6)
        m_lo, m_hi = iv.mul((lo, hi), (a_lo, a_hi))
        assert torch.all(x * y >= m_lo - 1e-5) and torch.all(x * y <= m_hi + 1e-5)
    # cos over an interval containing 0 reaches 1; over one containing pi reaches -1.
    assert iv.cos((torch.tensor(-0.1), torch.tensor(0.2)))[1] == 1.0
    assert iv.cos((torch.tensor(3.0), torch.tensor(3.3)))[0] == -1.0
    with pytest.raises(ValueError, match="lower bound"):
        iv.check_interval(torch.ones(2), torch.zeros(2))


# ----------------------------------------------------------------------------------------------
# Ensemble
# ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("cls", MODELS)
def test_ensemble_matches_members(cls):
    ensemble = make_ensemble(cls, 3, seed=5)
    for k in range(3):
        randomise_weights_member = ensemble.member(k)
        assert isinstance(randomise_weights_member, cls)
    obs, act = random_states(30)
    out = ensemble(obs, act)
    assert out.shape == (3, 30, 6) and ensemble.num_members == 3
    members = [ensemble.member(k) for k in range(3)]
    ref = torch.stack([m(obs, act) for m in members])
    torch.testing.assert_close(out, ref)
    # Per-member states, shared actions (open-loop rollouts).
    out2 = ensemble(out, act)
    torch.testing.assert_close(out2, torch.stack([m(out[k], act) for k, m in enumerate(members)]))
    # Both per member.
    acts = act.expand(3, 30, 2) * torch.tensor([1.0, 0.5, -1.0]).view(3, 1, 1)
    out3 = ensemble(out, acts, per_member=True)
    torch.testing.assert_close(out3, torch.stack([m(out[k], acts[k]) for k, m in enumerate(members)]))
    # Per-member intervals are sound.
    lo, hi = ensemble.forward_interval(obs - 0.02, obs + 0.02, act - 0.02, act + 0.02)
    assert lo.shape == (3, 30, 6)
    assert torch.all(lo <= out + 1e-5) and torch.all(hi >= out - 1e-5)
    for k, m in enumerate(members):
        m_lo, m_hi = m.forward_interval(obs - 0.02, obs + 0.02, act - 0.02, act + 0.02)
        torch.testing.assert_close(lo[k], m_lo)
        torch.testing.assert_close(hi[k], m_hi)


def test_ensemble_members_differ_and_disagreement():
    ensemble = make_ensemble(ResidualModel, 4, seed=0)
    obs, act = random_states(20)
    out = ensemble(obs, act)
    assert not torch.allclose(out[0], out[1])
    spread = ensemble.disagreement(obs, act)
    assert spread.shape == (4, 20)
    torch.testing.assert_close(spread, (out - out.mean(0)).norm(dim=-1))
    same = Ensemble([ensemble.member(0), ensemble.member(0)])
    assert same.disagreement(obs, act).abs().max() == 0
    # Seeded construction is reproducible.
    again = make_ensemble(ResidualModel, 4, seed=0)
    torch.testing.assert_close(again(obs, act), out)


def test_ensemble_rejects_mixed_members_and_bad_inputs():
    with pytest.raises(TypeError, match="one type"):
        Ensemble([ResidualModel(), StructuredModel()])
    with pytest.raises(ValueError, match="kwargs"):
        Ensemble([ResidualModel(hidden_size=8), ResidualModel(hidden_size=16)])
    ensemble = make_ensemble(ResidualModel, 3)
    with pytest.raises(ValueError, match="leading dim K=3"):
        ensemble(torch.zeros(4, 10, 6), torch.zeros(10, 2))


def test_model_registry_names():
    assert set(MODEL_TYPES) == {"StructuredModel", "ResidualModel", "PriorResidualModel"}


def test_highway_prior_structure_is_close_to_highway_env_car_and_its_interval_sound():
    from torchrl_park.models.highway_vehicle import (
        HighwayVehicleModel,
        HighwayVehicleParams,
        highway_prior,
    )

    car = HighwayVehicleParams()
    # With highway-env's values (wheelbase = length, its accel, no drag) the prior differs from
    # Vehicle.step only in the update order (speed before position): a few cm per decision.
    model = PriorResidualModel(**highway_prior(car), wheelbase=car.length, max_acceleration=car.max_acceleration,
                               drag=1e-9, steering_gain=1.0).double()
    obs, act = random_states(200, dtype=torch.float64)
    exact = HighwayVehicleModel(car)(obs, act)
    ours = model(obs, act)
    assert (ours - exact)[..., :2].abs().max() < 0.1
    assert (ours - exact)[..., 2:].abs().max() < 1.1  # 5 m/s^2 x 0.2 s on the speed, at most
    speed = (ours[..., 2] ** 2 + ours[..., 3] ** 2).sqrt()
    torch.testing.assert_close(ours[..., 2:4], speed[..., None] * ours[..., 4:6] * torch.sign(
        (ours[..., 2:4] * ours[..., 4:6]).sum(-1, keepdim=True)))  # velocity along the heading
    flat = PriorResidualModel(**highway_prior(car))
    randomise_weights(flat, seed=4)
    _check_sound(flat.forward_interval, flat, *random_states(40, seed=2), 0.05, 0.05)
