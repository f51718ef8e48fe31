"""Shard sets are real webdataset: plain webdataset reads ours, ours reads webdataset.TarWriter's, v1 still reads.

Also: rewriting one shard atomically (the teachers' path), the index update, and key checks on write.
"""

from __future__ import annotations

import io
import json
import shutil
import tarfile
from pathlib import Path

import numpy as np
import pytest
import torch
import webdataset as wds
from conftest import plane_sample, write_set
from test_schema import _assert_same

from unisplat.data.commands import main as data_main
from unisplat.data.datamodule import MultiViewDataModule
from unisplat.data.inspect import inspect_shards
from unisplat.data.inspect import main as inspect_main
from unisplat.data.schema import CLASSES, SAMPLE_FILES_KEY, SampleError, encode
from unisplat.data.shards import (
    ShardWriter,
    index_urls,
    iter_samples,
    iter_shard,
    read_index,
    rewrite_shard,
    update_index,
    write_index,
    write_shard,
)


@pytest.fixture(scope="module")
def synth_root(tmp_path_factory) -> Path:
    """A train split written by ``unisplat data synth`` (3 clips of 3 views at 16², one shard)."""
    root = tmp_path_factory.mktemp("synth")
    data_main(["synth", "--out", str(root), "--splits", "train", "--scenes", "3", "--views", "3", "--res", "16"])
    index = read_index(root / "train")
    assert index["schema_version"] == 2 and index["samples"] == 3
    return root


def _plain_webdataset(urls: list[str]) -> list[dict]:
    """What a user's own webdataset code reads: ``WebDataset(urls).decode()`` (numpy, its default handlers)."""
    return list(wds.WebDataset(urls, shardshuffle=False).decode("rgb8"))


def test_plain_webdataset_reads_a_synth_set_into_the_same_arrays(synth_root):
    urls = index_urls(synth_root / "train")
    ours = list(iter_samples(urls))
    theirs = _plain_webdataset(urls)
    assert [s["__key__"] for s in theirs] == [s["__key__"] for s in ours]
    for a, b in zip(ours, theirs):
        assert b["meta.json"].pop(SAMPLE_FILES_KEY) == sorted(k for k in b if not k.startswith("__"))  # its files
        assert b["meta.json"] == a["meta"] and b["refer.json"] == a["refer"]
        for field, name in (("cams", "cams.npy"), ("K", "intrinsics.npy"), ("depth", "depth.npy"),
                            ("label", "label.npy"), ("boxes", "boxes.npy"), ("occ", "occ.npy")):  # fmt: skip
            assert b[name].dtype == a[field].dtype and np.array_equal(b[name], a[field]), name
        for i in range(a["meta"]["views"]):
            assert np.array_equal(b[f"rgb.{i}.png"], a["rgb"][i])
        teacher = b["teacher.npz"]
        for name in ("pose_enc", "points", "conf", "sem"):
            assert np.array_equal(teacher[name], a["teacher"][name]), name
        assert str(teacher["names"]) == a["teacher"]["names"]


def _batches(root: Path, batch_size: int = 1) -> list:
    dm = MultiViewDataModule(
        root=str(root), batch_size=batch_size, resampled=False, shardshuffle=False, shuffle_buffer=0, seed=3,
        n_context=2, n_target=1,
    )  # fmt: skip
    return list(dm.train_dataloader())


def _assert_same_batches(a: list, b: list) -> None:
    assert len(a) == len(b) > 0
    for x, y in zip(a, b):
        assert x.keys == y.keys and x.n_context == y.n_context and torch.equal(x.view_ids, y.view_ids)
        for name in ("images", "depth", "labels"):
            assert torch.equal(getattr(x, name), getattr(y, name)), name
        assert torch.equal(x.cameras.viewmats, y.cameras.viewmats) and torch.equal(x.cameras.Ks, y.cameras.Ks)
        for name in ("pose_enc", "points", "conf", "sem"):
            assert torch.equal(getattr(x.teacher, name), getattr(y.teacher, name)), name


