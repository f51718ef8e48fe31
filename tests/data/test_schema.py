"""Schema validation names shard, key and field for each kind of bad sample; encode/decode is lossless."""

from __future__ import annotations

import copy
import json

import numpy as np
import pytest

from unisplat.data.schema import CLASSES, SAMPLE_FILES_KEY, SampleError, decode, encode, validate_sample


def _assert_same(a: dict, b: dict) -> None:
    """Bit-exact equality of two samples (arrays: dtype, shape and bytes)."""
    meta = {"__url__", "__schema__"}  # where and in which schema version a sample was read
    assert set(a) - meta == set(b) - meta
    for name in a:
        if name in meta:
            continue
        x, y = a[name], b[name]
        if isinstance(x, dict):
            _assert_same(x, y)
        elif isinstance(x, np.ndarray):
            assert x.dtype == y.dtype and x.shape == y.shape and x.tobytes() == y.tobytes(), name
        else:
            assert x == y, name


def test_encode_decode_round_trip_is_bit_exact(sample):
    files = encode(sample)
    assert {f"rgb.{i}.png" for i in range(4)} <= set(files) and "teacher.npz" in files
    back = decode({"__key__": sample["__key__"], **files}, "mem")
    _assert_same(sample, back)
    assert validate_sample(back, "mem") is back


def _corrupt(sample: dict, path: str, value) -> dict:
    bad = copy.deepcopy(sample)
    *parents, leaf = path.split(".")
    target = bad
    for p in parents:
        target = target[p]
    if value is KeyError:
        del target[leaf]
    else:
        target[leaf] = value(target[leaf]) if callable(value) else value
    return bad


def _nan_camera(cams):
    cams = cams.copy()
    cams[1, 0, 3] = np.nan
    return cams


def _singular_pose(cams):
    cams = cams.copy()
    cams[2, :3, :3] = 0.0
    return cams


CORRUPTIONS = [
    ("bad dtype", "cams", lambda c: c.astype(np.float64), "cams", "dtype float32"),
    ("bad shape", "depth", lambda d: d[:, :-1], "depth", "shape [4, 16, 24]"),
    ("missing key", "K", KeyError, "K", "missing"),
    ("NaN camera", "cams", _nan_camera, "cams", "finite"),
    ("non-invertible pose", "cams", _singular_pose, "cams", "not invertible"),
    ("view count", "meta.views", 3, "rgb", "shape [3, 16, 24, 3]"),
    ("label range", "label", lambda l: np.full_like(l, len(CLASSES) + 1), "label", f"[0, {len(CLASSES)}]"),
    ("negative depth", "depth", lambda d: -d, "depth", ">= 0"),
    ("focal", "K", lambda k: k * np.array([-1, 1, 1], np.float32)[:, None], "K", "positive focal"),
    ("teacher sem size", "teacher.sem", lambda s: s[..., :-1], "teacher.sem", "shape [4, *, 8, 12]"),
    ("teacher dtype", "teacher.points", lambda p: p.astype(np.float32), "teacher.points", "float16"),
    ("box columns", "boxes", lambda b: b[:, :9], "boxes", "shape [*, 10]"),
    ("occupancy label range", "occ", lambda o: o + np.array([0, 0, 0, len(CLASSES)], np.int16), "occ",
     f"labels in [0, {len(CLASSES)}] or 255 (ignored) for index.json's classes ({len(CLASSES)}), found label 12"),
    ("refer target", "refer", [{"text": "x", "target": 5, "distractors": 0}], "refer[0]", "box index"),
    ("dotted key", "__key__", "scene.001", "__key__", "no '/', dots"),
    ("slash key", "__key__", "scenes/a", "__key__", "no '/', dots"),
    ("parent key", "__key__", "..", "__key__", "unsafe in a file name"),
    ("space key", "__key__", "a b", "__key__", "letters, digits"),
    ("dash-first key", "__key__", "-rf", "__key__", "starting with a letter or digit"),
    ("empty key", "__key__", "", "__key__", "1-200"),
    ("long key", "__key__", "a" * 201, "__key__", "1-200"),
    ("unknown field", "mask", np.zeros(3), "mask", "unknown field"),
]


