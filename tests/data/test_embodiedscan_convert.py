"""EmbodiedScan's release read on a fixture in its exact layout: boxes, classes, extrinsics, depth shift,
occupancy with its visibility masks, grounding items, and a pkl that would run code refused."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from conftest import plane_sample
from embodiedscan_fixture import AXIS_ALIGN, CATEGORIES, cam2global, write_release, write_unsafe_pkl

from unisplat.data.converters.embodiedscan import (
    OCC_IGNORE,
    class_mapping,
    index_meta,
    clip_occupancy,
    occupancy_paths,
    parse_scan,
    read_grounding,
    read_info,
    read_occupancy,
    select_views,
)
from unisplat.data.converters.embodiedscan_classes import DETECTION_CLASSES, DETECTION_SPLITS, OCCUPANCY_CLASSES
from unisplat.data.schema import SampleError, validate_sample
from unisplat.metrics import OccupancyMetric, occupancy_grid
from unisplat.safeload import UnsafeFileError


@pytest.fixture
def release(tmp_path):
    expected = write_release(tmp_path)
    categories, data_list = read_info(tmp_path / "embodiedscan_infos_val.pkl")
    label_map = class_mapping(categories, DETECTION_CLASSES, "metainfo")
    scans = {item["sample_idx"]: parse_scan(item, tmp_path, label_map, "data_list") for item in data_list}
    return tmp_path, expected, categories, scans


def test_class_lists_are_embodiedscans():
    assert len(DETECTION_CLASSES) == 284 and len(OCCUPANCY_CLASSES) == 80
    assert DETECTION_CLASSES[48] == "chair" and OCCUPANCY_CLASSES[:2] == ("floor", "wall")
    assert sorted(sum(DETECTION_SPLITS.values(), ())) == list(range(1, 285))
    assert 49 in DETECTION_SPLITS["head"]  # chair: label 48 of its head list, class id 49 here


def test_boxes_classes_extrinsics_and_depth_shift_are_recovered(release):
    root, expected, categories, scans = release
    scan = scans["scannet/scene0000_00"]
    assert scan.boxes.shape == (3, 10) and scan.bbox_ids.tolist() == [0, 1, 3]
    assert scan.boxes[:, 9].tolist() == expected["boxes_class"]
    assert scan.dropped == {"box_class_not_in_list": 1}
    np.testing.assert_allclose(scan.boxes[0, :9], [1.0, 2.0, 0.5, 0.6, 0.6, 1.0, 0.3, 0.0, 0.0], rtol=1e-6)
    assert scan.depth_shift == 1000.0 and scans["matterport3d/bldg/region0"].depth_shift == 4000.0
    for i, image in enumerate(scan.images):
        np.testing.assert_allclose(image.w2c, np.linalg.inv(AXIS_ALIGN @ cam2global(i)), atol=1e-12)
        # a point straight ahead of the camera, given in the unaligned global frame, lands on the image centre
        ahead = cam2global(i) @ np.array([0.0, 0.0, 2.0, 1.0])
        cam = image.w2c @ (AXIS_ALIGN @ ahead)
        uv = (image.K @ cam[:3])[:2] / cam[2]
        np.testing.assert_allclose(uv, [8.0, 6.0], atol=1e-9)  # cx 7.5 + 0.5 px: centres at +0.5
        assert image.img_path.is_file() and image.depth_path.is_file()
    from PIL import Image

    raw = np.asarray(Image.open(scans["matterport3d/bldg/region0"].images[0].depth_path))
    assert raw[0, 0] / scans["matterport3d/bldg/region0"].depth_shift == pytest.approx(2.5)


def test_ordered_view_selection_follows_embodiedscans_test_rule():
    assert select_views(6, 3, ordered=True) == [0, 2, 4]  # step (6 - 1) // 2 = 2
    assert select_views(100, 50, ordered=True) == list(range(0, 100, 2))
    assert select_views(50, 50, ordered=True) == list(range(50))
    assert select_views(4, 5, ordered=True) == []
    assert select_views(7, 1, ordered=True) == [0]
    draw = select_views(30, 10, ordered=False, rng=np.random.default_rng(0))
    assert len(set(draw)) == 10 and draw == sorted(draw)
    assert draw == select_views(30, 10, ordered=False, rng=np.random.default_rng(0))


def test_occupancy_labels_are_mapped_and_unseen_voxels_ignored(release):
    root, expected, categories, scans = release
    occ_map = class_mapping(categories, OCCUPANCY_CLASSES, "metainfo")
    occ_path, mask_path = occupancy_paths(root, "scannet/scene0000_00")
    rows, masks = read_occupancy(occ_path, mask_path, 6, occ_map)
    labels = {tuple(r[:3]): int(r[3]) for r in rows}
    assert labels == expected["occ_labels"]
    clip = clip_occupancy(rows, masks, [0, 2])
    grid = occupancy_grid(torch.from_numpy(clip.astype(np.int64)))
    visible = masks[0] | masks[2]
    assert (grid[torch.from_numpy(~visible)] == OCC_IGNORE).all()  # every unseen voxel, occupied or not
    assert grid[39, 39, 15] == OCC_IGNORE and grid[7, 7, 7] == OCC_IGNORE  # unseen wall; unmapped category
    assert grid[0, 0, 0] == OCCUPANCY_CLASSES.index("floor") + 1 and grid[5, 6, 3] == OCCUPANCY_CLASSES.index("chair") + 1
    assert int((grid == 0).sum()) == int(visible.sum()) - 3  # visible and empty
    metric = OccupancyMetric(len(OCCUPANCY_CLASSES), OCCUPANCY_CLASSES)
    metric.update(grid[None].clamp_max(80) * (grid[None] != OCC_IGNORE), grid[None])
    assert metric.compute()["miou"] == 1.0
    assert occupancy_paths(root, "arkitscenes/Training/123") is None


def test_grounding_items_map_to_box_indices_and_bad_items_are_counted(release):
    root, _, _, scans = release
    prompts, skipped = read_grounding(root / "embodiedscan_val_vg.json", scans)
    assert skipped == {"target_not_in_pkl": 1, "scan_not_in_pkl": 1}
    got = prompts["scannet/scene0000_00"]
    assert got == [
        {"text": "the chair left of the table", "target": 0, "distractors": 0, "anchors": [1]},
        {"text": "the table and the bed", "target": [1, 2], "distractors": 4, "anchors": []},
    ]


def test_a_pkl_carrying_anything_but_plain_data_is_refused_without_running_it(tmp_path):
    marker = tmp_path / "ran"
    write_unsafe_pkl(tmp_path / "embodiedscan_infos_val.pkl", marker)
    with pytest.raises(UnsafeFileError, match="system"):
        read_info(tmp_path / "embodiedscan_infos_val.pkl")
    assert not marker.exists()
    assert CATEGORIES["chair"] == 31


def test_convert_writes_clips_with_boxes_occupancy_prompts_cameras_and_depth(tmp_path):
    from unisplat.data.converters import ConvertOptions, convert
    from unisplat.data.shards import class_counts, index_urls, iter_samples, read_index

    root, out = tmp_path / "release", tmp_path / "out"
    root.mkdir()
    write_release(root)
    report = convert("embodiedscan", root, out, ConvertOptions(res=(12, 16), views=3, split="val"), progress=False)
    assert report["clips"] == 2 and report["format_counts"] == {
        "box_class_not_in_list": 2, "grounding_scan_not_in_pkl": 1, "grounding_target_not_in_pkl": 1,
        "scan_without_occupancy_files": 1,
    }  # fmt: skip
    index = read_index(out / "val")
    assert index["classes"] == list(DETECTION_CLASSES) and index["occupancy_classes"] == list(OCCUPANCY_CLASSES)
    assert index["occupancy_grid"]["origin"] == [-3.2, -3.2, -0.78]
    assert class_counts(index) == {"num_classes": len(DETECTION_CLASSES), "occupancy_classes": len(OCCUPANCY_CLASSES)}
    samples = {s["meta"]["sample_idx"]: s for s in iter_samples(index_urls(out / "val"), **class_counts(index))}
    assert samples.keys() == {"scannet/scene0000_00", "matterport3d/bldg/region0"}
    for sample in samples.values():
        assert sample["meta"]["images"] == [0, 2, 4]  # EmbodiedScan's ordered rule: step (6 - 1) // 2
        expected = np.stack([np.linalg.inv(AXIS_ALIGN @ cam2global(i)) for i in (0, 2, 4)])
        np.testing.assert_allclose(sample["cams"], expected, atol=1e-5)
        np.testing.assert_allclose(sample["depth"], 2.5, rtol=1e-3)  # 2500 / 1000 and 10000 / 4000
        assert sample["boxes"][:, 9].tolist() == [49, DETECTION_CLASSES.index("table") + 1, DETECTION_CLASSES.index("bed") + 1]
        assert sample["meta"]["visible_boxes"] == [1]  # images 0, 2, 4 see bbox id 1 only (odd ones see 0 too)
    scannet = samples["scannet/scene0000_00"]
    assert "occ" not in samples["matterport3d/bldg/region0"] and scannet["occ"].dtype == np.int16
    assert {tuple(r[:3]): int(r[3]) for r in scannet["occ"] if r[3] != 255}[(5, 6, 3)] == OCCUPANCY_CLASSES.index("chair") + 1
    assert [p["target"] for p in scannet["refer"]] == [0, [1, 2]]


def test_the_cli_converts_training_clips_as_seeded_draws(tmp_path, capsys):
    from unisplat.cli import main
    from unisplat.data.shards import class_counts, index_urls, iter_samples, read_index

    root = tmp_path / "release"
    root.mkdir()
    write_release(root)
    (root / "embodiedscan_infos_val.pkl").rename(root / "embodiedscan_infos_train.pkl")
    main(["data", "convert", "embodiedscan", str(root), "--out", str(tmp_path / "out"), "--views", "3",
          "--res", "12", "16", "--no-progress"])  # fmt: skip
    assert "converted 4 clips of 3 views at 12x16" in capsys.readouterr().out  # 6 // 3 draws per scan
    train = tmp_path / "out" / "train"
    samples = list(iter_samples(index_urls(train), **class_counts(read_index(train))))
    for s in samples:
        ids = s["meta"]["images"]
        assert len(set(ids)) == 3 and ids == sorted(ids) and "refer" in s
    with pytest.raises(SystemExit):
        main(["data", "convert", "embodiedscan", str(root), "--out", str(tmp_path / "x"), "--depth-scale", "0.001"])
    assert "depth shift" in capsys.readouterr().err


def test_an_undecodable_image_or_depth_is_skipped_and_counted_not_a_crash(tmp_path, capsys):
    from unisplat.cli import main

    root = tmp_path / "release"
    root.mkdir()
    write_release(root)
    (root / "scannet" / "posed_images" / "scene0000_00" / "00002.jpg").write_bytes(b"not a jpeg")
    (root / "scannet" / "posed_images" / "scene0000_00" / "00004.png").write_bytes(b"not a png")
    main(["data", "convert", "embodiedscan", str(root), "--out", str(tmp_path / "out"), "--split", "val",
          "--views", "3", "--res", "12", "16", "--no-progress"])  # fmt: skip
    out = capsys.readouterr().out
    report = json.loads((tmp_path / "out" / "val" / "convert_report.json").read_text())
    assert report["skipped_by_reason"] == {"unreadable_image": 1, "unreadable_depth": 1}, out


def test_schema_takes_ignored_occupancy_voxels_and_multi_target_prompts():
    sample = plane_sample()
    sample["occ"] = np.array([[1, 2, 3, 4], [0, 0, 0, 255]], np.int16)
    sample["refer"] = [{"text": "the two", "target": [0, 1], "distractors": 0, "anchors": []}]
    validate_sample(sample, "test")
    sample["refer"] = [{"text": "the two", "target": [0, 2], "distractors": 0}]
    with pytest.raises(SampleError, match="non-empty list"):
        validate_sample(sample, "test")
    sample["refer"], sample["occ"] = [], np.array([[0, 0, 0, 254]], np.int16)
    with pytest.raises(SampleError, match="or 255"):
        validate_sample(sample, "test")


def test_occupancy_labels_above_the_80_occupancy_classes_are_refused_when_the_set_is_written(tmp_path):
    """Labels 81..284 are box class ids, not occupancy ones: the writer (meta = index_meta()) refuses them."""
    from unisplat.data.shards import ShardWriter

    n = len(OCCUPANCY_CLASSES)
    assert n == 80 < len(DETECTION_CLASSES)
    ok, bad = plane_sample("ok"), plane_sample("bad")
    ok["occ"], bad["occ"] = np.array([[1, 2, 3, n]], np.int16), np.array([[1, 2, 3, n + 1]], np.int16)
    with pytest.raises(SampleError) as info:
        with ShardWriter(tmp_path, "val", 4, meta=index_meta(), classes=DETECTION_CLASSES) as writer:
            writer.write(ok)
            writer.write(bad)
    assert str(info.value) == (
        f"{tmp_path / 'val-000000.tar'}: sample 'bad': field 'occ': expected voxel indices >= 0 and labels in "
        f"[0, {n}] or 255 (ignored) for index.json's occupancy_classes ({n}), found label {n + 1}"
    )


def test_a_malformed_grounding_file_is_named_in_the_error(tmp_path):
    from unisplat.data.converters import ConvertOptions, FormatError, convert

    root = tmp_path / "release"
    root.mkdir()
    write_release(root)
    (root / "embodiedscan_val_vg.json").write_text("[{")
    with pytest.raises(FormatError, match=r"embodiedscan: .*embodiedscan_val_vg\.json: unreadable JSON"):
        convert("embodiedscan", root, tmp_path / "out", ConvertOptions(res=(12, 16), views=3, split="val"),
                progress=False)
