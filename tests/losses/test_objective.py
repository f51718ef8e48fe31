"""UniSplatObjective: every term logged, the total is the documented weighted sum, switches and errors."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from unisplat.data.synthetic.generate import generate_scene
from unisplat.geometry.camera import relative_viewmats
from unisplat.losses.objective import UniSplatObjective
from unisplat.models.unisplat import decode_cameras
from unisplat.types import Batch, Cameras, Gaussians, ModelOutput, Teacher

from .conftest import FixedTextEncoder

H = W = 16
TERMS = ("l1", "lpips", "sem", "pose", "point", "recalib_geo", "recalib_sem", "imp")
GROUPS = ("rgb", "geo", "recalib", "total")


def squared_difference_lpips(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """A cheap stand-in for the LPIPS network (same call and output shape) for the wiring tests."""
    return (a - b).square().mean(dim=(1, 2, 3), keepdim=True)


def clip_batch() -> Batch:
    s = generate_scene(5, views=2, res=H, overlap=0.7, sem_encoder=FixedTextEncoder())
    t = s["teacher"]
    viewmats = relative_viewmats(torch.from_numpy(s["cams"]))[None]
    teacher = Teacher(
        pose_enc=torch.from_numpy(t["pose_enc"])[None],
        points=torch.from_numpy(t["points"].astype(np.float32))[None],
        conf=torch.from_numpy(t["conf"].astype(np.float32))[None],
        sem=torch.from_numpy(t["sem"].astype(np.float32))[None],
    )
    return Batch(
        images=torch.from_numpy(s["rgb"]).float().permute(0, 3, 1, 2)[None] / 255.0,
        cameras=Cameras(viewmats, torch.from_numpy(s["K"])[None], (H, W)),
        n_context=2,
        view_ids=torch.arange(2)[None],
        keys=["k"],
        teacher=teacher,
    )


def model_output(batch: Batch, seed: int = 0) -> ModelOutput:
    """A plausible output near the clip's ground truth, every predicted tensor a leaf with gradients."""
    g = torch.Generator().manual_seed(seed)
    t = batch.teacher

    def noisy(x: torch.Tensor, scale: float) -> torch.Tensor:
        return (x + scale * torch.randn(x.shape, generator=g)).requires_grad_(True)

    depth = torch.linalg.vector_norm(t.points, dim=-1)[:, :, None]  # positive, roughly the depth
    dummy = Gaussians(torch.zeros(1, 1, 3), torch.ones(1, 1, 4), torch.ones(1, 1, 3), torch.full((1, 1), 0.5))
    pose_coarse = [noisy(t.pose_enc, 0.3), noisy(t.pose_enc, 0.1)]
    pose_final = [noisy(t.pose_enc, 0.05), noisy(t.pose_enc, 0.02)]
    return ModelOutput(
        pose_enc_coarse=pose_coarse,
        pose_enc_final=pose_final,
        cameras_coarse=decode_cameras(pose_coarse[-1], batch.hw),
        cameras_final=decode_cameras(pose_final[-1], batch.hw),
        g_geo=dummy,
        importance=torch.rand(1, 2, 1, H, W, generator=g).requires_grad_(True),
        enc_mask=torch.zeros(1, 2, 4, dtype=torch.bool),
        dec_mask=torch.zeros(1, 2, 4, dtype=torch.bool),
        g_anchor=dummy,
        g_sem=dummy,
        g_app=dummy,
        render_rgb=noisy(batch.images, 0.05),
        render_depth=noisy(depth, 0.01),
        render_sem=noisy(torch.randn(1, 2, 64, H, W, generator=g), 0.0),
        sem_expanded=noisy(t.sem, 0.1),
        points=noisy(t.points, 0.05),
        points_conf=noisy(1.0 + torch.rand(1, 2, H, W, generator=g), 0.0),
        tokens=torch.zeros(1, 2, 4, 8),
        cls=torch.zeros(1, 8),
    )


@pytest.fixture
def objective(monkeypatch) -> UniSplatObjective:
    obj = UniSplatObjective()
    monkeypatch.setattr(obj.perceptual, "network", lambda device: squared_difference_lpips)
    return obj


def test_logs_every_term_and_total_is_the_weighted_sum(objective):
    batch = clip_batch()
    total, logs = objective(model_output(batch), batch)
    assert set(logs) == {f"loss/{k}" for k in TERMS + GROUPS} | {"recalib/valid_fraction"}
    v = {k.split("/", 1)[1]: float(x) for k, x in logs.items()}
    assert all(np.isfinite(list(v.values()))) and all(v[k] > 0 for k in TERMS)
    rgb = v["l1"] + 0.05 * v["lpips"]
    geo = 10.0 * v["pose"] + 1.5 * v["point"]
    recalib = 0.5 * v["recalib_geo"] + v["recalib_sem"]
    expected = 1.0 * rgb + 0.3 * v["sem"] + 1.2 * geo + 1.0 * recalib + 0.1 * v["imp"]
    assert v["rgb"] == pytest.approx(rgb, rel=1e-5) and v["geo"] == pytest.approx(geo, rel=1e-5)
    assert v["recalib"] == pytest.approx(recalib, rel=1e-5)
    assert total.item() == pytest.approx(expected, rel=1e-5) and v["total"] == pytest.approx(expected, rel=1e-5)
    assert 0 < v["valid_fraction"] <= 1
    assert all(not x.requires_grad for x in logs.values())


