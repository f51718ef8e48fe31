import io
import json
import math
import tarfile

import numpy as np
import pytest

from unisplat.data.inspect import format_report, inspect_shards, main
from unisplat.data.schema import CLASSES, encode
from unisplat.data.shards import ShardWriter
from unisplat.viz import archetypes, read_recording

V, H, W = 2, 8, 12


def fabricated_sample(i: int, label_value: int | None = None) -> dict:
    """A valid clip of V views: two cameras 0.5 apart looking down +z, constant depth, labels and two boxes."""
    rng = np.random.default_rng(i)
    cams = np.tile(np.eye(4, dtype=np.float32), (V, 1, 1))
    cams[1, 0, 3] = -0.5
    K = np.tile(np.array([[10, 0, W / 2], [0, 10, H / 2], [0, 0, 1]], dtype=np.float32), (V, 1, 1))
    label = rng.integers(0, len(CLASSES) + 1, size=(V, H, W)).astype(np.uint8)
    if label_value is not None:
        label[:] = label_value
    boxes = np.array(
        [[0, 0, 3, 1, 1, 1, math.pi / 2, 0, 0, 4], [1, 0, 3, 2, 1, 1, 0, 0, 0, 5]], dtype=np.float32
    )
    return {
        "__key__": f"fab_{i:04d}",
        "meta": {"scene": f"scene{i}", "dataset": "fabricated", "views": V, "height": H, "width": W},
        "rgb": rng.integers(0, 256, size=(V, H, W, 3)).astype(np.uint8),
        "cams": cams,
        "K": K,
        "depth": np.full((V, H, W), 2.0, dtype=np.float16),
        "label": label,
        "boxes": boxes,
        "teacher": {
            "pose_enc": np.tile(np.array([0, 0, 0, 0, 0, 0, 1, 1.0, 1.2], np.float32), (V, 1)),
            "sem": rng.normal(size=(V, 4, H // 2, W // 2)).astype(np.float16),
            "names": "oracle",
            "versions": "test-1",
        },
    }


def write_set(out_dir, n: int, per_shard: int = 2) -> None:
    with ShardWriter(out_dir, "train", samples_per_shard=per_shard, meta={"dataset": "fabricated"}) as writer:
        for i in range(n):
            writer.write(fabricated_sample(i))


def write_raw_shard(path, samples: list[dict]) -> None:
    """A tar written without validation (to plant bad samples)."""
    with tarfile.open(path, "w", format=tarfile.USTAR_FORMAT) as tar:
        for sample in samples:
            for suffix, data in encode(sample).items():
                info = tarfile.TarInfo(f"{sample['__key__']}.{suffix}")
                info.size = len(data)
                tar.addfile(info, io.BytesIO(data))


def test_report_counts_schema_and_classes(tmp_path):
    write_set(tmp_path / "set", 5)
    report = inspect_shards([str(tmp_path / "set")], max_scenes=2)
    assert report["samples"] == 5 and report["skipped"] == 0
    assert [s["samples"] for s in report["shards"]] == [2, 2, 1]
    assert report["views"] == {V: 5} and report["resolutions"] == {f"{H}x{W}": 5}
    assert report["fields"] == {f: 5 for f in ("K", "boxes", "cams", "depth", "label", "meta", "rgb", "teacher")}
    assert report["teacher_fields"] == {f: 5 for f in ("names", "pose_enc", "sem", "versions")}
    assert report["sem_dims"] == {4: 5}
    expected = np.zeros(len(CLASSES) + 1, dtype=np.int64)
    for i in range(5):
        expected += np.bincount(fabricated_sample(i)["label"].ravel(), minlength=len(CLASSES) + 1)
    assert list(report["class_pixels"].values()) == expected.tolist()
    assert list(report["class_pixels"]) == ["ignore", *CLASSES]
    assert report["boxes"] == 10 and report["box_classes"] == {"chair": 5, "table": 5}
    assert report["index_problems"] == [] and report["recording"] is None
    text = format_report(report)
    assert "5 valid" in text and "chair" in text and "train-000002.tar: 1 samples" in text


def test_recording_holds_views_points_labels_frusta_boxes(tmp_path):
    write_set(tmp_path / "set", 3)
    rrd = tmp_path / "inspect.rrd"
    report = inspect_shards([str(tmp_path / "set")], rerun_path=str(rrd), max_scenes=2)
    assert report["recording"] == str(rrd)
    rec = read_recording(rrd)
    for i in range(V):
        assert {"Transform3D", "Pinhole"} <= archetypes(rec[f"world/cams/{i}"])
        assert "Image" in archetypes(rec[f"world/cams/{i}/rgb"])
        assert "SegmentationImage" in archetypes(rec[f"world/cams/{i}/label"])
        assert "Points3D" in archetypes(rec[f"world/points/{i}"])
        assert len(rec[f"world/points/{i}"]["Points3D:positions"]) == 2  # one row per logged scene
    boxes = rec["world/boxes"]
    assert "Boxes3D" in archetypes(boxes)
    np.testing.assert_allclose(boxes["Boxes3D:quaternions"][-1][0], [0, 0, math.sqrt(0.5), math.sqrt(0.5)], atol=1e-6)
    # depth 2 along +z from camera 1 (centre at x = +0.5): world z = 2, x shifted by +0.5
    pts1 = np.asarray(rec["world/points/1"]["Points3D:positions"][0])
    pts0 = np.asarray(rec["world/points/0"]["Points3D:positions"][0])
    np.testing.assert_allclose(pts1[:, 2], 2.0, atol=1e-5)
    np.testing.assert_allclose(pts1[:, 0] - pts0[:, 0], 0.5, atol=1e-5)


def test_bad_sample_names_shard_key_and_field(tmp_path):
    bad = fabricated_sample(1)
    bad["cams"][0, 0, 0] = np.nan
    shard = tmp_path / "train-000000.tar"
    write_raw_shard(shard, [fabricated_sample(0), bad, fabricated_sample(2)])
    with pytest.raises(ValueError, match=r"train-000000\.tar: sample 'fab_0001': field 'cams'"):
        inspect_shards([str(shard)])
    rrd = tmp_path / "partial.rrd"
    with pytest.raises(ValueError, match="fab_0001"):
        inspect_shards([str(shard)], rerun_path=str(rrd))
    assert not rrd.exists() and not (tmp_path / "partial.rrd.part").exists()
    report = inspect_shards([str(shard)], skip_bad=True)
    assert report["samples"] == 2 and report["skipped"] == 1
    assert len(report["errors"]) == 1 and "fab_0001" in report["errors"][0] and "'cams'" in report["errors"][0]


def test_cli_exit_codes_and_truncated_shard(tmp_path, capsys):
    write_set(tmp_path / "set", 4)
    main([str(tmp_path / "set"), "--json", str(tmp_path / "r.json")])
    assert "4 valid" in capsys.readouterr().out
    assert json.loads((tmp_path / "r.json").read_text())["samples"] == 4
    shard = tmp_path / "set" / "train-000001.tar"
    shard.write_bytes(shard.read_bytes()[:3000])
    with pytest.raises(SystemExit) as exc:
        main([str(tmp_path / "set")])
    assert exc.value.code == 1
    err = capsys.readouterr().err
    assert "train-000001.tar" in err and "field 'tar'" in err
    with pytest.raises(SystemExit):  # skipping the truncated shard still leaves the set short of index.json
        main([str(tmp_path / "set"), "--skip-bad"])
    out = capsys.readouterr().out
    assert "PROBLEM: index.json lists 4 samples" in out and "1 skipped" in out
