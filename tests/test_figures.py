"""Figures: valid PNGs of sensible size, atomic writes, and clear errors on bad input."""

from __future__ import annotations

import struct

import numpy as np
import pytest

from torchrl_park.viz.figures import (
    plot_loss_curves,
    plot_success_vs_mismatch,
    plot_trajectories,
    wilson_interval,
)

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def png_size(path) -> tuple[int, int]:
    data = path.read_bytes()
    assert data[:8] == PNG_MAGIC, "not a PNG"
    assert data[12:16] == b"IHDR"
    return struct.unpack(">II", data[16:24])


def assert_sensible_png(path):
    width, height = png_size(path)
    assert 200 <= width <= 3000 and 200 <= height <= 3000, (width, height)
    assert path.stat().st_size > 5_000  # a blank canvas compresses to far less
    leftovers = [p.name for p in path.parent.iterdir() if p.name.startswith(".")]
    assert leftovers == [], f"temporary files left behind: {leftovers}"


def lot_episode(rng, success: bool, steps: int = 30, states: bool = False) -> dict:
    obstacles = np.array([
        [0.0, 12.0, 20.0, 0.1, 1.0, 0.0],  # wall
        [0.0, -12.0, 20.0, 0.1, 1.0, 0.0],  # wall
        [6.0, 8.0, 2.35, 0.95, 0.0, 1.0],  # parked car, rotated 90 degrees
        [99.0, 99.0, 1.0, 1.0, 1.0, 0.0],  # padding row
    ])
    t = np.linspace(0.0, 1.0, steps)
    xy = np.stack([-10 + 13 * t, -5 + 13 * t**2 + rng.normal(0, 0.1, steps)], -1)
    if states:
        heading = np.full(steps, np.pi / 2)
        xy = np.concatenate([xy, np.zeros((steps, 2)), np.cos(heading)[:, None], np.sin(heading)[:, None]], -1)
    return {"xy": xy, "obstacles": obstacles, "obstacles_mask": np.array([True, True, True, False]),
            "goal_slot": np.array([3.0, 8.0, 2.6, 1.2, 0.0, 1.0]), "success": success}


def test_loss_curves_png(tmp_path):
    epochs = 40
    decay = np.exp(-np.arange(epochs) / 10)
    histories = {"structured": {"train": 1e-1 * decay + 1e-3, "val": 1.2e-1 * decay + 2e-3},
                 "residual": {"train": list(5e-2 * decay + 1e-4)}}  # no val: allowed
    out = plot_loss_curves(histories, tmp_path / "loss_curves.png")
    assert out == tmp_path / "loss_curves.png"
    assert_sensible_png(out)


def test_loss_curves_overwrites_atomically(tmp_path):
    target = tmp_path / "loss.png"
    target.write_bytes(b"old")
    plot_loss_curves({"m": {"train": [3.0, 2.0, 1.0]}}, target)
    assert target.read_bytes()[:8] == PNG_MAGIC


@pytest.mark.parametrize("histories, message", [
    ({}, "non-empty"),
    ({"m": {"train": []}}, "empty"),
    ({"m": {"val": [1.0]}}, "'train'"),
    ({"m": {"train": [1.0, 2.0], "val": [1.0]}}, "'val' has 1 values but 'train' has 2"),
    ({"m": {"train": [1.0, float("nan")]}}, "NaN"),
    ({"m": {"train": [1.0], "test": [1.0]}}, "unknown keys"),
])
def test_loss_curves_bad_input(tmp_path, histories, message):
    with pytest.raises(ValueError, match=message):
        plot_loss_curves(histories, tmp_path / "x.png")
    assert not (tmp_path / "x.png").exists()


def test_loss_curves_bad_path(tmp_path):
    with pytest.raises(ValueError, match=".png"):
        plot_loss_curves({"m": {"train": [1.0]}}, tmp_path / "x.jpg")
    with pytest.raises(ValueError, match="does not exist"):
        plot_loss_curves({"m": {"train": [1.0]}}, tmp_path / "missing" / "x.png")


def test_trajectories_single_and_per_method(tmp_path):
    rng = np.random.default_rng(0)
    single = [lot_episode(rng, True), lot_episode(rng, False)]
    assert_sensible_png(plot_trajectories(single, tmp_path / "one.png"))
    methods = {"cem": [lot_episode(rng, True), lot_episode(rng, False)],
               "robust": [lot_episode(rng, True, states=True) for _ in range(3)]}
    out = plot_trajectories(methods, tmp_path / "trajectories.png")
    assert_sensible_png(out)
    # Drawing more methods puts more ink on the canvas: the figure is not blank or constant.
    assert out.read_bytes() != (tmp_path / "one.png").read_bytes()


