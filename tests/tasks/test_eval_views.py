"""Target-view cameras: composition in the predicted frame (perfect prediction up to a similarity), scale modes,
test-time pose alignment."""

import math

import pytest
import torch

from unisplat.geometry.camera import intrinsics_from_fov, relative_viewmats
from unisplat.tasks.eval_views import (
    align_target_poses,
    baseline_scale,
    camera_centres,
    compose_target_viewmats,
    context_baseline,
    depth_scale,
    so3_exp,
    target_cameras,
    target_scale,
)
from unisplat.types import Cameras, Gaussians

HW = (24, 32)


def random_rotations(n: int, gen: torch.Generator) -> torch.Tensor:
    """Proper rotations from the QR decomposition of Gaussian matrices (float64)."""
    q, r = torch.linalg.qr(torch.randn(n, 3, 3, generator=gen, dtype=torch.float64))
    q = q * torch.sign(torch.diagonal(r, dim1=-2, dim2=-1))[:, None, :]
    return q * torch.sign(torch.linalg.det(q))[:, None, None]


def random_viewmats(b: int, v: int, gen: torch.Generator) -> torch.Tensor:
    T = torch.eye(4, dtype=torch.float64).repeat(b, v, 1, 1)
    T[..., :3, :3] = random_rotations(b * v, gen).reshape(b, v, 3, 3)
    T[..., :3, 3] = torch.randn(b, v, 3, generator=gen, dtype=torch.float64)
    return T


