"""Format ``colmap``: sparse models written by pycolmap (binary, text, and COLMAP 3.x's three-file layout)."""

from __future__ import annotations

import numpy as np
import pytest
from captures import smooth, covisible_points, make_capture, write_colmap
from distortion import distort_fisheye, distort_opencv, distorted_image, image_error, resample_pinhole
from PIL import Image

from unisplat.data.converters import ConvertOptions, FormatError, convert
from unisplat.data.converters.clips import tracks_overlap
from unisplat.data.shards import index_urls, iter_samples, read_evaluation_index

pytest.importorskip("pycolmap")


def samples_of(split_dir) -> list[dict]:
    return list(iter_samples(index_urls(split_dir)))


def centred_K(K: np.ndarray, hw, out_hw) -> np.ndarray:
    (H, W), (h, w) = hw, out_hw
    half_w = min(K[0, 2], W - K[0, 2], (w / h) * min(K[1, 2], H - K[1, 2]))
    s = w / (2 * half_w)
    return np.array([[K[0, 0] * s, 0, w / 2], [0, K[1, 1] * s, h / 2], [0, 0, 1]])


@pytest.mark.parametrize("layout", ["binary", "text", "classic"])
def test_a_colmap_model_converts_with_exact_cameras_and_a_tracks_evaluation_index(tmp_path, layout):
    cap = make_capture(seed=60, views=5)
    write_colmap(tmp_path / "proj", cap, binary=layout != "text", classic=layout == "classic")
    Image.fromarray(cap.rgb[0]).save(tmp_path / "proj" / "images" / "extra.png")  # in the folder, not in the model
    report = convert("colmap", tmp_path / "proj", tmp_path / "out", ConvertOptions(res=(24, 24), views=5, split="val"),
                     progress=False)
    (sample,) = samples_of(tmp_path / "out" / "val")
    assert sample["meta"]["frames"] == [f"frame_{i:05d}.png" for i in range(1, 6)]
    np.testing.assert_allclose(sample["cams"], cap.w2c, atol=1e-5)
    np.testing.assert_allclose(sample["K"], np.stack([centred_K(k, cap.hw, (24, 24)) for k in cap.K]), atol=1e-4)
    assert report["skipped_by_reason"] == {"not_registered": 1}
    entry = read_evaluation_index(tmp_path / "out" / "val")[sample["__key__"]]
    _, tracks = covisible_points(cap)
    observed = [frozenset(k for k, t in enumerate(tracks) if any(j == i for j, _ in t)) for i in range(5)]
    expected = tracks_overlap(observed, [0, 4])
    if 0.05 <= expected <= 0.8:
        assert entry["overlap_source"] == "tracks" and entry["overlap"] == pytest.approx(expected, abs=1e-4)
    else:
        assert entry is None


