"""load_checkpoint on damaged and hostile files: one ValueError naming the file and the fault,
fast, never torch's advice to load unsafely."""

from __future__ import annotations

import io
import os
import time

import pytest
import torch

from torchrl_park.models.checkpoint import (
    MAX_MEMBERS,
    MAX_SIZE,
    load_checkpoint,
    save_checkpoint,
)
from torchrl_park.models.ensemble import make_ensemble
from torchrl_park.models.world_models import PriorResidualModel, ResidualModel


class _Hostile:
    """Unpickling this would run ``os.system``: the safe loader must refuse it."""

    def __reduce__(self):
        return (os.system, ("echo pwned",))


@pytest.fixture(scope="module")
def saved(tmp_path_factory):
    path = tmp_path_factory.mktemp("ck") / "ensemble.pt"
    save_checkpoint(make_ensemble(ResidualModel, 3, hidden_size=8), path, {"epochs": 2})
    return path, path.read_bytes(), torch.load(path, weights_only=True)


def _torch_bytes(obj) -> bytes:
    buffer = io.BytesIO()
    torch.save(obj, buffer)
    return buffer.getvalue()


def _edited(payload: dict, **changes) -> bytes:
    """The payload with fields replaced; a value of ``...`` deletes the field."""
    edited = {k: v for k, v in {**payload, **changes}.items() if v is not ...}
    return _torch_bytes(edited)


def _expect_refused(path, content: bytes, match: str) -> str:
    path.write_bytes(content)
    start = time.perf_counter()
    with pytest.raises(ValueError, match=match) as info:
        load_checkpoint(path)
    assert time.perf_counter() - start < 2.0
    message = str(info.value)
    assert str(path) in message
    assert "weights_only" not in message and "arbitrary code" not in message
    assert "\n" not in message
    return message


def test_intact_file_loads(saved):
    path, _, _ = saved
    checkpoint = load_checkpoint(path)
    assert checkpoint.model.num_members == 3 and checkpoint.metadata == {"epochs": 2}


def test_empty_file(tmp_path):
    _expect_refused(tmp_path / "m.pt", b"", "empty or ends early")


@pytest.mark.parametrize("fraction", [0.01, 0.2, 0.5, 0.9, 0.99])
def test_truncated_file(saved, tmp_path, fraction):
    _, raw, _ = saved
    _expect_refused(tmp_path / "m.pt", raw[: int(len(raw) * fraction)],
                    "truncated|ends early|not a readable torch archive")


@pytest.mark.parametrize("seed", range(4))
def test_random_bytes(tmp_path, seed):
    content = torch.randint(0, 256, (7000,), generator=torch.Generator().manual_seed(seed),
                            dtype=torch.uint8).numpy().tobytes()
    _expect_refused(tmp_path / "m.pt", content, "not a torchrl_park checkpoint")


def test_hostile_pickle_is_refused_without_unsafe_advice(tmp_path, capfd):
    message = _expect_refused(tmp_path / "m.pt", _torch_bytes({"x": _Hostile()}),
                              "refused|not a torch file")
    assert "never loaded unsafely" in message
    assert "pwned" not in capfd.readouterr().out


def test_other_torch_objects_are_refused(tmp_path):
    _expect_refused(tmp_path / "m.pt", _torch_bytes([1, 2, 3]), "format_version")
    _expect_refused(tmp_path / "m.pt", _torch_bytes({"format_version": 99}),
                    "format_version 99 is not supported")


@pytest.mark.parametrize("field", ["model_type", "kwargs", "state_dict", "metadata",
                                   "member_type", "num_members"])
def test_missing_field_is_named(saved, tmp_path, field):
    _, _, payload = saved
    _expect_refused(tmp_path / "m.pt", _edited(payload, **{field: ...}),
                    f"field '{field}' is missing")


@pytest.mark.parametrize("field, value, match", [
    ("model_type", 3, "field 'model_type' must be str, got int"),
    ("kwargs", [8], "field 'kwargs' must be dict, got list"),
    ("state_dict", "weights", "field 'state_dict' must be dict, got str"),
    ("metadata", None, "field 'metadata' must be dict"),
    ("num_members", 2.5, "field 'num_members' must be int, got float"),
    ("num_members", True, "field 'num_members' must be int, got bool"),
    ("kwargs", {"hidden_size": "8"}, "do not build a ResidualModel"),
    ("kwargs", {"hidden_size": 8, "bogus": 1}, "unexpected keyword argument 'bogus'"),
    ("kwargs", {"hidden_size": [8]}, r"kwargs\['hidden_size'\] must be a number"),
    ("state_dict", {"stacked.input_mean": 1.0}, "is not a named tensor"),
    ("model_type", "Transformer", "unknown model type 'Transformer'"),
    ("member_type", "os.system", "unknown member type 'os.system'"),
])
def test_wrong_types_are_named(saved, tmp_path, field, value, match):
    _, _, payload = saved
    _expect_refused(tmp_path / "m.pt", _edited(payload, **{field: value}), match)


def test_a_million_members_fails_fast_before_building(saved, tmp_path):
    _, _, payload = saved
    content = _edited(payload, num_members=1_000_000)
    assert len(content) < 20_000
    _expect_refused(tmp_path / "m.pt", content, f"num_members = 1000000 is out of range \\[1, {MAX_MEMBERS}\\]")


@pytest.mark.parametrize("kwargs, match", [
    ({"hidden_size": 10**9}, f"kwargs\\['hidden_size'\\] = 1000000000 is out of range .*{MAX_SIZE}"),
    ({"hidden_size": 8, "num_blocks": 10**7}, "num_blocks'\\] = 10000000 is out of range"),
    # within the bounds, but the header's sizes must match the weights the file holds
    ({"hidden_size": 4096}, "weights do not fit .*'stacked.input_layer.weight' has shape"),
    ({"hidden_size": 8, "num_blocks": 500}, "weights do not fit .*missing"),
])
def test_sizes_in_the_header_are_bounded_and_checked_before_building(saved, tmp_path, kwargs,
                                                                     match):
    _, _, payload = saved
    _expect_refused(tmp_path / "m.pt", _edited(payload, kwargs=kwargs), match)


def test_member_count_must_match_the_weights(saved, tmp_path):
    _, _, payload = saved
    _expect_refused(tmp_path / "m.pt", _edited(payload, num_members=5),
                    r"has shape \[3, .*the header implies \[5, ")


def test_non_finite_weights_are_refused(tmp_path):
    model = PriorResidualModel(hidden_size=4)
    with torch.no_grad():
        model.fc1.weight[0, 0] = float("nan")
    path = save_checkpoint(model, tmp_path / "m.pt")
    with pytest.raises(ValueError, match="'fc1.weight' holds 1 NaN/inf"):
        load_checkpoint(path)


def test_missing_file_is_file_not_found(tmp_path):
    with pytest.raises(FileNotFoundError, match="no checkpoint at"):
        load_checkpoint(tmp_path / "absent.pt")


def test_save_is_atomic_and_leaves_no_temp_file(tmp_path, monkeypatch):
    path = save_checkpoint(ResidualModel(hidden_size=4), tmp_path / "m.pt")
    before = path.read_bytes()

    def broken_save(*args, **kwargs):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(torch, "save", broken_save)
    with pytest.raises(OSError, match="No space left"):
        save_checkpoint(ResidualModel(hidden_size=16), path)
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.pt"]
