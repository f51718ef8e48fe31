"""Lifting (ImVoxelNet back-projection): a feature at a known pixel and depth lands in its voxel and nowhere
else; parity with a per-voxel loop; chunking changes nothing; multi-view averaging; the frame helper."""

from __future__ import annotations

import math

import pytest
import torch

from unisplat.geometry.boxes import euler_zxy_to_matrix
from unisplat.geometry.camera import closed_form_inverse_se3, project, unproject_pixels
from unisplat.lifting import VoxelGrid, lift_features, world_viewmats


def _pose(angles, centre) -> torch.Tensor:
    """World-to-camera 4x4 of a camera at ``centre`` with camera-to-world rotation from ZXY angles."""
    c2w = torch.eye(4)
    c2w[:3, :3] = euler_zxy_to_matrix(torch.tensor(angles))
    c2w[:3, 3] = torch.tensor(centre)
    return closed_form_inverse_se3(c2w)


def _camera_on_voxel(grid: VoxelGrid, ijk, V: torch.Tensor, pixel, f: float = 20.0) -> torch.Tensor:
    """Intrinsics that put voxel ``ijk``'s centre exactly on the centre of ``pixel`` (x, y)."""
    centre = grid.centres()[tuple(ijk)]
    cam = V[:3, :3] @ centre + V[:3, 3]
    assert cam[2] > 0.5
    K = torch.eye(3)
    K[0, 0] = K[1, 1] = f
    K[0, 2] = pixel[0] + 0.5 - f * cam[0] / cam[2]
    K[1, 2] = pixel[1] + 0.5 - f * cam[1] / cam[2]
    return K, float(cam[2])


GRID = VoxelGrid(origin=(-1.0, -1.0, 0.0), voxel_size=0.2, dims=(10, 10, 8))
HW = (24, 32)


def _one_hot_scene(depth_value=None):
    V = _pose((0.4, -1.9, 0.1), (0.3, -2.6, 0.9))  # looking roughly along +y, tilted, rolled
    target, pixel = (6, 4, 3), (21, 9)
    K, z = _camera_on_voxel(GRID, target, V, pixel)
    feats = torch.zeros(1, 1, 2, *HW)
    feats[0, 0, 0, pixel[1], pixel[0]] = 1.0  # channel 0: one-hot at the pixel
    feats[0, 0, 1] = 1.0  # channel 1: constant
    depth = None
    if depth_value is not None:
        depth = torch.full((1, 1, *HW), depth_value if depth_value > 0 else z)
    return feats, V[None, None], K[None, None], target, pixel, z, depth


def test_rgb_only_feature_spreads_along_its_ray_only():
    feats, V, K, target, pixel, z, _ = _one_hot_scene()
    out = lift_features(feats, V, K, HW, GRID)
    assert out.volume.shape == (1, 2, 10, 10, 8) and out.count.shape == (1, 1, 10, 10, 8)
    assert out.volume[0, 0][target] == pytest.approx(1.0, abs=1e-6)
    hit = out.volume[0, 0] > 1e-6
    # every voxel that got the feature projects within one pixel of the pixel's centre (lies on its ray)
    uv, depth = project(GRID.centres()[hit], K[0, 0], V[0, 0])
    assert ((uv - (torch.tensor(pixel) + 0.5)).abs() < 1.0).all() and (depth > 0).all()
    assert 1 < int(hit.sum()) < 20
    # the constant channel is 1 wherever the view sees the voxel, 0 elsewhere; count is 0/1
    seen = out.count[0, 0] > 0
    assert torch.allclose(out.volume[0, 1][seen], torch.ones(int(seen.sum())))
    assert (out.volume[0, 1][~seen] == 0).all() and set(out.count.unique().tolist()) <= {0.0, 1.0}


