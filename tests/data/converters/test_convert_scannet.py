"""Format ``scannet``: the SensReader export and LSM's training and test layouts, fabricated by the tests in their
exact file layouts from captures with known cameras, depth and labels."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import yaml
from captures import make_capture
from PIL import Image
from test_convert_transforms import expected_window, samples_of

from unisplat.cli import main
from unisplat.data.converters import ConvertOptions, FormatError, convert
from unisplat.data.converters.labels import LabelMap, read_label_tsv
from unisplat.data.converters.scannet import lsm_test_clips
from unisplat.data.datamodule import MultiViewDataModule
from unisplat.data.shards import read_evaluation_index
from unisplat.data.views import resize_nearest

# A small scannetv2-labels.combined.tsv in the release's column layout: raw id -> nyu40class.
TSV_ROWS = [  # id, raw_category, category, count, nyu40id, eigen13id, nyuClass, nyu40class
    (1, "wall", "wall", 8277, 1, 12, "wall", "wall"),
    (2, "chair", "chair", 4646, 5, 4, "chair", "chair"),
    (3, "books", "book", 1678, 23, 2, "book", "books"),
    (4, "floor", "floor", 1542, 2, 5, "floor", "floor"),
    (7, "table", "table", 1170, 7, 10, "table", "table"),
    (22, "ceiling", "ceiling", 806, 22, 3, "ceiling", "ceiling"),
    (39, "couch", "sofa", 502, 6, 9, "sofa", "Sofa"),  # upper case on purpose: LSM lower-cases
    (157, "bed", "bed", 370, 4, 1, "bed", "bed"),
]
REPO = Path(__file__).resolve().parents[3]
RAW_IDS = np.array([0, 1, 2, 3, 4, 7, 22, 39, 157, 9999])  # 9999: not in the tsv
EXPECTED = np.array([0, 1, 4, 8, 2, 5, 3, 6, 7, 8])  # wall floor ceiling chair table sofa bed other = 1..8


def write_tsv(path: Path) -> Path:
    header = "id\traw_category\tcategory\tcount\tnyu40id\teigen13id\tnyuClass\tnyu40class\teigen13class\tModelNet40\n"
    lines = ["\t".join(map(str, row)) + "\tx\ty" for row in TSV_ROWS]
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(header + "\n".join(lines) + "\n")
    return path


def raw_labels(hw: tuple[int, int], seed: int) -> np.ndarray:
    """uint16 raw ids: vertical bands of every id in RAW_IDS (each several pixels wide), shifted per view."""
    H, W = hw
    cols = (np.arange(W) // 3 + seed) % len(RAW_IDS)
    return np.repeat(RAW_IDS[cols][None], H, 0).astype(np.uint16)


def mapped(raw: np.ndarray) -> np.ndarray:
    return EXPECTED[np.searchsorted(RAW_IDS, raw)].astype(np.uint8)


def scannet_txt(K: np.ndarray) -> str:
    """ScanNet's 4x4 intrinsic file (pixel centres at integers: cx, cy 0.5 less than ours)."""
    m = np.eye(4)
    m[:3, :3] = K
    m[:2, 2] -= 0.5
    return "\n".join(" ".join(f"{x:.9f}" for x in row) for row in m) + "\n"


def save_mm(path: Path, depth: np.ndarray) -> None:
    Image.fromarray(np.round(depth * 1000.0).astype(np.uint16)).save(path)


