"""Fitting and evaluating world models on transition datasets.

A dataset is a TensorDict ``[N]`` with ``observation``, ``action``, ``("next", "observation")``
and an int64 ``episode`` id (the layout of ``torchrl_park.data``); a TorchRL replay buffer is
accepted too (its whole storage is used). ``fit_world_model`` fits any model of
``torchrl_park.models.world_models`` or an ``Ensemble`` of them (all members in one vectorised
optimiser step, each on its own bootstrap resample), with early stopping on the validation
split and the per-epoch losses recorded for the loss curves of the report.
"""

from __future__ import annotations

import copy
import math
import time
from dataclasses import asdict, dataclass, field

import torch
from tensordict import TensorDictBase
from torch import nn
from tqdm.auto import trange

from torchrl_park.contract import ACTION, EPISODE, OBSERVATION
from torchrl_park.models.ensemble import Ensemble
from torchrl_park.models.noise import NoiseAugmentation

NEXT_OBSERVATION = ("next", OBSERVATION)


NOTEBOOK_STATE_SCALE = (100.0, 100.0, 5.0, 5.0, 1.0, 1.0)
"""highway-env's ``parking-v0`` observation scales: the notebook's state units are metres / these."""


@dataclass(frozen=True)
class TrainConfig:
    """Options of ``fit_world_model``."""

    epochs: int = 300
    """Maximum number of passes over the training split."""
    batch_size: int | None = 256
    """Minibatch size; ``None`` = full batch (one optimiser step per epoch, as in the notebook)."""
    lr: float = 0.01
    """Adam learning rate (the notebook and the report use 0.01)."""
    weight_decay: float = 0.0
    """Adam weight decay."""
    patience: int | None = 30
    """Stop after this many epochs without a validation improvement; ``None`` = never stop early."""
    min_delta: float = 0.0
    """Smallest validation-loss decrease that counts as an improvement."""
    bootstrap: bool = True
    """Ensembles: each member trains on its own resample (with replacement) of the training split."""
    fit_normalization: bool = True
    """Call ``model.fit_normalization`` on the training split first (models that have one)."""
    grad_clip: float | None = None
    """Clip the global gradient norm to this value; ``None`` = no clipping."""
    keep_best: bool = True
    """Restore the weights of the epoch with the lowest validation MSE (False: keep the last
    epoch's, as the notebook does)."""
    loss_scale: tuple[float, ...] | None = None
    """Per-state-dim divisor of the prediction error in the training loss: the MSE is taken in
    those units (the notebook's: highway-env's normalised ``x/100, y/100, vx/5, vy/5, cos, sin``)."""
    seed: int = 0
    """Seed of the shuffling / bootstrap generator (model initialisation is the caller's)."""
    device: str = "cpu"
    """Device the data and model are moved to."""

    def __post_init__(self):
        if self.epochs < 1:
            raise ValueError(f"TrainConfig.epochs must be >= 1, got {self.epochs}")
        if self.batch_size is not None and self.batch_size < 1:
            raise ValueError(f"TrainConfig.batch_size must be >= 1 or None, got {self.batch_size}")
        if not self.lr > 0:
            raise ValueError(f"TrainConfig.lr must be > 0, got {self.lr}")
        if self.patience is not None and self.patience < 1:
            raise ValueError(f"TrainConfig.patience must be >= 1 or None, got {self.patience}")
        if self.loss_scale is not None and (len(self.loss_scale) != 6 or not all(
                math.isfinite(v) and v > 0 for v in self.loss_scale)):
            raise ValueError(f"TrainConfig.loss_scale must be None or 6 finite values > 0, got {self.loss_scale!r}")

    @classmethod
    def notebook(cls, **changes) -> TrainConfig:
        """The highway-env notebook's schedule: full batch, 1500 epochs, Adam lr 0.01, no early
        stop, the last epoch's weights, MSE in highway-env's normalised units (its validation
        split is only plotted, so train it on all transitions: ``fit_world_model(m, data, data)``)."""
        return cls(**{"epochs": 1500, "batch_size": None, "lr": 0.01, "patience": None, "keep_best": False,
                      "loss_scale": NOTEBOOK_STATE_SCALE, **changes})