def test_depth_weighted_feature_lands_in_its_voxel_and_nowhere_else():
    feats, V, K, target, pixel, z, depth = _one_hot_scene(depth_value=-1)
    out = lift_features(feats, V, K, HW, GRID, depth=depth, depth_sigma=0.01)
    vol = out.volume[0, 0]
    assert vol[target] == pytest.approx(1.0, abs=1e-6)
    others = vol.clone()
    others[target] = 0
    assert others.abs().max() < 1e-6
    # the voxel is the one an independent unprojection of the pixel centre at that depth falls in
    point = unproject_pixels(torch.tensor([[pixel[0] + 0.5, pixel[1] + 0.5]]), torch.tensor([z]), K[0, 0], V[0, 0])
    assert tuple(GRID.voxel_index(point)[0].tolist()) == target
    # a wrong depth (one voxel further) moves the weight off the voxel
    shifted = lift_features(feats, V, K, HW, GRID, depth=depth + 0.2, depth_sigma=0.01)
    assert shifted.volume[0, 0][target] < 1e-6


def _bilinear_border(fmap: torch.Tensor, u: float, v: float, hw) -> torch.Tensor:
    """Per-point bilinear sample of [c, hf, wf] at image pixel (u, v), texel centres at +0.5, edge clamped."""
    c, hf, wf = fmap.shape
    x = min(max(u * wf / hw[1] - 0.5, 0.0), wf - 1.0)
    y = min(max(v * hf / hw[0] - 0.5, 0.0), hf - 1.0)
    x0, y0 = int(math.floor(x)), int(math.floor(y))
    x1, y1 = min(x0 + 1, wf - 1), min(y0 + 1, hf - 1)
    ax, ay = x - x0, y - y0
    return ((1 - ax) * (1 - ay) * fmap[:, y0, x0] + ax * (1 - ay) * fmap[:, y0, x1]
            + (1 - ax) * ay * fmap[:, y1, x0] + ax * ay * fmap[:, y1, x1])


def test_matches_a_per_voxel_loop_and_chunking_changes_nothing():
    torch.manual_seed(0)
    grid = VoxelGrid(origin=(-0.6, -0.6, 0.0), voxel_size=0.3, dims=(4, 4, 3))
    b, v, c, hw = 2, 3, 3, (16, 20)
    feats = torch.randn(b, v, c, 8, 10, dtype=torch.float64)
    V = torch.stack([torch.stack([_pose((0.3 * i + j, -1.6 + 0.1 * j, 0.05 * i), (0.2 * i, -2.0 + 0.3 * j, 0.6))
                                  for i in range(v)]) for j in range(b)]).double()
    K = torch.tensor([[12.0, 0, 10.0], [0, 12.0, 8.0], [0, 0, 1]], dtype=torch.float64).expand(b, v, 3, 3)
    out = lift_features(feats, V, K, hw, grid)
    centres = grid.centres(dtype=torch.float64).reshape(-1, 3)
    ref = torch.zeros(b, c, len(centres), dtype=torch.float64)
    cnt = torch.zeros(b, len(centres), dtype=torch.float64)
    for bi in range(b):
        for n, X in enumerate(centres):
            for vi in range(v):
                cam = V[bi, vi, :3, :3] @ X + V[bi, vi, :3, 3]
                if cam[2] <= 1e-2:
                    continue
                u = float(K[bi, vi, 0, 0] * cam[0] / cam[2] + K[bi, vi, 0, 2])
                vv = float(K[bi, vi, 1, 1] * cam[1] / cam[2] + K[bi, vi, 1, 2])
                if 0 <= u < hw[1] and 0 <= vv < hw[0]:
                    ref[bi, :, n] += _bilinear_border(feats[bi, vi], u, vv, hw)
                    cnt[bi, n] += 1
    ref = ref / cnt.clamp_min(1)[:, None]
    assert cnt.min() == 0 and cnt.max() >= 2  # some voxels unseen, some seen twice or more
    assert torch.allclose(out.volume.reshape(b, c, -1), ref, atol=1e-9)
    assert torch.equal(out.count.reshape(b, -1), cnt)
    chunked = lift_features(feats, V, K, hw, grid, view_chunk=1, chunk_elements=7)
    assert torch.allclose(chunked.volume, out.volume, atol=1e-12) and torch.equal(chunked.count, out.count)
    depth = torch.rand(b, v, 5, 6, dtype=torch.float64) * 3
    d1 = lift_features(feats, V, K, hw, grid, depth=depth)
    d2 = lift_features(feats, V, K, hw, grid, depth=depth, view_chunk=2, chunk_elements=11)
    assert torch.allclose(d1.volume, d2.volume, atol=1e-12)


