"""Shard sets: bit-exact round trips, clear errors for corrupt shards, skip-and-count, atomic writes."""

from __future__ import annotations

import io
import json
import tarfile

import numpy as np
import pytest
from conftest import plane_sample, write_set
from test_schema import _assert_same, _nan_camera, _singular_pose

from unisplat.data.schema import CLASSES, SCHEMA_VERSION, SampleError, encode
from unisplat.data.shards import (
    ShardWriter,
    SkipCounter,
    class_counts,
    index_class_counts,
    index_urls,
    iter_samples,
    iter_shard,
    read_evaluation_index,
    read_index,
    update_index,
    write_evaluation_index,
)

BOX_CLASSES = [f"box_{k}" for k in range(1, 285)]  # EmbodiedScan-sized: 284 box classes, 80 occupancy classes
OCC_CLASSES = [f"occ_{k}" for k in range(1, 81)]


@pytest.fixture
def samples() -> list[dict]:
    return [plane_sample(f"plane_{i}", seed=i) for i in range(5)]


def test_round_trip_preserves_every_field_and_writes_the_index(tmp_path, samples):
    urls = write_set(tmp_path, "train", samples, samples_per_shard=2)
    assert [p.split("/")[-1] for p in urls] == ["train-000000.tar", "train-000001.tar", "train-000002.tar"]
    index = read_index(tmp_path)
    assert index["samples"] == 5 and index["shard_samples"] == [2, 2, 1] and index["schema_version"] == SCHEMA_VERSION
    assert (index["views"], index["height"], index["width"], index["sem_dim"]) == (4, 16, 24, 8)
    assert index["classes"][0] == "wall" and index["dataset"] == "plane" and index["split"] == "train"
    back = list(iter_samples(urls))
    assert [s["__key__"] for s in back] == [s["__key__"] for s in samples]
    for a, b in zip(samples, back):
        _assert_same(a, b)
        assert b["__url__"] in urls


def test_url_specs_brace_pipe_and_joins_read_the_same(tmp_path, samples):
    write_set(tmp_path, "val", samples, samples_per_shard=2)
    keys = [s["__key__"] for s in samples]
    specs = [
        f"{tmp_path}/val-{{000000..000002}}.tar",
        [f"pipe:cat {tmp_path}/val-00000{i}.tar" for i in range(3)],
        f"{tmp_path}/val-000000.tar::{tmp_path}/val-{{000001..000002}}.tar",
    ]
    for spec in specs:
        assert [s["__key__"] for s in iter_samples(spec)] == keys


def _raw_shard(path, samples: list[dict], raw: dict[str, dict[str, bytes]] | None = None) -> str:
    """A tar of schema-v2 files as ShardWriter writes them, but without validation; ``raw`` replaces some
    samples' files (plus a v1-style ``__end__`` member, which readers skip)."""
    with tarfile.open(path, "w") as tar:
        for s in samples:
            for suffix, data in (raw or {}).get(s["__key__"], encode(s)).items():
                info = tarfile.TarInfo(f"{s['__key__']}.{suffix}")
                info.size = len(data)
                tar.addfile(info, io.BytesIO(data))
        end = json.dumps({"samples": len(samples)}).encode()
        info = tarfile.TarInfo("__end__")
        info.size = len(end)
        tar.addfile(info, io.BytesIO(end))
    return str(path)


def _bad_file(name: str, fn):
    def make(sample: dict) -> dict[str, bytes]:
        files = encode(sample)
        arr = sample[name.split(".")[0]]
        buf = io.BytesIO()
        np.save(buf, fn(arr))
        files[name] = buf.getvalue()
        return files

    return make


TAR_CORRUPTIONS = [
    ("bad dtype", _bad_file("cams.npy", lambda c: c.astype(np.float64)), "cams", "dtype float32"),
    ("bad shape", _bad_file("depth.npy", lambda d: d[:2]), "depth", "expected shape"),
    ("missing key", lambda s: {k: v for k, v in encode(s).items() if k != "intrinsics.npy"}, "intrinsics.npy", "missing required file"),
    ("NaN camera", _bad_file("cams.npy", _nan_camera), "cams", "finite"),
    ("non-invertible pose", _bad_file("cams.npy", _singular_pose), "cams", "not invertible"),
]