@dataclass
class TrainHistory:
    """What ``fit_world_model`` did, epoch by epoch."""

    train_loss: list[float] = field(default_factory=list)
    """Mean training loss of each epoch (on the noisy inputs when noise is used)."""
    val_loss: list[float] = field(default_factory=list)
    """Clean one-step validation MSE after each epoch (mean over members for ensembles)."""
    val_loss_members: list[list[float]] = field(default_factory=list)
    """Ensembles: per-member validation MSE after each epoch."""
    best_epoch: int = -1
    """Epoch whose weights were kept (lowest validation loss)."""
    best_val_loss: float = math.inf
    stopped_early: bool = False
    seconds: float = 0.0
    """Wall-clock fit time."""

    def to_dict(self) -> dict:
        return asdict(self)


def as_dataset(data) -> TensorDictBase:
    """A TensorDict of transitions from a TensorDict or a TorchRL replay buffer."""
    if isinstance(data, TensorDictBase):
        td = data
    elif hasattr(data, "storage") and hasattr(data, "__getitem__"):
        td = data[:]
    else:
        raise TypeError(f"expected a TensorDict or a ReplayBuffer of transitions, got {type(data).__name__}")
    td = td.reshape(-1)
    for key in (OBSERVATION, ACTION, NEXT_OBSERVATION):
        if key not in td.keys(include_nested=True):
            raise ValueError(f"transition data lacks key {key!r}; needs observation, action, ('next', 'observation')")
    return td


def _arrays(data, device) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    td = as_dataset(data)
    return (td.get(OBSERVATION).to(device, torch.float32), td.get(ACTION).to(device, torch.float32),
            td.get(NEXT_OBSERVATION).to(device, torch.float32))


def _check_finite(split: str, arrays: tuple[torch.Tensor, ...]) -> None:
    """Refuse NaN/inf inputs: one such row turns every later loss, and the model, into NaN."""
    n = arrays[0].shape[0]
    total, rows, first = 0, torch.zeros(n, dtype=torch.bool, device=arrays[0].device), None
    for key, value in zip((OBSERVATION, ACTION, NEXT_OBSERVATION), arrays, strict=True):
        bad = ~torch.isfinite(value)
        if not bool(bad.any()):
            continue
        per_row = bad.any(-1)
        index = int(per_row.nonzero()[0, 0])
        total += int(bad.sum())
        rows |= per_row
        if first is None or index < first[0]:
            first = (index, key)
    if first is not None:
        raise ValueError(f"fit_world_model: the {split} data holds {total} non-finite (NaN/inf) "
                         f"value(s) in {int(rows.sum())} of {n} transitions; the first is "
                         f"transition {first[0]}, key {first[1]!r}: drop or repair them")


def _predict(model: nn.Module, observation, action, per_member: bool = False):
    if isinstance(model, Ensemble):
        return model(observation, action, per_member=per_member)
    return model(observation, action)


@torch.no_grad()
def _mse_per_member(model: nn.Module, obs, act, nxt) -> torch.Tensor:
    """``[K]`` for an ensemble, ``[1]`` otherwise; evaluated in chunks to bound memory."""
    total = None
    for start in range(0, obs.shape[0], 8192):
        sl = slice(start, start + 8192)
        err = ((_predict(model, obs[sl], act[sl]) - nxt[sl]) ** 2).sum(dim=(-1, -2))
        total = err if total is None else total + err
    return (total / (obs.shape[0] * obs.shape[-1])).reshape(-1)


def one_step_mse(model: nn.Module, data, device: str = "cpu") -> float:
    """Mean squared one-step error over all 6 state dims (mean over members for ensembles)."""
    obs, act, nxt = _arrays(data, device)
    was_training = model.training
    model.eval()
    value = float(_mse_per_member(model, obs, act, nxt).mean())
    model.train(was_training)
    return value


