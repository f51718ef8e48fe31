"""Format ``dtu``: MVSNet-layout DTU fabricated by the test, converted with MVSplat's camera conventions; the
same scan written as MVSplat's ``convert_dtu.py`` chunk and converted by ``chunks`` gives the same samples."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from captures import make_capture
from PIL import Image
from test_convert_chunks import png_tensor
from test_convert_transforms import expected_window, samples_of

from unisplat.data.converters import ConvertOptions, FormatError, convert
from unisplat.data.shards import read_evaluation_index

FIRST = 23  # the capture's views are DTU views 23..33
INDEX = {"scan1_train_00": {"context": [33, 31], "target": [32]}, "scan1_train_01": {"context": [33, 31], "target": [24]},
         "scan1_train_02": None, "scan8_train_00": {"context": [33, 31], "target": [32]}}  # fmt: skip


def mvsnet_cam(w2c: np.ndarray, K: np.ndarray) -> str:
    """An MVSNet camera file: translation in DTU units (x 200 here), K of the 4x downsampled image."""
    e = w2c.copy()
    e[:3, 3] *= 200.0
    k = K.copy()
    k[:2] /= 4.0
    rows = ["extrinsic", *(" ".join(f"{x:.10f}" for x in r) for r in e), "", "intrinsic",
            *(" ".join(f"{x:.10f}" for x in r) for r in k), "", "425.0 2.5"]  # fmt: skip
    return "\n".join(rows) + "\n"


def write_dtu(root, cap):
    (root / "Cameras" / "train").mkdir(parents=True)
    scan = root / "Rectified" / "scan1_train"
    scan.mkdir(parents=True)
    for v in range(49):
        i = min(max(v - FIRST, 0), len(cap.rgb) - 1)
        (root / "Cameras" / "train" / f"{v:08d}_cam.txt").write_text(mvsnet_cam(cap.w2c[i], cap.K[i]))
        if FIRST <= v < FIRST + len(cap.rgb):
            Image.fromarray(cap.rgb[v - FIRST]).save(scan / f"rect_{v + 1:03d}_3_r5000.png")
    (root / "evaluation_index_dtu_nctx2.json").write_text(json.dumps(INDEX))


def mvsplat_chunk(root, stage):
    """What MVSplat's convert_dtu.py writes for scan1_train, derived here from its code's rules: K x 4,
    cameras [fx / 2cx, fy / 2cy, 0.5, 0.5, 0, 0, w2c[:3] with t / 200] in float32, raw PNG bytes."""
    cams, images = [], []
    for v in range(49):
        lines = (root / "Cameras" / "train" / f"{v:08d}_cam.txt").read_text().splitlines()
        e = np.array(" ".join(lines[1:5]).split(), dtype=np.float32).reshape(4, 4)
        k = np.array(" ".join(lines[7:10]).split(), dtype=np.float32).reshape(3, 3)
        k[:2] *= 4
        e[:3, 3] *= 1.0 / 200
        cams.append([k[0, 0] / (2 * k[0, 2]), k[1, 1] / (2 * k[1, 2]), 0.5, 0.5, 0.0, 0.0, *e[:3].flatten()])
        png = root / "Rectified" / "scan1_train" / f"rect_{v + 1:03d}_3_r5000.png"
        images.append(png_tensor(np.asarray(Image.open(png))) if png.is_file() else torch.zeros(0, dtype=torch.uint8))
    stage.mkdir(parents=True)
    torch.save([{"key": "scan1_train", "url": "", "timestamps": torch.arange(49), "cameras": torch.tensor(cams),
                 "images": images}], stage / "000000.torch")
    (stage / "index.json").write_text(json.dumps({"scan1_train": "000000.torch"}))
    (stage / "evaluation_index_dtu_nctx2.json").write_text(json.dumps(INDEX))


def test_dtu_mvsnet_cameras_follow_mvsplat_conventions_and_match_its_chunks(tmp_path):
    cap = make_capture(seed=12, views=11)
    write_dtu(tmp_path / "dtu", cap)
    out_hw = (32, 32)
    opts = ConvertOptions(res=out_hw, views=3, split="test")
    report = convert("dtu", tmp_path / "dtu", tmp_path / "out", opts, progress=False)
    assert report["clips"] == 2 and report["format_counts"] == {"index_null_entry": 1, "index_key_without_scan": 1}
    samples = {s["meta"]["index_key"]: s for s in samples_of(tmp_path / "out" / "test")}
    index = read_evaluation_index(tmp_path / "out" / "test")
    H, W = cap.hw
    K = cap.K[0]
    K_mvsplat = np.array([[K[0, 0] * W / (2 * K[0, 2]), 0, W / 2], [0, K[1, 1] * H / (2 * K[1, 2]), H / 2], [0, 0, 1]])
    assert abs(K_mvsplat[0, 2] - K[0, 2]) > 1  # the capture's principal point is off-centre: the rule matters
    K_out, _ = expected_window(K_mvsplat, cap.hw, out_hw)
    for name, frames in (("scan1_train_00", [31, 32, 33]), ("scan1_train_01", [24, 31, 33])):
        sample = samples[name]
        assert [int(f) for f in sample["meta"]["frames"]] == frames
        np.testing.assert_allclose(sample["cams"], cap.w2c[[f - FIRST for f in frames]], atol=1e-5)
        np.testing.assert_allclose(sample["K"][0], K_out, rtol=1e-5)
        entry = index[sample["__key__"]]
        assert entry["context"] == ([2, 1] if name.endswith("01") else [2, 0])  # positions of 33 and 31
        assert [frames[i] for i in entry["context"]] == [33, 31] and [frames[i] for i in entry["target"]] == INDEX[name]["target"]

    mvsplat_chunk(tmp_path / "dtu", tmp_path / "chunks" / "test")
    convert("chunks", tmp_path / "chunks" / "test", tmp_path / "out_chunks", opts, progress=False)
    for sample in samples_of(tmp_path / "out_chunks" / "test"):
        ours = samples[sample["meta"]["index_key"]]
        assert sample["meta"]["frames"] == ours["meta"]["frames"]
        np.testing.assert_allclose(sample["cams"], ours["cams"], atol=1e-5)
        np.testing.assert_allclose(sample["K"], ours["K"], rtol=1e-5)
        np.testing.assert_array_equal(sample["rgb"], ours["rgb"])


def test_a_malformed_evaluation_index_is_named_in_the_error(tmp_path):
    write_dtu(tmp_path / "dtu", make_capture(seed=12, views=11))
    (tmp_path / "dtu" / "evaluation_index_dtu_nctx2.json").write_text("{oops")
    with pytest.raises(FormatError, match=r"dtu: .*evaluation_index_dtu_nctx2\.json: unreadable JSON"):
        convert("dtu", tmp_path / "dtu", tmp_path / "out", ConvertOptions(res=(32, 32), views=3, split="test"),
                progress=False)