def test_a_set_rewritten_with_webdataset_tarwriter_inspects_clean_and_gives_identical_batches(synth_root, tmp_path):
    """A new user's route: decode with webdataset, write back sample by sample with its TarWriter's own
    encoders (npy, png, json, npz by extension), copy the index: the set is accepted as it is."""
    src = synth_root / "train"
    dst = tmp_path / "copy" / "train"
    dst.mkdir(parents=True)
    index = read_index(src)
    for name in index["shards"]:
        with wds.TarWriter(str(dst / name)) as writer:
            for sample in _plain_webdataset([str(src / name)]):
                writer.write({k: v for k, v in sample.items() if k != "__url__"})
    write_index(dst, index)
    report = inspect_shards([str(dst)])
    assert report["samples"] == 3 and report["skipped"] == 0 and report["index_problems"] == []
    assert report["schema_versions"] == {2: 3}
    _assert_same_batches(_batches(synth_root), _batches(dst.parent))


def test_a_set_cut_between_two_samples_is_reported_truncated_naming_the_shard(synth_root, tmp_path, capsys):
    root = tmp_path / "cut"
    shutil.copytree(synth_root, root)
    shard = Path(index_urls(root / "train")[0])  # 3 samples; cut it after the first one
    with tarfile.open(shard) as tar:
        members = tar.getmembers()
    first_key = members[0].name.split(".")[0]
    second = next(m for m in members if m.name.split(".")[0] != first_key)
    shard.write_bytes(shard.read_bytes()[: second.offset])
    with pytest.raises(SystemExit) as exc:
        inspect_main([str(root / "train")])
    err = capsys.readouterr().err
    assert exc.value.code == 1 and shard.name in err and "truncated" in err and "field 'tar'" in err
    with pytest.raises(SampleError, match=f"{shard.name}.*truncated"):
        _batches(root)


def _write_v1_set(out_dir: Path, split: str, samples: list[dict], per_shard: int) -> None:
    """A shard set exactly as schema v1 wrote it: ``<key>.json``, ``<key>.K.npy``, an ``__end__`` count member."""
    out_dir.mkdir(parents=True)
    names, counts = [], []
    for start in range(0, len(samples), per_shard):
        chunk = samples[start : start + per_shard]
        name = f"{split}-{len(names):06d}.tar"
        with tarfile.open(out_dir / name, "w", format=tarfile.USTAR_FORMAT) as tar:
            for sample in chunk:
                files = encode(sample)
                del files["meta.json"]  # v1 wrote the meta alone, without v2's file list
                files["json"] = json.dumps(sample["meta"], sort_keys=True).encode()
                files["K.npy"] = files.pop("intrinsics.npy")
                for suffix, data in files.items():
                    info = tarfile.TarInfo(f"{sample['__key__']}.{suffix}")
                    info.size = len(data)
                    tar.addfile(info, io.BytesIO(data))
            end = json.dumps({"samples": len(chunk)}).encode()
            info = tarfile.TarInfo("__end__")
            info.size = len(end)
            tar.addfile(info, io.BytesIO(end))
        names.append(name)
        counts.append(len(chunk))
    s = samples[0]
    index = {
        "schema_version": 1, "split": split, "samples": len(samples), "classes": list(CLASSES),
        "shards": names, "shard_samples": counts, "views": s["meta"]["views"], "height": s["meta"]["height"],
        "width": s["meta"]["width"], "sem_dim": int(s["teacher"]["sem"].shape[1]), "dataset": "plane",
    }  # fmt: skip
    (out_dir / "index.json").write_text(json.dumps(index))


def test_a_v1_set_still_loads_and_inspect_says_so(tmp_path, capsys):
    samples = [plane_sample(f"plane_{i}", seed=i) for i in range(5)]
    _write_v1_set(tmp_path / "v1" / "train", "train", samples, per_shard=2)
    write_set(tmp_path / "v2" / "train", "train", samples, samples_per_shard=2)
    back = list(iter_samples(index_urls(tmp_path / "v1" / "train")))
    assert [s["__schema__"] for s in back] == [1] * 5
    for a, b in zip(samples, back):
        _assert_same(a, b)
    _assert_same_batches(_batches(tmp_path / "v1", 2), _batches(tmp_path / "v2", 2))
    inspect_main([str(tmp_path / "v1" / "train")])
    assert "schema: read v1 (5 samples); index.json says v1" in capsys.readouterr().out
    shard = tmp_path / "v1" / "train" / "train-000001.tar"  # v1 truncation is now found from the index too
    shard.write_bytes(shard.read_bytes()[:2048])
    with pytest.raises(SampleError, match="train-000001.tar.*truncated"):
        list(iter_samples(index_urls(tmp_path / "v1" / "train")))