@pytest.mark.parametrize("name,make,field,expect", TAR_CORRUPTIONS, ids=[c[0] for c in TAR_CORRUPTIONS])
def test_corrupt_sample_in_a_shard_fails_clearly_or_is_skipped_and_counted(tmp_path, samples, name, make, field, expect):
    bad = samples[1]
    url = _raw_shard(tmp_path / "train-000000.tar", samples[:3], {bad["__key__"]: make(bad)})
    with pytest.raises(SampleError) as info:
        list(iter_samples(url))
    assert (info.value.shard, info.value.key, info.value.field) == (url, bad["__key__"], field)
    assert url in str(info.value) and expect in str(info.value)
    counter = SkipCounter()
    kept = [s["__key__"] for s in iter_samples(url, skip_bad=True, counter=counter)]
    assert kept == ["plane_0", "plane_2"] and counter.count == 1


def _member_offset(path, name: str) -> int:
    with tarfile.open(path) as tar:
        return tar.getmember(name).offset


@pytest.mark.parametrize("where", ["inside a member", "between samples"])
def test_truncated_tar_names_the_shard(tmp_path, samples, where):
    """A cut is found from index.json's per-shard count; the sample being read when the tar ends cannot be
    proven complete, so it is dropped with the error."""
    [url] = write_set(tmp_path, "train", samples[:3], samples_per_shard=3)
    data = open(url, "rb").read()
    cut = {
        "inside a member": _member_offset(url, "plane_2.depth.npy") + 700,
        "between samples": _member_offset(url, "plane_2.boxes.npy"),  # the first member of plane_2
    }[where]
    open(url, "wb").write(data[:cut])
    with pytest.raises(SampleError, match="truncated") as info:
        list(iter_samples(url))
    assert info.value.shard == url and info.value.field == "tar" and url in str(info.value)
    complete = ["plane_0"] if where == "between samples" else ["plane_0", "plane_1"]
    assert info.value.key == {"between samples": "plane_1"}.get(where, "plane_2")
    if where == "between samples":
        assert "index.json lists 3 samples, the tar holds 2" in str(info.value)
    counter = SkipCounter()
    kept = [s["__key__"] for s in iter_samples([url, url], skip_bad=True, counter=counter)]
    assert kept == complete * 2 and counter.count == 2


@pytest.mark.parametrize("member", ["plane_2.cams.npy", "plane_2.teacher.npz"])
def test_cut_between_members_of_the_last_sample_is_truncation(tmp_path, samples, member):
    """tarfile stops silently at a member boundary; the missing end-of-archive blocks give it away, even
    when what is left of the sample would pass the schema (only its optional teacher file is cut off)."""
    [url] = write_set(tmp_path, "train", samples[:3], samples_per_shard=3)
    data, cut = open(url, "rb").read(), _member_offset(url, member)
    open(url, "wb").write(data[:cut])
    with pytest.raises(SampleError, match="truncated") as info:
        list(iter_samples(url))
    assert (info.value.shard, info.value.key, info.value.field) == (url, "plane_2", "tar")
    counter = SkipCounter()
    assert [s["__key__"] for s in iter_samples(url, skip_bad=True, counter=counter)] == ["plane_0", "plane_1"]
    assert counter.count == 1


def test_a_clean_cut_is_caught_in_a_loose_file_and_warned_about_once_for_a_pipe(tmp_path, samples, caplog):
    [url] = write_set(tmp_path / "set", "train", samples[:3], samples_per_shard=3)
    loose = tmp_path / "loose.tar"
    data = open(url, "rb").read()
    loose.write_bytes(data[: _member_offset(url, "plane_2.boxes.npy")])
    with pytest.raises(SampleError, match="truncated"):  # no index, but no end-of-archive blocks either
        list(iter_samples(str(loose)))
    with caplog.at_level("WARNING", logger="unisplat.data.shards"):
        for _ in range(2):  # a pipe's tar cannot be checked: what arrives is read, and that is said once
            assert [s["__key__"] for s in iter_samples(f"pipe:cat {loose}")] == ["plane_0", "plane_1"]
    warned = [r for r in caplog.records if "cannot be detected" in r.getMessage()]
    assert len(warned) == 1 and "loose.tar" in warned[0].getMessage()


