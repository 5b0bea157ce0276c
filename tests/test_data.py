"""Datasets: collection layout, episode ids, split without leakage, atomic save / strict load."""

import os

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule

from torchrl_park import data as D
from torchrl_park.envs.highway import HighwayParkingEnv

N = 70


def _factory():
    # 2 s episodes at 5 Hz (11 steps with highway-env's float clock): several episodes in N.
    return HighwayParkingEnv({"vehicles_count": 2, "duration": 2})


@pytest.fixture(scope="module")
def dataset():
    return D.collect_transitions(_factory, N, seed=3, frames_per_batch=30, progress=False)


def test_layout_and_episode_ids(dataset):
    assert dataset.batch_size == (N,)
    assert dataset["observation"].shape == (N, 6) and dataset["action"].shape == (N, 2)
    assert dataset["next", "observation"].shape == (N, 6)
    assert dataset["episode"].dtype == torch.int64 and dataset["obstacles"].shape == (N, 6, 6)
    assert dataset["obstacles_mask"].all()  # 4 walls + 2 parked cars, no padding
    assert "collector" not in dataset.keys()
    episodes = dataset["episode"]
    assert len(torch.unique(episodes)) >= 5
    # Within an episode, consecutive transitions chain; every episode but the last ends done.
    for ep in torch.unique(episodes):
        rows = dataset[episodes == ep]
        torch.testing.assert_close(rows["next", "observation"][:-1], rows["observation"][1:],
                                   rtol=0, atol=0)
        if ep != episodes[-1]:
            assert rows["next", "done"][-1] and not rows["next", "done"][:-1].any()
    assert (dataset["action"].abs() <= 1).all()


def test_same_seed_same_dataset_other_seed_differs(dataset):
    again = D.collect_transitions(_factory, N, seed=3, frames_per_batch=30, progress=False)
    assert (again == dataset).all()
    other = D.collect_transitions(_factory, 20, seed=4, frames_per_batch=20, progress=False)
    assert not torch.equal(other["action"], dataset["action"][:20])


def test_random_action_repeat_holds_actions():
    policy = D.RandomActionRepeat(-torch.ones(2), torch.ones(2), action_repeat=3, seed=0)
    actions = torch.stack([policy(TensorDict({}, batch_size=[4]))["action"] for _ in range(9)])
    assert actions.shape == (9, 4, 2) and (actions.abs() <= 1).all()
    for start in (0, 3, 6):
        assert (actions[start:start + 3] == actions[start]).all()
    assert not torch.equal(actions[0], actions[3])
    with pytest.raises(ValueError, match="action_repeat"):
        D.RandomActionRepeat(-torch.ones(2), torch.ones(2), action_repeat=0, seed=0)


def test_user_policy_is_used():
    zero = TensorDictModule(lambda obs: torch.zeros(*obs.shape[:-1], 2), ["observation"],
                            ["action"])
    td = D.collect_transitions(_factory, 15, seed=0, policy=zero, progress=False)
    assert len(td) == 15 and (td["action"] == 0).all()


def test_collect_rejects_bad_arguments():
    with pytest.raises(ValueError, match="num_transitions"):
        D.collect_transitions(_factory, 0, seed=0)
    with pytest.raises(TypeError, match="env_or_factory"):
        D.collect_transitions("highway", 10, seed=0)


def test_split_by_episode_has_no_leakage(dataset):
    train, val = D.split_by_episode(dataset, 0.3, seed=0)
    train_eps, val_eps = set(train["episode"].tolist()), set(val["episode"].tolist())
    assert train_eps and val_eps and not (train_eps & val_eps)
    assert train_eps | val_eps == set(dataset["episode"].tolist())
    assert len(train) + len(val) == len(dataset)
    again, _ = D.split_by_episode(dataset, 0.3, seed=0)
    assert (again == train).all()
    for bad in (-0.1, 1.0, "0.2"):
        with pytest.raises(ValueError, match="val_fraction"):
            D.split_by_episode(dataset, bad, seed=0)


