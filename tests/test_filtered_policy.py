"""FilteredObservationPolicy: the wrapped policy sees the observation itself on clean data and
the grey-box filter's state (closer to the truth) under observation noise; rows restart with
their episode; bad arguments are named."""

from __future__ import annotations

import pytest
import torch
from greybox_data import drive
from tensordict import TensorDict
from tensordict.nn import TensorDictModuleBase

from torchrl_park import contract as K
from torchrl_park.envs.dynamics import CarDynamics
from torchrl_park.models.greybox import dataset_from_rollouts, fit_greybox
from torchrl_park.planning.filtered_policy import FilteredObservationPolicy

CAR = CarDynamics()


class _Scripted(TensorDictModuleBase):
    """Sends the scripted actions in turn and records the observations it was given."""

    def __init__(self, actions):
        super().__init__()
        self.in_keys, self.out_keys = [K.OBSERVATION, K.DESIRED_GOAL], [K.ACTION]
        self.actions, self.t, self.seen = actions, 0, []

    def reset(self):
        self.t = 0

    def forward(self, td):
        self.seen.append(td.get(K.OBSERVATION).clone())
        td.set(K.ACTION, self.actions[:, self.t].float())
        self.t += 1
        return td


@pytest.fixture(scope="module")
def fit(_one_thread):
    obs, actions = drive(CAR, 12, 60, seed=0)
    return fit_greybox(dataset_from_rollouts(obs, actions))


def _run(fit, obs, actions, goal=None):
    b, t = actions.shape[:2]
    inner = _Scripted(actions)
    policy = FilteredObservationPolicy(inner, fit)
    goal = torch.zeros(b, 6) if goal is None else goal
    for step in range(t):
        td = TensorDict({K.OBSERVATION: obs[:, step].float(), K.DESIRED_GOAL: goal[:, step] if goal.dim() == 3 else goal},
                        batch_size=[b])
        out = policy(td)
        assert torch.equal(out.get(K.OBSERVATION), obs[:, step].float())  # the env's entry is kept
    return policy, torch.stack(inner.seen, 1)


def test_clean_observations_pass_through_bit_for_bit(fit):
    obs, actions = drive(CAR, 3, 40, seed=5)
    _, seen = _run(fit, obs, actions)
    assert torch.equal(seen, obs[:, :40].float())


def test_noisy_observations_reach_the_policy_filtered(fit):
    obs, actions = drive(CAR, 8, 80, seed=6)
    g = torch.Generator().manual_seed(7)
    noisy = obs + 0.15 * torch.randn(obs.shape, generator=g, dtype=obs.dtype)
    policy, seen = _run(fit, noisy, actions)
    late = slice(20, 80)
    raw_error = (noisy[:, late, :2] - obs[:, late, :2]).norm(dim=-1).mean()
    seen_error = (seen[:, late, :2].double() - obs[:, late, :2]).norm(dim=-1).mean()
    assert seen_error < 0.5 * raw_error
    assert policy.adaptive.observation_noise()[:, :2].gt(0).all()


def test_a_new_goal_restarts_the_row(fit):
    obs, actions = drive(CAR, 2, 30, seed=8)
    g = torch.Generator().manual_seed(9)
    noisy = obs + 0.15 * torch.randn(obs.shape, generator=g, dtype=obs.dtype)
    goal = torch.zeros(2, 30, 6)
    goal[1, 25:] = 1.0  # row 1 starts a new episode at step 25
    policy, seen = _run(fit, noisy, actions, goal)
    # the restarted row has no noise estimate yet, so its policy sees the raw observation again
    assert torch.equal(seen[1, 25], noisy[1, 25].float())
    assert not torch.equal(seen[0, 25], noisy[0, 25].float())
    policy.keep_rows(torch.tensor([1]))
    assert policy.adaptive.batch_size == 1 and policy._last_obs.shape == (1, 6)


def test_bad_arguments_are_named(fit):
    with pytest.raises(TypeError, match="policy"):
        FilteredObservationPolicy(lambda td: td, fit)
    with pytest.raises(TypeError, match="prior"):
        FilteredObservationPolicy(_Scripted(torch.zeros(1, 1, 2)), "fit")
    with pytest.raises(ValueError, match="delta"):
        FilteredObservationPolicy(_Scripted(torch.zeros(1, 1, 2)), fit, delta=2.0)


def test_the_filtered_main_job_method_plans_with_the_main_jobs_own_ensemble(_one_thread):
    # ensemble+robust+filter is an ablation of the filter alone: its prepare step trains the very
    # ensemble ensemble+robust trains (seeded as that method's), plus the filter's grey-box prior.
    import torchrl_park.evaluation.catalogue  # noqa: F401  (registers the methods)
    from torchrl_park.evaluation.methods import get_methods
    from torchrl_park.evaluation.mismatch import NOMINAL
    from torchrl_park.evaluation.runner import Job, prepare_job

    def job(name):
        return Job(method=get_methods([name])[0], env="perpendicular", seed=0, perturbation=NOMINAL,
                   num_episodes=1, eval_seed=0, quick=True)

    plain, filtered = prepare_job(job("ensemble+robust")), prepare_job(job("ensemble+robust+filter"))
    assert set(filtered) >= {"experiment", "fit"}
    a, b = plain["state_dict"], filtered["experiment"]["state_dict"]
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