def test_a_pipe_cut_inside_the_last_sample_after_its_meta_is_an_error_not_a_sample_without_the_rest(tmp_path, samples):
    """The cut falls between two files of the last sample (before its teacher.npz): meta.json's file list
    tells, where a pipe has no index count and no end-of-archive check."""
    [url] = write_set(tmp_path / "set", "train", samples[:3], samples_per_shard=3)
    cut = tmp_path / "cut.tar"
    cut.write_bytes(open(url, "rb").read()[: _member_offset(url, "plane_2.teacher.npz")])
    with pytest.raises(SampleError, match="missing file plane_2.teacher.npz, which meta.json lists") as info:
        list(iter_samples(f"pipe:cat {cut}"))
    assert info.value.key == "plane_2"
    counter = SkipCounter()
    assert [s["__key__"] for s in iter_samples(f"pipe:cat {cut}", skip_bad=True, counter=counter)] == [
        "plane_0", "plane_1"]
    assert counter.count == 1


def test_failing_pipe_command_is_a_shard_error(tmp_path):
    with pytest.raises(SampleError, match="tar") as info:
        list(iter_samples(f"pipe:cat {tmp_path}/missing.tar"))
    assert "missing.tar" in info.value.shard


def test_interrupted_writing_leaves_no_final_shard_and_no_index(tmp_path, samples):
    write_set(tmp_path, "train", samples[:2], samples_per_shard=2)  # a previous, complete generation
    assert (tmp_path / "index.json").is_file()
    bad = dict(samples[3], cams=_nan_camera(samples[3]["cams"]))
    with pytest.raises(SampleError):
        with ShardWriter(tmp_path, "train", samples_per_shard=2) as writer:
            assert not (tmp_path / "index.json").exists()  # the old index is invalidated first
            writer.write(samples[2])
            assert sorted(p.name for p in tmp_path.iterdir()) == ["train-000000.tar", "train-000000.tar.tmp"]
            writer.write(bad)
    names = sorted(p.name for p in tmp_path.iterdir())
    assert names == ["train-000000.tar"] and not (tmp_path / "index.json").exists()
    with pytest.raises(FileNotFoundError, match="index.json"):
        read_index(tmp_path)


def test_rewriting_a_set_removes_stale_shards(tmp_path, samples):
    write_set(tmp_path, "train", samples, samples_per_shard=1)
    urls = write_set(tmp_path, "train", samples[:2], samples_per_shard=1)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["index.json", "train-000000.tar", "train-000001.tar"]
    assert read_index(tmp_path)["shards"] == [u.split("/")[-1] for u in urls]


def test_writer_rejects_duplicate_keys_and_mixed_layouts(tmp_path, samples):
    with pytest.raises(SampleError, match="duplicate key"):
        with ShardWriter(tmp_path, "train") as writer:
            writer.write(samples[0])
            writer.write(samples[0])
    with pytest.raises(SampleError, match="height"):
        with ShardWriter(tmp_path, "train") as writer:
            writer.write(samples[0])
            writer.write(plane_sample("other", hw=(20, 24)))


def test_evaluation_index_round_trip_and_checks(tmp_path):
    entries = {"a": {"context": [0, 2], "target": [1], "overlap": 0.4, "tag": "medium"}, "b": None}
    write_evaluation_index(tmp_path, entries)
    assert read_evaluation_index(tmp_path) == entries
    assert read_evaluation_index(tmp_path / "evaluation_index.json") == entries
    with pytest.raises(ValueError, match="entry 'c'"):
        write_evaluation_index(tmp_path, {"c": {"context": [0]}})
    assert read_evaluation_index(tmp_path) == entries  # the failed write left the file alone


def _with_occ_label(key: str, label: int) -> dict:
    sample = plane_sample(key)
    sample["occ"] = np.array([[1, 2, 3, label], [0, 0, 0, 255]], np.int16)
    return sample


def _occ_message(url: str, key: str, label: int) -> str:
    return (f"{url}: sample {key!r}: field 'occ': expected voxel indices >= 0 and labels in [0, 80] or 255 (ignored) "
            f"for index.json's occupancy_classes (80), found label {label}")