def test_to_replay_buffer_samples_repeat_with_seed(dataset):
    a = D.to_replay_buffer(dataset, batch_size=8, seed=1)
    b = D.to_replay_buffer(dataset, batch_size=8, seed=1)
    assert len(a) == N
    sa, sb = a.sample(), b.sample()
    assert sa.batch_size == (8,) and (sa == sb).all()


def test_round_trip_is_bit_identical(dataset, tmp_path):
    path = D.save_dataset(dataset, tmp_path / "d.pt")
    loaded = D.load_dataset(path)
    assert loaded.batch_size == dataset.batch_size
    keys = set(dataset.keys(True, True))
    assert set(loaded.keys(True, True)) == keys
    for key in keys:
        assert loaded[key].dtype == dataset[key].dtype
        assert torch.equal(loaded[key], dataset[key]), key
    assert not [p for p in os.listdir(tmp_path) if p.endswith(".tmp")]


def test_crash_mid_write_keeps_previous_dataset(dataset, tmp_path, monkeypatch):
    path = D.save_dataset(dataset, tmp_path / "d.pt")
    before = path.read_bytes()

    def dying_save(obj, f):
        f.write(b"PK\x03\x04 half a file")
        raise KeyboardInterrupt("power cut")

    monkeypatch.setattr(D.torch, "save", dying_save)
    with pytest.raises(KeyboardInterrupt):
        D.save_dataset(dataset[:10], path)
    assert path.read_bytes() == before
    assert not [p for p in os.listdir(tmp_path) if p != "d.pt"]