@pytest.mark.parametrize("episodes, error, message", [
    ([], ValueError, "empty"),
    ({"cem": []}, ValueError, "empty"),
    ([{"obstacles": np.zeros((1, 6))}], ValueError, "no 'xy'"),
    ([{"xy": np.zeros((5, 3))}], ValueError, r"\[T >= 1, 2\]"),
    ([{"xy": np.zeros((5, 2)), "obstacles": np.zeros((2, 5))}], ValueError, r"\[M, 6\]"),
    ([{"xy": np.zeros((5, 2)), "obstacles": np.zeros((2, 6)), "obstacles_mask": [True]}], ValueError, "rows"),
    ([{"xy": np.zeros((5, 2)), "goal_slot": [1.0, 2.0]}], ValueError, "goal_slot"),
    ("episodes", TypeError, "list of episode dicts"),
    ([[0.0, 1.0]], TypeError, "must be a dict"),
])
def test_trajectories_bad_input(tmp_path, episodes, error, message):
    with pytest.raises(error, match=message):
        plot_trajectories(episodes, tmp_path / "t.png")


def test_wilson_interval_properties():
    low, high = wilson_interval(0, 20)
    assert low == 0.0 and 0.0 < high < 0.25  # not degenerate at 0/n
    low, high = wilson_interval(20, 20)
    assert 0.75 < low < 1.0 and high == 1.0
    low, high = wilson_interval(10, 20)
    assert low < 0.5 < high and abs((0.5 - low) - (high - 0.5)) < 1e-12  # symmetric at p = 1/2
    narrow = wilson_interval(100, 200)
    assert narrow[1] - narrow[0] < high - low  # more episodes, tighter interval
    with pytest.raises(ValueError, match="successes"):
        wilson_interval(5, 4)


def test_success_vs_mismatch_png(tmp_path):
    table = [{"method": m, "mismatch": s, "successes": k, "episodes": 20}
             for m, ks in {"cem": [18, 12, 5], "robust": [17, 15, 13]}.items()
             for s, k in zip([0.3, 0.0, 0.6], ks, strict=True)]  # unsorted on purpose
    assert_sensible_png(plot_success_vs_mismatch(table, tmp_path / "success.png", xlabel="steering gain error"))


@pytest.mark.parametrize("table, message", [
    ([], "non-empty"),
    ([{"method": "cem", "mismatch": 0.1, "successes": 3}], r"missing \['episodes'\]"),
    ([{"method": "cem", "mismatch": 0.1, "successes": 5, "episodes": 4}], "successes"),
    ([{"method": "cem", "mismatch": 0.1, "successes": 0, "episodes": 0}], "episodes"),
    ([{"method": "cem", "mismatch": float("inf"), "successes": 1, "episodes": 4}], "finite"),
    ([{"method": "cem", "mismatch": 0.1, "successes": 1, "episodes": 4}] * 2, "same mismatch"),
])
def test_success_vs_mismatch_bad_input(tmp_path, table, message):
    with pytest.raises(ValueError, match=message):
        plot_success_vs_mismatch(table, tmp_path / "s.png")


def test_trajectories_from_real_rollout(tmp_path):
    parking = pytest.importorskip("torchrl_park.envs.parking", reason="ParkingEnv not available")
    import torch

    from torchrl_park.evaluation.rollouts import episodes_from_rollout

    steps, batch = 10, 2
    env = parking.ParkingEnv("perpendicular", batch_size=(batch,), seed=0)
    generator = torch.Generator().manual_seed(0)

    def policy(td):
        td["action"] = torch.rand(batch, 2, generator=generator) * 2 - 1
        return td

    rollout = env.rollout(steps, policy, break_when_any_done=False)
    episodes = episodes_from_rollout(rollout)
    assert len(episodes) == batch
    for row, ep in enumerate(episodes):
        assert ep["xy"].shape == (steps + 1, 6)  # every reached state, the final one included
        assert np.allclose(ep["xy"][-1], rollout["next", "observation"][row, -1].numpy())
        assert ep["obstacles"].shape == (int(rollout["obstacles_mask"][row, 0].sum()), 6)
        assert ep["goal_slot"].shape == (6,) and isinstance(ep["success"], bool)
    assert_sensible_png(plot_trajectories({"random": episodes}, tmp_path / "trajectories.png"))


def test_trajectories_one_panel_per_distinct_lot(tmp_path):
    rng = np.random.default_rng(1)
    same_lot = {"cem": [lot_episode(rng, True)], "robust": [lot_episode(rng, False)]}
    other = lot_episode(rng, True)
    other["goal_slot"] = np.array([-3.0, 8.0, 2.6, 1.2, 0.0, 1.0])  # another target: another lot
    one = png_size(plot_trajectories(same_lot, tmp_path / "one.png"))
    two = png_size(plot_trajectories({**same_lot, "drop": [other]}, tmp_path / "two.png"))
    assert two[0] > 1.15 * one[0]  # a second panel beside the first
    with pytest.raises(ValueError, match="max_panels"):
        plot_trajectories(same_lot, tmp_path / "x.png", max_panels=0)
