"""Files users hand us load without running code: malicious pickles are refused (and do nothing), data loads."""

from __future__ import annotations

import pickle
import subprocess
from pathlib import Path

import numpy as np
import pytest
import torch

from unisplat.safeload import UnsafeFileError, load_plain_pickle, load_state_dict, load_torch_file, unsafe_globals


class CreatesAFile:
    """Unpickling this calls ``open(path, "w")``: a stand-in for any command a pickle can run."""

    def __init__(self, path: Path) -> None:
        self.path = str(path)

    def __reduce__(self):
        return (open, (self.path, "w"))


class RunsACommand:
    def __init__(self, path: Path) -> None:
        self.path = str(path)

    def __reduce__(self):
        return (subprocess.call, (["touch", self.path],))


@pytest.mark.parametrize("payload", [CreatesAFile, RunsACommand])
def test_a_torch_file_with_a_malicious_pickle_is_refused_and_does_nothing(tmp_path, payload):
    marker = tmp_path / "pwned"
    path = tmp_path / "evil.ckpt"
    torch.save({"state_dict": {"w": torch.ones(2)}, "hyper_parameters": {"x": payload(marker)}}, path)
    with pytest.raises(UnsafeFileError) as err:
        load_torch_file(path, trust_hint="rerun with --trust-me")
    message = str(err.value)
    assert str(path) in message and "--trust-me" in message and "Nothing was loaded" in message
    assert ("io.open" in message) or ("subprocess.call" in message)
    assert not marker.exists()
    # the explicit trust switch is what it says: the same file then runs its payload
    load_torch_file(path, trust=True)
    assert marker.exists()


def test_a_legacy_format_malicious_file_is_refused_too(tmp_path):
    marker, path = tmp_path / "pwned", tmp_path / "legacy.pt"
    torch.save({"x": CreatesAFile(marker)}, path, _use_new_zipfile_serialization=False)
    with pytest.raises(UnsafeFileError, match="trust=True"):
        load_torch_file(path)
    assert not marker.exists()


def test_the_project_data_types_load_safely(tmp_path):
    path = tmp_path / "state.pt"
    state = {
        "numpy_rng": np.random.RandomState(3).get_state(),
        "array": np.arange(6, dtype=np.float32).reshape(2, 3),
        "scalar": np.float64(2.5),
        "dtype": np.dtype("int16"),
        "path": Path("/data/run"),
        "tensor": torch.arange(3),
        "nested": {"list": [1, 2.0, None, "x"], "tuple": (1, True)},
    }
    torch.save(state, path)
    assert unsafe_globals(path) == []
    back = load_torch_file(path)
    assert np.array_equal(back["array"], state["array"]) and back["array"].dtype == np.float32
    assert back["numpy_rng"][0] == "MT19937" and np.array_equal(back["numpy_rng"][1], state["numpy_rng"][1])
    assert back["scalar"] == 2.5 and back["dtype"] == np.int16 and back["path"] == Path("/data/run")
    assert torch.equal(back["tensor"], state["tensor"]) and back["nested"] == state["nested"]


def test_a_truncated_torch_file_is_a_clear_error(tmp_path):
    path = tmp_path / "cut.ckpt"
    torch.save({"w": torch.randn(1000)}, path)
    path.write_bytes(path.read_bytes()[:1500])
    with pytest.raises(ValueError, match="cut.ckpt: not a readable torch.save file"):
        load_torch_file(path)
    with pytest.raises(FileNotFoundError, match="missing.ckpt"):
        load_torch_file(tmp_path / "missing.ckpt")