def test_depth_weight_reads_the_depth_map_at_the_voxels_own_pixel_up_to_the_image_border():
    """d_v is the depth map (its own size) at the voxel's pixel, nearest: a per-voxel loop, border voxels included."""
    torch.manual_seed(1)
    grid = VoxelGrid(origin=(-0.9, -0.9, 0.0), voxel_size=0.15, dims=(12, 12, 6))
    b, v, c, hw = 1, 2, 2, (16, 20)
    feats = torch.randn(b, v, c, 4, 5, dtype=torch.float64)  # 4×5 patch grid: a half patch is 2 px
    V = torch.stack([_pose((0.3 * i, -1.6, 0.05 * i), (0.2 * i, -2.0, 0.6)) for i in range(v)])[None].double()
    K = torch.tensor([[12.0, 0, 10.0], [0, 12.0, 8.0], [0, 0, 1]], dtype=torch.float64).expand(b, v, 3, 3)
    depth = 1.0 + 2.5 * torch.rand(b, v, *hw, dtype=torch.float64)  # full-resolution depth, every pixel different
    sigma = 0.7
    out = lift_features(feats, V, K, hw, grid, depth=depth, depth_sigma=sigma)
    centres = grid.centres(dtype=torch.float64).reshape(-1, 3)
    ref = torch.zeros(c, len(centres), dtype=torch.float64)
    cnt = torch.zeros(len(centres), dtype=torch.float64)
    border = 0
    for n, X in enumerate(centres):
        for vi in range(v):
            cam = V[0, vi, :3, :3] @ X + V[0, vi, :3, 3]
            if cam[2] <= 1e-2:
                continue
            u = float(K[0, vi, 0, 0] * cam[0] / cam[2] + K[0, vi, 0, 2])
            vv = float(K[0, vi, 1, 1] * cam[1] / cam[2] + K[0, vi, 1, 2])
            if 0 <= u < hw[1] and 0 <= vv < hw[0]:
                d = depth[0, vi, int(vv), int(u)]  # the pixel the voxel falls in
                border += not (2 <= u < hw[1] - 2 and 2 <= vv < hw[0] - 2)
                ref[:, n] += _bilinear_border(feats[0, vi], u, vv, hw) * torch.exp(-0.5 * ((cam[2] - d) / sigma) ** 2)
                cnt[n] += 1
    ref = ref / cnt.clamp_min(1)
    assert border > 20  # voxels in the outer half-patch band, where the feature sample is clamped
    assert torch.allclose(out.volume.reshape(c, -1), ref, atol=1e-9)
    assert torch.equal(out.count.reshape(-1), cnt)


def test_two_views_average_and_gradient_reaches_the_features():
    V0 = _pose((0.0, -math.pi / 2, 0.0), (0.0, -3.0, 1.0))  # camera looking along +y
    V1 = _pose((math.pi, -math.pi / 2, 0.0), (0.0, 3.0, 1.0))  # looking along -y
    K = torch.tensor([[40.0, 0, 16.0], [0, 40.0, 12.0], [0, 0, 1]])
    feats = torch.stack([torch.full((1, *HW), 2.0), torch.full((1, *HW), 4.0)])[None].requires_grad_(True)
    out = lift_features(feats, torch.stack([V0, V1])[None], K.expand(1, 2, 3, 3), HW, GRID)
    both = out.count[0, 0] == 2
    one = out.count[0, 0] == 1
    assert both.any() and one.any()
    assert torch.allclose(out.volume[0, 0][both], torch.full((int(both.sum()),), 3.0))
    single = out.volume[0, 0][one]
    assert ((single - 2.0).abs().minimum((single - 4.0).abs()) < 1e-5).all()
    out.volume.sum().backward()
    assert feats.grad is not None and (feats.grad.abs().sum(dim=(2, 3, 4)) > 0).all()


