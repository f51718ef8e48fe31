"""Format ``chunks``: pixelSplat ``.torch`` chunks and NoPoSplat evaluation indexes, fabricated in their exact layout."""

from __future__ import annotations

import io
import json

import numpy as np
import pytest
import torch
from captures import make_capture
from PIL import Image
from test_convert_transforms import expected_window, samples_of

from unisplat.data.converters import ConvertOptions, FormatError, convert
from unisplat.data.shards import read_evaluation_index
from unisplat.safeload import UnsafeFileError


class NotAllowed:
    """A class a weights_only load refuses (a chunk holding it needs full unpickling)."""


def png_tensor(pixels: np.ndarray) -> torch.Tensor:
    buf = io.BytesIO()
    Image.fromarray(pixels).save(buf, format="PNG")
    return torch.frombuffer(bytearray(buf.getvalue()), dtype=torch.uint8)


def example(key: str, cap) -> dict:
    """One pixelSplat example: cameras [V, 18] = fx/W fy/H cx/W cy/H 0 0 + row-major 3x4 w2c, encoded images."""
    H, W = cap.hw
    cams = np.zeros((len(cap.rgb), 18))
    cams[:, 0], cams[:, 1] = cap.K[:, 0, 0] / W, cap.K[:, 1, 1] / H
    cams[:, 2], cams[:, 3] = cap.K[:, 0, 2] / W, cap.K[:, 1, 2] / H
    cams[:, 6:] = cap.w2c[:, :3].reshape(-1, 12)
    return {"key": key, "url": f"https://www.youtube.com/watch?v={key}",
            "timestamps": torch.arange(len(cap.rgb), dtype=torch.int64) * 33366 + 1000,
            "cameras": torch.from_numpy(cams).float(), "images": [png_tensor(im) for im in cap.rgb]}  # fmt: skip


def write_stage(stage, caps: dict) -> None:
    """Two chunk files (the first holds two sequences) and the stage's index.json."""
    stage.mkdir(parents=True, exist_ok=True)
    keys = list(caps)
    chunks = {"000000.torch": keys[:2], "000001.torch": keys[2:]}
    for name, chunk_keys in chunks.items():
        torch.save([example(k, caps[k]) for k in chunk_keys], stage / name)
    (stage / "index.json").write_text(json.dumps({k: name for name, ks in chunks.items() for k in ks}))


@pytest.fixture(scope="module")
def caps():
    return {"5aca87f95a9412c6": make_capture(seed=1, views=7), "a1b2c3d4e5f60708": make_capture(seed=2, views=7),
            "0f0e0d0c0b0a0908": make_capture(seed=3, views=7)}  # fmt: skip


def test_chunk_sequences_convert_with_exact_cameras_after_unnormalising_and_cropping(tmp_path, caps):
    write_stage(tmp_path / "re10k" / "train", caps)
    out_hw = (32, 32)
    report = convert("chunks", tmp_path / "re10k" / "train", tmp_path / "out", ConvertOptions(res=out_hw, views=4),
                     progress=False)
    samples = samples_of(tmp_path / "out" / "train")
    assert report["clips"] == len(samples) == 6 and report["frames"]["in_clips"] == 21  # 0-3, 3-6 per sequence
    for sample in samples:
        key = sample["meta"]["chunk_key"]
        cap = caps[key]
        ids = [int(f) for f in sample["meta"]["frames"]]
        assert ids in ([0, 1, 2, 3], [3, 4, 5, 6])
        assert sample["meta"]["url"].endswith(key) and sample["meta"]["chunk"] in ("000000.torch", "000001.torch")
        expected_K, box = expected_window(cap.K[0], cap.hw, out_hw)
        np.testing.assert_allclose(sample["cams"], cap.w2c[ids], atol=1e-5)
        np.testing.assert_allclose(sample["K"], np.repeat(expected_K[None], 4, 0), atol=1e-5 * expected_K.max())
        for j, i in enumerate(ids):  # the decoded frame's centred window, resized
            ref = np.asarray(Image.fromarray(cap.rgb[i]).resize(out_hw[::-1], Image.Resampling.BICUBIC, box=box))
            assert np.abs(sample["rgb"][j].astype(int) - ref).max() <= 1