def test_state_dicts_load_from_safetensors_and_nested_torch_files(tmp_path):
    from safetensors.torch import save_file

    weights = {"blocks.0.attn.qkv.weight": torch.randn(6, 2), "norm.bias": torch.zeros(2)}
    save_file(weights, tmp_path / "vit.safetensors")
    for name, obj in [("plain.pth", weights), ("timm.pth", {"model": weights}), ("pl.ckpt", {"epoch": 3, "state_dict": weights})]:
        torch.save(obj, tmp_path / name)
    for name in ("vit.safetensors", "plain.pth", "timm.pth", "pl.ckpt"):
        got = load_state_dict(tmp_path / name)
        assert got.keys() == weights.keys() and all(torch.equal(got[k], weights[k]) for k in weights), name
    torch.save({"epoch": 3, "note": "no weights"}, tmp_path / "empty.pth")
    with pytest.raises(ValueError, match=r"empty.pth: expected a state dict of tensors .* found \['epoch', 'note'\]"):
        load_state_dict(tmp_path / "empty.pth")
    (tmp_path / "bad.safetensors").write_bytes(b"\x10\x00\x00\x00\x00\x00\x00\x00{not json}")
    with pytest.raises(ValueError, match="bad.safetensors: not a readable safetensors file"):
        load_state_dict(tmp_path / "bad.safetensors")


INFO = {
    "metainfo": {"categories": {"chair": 0, "table": 1}, "dataset": "embodiedscan", "info_version": "1.0"},
    "data_list": [
        {
            "sample_idx": "scannet/scene0000_00",
            "axis_align_matrix": np.eye(4, dtype=np.float64),
            "cam2img": np.array([[577.9, 0, 319.5, 0], [0, 578.7, 239.5, 0], [0, 0, 1, 0], [0, 0, 0, 1]]),
            "images": [{"img_path": "posed_images/scene0000_00/00000.jpg", "cam2global": np.eye(4), "visible_instance_ids": [0, 1]}],
            "instances": [{"bbox_3d": [1.0, 2.0, 0.5, 0.4, 0.4, 0.9, 0.1, 0.0, 0.0], "bbox_label_3d": np.int64(3), "bbox_id": 7}],
            "depth_shift": np.float32(1000.0),
            "flags": {True, False},
        }
    ],
}


@pytest.mark.parametrize("protocol", [2, 4, 5])
def test_plain_pickle_round_trips_embodiedscan_style_info(tmp_path, protocol):
    path = tmp_path / "embodiedscan_infos_train.pkl"
    path.write_bytes(pickle.dumps(INFO, protocol=protocol))
    back = load_plain_pickle(path)
    item, want = back["data_list"][0], INFO["data_list"][0]
    assert back["metainfo"] == INFO["metainfo"]
    assert np.array_equal(item["cam2img"], want["cam2img"]) and item["cam2img"].dtype == np.float64
    assert item["instances"][0]["bbox_label_3d"] == 3 and isinstance(item["instances"][0]["bbox_label_3d"], np.int64)
    assert item["images"][0]["visible_instance_ids"] == [0, 1] and item["flags"] == {True, False}
    assert item["depth_shift"] == np.float32(1000.0)


@pytest.mark.parametrize("payload", [CreatesAFile, RunsACommand])
def test_a_plain_pickle_naming_any_other_global_is_refused_before_it_runs(tmp_path, payload):
    marker, path = tmp_path / "pwned", tmp_path / "infos.pkl"
    path.write_bytes(pickle.dumps({"data_list": [payload(marker)]}))
    with pytest.raises(UnsafeFileError, match=r"infos.pkl: refused to load — its pickle names (io.open|subprocess.call)"):
        load_plain_pickle(path)
    assert not marker.exists()
    with pytest.raises(pickle.UnpicklingError):  # UnsafeFileError is an UnpicklingError for callers that catch it
        load_plain_pickle(path)


def test_a_truncated_plain_pickle_is_a_clear_error(tmp_path):
    path = tmp_path / "infos.pkl"
    path.write_bytes(pickle.dumps(INFO)[:200])
    with pytest.raises(ValueError, match="infos.pkl: not a readable pickle"):
        load_plain_pickle(path)