def depth_camera(cap, offset=(2, 1)):
    """Half-resolution depth images of a depth camera whose principal point sits ``offset`` px off the
    colour one's (K_d = K / 2 + offset): depth pixel (j, i) sees colour pixel (2 (j - oy), 2 (i - ox))."""
    (H, W), (ox, oy) = cap.hw, offset
    K_d = cap.K[0].copy()
    K_d[:2] /= 2
    K_d[0, 2] += ox
    K_d[1, 2] += oy
    h, w = H // 2, W // 2
    jj, ii = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
    sy, sx = 2 * (jj - oy), 2 * (ii - ox)
    inside = (sy >= 0) & (sy < H) & (sx >= 0) & (sx < W)
    depth = np.where(inside[None], cap.depth[:, np.clip(sy, 0, H - 1), np.clip(sx, 0, W - 1)], 0.0)
    # registered back: colour pixel (v, u) -> depth pixel (v // 2 + oy, u // 2 + ox) -> colour (2 (v // 2), 2 (u // 2))
    vv, uu = np.meshgrid(np.arange(H), np.arange(W), indexing="ij")
    expected = cap.depth[:, 2 * (vv // 2), 2 * (uu // 2)]
    return K_d, depth.astype(np.float32), expected.astype(np.float32)


def write_sensreader(scene: Path, cap, bad: tuple[int, ...] = (), labels: bool = True) -> np.ndarray:
    """``color/N.jpg`` (here PNG bytes are not allowed: real JPEG), ``depth/N.png`` at the depth camera,
    ``pose/N.txt`` c2w (``-inf`` rows for frames in ``bad``), ``intrinsic/*.txt``, ``label-filt/N.png``."""
    for sub in ("color", "depth", "pose", "intrinsic", "label-filt"):
        (scene / sub).mkdir(parents=True, exist_ok=True)
    K_d, depth, expected = depth_camera(cap)
    (scene / "intrinsic" / "intrinsic_color.txt").write_text(scannet_txt(cap.K[0]))
    (scene / "intrinsic" / "intrinsic_depth.txt").write_text(scannet_txt(K_d))
    for i in range(len(cap.rgb)):
        Image.fromarray(cap.rgb[i]).save(scene / "color" / f"{i}.jpg", quality=98)
        save_mm(scene / "depth" / f"{i}.png", depth[i])
        c2w = np.linalg.inv(cap.w2c[i])
        text = "\n".join(" ".join(f"{x:.12f}" for x in row) for row in c2w)
        if i in bad:
            text = "\n".join(["-inf -inf -inf -inf"] * 4)
        (scene / "pose" / f"{i}.txt").write_text(text + "\n")
        if labels:
            Image.fromarray(raw_labels(cap.hw, i)).save(scene / "label-filt" / f"{i}.png")
    return expected


def test_label_map_follows_lsm_rule_through_the_tsv(tmp_path):
    table = read_label_tsv(write_tsv(tmp_path / "scannetv2-labels.combined.tsv"))
    assert table[39] == "sofa" and table[3] == "books"
    lm = LabelMap(table)
    np.testing.assert_array_equal(lm(RAW_IDS.astype(np.uint16)), EXPECTED)
    np.testing.assert_array_equal(lm(np.array([[65535, 0]], dtype=np.uint16)), [[8, 0]])
    (tmp_path / "bad.tsv").write_text("id\tname\n1\twall\n")
    with pytest.raises(FormatError, match="nyu40class"):
        read_label_tsv(tmp_path / "bad.tsv")


def test_sensreader_export_converts_with_exact_cameras_registered_depth_labels_and_inf_poses_counted(tmp_path):
    cap = make_capture(seed=4, views=7)
    write_tsv(tmp_path / "scannet" / "scannetv2-labels.combined.tsv")
    expected_depth = write_sensreader(tmp_path / "scannet" / "scans" / "scene0001_00", cap, bad=(2, 5))
    out_hw = (32, 32)
    report = convert("scannet", tmp_path / "scannet" / "scans", tmp_path / "out", ConvertOptions(res=out_hw, views=5),
                     progress=False)
    assert report["skipped_by_reason"] == {"nonfinite_pose": 2}
    assert report["frames"] == {"listed": 7, "in_clips": 5, "skipped": 2, "not_in_a_clip": 0}
    (sample,) = samples_of(tmp_path / "out" / "train")
    ids = [int(f) for f in sample["meta"]["frames"]]
    assert ids == [0, 1, 3, 4, 6] and sample["meta"]["dataset"] == "scannet"
    K_out, box = expected_window(cap.K[0], cap.hw, out_hw)
    np.testing.assert_allclose(sample["cams"], cap.w2c[ids], atol=1e-5)
    np.testing.assert_allclose(sample["K"], np.repeat(K_out[None], 5, 0), atol=1e-5 * K_out.max())
    for j, i in enumerate(ids):
        want = resize_nearest(np.round(expected_depth[i] * 1000) / 1000, box, out_hw)
        np.testing.assert_allclose(sample["depth"][j].astype(np.float32), want, rtol=2e-3)
        np.testing.assert_array_equal(sample["label"][j], resize_nearest(mapped(raw_labels(cap.hw, i)), box, out_hw))
    # ignoring the depth camera's own intrinsics (a plain resize) would put depth on the wrong pixels
    plain = resize_nearest(resize_nearest(np.pad(cap.depth[0][::2, ::2], ((1, 0), (2, 0)))[:24, :32],
                                          (0, 0, 32, 24), cap.hw), box, out_hw)
    assert np.abs(plain - sample["depth"][0].astype(np.float32)).max() > 0.1


def write_lsm_train(scene: Path, cap, bad: tuple[int, ...] = ()) -> None:
    for sub in ("color", "depth", "pose"):
        (scene / sub).mkdir(parents=True, exist_ok=True)
    K_file = cap.K[0].copy()
    K_file[:2, 2] -= 0.5
    for i in range(len(cap.rgb)):
        stem = f"{i:06d}"
        Image.fromarray(cap.rgb[i]).save(scene / "color" / f"{stem}.png")
        save_mm(scene / "depth" / f"{stem}.png", cap.depth[i])
        c2w = np.linalg.inv(cap.w2c[i])
        if i in bad:
            c2w = np.full((4, 4), -np.inf)
        np.savez(scene / "pose" / f"{stem}.npz", camera_intrinsics=K_file.astype(np.float32), camera_pose=c2w)


def test_lsm_training_layout_converts_with_exact_cameras_and_depth(tmp_path):
    caps = {"scene0002_00": make_capture(seed=5, views=6), "scene0003_01": make_capture(seed=6, views=4)}
    for name, cap in caps.items():
        write_lsm_train(tmp_path / "scannet_processed" / name, cap, bad=(1,) if name == "scene0002_00" else ())
    out_hw = (32, 32)
    report = convert("scannet", tmp_path / "scannet_processed", tmp_path / "out", ConvertOptions(res=out_hw, views=4),
                     progress=False)
    assert report["skipped_by_reason"] == {"nonfinite_pose": 1} and report["clips"] == 3
    for sample in samples_of(tmp_path / "out" / "train"):
        cap = caps[sample["meta"]["scene"]]
        ids = [int(f) for f in sample["meta"]["frames"]]
        assert 1 not in ids or sample["meta"]["scene"] == "scene0003_01"
        K_out, box = expected_window(cap.K[0], cap.hw, out_hw)
        np.testing.assert_allclose(sample["cams"], cap.w2c[ids], atol=1e-5)
        np.testing.assert_allclose(sample["K"][0], K_out, atol=1e-5 * K_out.max())
        want = np.stack([resize_nearest(np.round(cap.depth[i] * 1000) / 1000, box, out_hw) for i in ids])
        np.testing.assert_allclose(sample["depth"].astype(np.float32), want, rtol=2e-3)


def write_lsm_test(root: Path, name: str, cap, ids: list[str], bad: tuple[str, ...] = ()) -> None:
    scene = root / name
    for sub in ("images", "depths", "labels"):
        (scene / sub).mkdir(parents=True, exist_ok=True)
    K_file = cap.K[0].copy()
    K_file[:2, 2] -= 0.5
    for i, stem in enumerate(ids):
        Image.fromarray(cap.rgb[i]).save(scene / "images" / f"{stem}.jpg", quality=98)
        c2w = np.full((4, 4), -np.inf) if stem in bad else np.linalg.inv(cap.w2c[i])
        np.savez(scene / "images" / f"{stem}.npz", camera_pose=c2w.astype(np.float32), camera_intrinsics=K_file)
        save_mm(scene / "depths" / f"{stem}.png", cap.depth[i])
        Image.fromarray(raw_labels(cap.hw, i)).save(scene / "labels" / f"{stem}.png")


def test_lsm_test_view_choice_rule():
    ids = [f"{i:03d}" for i in range(18)]
    clips, dropped = lsm_test_clips(ids, 3, with_selected_seqs=True)  # targets at i % 8 in {1, 4}: 1, 4, 9, 12, 17
    assert [c for c, _ in clips] == [ids[0:3], ids[3:6], ids[8:11], ids[11:14]] and dropped == 1
    assert all(e == {"context": [0, 2], "target": [1]} for _, e in clips)
    clips, _ = lsm_test_clips(ids, 5, with_selected_seqs=False)  # N = 3 context views
    assert clips == [(ids[:5], {"context": [0, 2, 4], "target": [1, 3]})]


def test_lsm_test_layout_writes_lsm_view_choice_labels_and_skips_inf_pose_clips(tmp_path):
    root = tmp_path / "scannet_test"
    ids = [f"{i * 10:06d}" for i in range(10)]
    cap = make_capture(seed=7, views=10)
    write_lsm_test(root, "scene0011_00", cap, ids, bad=(ids[4],))
    write_lsm_test(root, "scene0696_02", make_capture(seed=8, views=3), ids[:3])  # LSM ignores this scene
    write_tsv(root / "scannetv2-labels.combined.tsv")
    shuffled = [ids[i] for i in (3, 0, 9, 1, 5, 2, 8, 4, 7, 6)]  # LSM sorts the listed ids
    (root / "selected_seqs_test.json").write_text(json.dumps({"scene0011_00": shuffled, "scene0696_02": ids[:3]}))
    out_hw = (32, 32)
    opts = ConvertOptions(res=out_hw, views=3, split="test")
    report = convert("scannet", root, tmp_path / "out", opts, progress=False)
    # targets at sorted positions 1, 4, 9: (0, 1, 2) kept; (3, 4, 5) has the -inf pose; 9 has no next frame
    assert report["clips"] == 1 and report["skipped_by_reason"] == {"nonfinite_pose": 1}
    assert report["format_counts"] == {"lsm_target_without_next_frame": 1, "lsm_clip_with_bad_frame": 1,
                                       "lsm_ignored_scene": 1}
    (sample,) = samples_of(tmp_path / "out" / "test")
    assert sample["meta"]["frames"] == ids[:3] and sample["meta"]["scannet_scene"] == "scene0011_00"
    index = read_evaluation_index(tmp_path / "out" / "test")
    entry = index[sample["__key__"]]
    assert entry["context"] == [0, 2] and entry["target"] == [1] and entry["rule"] == "lsm_selected_seqs_llff8_ids14"
    assert entry["overlap_source"] == "depth" and entry["overlap"] > 0
    K_out, box = expected_window(cap.K[0], cap.hw, out_hw)
    np.testing.assert_allclose(sample["cams"], cap.w2c[:3], atol=1e-5)
    np.testing.assert_allclose(sample["K"][1], K_out, atol=1e-5 * K_out.max())
    for j in range(3):
        np.testing.assert_array_equal(sample["label"][j], resize_nearest(mapped(raw_labels(cap.hw, j)), box, out_hw))

    # the data part of configs/eval/scannet_lsm.yaml reads it with LSM's views: context frames i-1, i+1, target i
    config = yaml.safe_load((REPO / "configs" / "eval" / "scannet_lsm.yaml").read_text())["data"]
    assert config["class_path"] == "unisplat.data.datamodule.MultiViewDataModule"
    dm = MultiViewDataModule(**{**config["init_args"], "root": str(tmp_path / "out"), "image_size": list(out_hw)})
    (batch,) = list(dm.test_dataloader())
    assert batch.n_context == 2 and batch.view_ids.tolist() == [[0, 2, 1]] and batch.labels is not None
    assert batch.keys == [sample["__key__"]]

    with pytest.raises(FormatError, match="--views 3"):
        convert("scannet", root, tmp_path / "out5", ConvertOptions(res=out_hw, views=5, split="test"), progress=False)


def test_lsm_test_layout_without_selected_seqs_takes_the_first_2n_minus_1_sorted_images(tmp_path):
    root = tmp_path / "scannet_test"
    ids = ["a7", "a1", "a3", "b1", "a1-2"]  # file-name order (LSM's images_paths.sort()): a1-2 a1 a3 a7 b1
    cap = make_capture(seed=9, views=5)
    write_lsm_test(root, "scene0020_00", cap, ids)
    write_tsv(root / "scannetv2-labels.combined.tsv")
    main(["data", "convert", "scannet", str(root), "--out", str(tmp_path / "out"), "--res", "32", "32", "--views", "3",
          "--split", "test", "--no-progress"])  # the real CLI
    main(["data", "inspect", str(tmp_path / "out" / "test")])  # raises on any invalid sample
    (sample,) = samples_of(tmp_path / "out" / "test")
    assert sample["meta"]["frames"] == ["a1-2", "a1", "a3"] and sample["label"].shape == (3, 32, 32)  # not by stem
    order = [ids.index(f) for f in sample["meta"]["frames"]]
    np.testing.assert_allclose(sample["cams"], cap.w2c[order], atol=1e-5)
    (entry,) = read_evaluation_index(tmp_path / "out" / "test").values()
    assert entry["context"] == [0, 2] and entry["target"] == [1] and entry["rule"] == "lsm_first_2n_minus_1"


def test_labels_without_the_tsv_and_missing_npz_keys_are_named(tmp_path):
    cap = make_capture(seed=10, views=3)
    write_sensreader(tmp_path / "scans" / "scene0030_00", cap)
    with pytest.raises(FormatError, match="scannetv2-labels.combined.tsv"):
        convert("scannet", tmp_path / "scans", tmp_path / "out", ConvertOptions(res=(32, 32), views=3), progress=False)
    scene = tmp_path / "proc" / "scene0031_00"
    write_lsm_train(scene, cap)
    np.savez(scene / "pose" / "000001.npz", camera_pose=np.eye(4))
    with pytest.raises(FormatError, match="000001.npz: missing key 'camera_intrinsics'"):
        convert("scannet", tmp_path / "proc", tmp_path / "out2", ConvertOptions(res=(32, 32), views=3), progress=False)


def test_scannetpp_undistorted_dslr_transforms_and_lsm_rendered_depth_layout(tmp_path):
    from captures import c2w_opengl

    cap = make_capture(seed=11, views=5)
    names = [f"DSC{i + 1:05d}.JPG" for i in range(5)]
    scene = tmp_path / "scannetpp" / "data" / "0a5c013435"
    (scene / "dslr" / "resized_undistorted_images").mkdir(parents=True)
    (scene / "dslr" / "nerfstudio").mkdir(parents=True)
    H, W = cap.hw
    frames = []
    for i, name in enumerate(names):
        Image.fromarray(cap.rgb[i]).save(scene / "dslr" / "resized_undistorted_images" / name, quality=98)
        frames.append({"file_path": name, "transform_matrix": c2w_opengl(cap.w2c[i]).tolist(), "is_bad": False})
    K = cap.K[0]
    (scene / "dslr" / "nerfstudio" / "transforms_undistorted.json").write_text(json.dumps({
        "camera_model": "PINHOLE", "fl_x": K[0, 0], "fl_y": K[1, 1], "cx": K[0, 2], "cy": K[1, 2], "w": W, "h": H,
        "k1": 0.0, "k2": 0.0, "p1": 0.0, "p2": 0.0, "frames": frames[:4], "test_frames": frames[4:]}))
    out_hw = (32, 32)
    convert("scannetpp", tmp_path / "scannetpp", tmp_path / "out", ConvertOptions(res=out_hw, views=4), progress=False)
    (sample,) = samples_of(tmp_path / "out" / "train")
    assert sample["meta"]["frames"] == names[:4] and sample["meta"]["dataset"] == "scannetpp"
    K_out, box = expected_window(K, cap.hw, out_hw)
    np.testing.assert_allclose(sample["cams"], cap.w2c[:4], atol=1e-5)
    np.testing.assert_allclose(sample["K"][0], K_out, atol=1e-5 * K_out.max())

    render = tmp_path / "scannetpp_render" / "0a5c013435" / "dslr"
    for sub in ("camera", "rgb_resized_undistorted", "render_depth"):
        (render / sub).mkdir(parents=True)
    for i, name in enumerate(names):
        stem = name[:-4]
        Image.fromarray(cap.rgb[i]).save(render / "rgb_resized_undistorted" / name, quality=98)
        save_mm(render / "render_depth" / f"{stem}.png", cap.depth[i])
        c2w = np.full((4, 4), np.nan) if i == 2 else np.linalg.inv(cap.w2c[i])
        np.savez(render / "camera" / f"{stem}.npz", intrinsic=K, extrinsic=c2w)
    report = convert("scannetpp", tmp_path / "scannetpp_render", tmp_path / "out_lsm", ConvertOptions(res=out_hw, views=4),
                     progress=False)
    assert report["skipped_by_reason"] == {"nonfinite_pose": 1}
    (sample,) = samples_of(tmp_path / "out_lsm" / "train")
    ids = [names.index(f + ".JPG") for f in sample["meta"]["frames"]]
    assert ids == [0, 1, 3, 4]
    np.testing.assert_allclose(sample["cams"], cap.w2c[ids], atol=1e-5)
    np.testing.assert_allclose(sample["K"][0], K_out, atol=1e-5 * K_out.max())
    want = np.stack([resize_nearest(np.round(cap.depth[i] * 1000) / 1000, box, out_hw) for i in ids])
    np.testing.assert_allclose(sample["depth"].astype(np.float32), want, rtol=2e-3)
