"""The camera oracle (tools/bench/camera_oracle.py): the model viewed as TrueCameraUniSplat renders at the cameras it
is handed and is the plain model without them, the task hands each batch's cameras over, the mean-colour row matches
the learning report's baseline, and a 2-step run of the real tiny config writes every row."""

import json

import pytest
import torch

from unisplat.losses import UniSplatObjective
from unisplat.models.unisplat import UniSplat, load_unisplat
from unisplat.tasks import PretrainTask

from models.tiny import tiny_batch, tiny_model


@pytest.fixture(scope="module")
def oracle(tool_loader):
    return tool_loader("camera_oracle")


def test_true_cameras_replace_both_camera_heads_and_nothing_else(oracle):
    batch = tiny_batch(b=2, v=2)
    plain = tiny_model().eval()
    model = oracle.as_true_camera_model(tiny_model().eval())
    with torch.no_grad():
        reference = plain(batch.images)
        own = model(batch.images)
        model.true_cameras = batch.cameras
        true = model(batch.images)
    for name in ("render_rgb", "render_depth", "points"):  # without true cameras: the plain model, bit for bit
        torch.testing.assert_close(getattr(own, name), getattr(reference, name), rtol=0, atol=0)
    for cams in (true.cameras_coarse, true.cameras_final):
        torch.testing.assert_close(cams.viewmats, batch.cameras.viewmats.float())
        torch.testing.assert_close(cams.Ks, batch.cameras.Ks.float())
    assert not torch.allclose(true.render_rgb, own.render_rgb, atol=1e-4)  # the renders moved to the true cameras
    torch.testing.assert_close(true.pose_enc_final[-1], own.pose_enc_final[-1])  # the heads still predict their own


def test_true_cameras_must_fit_the_pass(oracle):
    batch = tiny_batch(b=2, v=2)
    model = oracle.as_true_camera_model(tiny_model().eval())
    model.true_cameras = tiny_batch(b=1, v=2).cameras
    with pytest.raises(ValueError, match="TrueCameraUniSplat: true cameras for \\(1, 2\\) views"):
        model(batch.images)


def test_the_task_hands_each_batch_its_cameras_and_takes_them_back(oracle):
    batch = tiny_batch(b=2, v=2)
    task = PretrainTask(tiny_model(), UniSplatObjective(lambda_lpips=0.0, lambda_sem=0.0, lambda_imp=0.0))
    task.__class__ = oracle.TrueCameraTask
    oracle.as_true_camera_model(task.model)
    out = task(batch, mask_seed=0)
    torch.testing.assert_close(out.cameras_final.viewmats, batch.cameras.viewmats.float())
    assert task.model.true_cameras is None
    loss, _ = task.objective(out, batch)
    loss.backward()  # the camera heads still learn (from L_pose); the true cameras carry no gradient
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in task.model.camera_final.parameters())


def test_mean_colour_row_matches_the_learning_report_baseline(oracle, tool_loader, synth_2x2):
    report = tool_loader("learning_report")
    base = report.baselines(report.eval_datamodule(synth_2x2, "val", None, 2), report.training_constants(synth_2x2), 8)
    row = oracle.mean_colour(synth_2x2, "val", [32, 32])
    assert row["context_psnr"] == pytest.approx(base["psnr"], abs=1e-4)
    assert row["target_psnr"] == pytest.approx(base["target_psnr"], abs=1e-4)


def test_two_steps_of_the_tiny_config_write_every_row(oracle, synth_2x2, tmp_path):
    size = "[32,32]"
    result = oracle.main([
        "--steps", "2", "--out", str(tmp_path), "--set", f"data.init_args.root={synth_2x2}",
        "--set", f"data.init_args.image_size={size}", "--set", f"model.init_args.model.init_args.image_size={size}",
        "--set", "data.init_args.synthetic=null",
        "--set", "model.init_args.model.init_args.encoder.init_args.gaussian_grid=[4,4]",  # whole 8-px patches at 32²
    ])  # fmt: skip
    assert result["train"]["steps"] == 2
    rows = json.loads((tmp_path / "camera_oracle.json").read_text())["rows"]
    assert list(rows) == ["trained with true cameras, true cameras", "trained with true cameras, own cameras",
                          "mean colour"]  # fmt: skip
    for row in rows.values():
        assert 5.0 < row["context_psnr"] < 40.0 and 5.0 < row["target_psnr"] < 40.0
    assert (tmp_path / "camera_oracle.md").read_text().count("\n| ") == 4  # header + 3 rows
    assert type(load_unisplat(result["train"]["checkpoint"])) is UniSplat  # the checkpoint is a plain UniSplat's