def similar_frame(viewmats: torch.Tensor, s: torch.Tensor, R: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """The same cameras in a world x' = s·R·x + t whose unit is s times the original: [R_i Rᵀ | s·t_i − R_i Rᵀ t]."""
    out = viewmats.clone()
    Ri = viewmats[..., :3, :3] @ R.transpose(-1, -2)[:, None]
    out[..., :3, :3] = Ri
    out[..., :3, 3] = s.view(-1, 1, 1) * viewmats[..., :3, 3] - (Ri @ t[:, None, :, None])[..., 0]
    return out


@pytest.fixture
def scene():
    """Ground-truth cameras (2 context + 2 target, relative to context 0) and a similarity of the world."""
    gen = torch.Generator().manual_seed(0)
    b, n_context = 3, 2
    gt = relative_viewmats(random_viewmats(b, 4, gen), 0)
    s = torch.tensor([0.5, 1.7, 3.0], dtype=torch.float64)
    R, t = random_rotations(b, gen), torch.randn(b, 3, generator=gen, dtype=torch.float64)
    return gt, n_context, s, R, t


def test_camera_centres_and_baseline_known_values():
    T = torch.eye(4, dtype=torch.float64).repeat(1, 3, 1, 1)
    T[0, 1, :3, 3] = torch.tensor([-3.0, 0.0, 0.0])  # centre (3, 0, 0)
    T[0, 2, :3, :3] = torch.tensor([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    T[0, 2, :3, 3] = torch.tensor([0.0, 0.0, 4.0])  # centre = −Rᵀ t = (0, 0, −4)
    assert torch.allclose(camera_centres(T)[0, 1], torch.tensor([3.0, 0.0, 0.0], dtype=torch.float64))
    assert torch.allclose(camera_centres(T)[0, 2], torch.tensor([0.0, 0.0, -4.0], dtype=torch.float64))
    assert context_baseline(T).item() == pytest.approx(3.5)
    with pytest.raises(ValueError, match="v >= 2"):
        context_baseline(T[:, :1])


def test_perfect_prediction_composes_to_the_ground_truth_target_in_the_predicted_frame(scene):
    gt, n_context, s, R, t = scene
    pred = similar_frame(gt, s, R, t)  # a perfect prediction: every camera, up to the similarity
    scale = baseline_scale(pred[:, :n_context], gt[:, :n_context])
    assert torch.allclose(scale, s, atol=1e-12)
    composed = compose_target_viewmats(gt[:, n_context:], gt[:, 0], pred[:, 0], scale)
    assert torch.allclose(composed, pred[:, n_context:], atol=1e-10)
    # the ground-truth frame need not be view 0's: the composition only uses T₀→t
    world = random_viewmats(3, 1, torch.Generator().manual_seed(5))[:, 0]
    moved = gt @ world[:, None]
    assert torch.allclose(
        compose_target_viewmats(moved[:, n_context:], moved[:, 0], pred[:, 0], scale), composed, atol=1e-10
    )


def test_target_cameras_use_ground_truth_intrinsics_and_carry_context_cameras_over(scene):
    gt, n_context, s, R, t = scene
    pred = similar_frame(gt, s, R, t)
    fov = torch.full((3, 4), 0.9, dtype=torch.float64)
    Ks = intrinsics_from_fov(fov, 1.2 * fov, HW)
    pred_ctx = Cameras(pred[:, :n_context], Ks[:, :n_context] * 1.3, HW)  # predicted K differs on purpose
    cams = target_cameras(pred_ctx, Cameras(gt, Ks, HW), n_context, s)
    assert torch.allclose(cams.viewmats, pred[:, n_context:], atol=1e-10)
    assert torch.equal(cams.Ks, Ks[:, n_context:]) and cams.hw == HW
    every = target_cameras(pred_ctx, Cameras(gt, Ks, HW), 0, s)
    assert torch.allclose(every.viewmats, pred, atol=1e-10)


def test_a_wrong_scale_moves_the_target_but_keeps_its_rotation(scene):
    gt, n_context, s, R, t = scene
    pred = similar_frame(gt, s, R, t)
    composed = compose_target_viewmats(gt[:, n_context:], gt[:, 0], pred[:, 0], 2 * s)
    assert torch.allclose(composed[..., :3, :3], pred[:, n_context:, :3, :3], atol=1e-10)
    centre_error = (camera_centres(composed) - camera_centres(pred[:, n_context:])).norm(dim=-1)
    # the target centre relative to context 0 doubles: the error equals that offset in the predicted frame
    offset = (camera_centres(pred[:, n_context:]) - camera_centres(pred[:, :1])).norm(dim=-1)
    assert torch.allclose(centre_error, offset, atol=1e-9)


def test_depth_scale_is_the_median_ratio_and_robust_to_outliers():
    gen = torch.Generator().manual_seed(1)
    gt = 1 + 3 * torch.rand(2, 2, 8, 8, generator=gen, dtype=torch.float64)
    s = torch.tensor([0.25, 4.0], dtype=torch.float64)
    pred = s.view(2, 1, 1, 1) * gt
    outliers = torch.rand(2, 2, 8, 8, generator=gen) < 0.3
    pred = torch.where(outliers, pred * 10, pred)
    gt_holes = gt.clone()
    gt_holes[:, :, 0] = 0  # invalid ground truth is ignored
    assert torch.allclose(depth_scale(pred, gt_holes), s)
    empty = torch.zeros_like(gt)
    assert torch.equal(depth_scale(pred, empty), torch.ones(2, dtype=torch.float64))


def test_target_scale_modes(scene):
    gt, n_context, s, R, t = scene
    pred = similar_frame(gt, s, R, t)
    Ks = torch.eye(3).repeat(3, n_context, 1, 1)
    pred_cams, gt_cams = Cameras(pred[:, :n_context].float(), Ks, HW), Cameras(gt[:, :n_context].float(), Ks, HW)
    assert torch.allclose(target_scale("baseline", pred_cams, gt_cams), s.float(), rtol=1e-5)
    gt_depth = torch.rand(3, n_context, *HW) + 1
    pred_depth = s.float().view(3, 1, 1, 1) * gt_depth
    assert torch.allclose(target_scale("depth", pred_cams, gt_cams, pred_depth, gt_depth), s.float(), rtol=1e-5)
    with pytest.raises(ValueError, match="depth"):
        target_scale("depth", pred_cams, gt_cams, pred_depth, None)
    with pytest.raises(ValueError, match="mode"):
        target_scale("median", pred_cams, gt_cams)


def test_so3_exp_is_a_rotation_with_the_axis_angle_and_smooth_at_zero():
    omega = torch.tensor([[0.0, 0.0, math.pi / 2], [0.3, -0.2, 0.5]], dtype=torch.float64)
    R = so3_exp(omega)
    quarter_turn = torch.tensor([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
    assert torch.allclose(R[0], quarter_turn, atol=1e-12)
    assert torch.allclose(R @ R.transpose(-1, -2), torch.eye(3, dtype=torch.float64).expand(2, 3, 3), atol=1e-12)
    assert torch.allclose(R[1] @ omega[1], omega[1], atol=1e-12)  # the axis is fixed
    zero = torch.zeros(1, 3, dtype=torch.float64, requires_grad=True)
    torch.autograd.gradcheck(so3_exp, (zero,))


def plane_scene(hw: tuple[int, int] = (24, 24)):
    """Gaussians on a textured plane (one per pixel of a camera at the origin), a target pose and its render."""
    from unisplat.geometry.camera import pixel_grid, unproject
    from unisplat.render import render

    h, w = hw
    K = intrinsics_from_fov(torch.tensor(1.0), torch.tensor(1.0), hw)
    depth = torch.full(hw, 2.5)
    means = unproject(depth, K).reshape(1, h * w, 3)
    uv = pixel_grid(h, w) / torch.tensor([w, h])
    rgb = torch.stack([0.5 + 0.4 * torch.sin(6 * uv[..., 0]), 0.5 + 0.4 * torch.cos(5 * uv[..., 1]),
                       0.5 + 0.3 * torch.sin(4 * (uv[..., 0] + uv[..., 1]))], -1)  # fmt: skip
    g = Gaussians(
        means=means,
        quats=torch.tensor([1.0, 0, 0, 0]).expand(1, h * w, 4),
        scales=torch.full((1, h * w, 3), 2.5 / K[0, 0]),  # about one pixel footprint
        opacities=torch.full((1, h * w), 0.95),
        features={"rgb": rgb.reshape(1, h * w, 3)},
    )
    target = torch.eye(4)
    target[:3, :3] = so3_exp(torch.tensor([0.02, -0.04, 0.01]))
    target[:3, 3] = torch.tensor([0.1, 0.05, 0.0])
    cams = Cameras(target[None, None], K[None, None], hw)
    return g, cams, render(g, cams, channels=("rgb",), mode="RGB").features["rgb"].detach()


def test_test_time_alignment_pulls_a_perturbed_target_pose_back():
    from unisplat.render import render

    g, target, image = plane_scene()
    delta = torch.eye(4)
    delta[:3, :3] = so3_exp(torch.tensor([0.0, 0.02, 0.0]))
    delta[:3, 3] = torch.tensor([0.03, -0.02, 0.0])
    start = Cameras(delta @ target.viewmats, target.Ks, target.hw)
    with torch.inference_mode():  # as in Lightning's test loop
        fresh: list = []  # the Gaussians, copied once with inference mode off (as the eval task does)

        def render_rgb(cams):
            if not fresh:
                fresh.append(g.detached_copy())
            return render(fresh[0], cams, mode="RGB").features["rgb"]

        aligned = align_target_poses(render_rgb, start, image, steps=30, lr=5e-3)
        mse = lambda cams: (render(g, cams, mode="RGB").features["rgb"] - image).square().mean().item()  # noqa: E731
        assert mse(aligned) < 0.2 * mse(start)
    error = lambda cams: (cams.viewmats - target.viewmats).abs().max().item()  # noqa: E731
    assert error(aligned) < 0.6 * error(start)
    assert torch.equal(aligned.Ks, start.Ks) and not aligned.viewmats.requires_grad