@pytest.mark.parametrize("case", ["SIMPLE_RADIAL", "RADIAL", "OPENCV", "OPENCV_FISHEYE", "OPENCV_FISHEYE k=0"])
def test_colmap_distortion_models_are_undistorted(tmp_path, case):
    cap = smooth(make_capture(seed=61, views=2, hw=(60, 80), shift=(0, 0)))
    f, cx, cy = cap.K[0, 0, 0], cap.K[0, 0, 2], cap.K[0, 1, 2]
    model = case.split()[0]  # "k=0": a fisheye with zero coefficients is still equidistant, not a pinhole
    params, distort, coeffs = {
        "SIMPLE_RADIAL": ([f, cx, cy, -0.15], distort_opencv, (-0.15, 0.0, 0.0, 0.0)),
        "RADIAL": ([f, cx, cy, -0.4, 0.1], distort_opencv, (-0.4, 0.1, 0.0, 0.0)),
        "OPENCV": ([f, f, cx, cy, -0.4, 0.1, 0.002, -0.001], distort_opencv, (-0.4, 0.1, 0.002, -0.001)),
        "OPENCV_FISHEYE": ([f, f, cx, cy, -0.1, 0.01, 0.0, 0.0], distort_fisheye, (-0.1, 0.01, 0.0, 0.0)),
        "OPENCV_FISHEYE k=0": ([f, f, cx, cy, 0.0, 0.0, 0.0, 0.0], distort_fisheye, (0.0, 0.0, 0.0, 0.0)),
    }[case]
    images = [distorted_image(cap.rgb[i], cap.K[i], distort, coeffs) for i in range(2)]

    def error(name: str, model: str, params: list[float]) -> tuple[float, dict]:
        write_colmap(tmp_path / name, cap, model=model, params=params, images=images)
        report = convert("colmap", tmp_path / name, tmp_path / name / "out", ConvertOptions(res=(30, 40), views=2),
                         progress=False)
        (sample,) = samples_of(tmp_path / name / "out" / "train")
        err = [image_error(sample["rgb"][i], resample_pinhole(cap.rgb[i], cap.K[i], sample["K"][i].astype(float), (30, 40)))
               for i in range(2)]
        return float(np.mean(err)), report

    undistorted, report = error("undistorted", model, params)
    ignored, _ = error("ignored", "PINHOLE", [f, f, cx, cy])
    assert undistorted < 0.35 * ignored and undistorted < 4.0, (undistorted, ignored)  # measured 0.7-1.9 vs 3.2-24
    assert report["conventions"] == {f"undistorted_{'fisheye' if 'FISHEYE' in model else 'opencv'}": 2}


def test_colmap_refuses_other_models_by_name_and_skips_missing_images(tmp_path):
    cap = make_capture(seed=62, views=3)
    write_colmap(tmp_path / "ok", cap)
    (tmp_path / "ok" / "images" / "frame_00002.png").unlink()
    report = convert("colmap", tmp_path / "ok", tmp_path / "out", ConvertOptions(res=(16, 16), views=2), progress=False)
    assert report["skipped_by_reason"] == {"missing_image": 1}
    (sample,) = samples_of(tmp_path / "out" / "train")
    assert sample["meta"]["frames"] == ["frame_00001.png", "frame_00003.png"]
    K = cap.K[0]
    write_colmap(tmp_path / "full", cap, model="FULL_OPENCV",
                 params=[K[0, 0], K[1, 1], K[0, 2], K[1, 2]] + [0.0] * 8)  # fmt: skip
    with pytest.raises(FormatError, match="camera model FULL_OPENCV is not supported"):
        convert("colmap", tmp_path / "full", tmp_path / "out2", progress=False)
    (tmp_path / "nothing" / "images").mkdir(parents=True)
    with pytest.raises(FormatError, match="no sparse model"):
        convert("colmap", tmp_path / "nothing", tmp_path / "out3", progress=False)


def test_what_the_project_exports_converts_back_to_the_same_cameras(tmp_path):
    from unisplat.export.colmap import write_colmap_text
    from unisplat.export.nerfstudio import write_transforms_json

    cap = make_capture(seed=63, views=3)
    (tmp_path / "p" / "images").mkdir(parents=True)
    names = [f"view_{i}.png" for i in range(3)]
    for name, img in zip(names, cap.rgb):
        Image.fromarray(img).save(tmp_path / "p" / "images" / name)
    sizes = [cap.hw] * 3
    write_colmap_text(tmp_path / "p" / "sparse" / "0", names, cap.w2c, cap.K, sizes)
    write_transforms_json(tmp_path / "p" / "transforms.json", [f"images/{n}" for n in names], cap.w2c, cap.K, sizes)
    for fmt in ("colmap", "transforms"):
        report = convert(fmt, tmp_path / "p", tmp_path / fmt, ConvertOptions(res=(16, 16), views=3), progress=False)
        (sample,) = samples_of(tmp_path / fmt / "train")
        np.testing.assert_allclose(sample["cams"], cap.w2c, atol=1e-5)
        np.testing.assert_allclose(sample["K"], np.stack([centred_K(k, cap.hw, (16, 16)) for k in cap.K]), atol=1e-4)
        assert report["conventions"] == {} and not any("distortion" in n for n in report["notes"])  # zero k = pinhole