@pytest.mark.parametrize("name,path,value,field,expect", CORRUPTIONS, ids=[c[0] for c in CORRUPTIONS])
def test_each_corruption_names_shard_key_and_field(sample, name, path, value, field, expect):
    bad = _corrupt(sample, path, value)
    with pytest.raises(SampleError) as info:
        validate_sample(bad, "shards/train-000003.tar")
    err = info.value
    assert (err.shard, err.field) == ("shards/train-000003.tar", field)
    assert err.key == bad["__key__"]
    message = str(err)
    assert "train-000003.tar" in message and repr(field) in message and expect in message, message


def test_occupancy_labels_are_checked_against_the_occupancy_class_count_when_given(sample):
    sample["occ"] = np.array([[1, 2, 3, 80], [0, 0, 0, 255]], np.int16)
    assert validate_sample(sample, "s.tar", num_classes=284, occupancy_classes=80) is sample
    sample["occ"][0, 3] = 81
    assert validate_sample(sample, "s.tar", num_classes=284) is sample  # no own occupancy list: the box classes'
    with pytest.raises(SampleError) as info:
        validate_sample(sample, "shards/val-000000.tar", num_classes=284, occupancy_classes=80)
    assert (info.value.shard, info.value.key, info.value.field) == ("shards/val-000000.tar", "plane_0", "occ")
    assert str(info.value) == (
        "shards/val-000000.tar: sample 'plane_0': field 'occ': expected voxel indices >= 0 and labels in [0, 80] "
        "or 255 (ignored) for index.json's occupancy_classes (80), found label 81"
    )


def test_decode_reports_missing_and_unreadable_files(sample):
    files = {"__key__": "plane_0", "__url__": "s.tar", **encode(sample)}
    for name, expect in (("cams.npy", "missing required file plane_0.cams.npy"),
                         ("rgb.2.png", "missing file plane_0.rgb.2.png, which meta.json lists")):
        partial = {k: v for k, v in files.items() if k != name}
        with pytest.raises(SampleError, match=expect) as info:
            decode(partial)
        assert info.value.shard == "s.tar" and info.value.key == "plane_0"
    with pytest.raises(SampleError, match="unreadable .npy") as info:
        decode({**files, "depth.npy": b"\x93NUMPY garbage"})
    assert info.value.field == "depth.npy"
    with pytest.raises(SampleError, match="unexpected file plane_0.mask.npy"):
        decode({**files, "mask.npy": files["depth.npy"]})


def test_a_sample_cut_short_after_its_meta_is_an_error_and_the_file_list_is_not_part_of_the_sample(sample):
    """meta.json lists the sample's files: a tar read as a stream (``pipe:``) and cut before an optional file
    (teacher.npz comes last) no longer gives a valid-looking sample without it. Older shards, without the list,
    still read."""
    files = {"__key__": "plane_0", "__url__": "s.tar", **encode(sample)}
    assert "teacher.npz" in files and "depth.npy" in files
    for name in ("teacher.npz", "depth.npy"):
        with pytest.raises(SampleError, match=f"missing file plane_0.{name}, which meta.json lists") as info:
            decode({k: v for k, v in files.items() if k != name})
        assert info.value.field == name
    whole = decode(files)
    assert whole["meta"] == sample["meta"] and SAMPLE_FILES_KEY not in whole["meta"]
    assert json.loads(encode(whole)["meta.json"]) == json.loads(files["meta.json"])  # round trip: the same list
    meta = json.loads(files["meta.json"])
    del meta[SAMPLE_FILES_KEY]
    older = {k: v for k, v in files.items() if k != "teacher.npz"} | {"meta.json": json.dumps(meta).encode()}
    assert "teacher" not in decode(older)  # schema-2 shards written before the list: optional files stay optional


def test_sample_error_pickles_for_worker_processes():
    import pickle

    err = pickle.loads(pickle.dumps(SampleError("a.tar", "k", "cams", "bad")))
    assert (err.shard, err.key, err.field, str(err)) == ("a.tar", "k", "cams", "a.tar: sample 'k': field 'cams': bad")