def fit_world_model(model: nn.Module, train_data, val_data, config: TrainConfig | None = None,
                    noise: NoiseAugmentation | None = None, progress: bool = True) -> TrainHistory:
    """Fit ``model`` in place with MSE (the report's loss, or its modified loss with ``noise``).

    Keeps the weights of the epoch with the lowest clean validation MSE (``keep_best``), or the
    last epoch's.
    """
    config = config or TrainConfig()
    if noise is not None and not isinstance(noise, NoiseAugmentation):
        raise TypeError(f"noise must be a NoiseAugmentation or None, got {type(noise).__name__}")
    device = torch.device(config.device)
    model.to(device)
    obs, act, nxt = _arrays(train_data, device)
    v_obs, v_act, v_nxt = _arrays(val_data, device)
    n = obs.shape[0]
    if n == 0 or v_obs.shape[0] == 0:
        raise ValueError(f"empty split: {n} training and {v_obs.shape[0]} validation transitions")
    _check_finite("training", (obs, act, nxt))
    _check_finite("validation", (v_obs, v_act, v_nxt))
    if config.fit_normalization and hasattr(model, "fit_normalization"):
        model.fit_normalization(obs, act, nxt)
    ensemble = isinstance(model, Ensemble)
    k = model.num_members if ensemble else 1
    generator = torch.Generator().manual_seed(config.seed)
    noise_generator = noise.generator(device) if noise is not None and noise.active else None
    if ensemble and config.bootstrap:
        members_rows = torch.randint(n, (k, n), generator=generator)
    else:
        members_rows = torch.arange(n).expand(k, n)
    batch = n if config.batch_size is None else min(config.batch_size, n)
    loss_scale = None if config.loss_scale is None else torch.tensor(config.loss_scale, dtype=obs.dtype, device=device)
    optimizer = torch.optim.Adam(model.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    history = TrainHistory()
    best_state = copy.deepcopy(model.state_dict())
    bad_epochs = 0
    start_time = time.perf_counter()
    bar = trange(config.epochs, desc=f"fit {type(model).__name__}", disable=not progress, leave=False)
    for epoch in bar:
        model.train()
        perm = torch.argsort(torch.rand(k, n, generator=generator), dim=1)
        order = members_rows.gather(1, perm).to(device)
        epoch_loss, steps = 0.0, 0
        for begin in range(0, n, batch):
            rows = order[:, begin:begin + batch] if ensemble else order[0, begin:begin + batch]
            o, a, y = obs[rows], act[rows], nxt[rows]
            if noise_generator is not None:
                o, a = noise.perturb(o, a, noise_generator)
            pred = _predict(model, o, a, per_member=ensemble)
            error = pred - y if loss_scale is None else (pred - y) / loss_scale
            per_member = (error ** 2).mean(dim=(-1, -2)) if ensemble else (error ** 2).mean()
            # Summing member losses gives every member its own gradient: K fits in one step.
            loss = per_member.sum()
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            if config.grad_clip is not None:
                nn.utils.clip_grad_norm_(model.parameters(), config.grad_clip)
            step_loss = float(loss.detach()) / k
            if not math.isfinite(step_loss):
                _diverged(model, best_state, history, "training", step_loss, epoch, config)
            optimizer.step()
            epoch_loss += step_loss
            steps += 1
        model.eval()
        val_members = _mse_per_member(model, v_obs, v_act, v_nxt)
        val = float(val_members.mean())
        if not math.isfinite(val):
            _diverged(model, best_state, history, "validation", val, epoch, config)
        history.train_loss.append(epoch_loss / steps)
        history.val_loss.append(val)
        if ensemble:
            history.val_loss_members.append(val_members.tolist())
        if val < history.best_val_loss - config.min_delta:
            history.best_val_loss, history.best_epoch, bad_epochs = val, epoch, 0
            best_state = copy.deepcopy(model.state_dict())
        else:
            bad_epochs += 1
        bar.set_postfix(train=f"{history.train_loss[-1]:.2e}", val=f"{val:.2e}")
        if config.patience is not None and bad_epochs >= config.patience:
            history.stopped_early = True
            break
    bar.close()
    if config.keep_best:
        model.load_state_dict(best_state)
    model.eval()
    history.seconds = time.perf_counter() - start_time
    return history


def _diverged(model: nn.Module, best_state: dict, history: TrainHistory, which: str, value: float,
              epoch: int, config: TrainConfig) -> None:
    """Stop a fit whose loss is NaN/inf: restore the last finite best weights and say so."""
    model.load_state_dict(best_state)
    model.eval()
    kept = (f"the weights of epoch {history.best_epoch} (validation MSE "
            f"{history.best_val_loss:.3g})" if history.best_epoch >= 0 else "its initial weights")
    raise ValueError(f"fit_world_model: the {which} loss became {value} at epoch {epoch} "
                     f"(0-based); the model keeps {kept}. The data is finite, so the fit "
                     f"diverged: lower TrainConfig.lr (now {config.lr}) or set grad_clip "
                     f"(now {config.grad_clip})")


@torch.no_grad()
def open_loop_error(model: nn.Module, data, horizons=(10, 25, 50), max_windows: int = 512,
                    device: str = "cpu") -> dict[int, dict[str, float]]:
    """Roll the model open-loop along recorded actions of held-out episodes.

    For each horizon H, windows of H consecutive steps inside one episode start from the
    recorded state; the model is fed its own predictions and the recorded actions, and the
    state after H steps is compared with the recorded one. Rows of an episode must be in time
    order (episodes may interleave; they are grouped by the int64 ``episode`` key). Returns
    ``{H: {"mse": ..., "position_error": metres, "position_error_median": metres, "windows":
    count, "diverged": count}}``; ensembles average over members. A prediction that overflowed
    makes the mean errors inf (the median says how the typical window fares); horizons no
    episode is long enough for get NaN and 0 windows.
    """
    td = as_dataset(data)
    if EPISODE not in td.keys():
        raise ValueError(f"open_loop_error needs an int64 {EPISODE!r} key")
    order = torch.sort(td.get(EPISODE), stable=True).indices
    td = td[order]
    episode = td.get(EPISODE)
    obs, act, nxt = _arrays(td, device)
    was_training = model.training
    model.eval()
    results = {}
    n = obs.shape[0]
    for horizon in horizons:
        horizon = int(horizon)
        if horizon < 1:
            raise ValueError(f"horizons must be >= 1, got {horizon}")
        if n < horizon:
            results[horizon] = {"mse": math.nan, "position_error": math.nan, "position_error_median": math.nan,
                                "windows": 0, "diverged": 0}
            continue
        same = episode[horizon - 1:] == episode[: n - horizon + 1]
        starts = torch.nonzero(same).squeeze(-1)
        if len(starts) == 0:
            results[horizon] = {"mse": math.nan, "position_error": math.nan, "position_error_median": math.nan,
                                "windows": 0, "diverged": 0}
            continue
        if len(starts) > max_windows:
            pick = torch.linspace(0, len(starts) - 1, max_windows).round().long()
            starts = starts[pick]
        starts = starts.to(device)
        state = obs[starts]
        for step in range(horizon):
            state = _predict(model, state, act[starts + step])
        err = state - nxt[starts + horizon - 1]
        finite = torch.isfinite(err).all(dim=-1)
        # A model that blows up open-loop gets inf (not NaN, which would read as "no data").
        err = torch.where(finite.unsqueeze(-1), err, torch.full_like(err, math.inf))
        position = err[..., :2].norm(dim=-1)
        results[horizon] = {
            "mse": float((err**2).mean()),
            "position_error": float(position.mean()),
            "position_error_median": float(position.median()),
            "windows": int(len(starts)),
            "diverged": int((~finite).sum()),
        }
    model.train(was_training)
    return results