def test_noposplat_index_entries_become_samples_of_exactly_their_frames(tmp_path, caps):
    stage = tmp_path / "re10k" / "test"
    write_stage(stage, caps)
    a, b, c = caps
    index = {
        a: {"context": [6, 0], "target": [4, 2, 3], "overlap": 0.6123456789, "overlap_tag": "large"},
        b: None,
        c: {"context": [1, 5], "target": [2, 3, 4], "overlap": 0.25, "overlap_tag": "small", "extra": [1, "x"]},
        "not_in_these_chunks": {"context": [0, 9], "target": [4], "overlap": 0.5},
    }
    (stage / "evaluation_index_re10k.json").write_text(json.dumps(index))
    from unisplat.cli import main

    main(["data", "convert", "chunks", str(stage), "--out", str(tmp_path / "out"), "--res", "32", "32", "--views", "5",
          "--split", "test", "--no-progress"])  # fmt: skip
    report = json.loads((tmp_path / "out" / "test" / "convert_report.json").read_text())
    main(["data", "inspect", str(tmp_path / "out" / "test")])  # raises on any invalid sample
    samples = {s["meta"]["chunk_key"]: s for s in samples_of(tmp_path / "out" / "test")}
    assert set(samples) == {a, c}
    assert samples[a]["meta"]["frames"] == ["0", "2", "3", "4", "6"]  # chunk positions, each once, sorted
    assert samples[c]["meta"]["frames"] == ["1", "2", "3", "4", "5"]
    assert samples[a]["meta"]["timestamps"] == [1000 + 33366 * i for i in (0, 2, 3, 4, 6)]
    np.testing.assert_allclose(samples[a]["cams"], caps[a].w2c[[0, 2, 3, 4, 6]], atol=1e-5)
    entries = read_evaluation_index(tmp_path / "out" / "test")
    got = {samples_key: entries[s["__key__"]] for samples_key, s in samples.items()}
    assert got[a] == {"context": [4, 0], "target": [3, 1, 2], "overlap": 0.6123456789, "overlap_tag": "large",
                      "overlap_source": "source_index"}  # fmt: skip
    assert got[c] == {"context": [0, 4], "target": [1, 2, 3], "overlap": 0.25, "overlap_tag": "small", "extra": [1, "x"],
                      "overlap_source": "source_index"}  # fmt: skip
    assert set(entries) == {s["__key__"] for s in samples.values()}
    assert report["format_counts"] == {"index_null_entry": 1, "index_key_not_in_chunks": 1}
    assert report["evaluation"]["entries"] == 2 and report["evaluation"]["overlap_sources"] == {"source_index": 2}
    with pytest.raises(FormatError, match=r"entry '5aca87f95a9412c6'.*--views 5"):
        convert("chunks", stage, tmp_path / "out2", ConvertOptions(res=(32, 32), views=4, split="test"), progress=False)


def test_unsafe_chunks_are_refused_and_missing_fields_are_named(tmp_path, caps):
    key = next(iter(caps))
    bad = example(key, caps[key])
    bad["url"] = NotAllowed()
    (tmp_path / "unsafe").mkdir()
    torch.save([bad], tmp_path / "unsafe" / "000000.torch")
    with pytest.raises(UnsafeFileError, match="000000.torch"):
        convert("chunks", tmp_path / "unsafe", tmp_path / "out", ConvertOptions(res=(32, 32), views=4), progress=False)
    for field in ("cameras", "images", "key", "timestamps"):
        item = example(key, caps[key])
        del item[field]
        folder = tmp_path / f"no_{field}"
        folder.mkdir()
        torch.save([item], folder / "000000.torch")
        with pytest.raises(FormatError, match=rf"000000.torch: example 0: missing field '{field}'"):
            convert("chunks", folder, tmp_path / "out", ConvertOptions(res=(32, 32), views=4), progress=False)
    write_stage(tmp_path / "stage", caps)
    (tmp_path / "stage" / "index.json").write_text(json.dumps({key: "000009.torch"}))
    with pytest.raises(FormatError, match="names '000009.torch'"):
        convert("chunks", tmp_path / "stage", tmp_path / "out", ConvertOptions(res=(32, 32), views=4), progress=False)


def test_malformed_index_files_are_named_in_the_error(tmp_path, caps):
    write_stage(tmp_path / "stage", caps)
    bad = tmp_path / "stage" / "index.json"
    bad.write_text("{not json")
    with pytest.raises(FormatError, match=r"chunks: .*index\.json: unreadable JSON"):
        convert("chunks", tmp_path / "stage", tmp_path / "out", ConvertOptions(res=(32, 32), views=4), progress=False)
    write_stage(tmp_path / "stage", caps)
    (tmp_path / "stage" / "evaluation_index_re10k.json").write_text("[1, 2")
    with pytest.raises(FormatError, match=r"chunks: .*evaluation_index_re10k\.json: unreadable JSON"):
        convert("chunks", tmp_path / "stage", tmp_path / "out", ConvertOptions(res=(32, 32), views=4, split="test"),
                progress=False)