def test_rewrite_shard_is_atomic_keeps_keys_and_upgrades_v1_to_v2(tmp_path):
    samples = [plane_sample(f"plane_{i}", seed=i) for i in range(4)]
    folder = tmp_path / "train"
    _write_v1_set(folder, "train", samples, per_shard=2)
    shard = folder / "train-000000.tar"
    before = shard.read_bytes()

    def fail_on_second(sample):
        if sample["__key__"] == "plane_1":
            raise RuntimeError("teacher crashed")
        return sample

    with pytest.raises(RuntimeError, match="teacher crashed"):
        rewrite_shard(shard, fail_on_second)
    assert shard.read_bytes() == before and sorted(p.name for p in folder.iterdir()) == [
        "index.json", "train-000000.tar", "train-000001.tar"]  # fmt: skip
    with pytest.raises(SampleError, match="keep the key"):
        rewrite_shard(shard, lambda s: {**s, "__key__": "other"})
    assert shard.read_bytes() == before

    def new_teacher(sample):
        teacher = dict(sample["teacher"], conf=np.full_like(sample["teacher"]["conf"], 2), names="other")
        return {**sample, "teacher": teacher}

    for name in read_index(folder)["shards"]:
        info = rewrite_shard(folder / name, new_teacher)
        assert info["samples"] == 2 and info["sem_dim"] == 8
    update_index(folder, {"schema_version": 2, "teachers": ["other"]})
    index = read_index(folder)
    assert index["schema_version"] == 2 and index["teachers"] == ["other"] and index["shard_samples"] == [2, 2]
    back = list(iter_samples(index_urls(folder)))
    assert [s["__key__"] for s in back] == [s["__key__"] for s in samples] and {s["__schema__"] for s in back} == {2}
    for a, b in zip(samples, back):
        assert b["teacher"]["names"] == "other" and (b["teacher"]["conf"] == 2).all()
        _assert_same({**a, "teacher": b["teacher"]}, b)
    out = tmp_path / "out.tar"  # out of place: the source stays as it is
    rewrite_shard(folder / "train-000000.tar", lambda s: s, dst=out)
    assert [s["__key__"] for s in iter_shard(str(out))] == ["plane_0", "plane_1"]


def test_write_shard_is_atomic_and_checks_what_the_writer_checks(tmp_path, caplog):
    samples = [plane_sample(f"plane_{i}", seed=i) for i in range(3)]
    path = tmp_path / "train-000000.tar"
    assert write_shard(path, samples[:2])["samples"] == 2
    before = path.read_bytes()
    for bad, match in (([samples[2], samples[2]], "duplicate key"), ([samples[2], plane_sample("o", hw=(8, 24))], "height"),
                       ([dict(samples[2], cams=samples[2]["cams"][:, :3])], "cams"), ([], "no samples")):  # fmt: skip
        with pytest.raises((SampleError, ValueError), match=match):
            write_shard(path, bad)
        assert path.read_bytes() == before and sorted(p.name for p in tmp_path.iterdir()) == [path.name]
    with caplog.at_level("WARNING"):
        assert [s["__key__"] for s in iter_shard(str(path))] == ["plane_0", "plane_1"]


@pytest.mark.parametrize("key", ["a.b", "a/b", "..", "a b", "x;rm"])
def test_writer_refuses_keys_unsafe_as_file_names(tmp_path, key):
    with pytest.raises(SampleError, match="__key__"):
        with ShardWriter(tmp_path, "train") as writer:
            writer.write(plane_sample(key))
    assert not (tmp_path / "index.json").exists()
