"""View samplers and the per-view crop/resize: intrinsics stay right, the principal point lands at the centre."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from conftest import plane_sample

from unisplat.data.views import (
    IndexViewSampler,
    RandomViewSampler,
    ViewSelection,
    centred_crop_box,
    collate_clips,
    prepare_clip,
    resize_area,
    resize_image,
    resize_nearest,
    window_intrinsics,
)
from unisplat.geometry.camera import decode_pose, project, unproject


def _blob_image(hw, centre, sigma):
    v, u = np.mgrid[0 : hw[0], 0 : hw[1]] + 0.5
    blob = np.exp(-((u - centre[0]) ** 2 + (v - centre[1]) ** 2) / (2 * sigma**2))
    return np.repeat((blob * 255).round().astype(np.uint8)[..., None], 3, axis=-1)


def _centroid(img):
    w = img[..., 0].astype(np.float64)
    v, u = np.mgrid[0 : img.shape[0], 0 : img.shape[1]] + 0.5
    return np.array([(w * u).sum() / w.sum(), (w * v).sum() / w.sum()])


@pytest.mark.parametrize("out_hw", [(48, 48), (40, 64), (120, 160)])
def test_crop_resize_keeps_a_projected_point_on_its_pixel(out_hw):
    hw = (96, 128)
    K = torch.tensor([[110.0, 0, 70.3], [0, 100.0, 45.6], [0, 0, 1]], dtype=torch.float64)
    point = torch.tensor([[0.21, -0.12, 2.0]], dtype=torch.float64)  # camera frame
    uv, _ = project(point, K, torch.eye(4, dtype=torch.float64))
    img = _blob_image(hw, uv[0].numpy(), sigma=5.0)
    box = centred_crop_box(K.numpy(), hw, out_hw)
    K_new = window_intrinsics(K, box, out_hw)
    out = resize_image(img, box, out_hw)
    uv_new, _ = project(point, K_new, torch.eye(4, dtype=torch.float64))
    assert out.shape == (*out_hw, 3)
    np.testing.assert_allclose(_centroid(out), uv_new[0].numpy(), atol=0.06)
    assert K_new[0, 2].item() == pytest.approx(out_hw[1] / 2, abs=1e-9)  # principal point centred
    assert K_new[1, 2].item() == pytest.approx(out_hw[0] / 2, abs=1e-9)
    x0, y0, x1, y1 = box
    assert 0 <= x0 and 0 <= y0 and x1 <= hw[1] and y1 <= hw[0]
    assert (x1 - x0) / (y1 - y0) == pytest.approx(out_hw[1] / out_hw[0])
    assert min(x0, hw[1] - x1) < 1e-9 or min(y0, hw[0] - y1) < 1e-9  # the largest such window


def test_integer_crops_are_exact_slices_for_every_field():
    rng = np.random.default_rng(0)
    arr = rng.integers(0, 255, size=(10, 12, 3), dtype=np.uint8)
    box = (2.0, 1.0, 10.0, 9.0)
    np.testing.assert_array_equal(resize_image(arr, box, (8, 8)), arr[1:9, 2:10])
    np.testing.assert_array_equal(resize_nearest(arr, box, (8, 8)), arr[1:9, 2:10])
    # 2x down: each output centre lies on a source pixel corner; the pixel below-right of it is taken
    np.testing.assert_array_equal(resize_nearest(arr, box, (4, 4)), arr[2:10:2, 3:11:2])
    sem = rng.normal(size=(3, 10, 12)).astype(np.float16)
    block_mean = sem[:, 1:9, 2:10].astype(np.float32).reshape(3, 4, 2, 4, 2).mean((2, 4))
    np.testing.assert_allclose(resize_area(sem, box, (4, 4)), block_mean, atol=1e-6)


def test_area_resampling_integrates_subpixel_windows():
    rng = np.random.default_rng(1)
    arr = rng.normal(size=(2, 6, 7)).astype(np.float32)
    box, out_hw = (0.4, 0.7, 6.4, 5.2), (3, 4)
    fine = arr.repeat(10, axis=1).repeat(10, axis=2)  # each source pixel as 10 × 10 sub-pixels
    x0, y0, x1, y1 = (round(c * 10) for c in box)
    ref = fine[:, y0:y1, x0:x1].reshape(2, out_hw[0], (y1 - y0) // 3, out_hw[1], (x1 - x0) // 4).mean((2, 4))
    np.testing.assert_allclose(resize_area(arr, box, out_hw), ref, atol=1e-5)


def test_random_sampler_is_deterministic_and_orders_views():
    sampler = RandomViewSampler(n_context=2, n_target=2, seed=3)
    first = sampler("scene_a", 8, epoch=0)
    assert first == sampler("scene_a", 8, epoch=0) == RandomViewSampler(2, 2, seed=3)("scene_a", 8, epoch=0)
    draws = [sampler(f"s{i}", 8, epoch=e) for i in range(20) for e in range(2)]
    assert len({(d.context, d.target) for d in draws}) > 20  # depends on key and epoch
    for d in draws:
        assert list(d.context) == sorted(d.context) and list(d.target) == sorted(d.target)
        assert not set(d.context) & set(d.target)
    small = RandomViewSampler(2, 2)("s", 3)
    assert len(set(small.context)) == 2 and len(set(small.target)) == 2  # targets may reuse context views
    with pytest.raises(ValueError, match="fewer than n_context"):
        RandomViewSampler(3, 1)("short", 2)


@pytest.mark.parametrize(("n_context", "n_target", "gap", "views"), [(2, 1, (3, 3), 4), (2, 1, (2, 3), 4),
                                                                     (3, 2, (2, 5), 8), (4, 1, (1, 9), 6)])  # fmt: skip
def test_context_gap_bounds_the_context_window_and_keeps_targets_inside(n_context, n_target, gap, views):
    sampler = RandomViewSampler(n_context, n_target, seed=1, context_gap=gap)
    lo, hi = max(gap[0], n_context - 1), min(gap[1], views - 1)
    draws = [sampler(f"s{i}", views, epoch=e) for i in range(60) for e in range(2)]
    spans = {d.context[-1] - d.context[0] for d in draws}
    assert spans == set(range(lo, hi + 1))  # every allowed gap occurs, no other
    for d in draws:
        assert len(set(d.context)) == n_context and list(d.context) == sorted(d.context)
        inside = set(range(d.context[0] + 1, d.context[-1])) - set(d.context)
        if len(inside) >= n_target:
            assert set(d.target) <= inside  # interpolated targets, as an evaluation index holds them
        assert not set(d.target) & set(d.context)
    if lo == hi:
        assert {d.context[0] for d in draws} == set(range(views - lo))  # every start of the window occurs


def test_context_gap_rejects_impossible_windows():
    with pytest.raises(ValueError, match="context_gap must be"):
        RandomViewSampler(2, 1, context_gap=(3, 2))
    with pytest.raises(ValueError, match=r"sample 'short': 3 views cannot hold 2 context views with a gap in \[3, 4\]"):
        RandomViewSampler(2, 1, context_gap=(3, 4))("short", 3)
    adjacent = RandomViewSampler(2, 1, context_gap=(1, 1))("k", 4)  # nothing inside the window: targets from the clip
    assert adjacent.context[1] - adjacent.context[0] == 1 and adjacent.target[0] not in adjacent.context


def test_index_sampler_counts_null_entries_and_checks_ids():
    sampler = IndexViewSampler({"b": {"context": [3, 1], "target": [2], "overlap": 0.3}, "a": None, "c": None})
    assert sampler.num_null == 2 and sampler.keys == ["b"]
    assert sampler("b", 4) == ViewSelection((3, 1), (2,), 0.3)
    with pytest.raises(ValueError, match="asks for view 3"):
        sampler("b", 3)
    with pytest.raises(ValueError, match="no \\(non-null\\) entry"):
        sampler("a", 4)


@pytest.mark.parametrize("kind", ["crop", "resize"])
def test_prepare_clip_re_expresses_cameras_and_oracle_teacher_in_the_first_context_frame(kind):
    pp_offset, out_hw = {"crop": ((2.0, -1.0), (14, 20)), "resize": ((1.5, -0.75), (12, 12))}[kind]
    sample = plane_sample(views=4, hw=(16, 24), pp_offset=pp_offset)
    clip = prepare_clip(sample, ViewSelection((2, 0), (3,)), image_size=out_hw)
    assert clip["images"].shape == (3, *out_hw, 3) and clip["view_ids"].tolist() == [2, 0, 3]
    viewmats, Ks = clip["viewmats"].double(), clip["Ks"].double()
    torch.testing.assert_close(viewmats[0], torch.eye(4, dtype=torch.float64), atol=1e-6, rtol=0)
    world = torch.from_numpy(sample["cams"][[2, 0, 3]]).double()
    torch.testing.assert_close(viewmats, world @ torch.linalg.inv(world[0]), atol=1e-5, rtol=0)
    dec_viewmats, dec_Ks = decode_pose(clip["teacher"]["pose_enc"].double(), out_hw)
    torch.testing.assert_close(dec_viewmats, viewmats, atol=1e-5, rtol=0)
    torch.testing.assert_close(dec_Ks, Ks, atol=1e-4, rtol=1e-5)
    points = clip["teacher"]["points"].double()  # [v, h, w, 3] in the first-context frame
    if kind == "crop":
        torch.testing.assert_close(points, unproject(clip["depth"].double(), Ks, viewmats), atol=2e-3, rtol=2e-3)
    else:
        uv, z = project(points, Ks, viewmats)
        torch.testing.assert_close(z, clip["depth"].double(), atol=0, rtol=2e-3)
        pixel = torch.stack(torch.meshgrid(torch.arange(out_hw[0]), torch.arange(out_hw[1]), indexing="ij")[::-1], -1)
        assert (uv.floor() == pixel).all()
    assert clip["teacher"]["sem"].shape == (3, 8, out_hw[0] // 2, out_hw[1] // 2) and clip["labels"].dtype == torch.int64


def test_collate_orders_fields_and_rejects_mixed_samples():
    samples = [plane_sample(f"p{i}", seed=i) for i in range(2)]
    clips = [prepare_clip(s, ViewSelection((0, 1), (2,)), (8, 12)) for s in samples]
    batch = collate_clips(clips)
    assert batch.images.shape == (2, 3, 3, 8, 12) and batch.images.dtype == torch.float32
    assert 0 <= batch.images.min() and batch.images.max() <= 1 and batch.n_context == 2
    assert batch.cameras.hw == (8, 12) and batch.depth.shape == (2, 3, 8, 12) and batch.labels.dtype == torch.long
    assert batch.teacher.points.shape == (2, 3, 8, 12, 3) and batch.teacher.sem.shape == (2, 3, 8, 4, 6)
    assert batch.valid.tolist() == [True, True] and batch.keys == ["p0", "p1"] and batch.overlap is None
    assert len(batch.boxes) == 2 and batch.refer[0][0]["text"] == "the chair"
    del clips[1]["depth"]
    with pytest.raises(ValueError, match="'depth' is missing from samples \\['p1'\\]"):
        collate_clips(clips)