def test_world_viewmats_and_grid_helpers():
    Vw = _pose((0.3, -1.2, 0.2), (0.5, -2.0, 1.1))
    W = closed_form_inverse_se3(_pose((1.0, 0.2, -0.1), (0.1, 0.2, 0.3)))  # some rigid world_from_model
    Vm = Vw @ W  # model-frame extrinsics: x_cam = Vw · W · x_model
    assert torch.allclose(world_viewmats(Vm[None, None], W[None]), Vw[None, None], atol=1e-5)
    grid = VoxelGrid.from_meta({"shape": [40, 40, 16], "voxel": 0.16, "origin": [-3.2, -3.2, -0.78]})
    assert grid.num_voxels == 25600 and grid.extent[1][2] == pytest.approx(-0.78 + 2.56)
    centres = grid.centres()
    assert torch.equal(grid.voxel_index(centres), torch.stack(torch.meshgrid(
        *[torch.arange(d) for d in grid.dims], indexing="ij"), -1))
    with pytest.raises(ValueError, match="occupancy_grid"):
        VoxelGrid.from_meta({"shape": [40, 40]})
    with pytest.raises(ValueError, match="voxel_size"):
        VoxelGrid(voxel_size=0.0)
    with pytest.raises(ValueError, match="viewmats"):
        lift_features(torch.zeros(1, 2, 1, 4, 4), torch.eye(4).expand(1, 1, 4, 4), torch.eye(3).expand(1, 1, 3, 3), (4, 4), grid)


def test_lift_batch_puts_synthetic_label_pixels_into_voxels_of_their_class():
    """Real clips: one-hot class maps lifted with the GT depth land in (or next to) occupied voxels of that class."""
    from unisplat.data.synthetic.generate import generate_scene
    from unisplat.data.views import ViewSelection, collate_clips, prepare_clip
    from unisplat.lifting import lift_batch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        samples = [generate_scene(seed, views=3, res=40) for seed in (7, 8)]
    finally:
        torch.set_num_threads(before)
    batch = collate_clips([prepare_clip(s, ViewSelection((1, 0, 2), ()), image_size=(40, 40)) for s in samples])
    grid = VoxelGrid.from_meta(samples[0]["meta"]["occupancy_grid"])
    onehot = torch.nn.functional.one_hot(batch.labels.long(), 9).permute(0, 1, 4, 2, 3).float()  # [b v 9 h w]
    out = lift_batch(onehot, batch, grid, depth=batch.depth.float(), depth_sigma=grid.voxel_size / 2)
    assert out.volume.shape == (2, 9, 40, 40, 16)
    near = torch.stack(torch.meshgrid(*[torch.arange(-1, 2)] * 3, indexing="ij"), -1).reshape(-1, 3)

    def agreement(volume):
        checked = agree = 0
        for i in range(2):
            occ = torch.zeros(grid.dims, dtype=torch.long)
            ijk = batch.occupancy[i]
            occ[ijk[:, 0], ijk[:, 1], ijk[:, 2]] = ijk[:, 3]
            score, cls = volume[i, 4:].max(0)  # object classes 4..8
            for p in torch.nonzero(score > 0.2).tolist():
                nb = (torch.tensor(p) + near).clamp(torch.zeros(3, dtype=torch.long), torch.tensor(grid.dims) - 1)
                agree += int((occ[nb[:, 0], nb[:, 1], nb[:, 2]] == int(cls[tuple(p)]) + 4).any())
                checked += 1
        return checked, agree / max(checked, 1)

    checked, ratio = agreement(out.volume)
    assert checked > 30 and ratio > 0.95, (checked, ratio)
    # control: the model-frame cameras used as if they were the dataset's put the classes in the wrong voxels
    wrong = lift_features(onehot, batch.cameras.viewmats, batch.cameras.Ks, batch.cameras.hw, grid,
                          depth=batch.depth.float(), depth_sigma=grid.voxel_size / 2)
    assert agreement(wrong.volume)[1] < 0.5
    # without world_from_model the batch cannot be placed in the dataset frame
    import dataclasses

    with pytest.raises(ValueError, match="world_from_model"):
        lift_batch(onehot, dataclasses.replace(batch, world_from_model=None), grid)
