"""tools/bench/pose_ceiling.py: its solvers recover known poses (exactly, among outliers, from lifted true matches),
its read-out recovers a linear map and picks λ on held-out rows, and its tables are written."""

import json
import math

import pytest
import torch

from unisplat.geometry.camera import project, unproject_pixels
from unisplat.geometry.rotation import so3_exp
from unisplat.tasks.baselines import eval_datamodule


@pytest.fixture(scope="module")
def tool(tool_loader):
    return tool_loader("pose_ceiling")


def _similarity(seed: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    gen = torch.Generator().manual_seed(seed)
    R = so3_exp(torch.randn(3, generator=gen, dtype=torch.float64))
    return R, torch.randn(3, generator=gen, dtype=torch.float64), torch.tensor(1.7, dtype=torch.float64)


def test_umeyama_recovers_a_similarity_and_never_a_reflection(tool):
    R, t, s = _similarity(0)
    src = torch.randn(20, 3, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    R_fit, t_fit, s_fit = tool.umeyama(src, s * src @ R.T + t)
    assert torch.allclose(R_fit, R, atol=1e-9) and torch.allclose(t_fit, t, atol=1e-9) and torch.isclose(s_fit, s)
    mirrored = src * src.new_tensor([1.0, 1.0, -1.0])  # best orthogonal map is a reflection: R stays proper
    R_proper, _, _ = tool.umeyama(src, mirrored)
    assert torch.isclose(torch.det(R_proper), torch.tensor(1.0, dtype=torch.float64))


def test_ransac_keeps_the_inliers_among_outliers(tool):
    R, t, s = _similarity(2)
    gen = torch.Generator().manual_seed(3)
    src = torch.randn(100, 3, generator=gen, dtype=torch.float64) + 4.0
    dst = s * src @ R.T + t
    outliers = torch.rand(100, generator=gen) < 0.4
    dst[outliers] = torch.randn(int(outliers.sum()), 3, generator=gen, dtype=torch.float64) * 5
    R_fit, _, s_fit, inliers = tool.ransac_procrustes(src, dst, 200, 0.01, torch.Generator().manual_seed(0))
    assert torch.equal(inliers, ~outliers)
    assert torch.allclose(R_fit, R, atol=1e-9) and torch.isclose(s_fit, s)
    with pytest.raises(ValueError, match="at least 3"):
        tool.ransac_procrustes(src[:2], dst[:2], 10, 0.01, torch.Generator())


def test_ridge_recovers_a_linear_map_and_picks_lambda_on_held_out_rows(tool):
    gen = torch.Generator().manual_seed(4)
    x = torch.randn(300, 6, generator=gen) * 3 + 1
    W = torch.randn(6, 3, generator=gen)
    y = x @ W + 0.5 + 0.01 * torch.randn(300, 3, generator=gen)
    model = tool.fit_ridge(x, y)
    assert model[3] == min(tool.RIDGE_LAMBDAS)  # clean data: the least shrinkage predicts the held-out rows best
    x_new = torch.randn(50, 6, generator=gen)
    assert torch.allclose(tool.ridge_predict(model, x_new).float(), x_new @ W + 0.5, atol=0.05)
    wide, noise = torch.randn(150, 80, generator=gen), torch.randn(150, 3, generator=gen)
    assert tool.fit_ridge(wide, noise)[3] == max(tool.RIDGE_LAMBDAS)  # nothing to learn: the most shrinkage wins
    with pytest.raises(ValueError, match="held-out"):
        tool.fit_ridge(x[:2], y[:2])


def test_true_matches_lifted_with_true_depth_give_the_true_relative_rotation(tool, synth_2x2):
    dm = eval_datamodule(synth_2x2, "val", None, 2)
    dm.setup("test")
    ctx = next(iter(dm.test_dataloader())).context()
    b, _, _, h, w = ctx.images.shape
    ys, xs = torch.meshgrid(torch.arange(2, h, 4) + 0.5, torch.arange(2, w, 4) + 0.5, indexing="ij")
    px1 = torch.stack([xs, ys], dim=-1).reshape(-1, 2).expand(b, -1, -1)
    z1 = ctx.depth[:, 1, ys.long().flatten(), xs.long().flatten()]
    world = unproject_pixels(px1, z1, ctx.cameras.Ks[:, 1], ctx.cameras.viewmats[:, 1])
    px0, _ = project(world, ctx.cameras.Ks[:, 0], ctx.cameras.viewmats[:, 0])  # where view 0 sees them
    R_gt = tool.relative_rotation(ctx.cameras.viewmats)
    for i in range(b):
        inside = ((px0[i] > 1) & (px0[i] < torch.tensor([w - 1.0, h - 1.0]))).all(-1)
        assert inside.sum() >= 10
        p0, p1 = tool.lifted_matches(px0[i : i + 1, inside], px1[i : i + 1, inside], ctx.depth[i : i + 1],
                                     ctx.cameras.Ks[i : i + 1])  # fmt: skip
        R, _, s, kept = tool.ransac_procrustes(p0[0], p1[0], 100, 0.05, torch.Generator().manual_seed(0))
        assert kept.float().mean() > 0.6  # the rest: occluded in view 0 or at depth edges (bilinear depth)
        assert tool.rotation_errors(R[None], R_gt[i : i + 1]).item() < 1.0 and abs(s.item() - 1) < 0.05


def test_main_writes_the_model_free_rows(tool, synth_2x2, tmp_path):
    result = tool.main(["--data-root", str(synth_2x2), "--epochs", "3", "--batch", "2", "--iterations", "20",
                        "--out", str(tmp_path / "out")])  # fmt: skip
    rows = result["rotation_error_deg"]
    assert set(rows) == {
        "identity", "flow read-out, ridge", "descriptor matches + true depth", "fine matches + true depth"
    }
    assert all(r["pairs"] == rows["identity"]["pairs"] > 0 and math.isfinite(r["mean"]) for r in rows.values())
    assert result["train_pairs"] == 6 and result["ridge_lambda"] in tool.RIDGE_LAMBDAS
    # identity's error is the angle of the true relative rotation of each scored pair
    dm = eval_datamodule(synth_2x2, "val", None, 8)
    dm.setup("test")
    ctx = next(iter(dm.test_dataloader())).context()
    R = tool.relative_rotation(ctx.cameras.viewmats)
    angles = torch.rad2deg(torch.arccos(((R.diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2).clamp(-1, 1)))
    assert rows["identity"]["mean"] == pytest.approx(angles.mean().item(), abs=1e-4)
    saved = json.loads((tmp_path / "out" / "pose_ceiling.json").read_text())
    assert saved["rotation_error_deg"] == rows
    assert "| identity |" in (tmp_path / "out" / "pose_ceiling.md").read_text()
    with pytest.raises(SystemExit):
        tool.main(["--data-root", str(synth_2x2), "--threshold", "0"])