def test_weights_are_arguments(monkeypatch):
    batch = clip_batch()
    output = model_output(batch)
    obj = UniSplatObjective(lambda_rgb=2.0, lambda_sem=0.0, lambda_geo=0.5, lambda_pose=1.0, lambda_point=3.0,
                            lambda_recalib=4.0, lambda_recalib_geo=0.25, lambda_imp=1.0, lambda_lpips=0.0)  # fmt: skip
    total, logs = obj(output, batch)
    v = {k.split("/", 1)[1]: float(x) for k, x in logs.items()}
    assert "lpips" not in v  # λ_LPIPS = 0: not computed
    expected = 2.0 * v["l1"] + 0.5 * (v["pose"] + 3.0 * v["point"]) + 4.0 * (0.25 * v["recalib_geo"] + v["recalib_sem"])
    assert total.item() == pytest.approx(expected + v["imp"], rel=1e-5)


def test_gradients_reach_every_prediction(objective):
    batch = clip_batch()
    output = model_output(batch)
    total, _ = objective(output, batch)
    total.backward()
    for name in ("render_rgb", "render_sem", "sem_expanded", "points", "points_conf", "importance"):
        assert getattr(output, name).grad.abs().sum() > 0, name
    for cams in (output.pose_enc_coarse, output.pose_enc_final):
        assert all(c.grad.abs().sum() > 0 for c in cams)  # every iteration of both camera heads
    assert output.render_depth.grad is None  # only the occlusion test reads it (detached)


def test_zero_weights_drop_their_terms():
    batch = clip_batch()
    output = model_output(batch)
    obj = UniSplatObjective(lambda_rgb=0, lambda_sem=0, lambda_recalib_sem=0, lambda_imp=0, recalib_mode="same")
    total, logs = obj(output, batch)
    assert set(logs) == {"loss/pose", "loss/point", "loss/geo", "loss/recalib_geo", "loss/recalib", "loss/total",
                         "recalib/valid_fraction"}  # fmt: skip
    expected = 1.2 * logs["loss/geo"].item() + 0.5 * logs["loss/recalib_geo"].item()
    assert total.item() == pytest.approx(expected, rel=1e-5)
    depth = UniSplatObjective(lambda_lpips=0, lambda_recalib_depth=0.1)(output, batch)[1]
    assert "loss/recalib_depth" in depth and "loss/lpips" not in depth
    # a group weight of 0 turns every member off, whatever the members' weights
    no_geo = UniSplatObjective(lambda_lpips=0, lambda_geo=0)(output, batch)[1]
    assert "loss/pose" not in no_geo and "loss/point" not in no_geo and "loss/geo" not in no_geo


def test_missing_inputs_raise_naming_the_weight():
    batch = clip_batch()
    output = model_output(batch)
    no_sem = dataclasses.replace(batch, teacher=dataclasses.replace(batch.teacher, sem=None))
    with pytest.raises(ValueError, match="lambda_sem > 0"):
        UniSplatObjective(lambda_lpips=0)(output, no_sem)
    with pytest.raises(ValueError, match="lambda_imp > 0"):
        UniSplatObjective(lambda_lpips=0)(dataclasses.replace(output, importance=None), batch)
    with pytest.raises(ValueError, match="lambda_pose > 0 needs batch.teacher.pose_enc"):
        UniSplatObjective(lambda_lpips=0, lambda_sem=0)(output, dataclasses.replace(batch, teacher=None))
    with pytest.raises(ValueError, match="recalib_mode"):
        UniSplatObjective(recalib_mode="both")
    with pytest.raises(ValueError, match="lambda_sem"):
        UniSplatObjective(lambda_sem=-1.0)
    off = dict(lambda_rgb=0, lambda_sem=0, lambda_geo=0, lambda_recalib=0, lambda_imp=0)
    with pytest.raises(ValueError, match="every loss weight is 0"):
        UniSplatObjective(**off)(output, batch)


def test_recalibration_can_leave_the_cameras_to_the_pose_loss():
    batch = clip_batch()
    only_recalib = dict(lambda_lpips=0, lambda_rgb=0, lambda_sem=0, lambda_geo=0, lambda_imp=0,
                        lambda_recalib_depth=0.1)  # fmt: skip
    values = []
    for pose_grad in (True, False):
        output = model_output(batch)
        total, _ = UniSplatObjective(recalib_pose_grad=pose_grad, **only_recalib)(output, batch)
        total.backward()
        values.append(total.item())
        assert output.points.grad.abs().sum() > 0 and output.render_rgb.grad.abs().sum() > 0
        camera_grad = output.pose_enc_final[-1].grad
        if pose_grad:
            assert camera_grad is not None and camera_grad.abs().sum() > 0
        else:
            assert camera_grad is None  # the cameras learn from L_pose and the renders only
    assert values[0] == pytest.approx(values[1], rel=1e-6)  # the same loss, only its camera gradient differs