def test_truncated_file_is_a_clear_error(dataset, tmp_path):
    path = D.save_dataset(dataset, tmp_path / "d.pt")
    raw = path.read_bytes()
    path.write_bytes(raw[: len(raw) // 2])
    with pytest.raises(ValueError, match="truncated or corrupted"):
        D.load_dataset(path)


def test_foreign_files_are_refused(tmp_path):
    text = tmp_path / "notes.txt"
    text.write_text("not a dataset")
    with pytest.raises(ValueError, match="not a readable"):
        D.load_dataset(text)
    foreign = tmp_path / "foreign.pt"
    torch.save({"weights": torch.zeros(3)}, foreign)
    with pytest.raises(ValueError, match="format marker"):
        D.load_dataset(foreign)
    newer = tmp_path / "newer.pt"
    torch.save({"format": D.FORMAT, "version": 99}, newer)
    with pytest.raises(ValueError, match="version"):
        D.load_dataset(newer)


def test_wrong_layout_is_refused(dataset, tmp_path):
    # Missing key in a file carrying our marker.
    partial = dataset.exclude("episode")
    keys = [list(k) if isinstance(k, tuple) else [k] for k in partial.keys(True, True)]
    payload = {"format": D.FORMAT, "version": D.FORMAT_VERSION, "num_transitions": N,
               "keys": keys, "tensors": [partial.get(tuple(k)) for k in keys]}
    torch.save(payload, tmp_path / "missing.pt")
    with pytest.raises(ValueError, match="episode"):
        D.load_dataset(tmp_path / "missing.pt")
    # Wrong shape is refused on save as well, naming the key.
    bad = dataset.exclude("action").set("action", torch.zeros(N, 3))
    with pytest.raises(ValueError, match="action"):
        D.save_dataset(bad, tmp_path / "bad.pt")
    with pytest.raises(ValueError, match="batch size"):
        D.save_dataset(dataset.reshape(7, 10), tmp_path / "bad.pt")


def _assert_episodes_chain(td):
    for ep in torch.unique(td["episode"]):
        rows = td[td["episode"] == ep]
        assert torch.equal(rows["next", "observation"][:-1], rows["observation"][1:]), int(ep)
        assert not rows["next", "done"][:-1].any(), int(ep)


def test_batched_envs_get_distinct_episode_ids():
    from torchrl.envs import SerialEnv

    from torchrl_park.envs import ParkingEnv

    serial = D.collect_transitions(lambda: SerialEnv(2, _factory), 44, seed=0,
                                   frames_per_batch=22, progress=False)
    # Two sub-envs x 2 batches: at least 4 distinct episodes, none mixing sub-envs.
    assert len(torch.unique(serial["episode"])) >= 4
    _assert_episodes_chain(serial)
    parking = D.collect_transitions(lambda: ParkingEnv(scenario="empty", batch_size=(2,)), 40,
                                    seed=0, frames_per_batch=20, progress=False)
    assert len(torch.unique(parking["episode"])) >= 2 and "obstacles" in parking.keys()
    _assert_episodes_chain(parking)


def test_collect_cli_writes_a_loadable_dataset(tmp_path, capsys):
    import importlib.util
    import sys
    from pathlib import Path

    script = Path(__file__).resolve().parents[1] / "recipes" / "collect.py"
    spec = importlib.util.spec_from_file_location("collect_recipe", script)
    recipe = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = recipe  # dataclasses look the module up while building the class
    spec.loader.exec_module(recipe)
    out = tmp_path / "hw.pt"
    # The highway env's CLI name is the recipe's default (the name moved to the env registry).
    import dataclasses

    highway = next(f.default for f in dataclasses.fields(recipe.CollectOptions) if f.name == "env")
    recipe.main(["--env", highway, "--num-transitions", "25", "--duration", "2",
                 "--out", str(out)])
    assert len(D.load_dataset(out)) == 25
    assert "wrote 25 transitions" in capsys.readouterr().out
    with pytest.raises(ValueError, match=r"env.*carla|carla.*env"):
        recipe.parse_options(["--env", "carla", "--out", str(out)])


def _raw_save(td, path):
    """Write ``td`` in the dataset format without save_dataset's checks (a damaged file)."""
    keys = [list(k) if isinstance(k, tuple) else [k] for k in td.keys(True, True)]
    torch.save({"format": D.FORMAT, "version": D.FORMAT_VERSION, "num_transitions": len(td),
                "keys": keys, "tensors": [td.get(tuple(k)) for k in keys]}, path)
    return path


@pytest.mark.parametrize("key, rows, value", [
    (("next", "observation"), [41], float("nan")),
    (("action",), [5, 9], float("inf")),
    (("observation",), [12, 3, 60], -float("inf")),
    (("next", "reward"), [0], float("nan")),
])
def test_non_finite_values_are_refused_at_load_with_count_index_and_key(dataset, tmp_path, key,
                                                                         rows, value):
    bad = dataset.clone()
    bad.get(key)[rows, 0] = value
    path = _raw_save(bad, tmp_path / "bad.pt")
    name = key[0] if len(key) == 1 else key
    with pytest.raises(ValueError) as info:
        D.load_dataset(path)
    message = str(info.value)
    assert str(path) in message
    assert f"{len(rows)} non-finite (NaN/inf) value(s) in {len(rows)} of {N} transitions" in message
    assert f"the first is transition {min(rows)}, key {name!r}" in message
    # the same guard on save, so a bad dataset is never written
    with pytest.raises(ValueError, match=f"first is transition {min(rows)}"):
        D.save_dataset(bad, tmp_path / "other.pt")
    assert not (tmp_path / "other.pt").exists()


def test_first_offending_transition_wins_across_keys(dataset):
    bad = dataset.clone()
    bad["action"][30, 1] = float("nan")
    bad["next", "observation"][7, :] = float("nan")
    with pytest.raises(ValueError, match=r"7 non-finite .* in 2 of 70 transitions; the first is "
                                         r"transition 7, key \('next', 'observation'\)"):
        D.check_dataset_layout(bad)
    D.check_dataset_layout(bad, finite=False)  # the layout itself is fine


def test_damaged_file_message_never_advises_unsafe_loading(tmp_path):
    path = tmp_path / "random.pt"
    path.write_bytes(bytes(range(256)) * 20)
    with pytest.raises(ValueError, match="not a readable torchrl_park dataset") as info:
        D.load_dataset(path)
    assert "weights_only" not in str(info.value)