def test_the_writer_checks_occupancy_labels_against_metas_occupancy_classes(tmp_path):
    meta = {"occupancy_classes": OCC_CLASSES}
    with ShardWriter(tmp_path / "ok", "val", 2, meta=meta, classes=BOX_CLASSES) as writer:
        writer.write(_with_occ_label("in_range", 80))
    assert read_index(tmp_path / "ok")["occupancy_classes"] == OCC_CLASSES
    with pytest.raises(SampleError) as info:
        with ShardWriter(tmp_path / "bad", "val", 2, meta=meta, classes=BOX_CLASSES) as writer:
            writer.write(_with_occ_label("above", 81))  # a box class id, not an occupancy class
    assert str(info.value) == _occ_message(str(tmp_path / "bad" / "val-000000.tar"), "above", 81)
    assert not (tmp_path / "bad" / "index.json").exists()
    with ShardWriter(tmp_path / "same", "val", 2, classes=BOX_CLASSES) as writer:  # no own list: the box classes'
        writer.write(_with_occ_label("box_range", 284))
    with pytest.raises(ValueError, match=r"ShardWriter\(.*'val'\): meta: 'occupancy_classes' must be a non-empty list"):
        ShardWriter(tmp_path / "x", "val", meta={"occupancy_classes": []})


def test_readers_check_occupancy_labels_against_index_jsons_occupancy_classes(tmp_path):
    with ShardWriter(tmp_path, "val", 1, classes=BOX_CLASSES) as writer:
        writer.write(_with_occ_label("in_range", 80))
        writer.write(_with_occ_label("above", 81))
    assert class_counts(read_index(tmp_path)) == {"num_classes": 284, "occupancy_classes": None}
    assert len(list(iter_samples(index_urls(tmp_path), **class_counts(read_index(tmp_path))))) == 2
    update_index(tmp_path, {"occupancy_classes": OCC_CLASSES})
    counts = class_counts(read_index(tmp_path))
    assert counts == {"num_classes": 284, "occupancy_classes": 80}
    assert [s["__key__"] for s in iter_samples(index_urls(tmp_path)[0], **counts)] == ["in_range"]
    with pytest.raises(SampleError) as info:
        list(iter_samples(index_urls(tmp_path), **counts))
    assert str(info.value) == _occ_message(str(tmp_path / "val-000001.tar"), "above", 81)


def test_readers_check_labels_against_the_sets_own_class_list_by_default(tmp_path):
    """Without class counts, iter_samples / iter_shard check labels against index.json's class list, not CLASSES'."""
    wide = plane_sample("wide")
    wide["label"] = np.full_like(wide["label"], 200)  # a class of a 284-class set, beyond CLASSES' 8
    with ShardWriter(tmp_path / "wide", "val", 2, classes=BOX_CLASSES) as writer:
        writer.write(wide)
    urls = index_urls(tmp_path / "wide")
    assert index_class_counts(urls) == {"num_classes": 284, "occupancy_classes": None}
    assert [s["__key__"] for s in iter_samples(urls)] == ["wide"]
    assert [s["__key__"] for s in iter_shard(urls[0])] == ["wide"]
    with pytest.raises(SampleError, match=r"class ids in \[0, 8\] \(0 = ignore\), found 200"):
        list(iter_samples(urls, num_classes=len(CLASSES)))  # counts given explicitly are the ones checked
    narrow = write_set(tmp_path / "narrow", "train", [plane_sample("a")])
    assert int(next(iter_samples(narrow))["label"].max()) > 3
    update_index(tmp_path / "narrow", {"classes": ["wall", "floor", "ceiling"]})
    with pytest.raises(SampleError, match=r"class ids in \[0, 3\]"):  # before: read against CLASSES, passed
        list(iter_samples(narrow))
    with pytest.raises(ValueError) as info:
        list(iter_samples(urls + narrow))
    assert str(info.value).startswith(f"{tmp_path / 'narrow' / 'index.json'}: class counts {{'num_classes': 3, ")
    assert index_class_counts([f"pipe:cat {urls[0]}"]) == class_counts(None)  # no index.json: CLASSES'


def test_read_index_refuses_occupancy_classes_that_are_not_a_list_of_names(tmp_path):
    write_set(tmp_path, "train", [plane_sample("a")])
    index = json.loads((tmp_path / "index.json").read_text())
    for bad in ([], "chair", [1, 2]):
        (tmp_path / "index.json").write_text(json.dumps({**index, "occupancy_classes": bad}))
        with pytest.raises(ValueError) as info:
            read_index(tmp_path)
        assert str(info.value) == (f"{tmp_path / 'index.json'}: 'occupancy_classes' must be a non-empty list of "
                                   f"class names, got {bad!r}")
