import math
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from lightning.pytorch import LightningModule, Trainer
from torch.utils.data import DataLoader, TensorDataset

from unisplat.callbacks import RerunTrainingView
from unisplat.geometry.camera import decode_pose, encode_pose
from unisplat.models.unisplat import decode_cameras
from unisplat.types import Batch, Cameras, Gaussians, ModelOutput
from unisplat.viz import archetypes, read_recording

B, V, H, W, PATCH = 2, 2, 16, 16, 4
P = (H // PATCH) * (W // PATCH)


def fabricated_gaussians(n: int, g: torch.Generator) -> Gaussians:
    quats = torch.randn(B, n, 4, generator=g)
    return Gaussians(
        means=torch.randn(B, n, 3, generator=g) + torch.tensor([0.0, 0.0, 3.0]),
        quats=quats,
        scales=torch.rand(B, n, 3, generator=g) * 0.1 + 0.01,
        opacities=torch.rand(B, n, generator=g),
        features={"rgb": torch.rand(B, n, 3, generator=g), "sem": torch.randn(B, n, 64, generator=g)},
    )


def fabricated_step(seed: int = 0) -> tuple[ModelOutput, Batch]:
    """A ModelOutput and its (context) Batch with random tensors of the contract's shapes."""
    g = torch.Generator().manual_seed(seed)
    viewmats = torch.eye(4).repeat(B, V, 1, 1)
    viewmats[:, 1, 0, 3] = -0.3
    Ks = torch.tensor([[14.0, 0, W / 2], [0, 14.0, H / 2], [0, 0, 1]]).repeat(B, V, 1, 1)
    enc = encode_pose(viewmats, Ks, (H, W))
    coarse = enc.clone()
    coarse[..., 0] += 0.1
    output = ModelOutput(
        pose_enc_coarse=[coarse + 0.05, coarse],
        pose_enc_final=[enc + 0.01, enc],
        cameras_coarse=decode_cameras(coarse, (H, W)),
        cameras_final=decode_cameras(enc, (H, W)),
        g_geo=fabricated_gaussians(20, g),
        importance=torch.rand(B, V, 1, H, W, generator=g),
        enc_mask=torch.rand(B, V, P, generator=g) > 0.5,
        dec_mask=torch.rand(B, V, P, generator=g) > 0.5,
        g_anchor=fabricated_gaussians(20, g),
        g_sem=fabricated_gaussians(80, g),
        g_app=fabricated_gaussians(320, g),
        render_rgb=torch.rand(B, V, 3, H, W, generator=g),
        render_depth=torch.rand(B, V, 1, H, W, generator=g) + 1.0,
        render_sem=torch.randn(B, V, 64, H, W, generator=g),
        sem_expanded=torch.randn(B, V, 32, H // 2, W // 2, generator=g),
        points=torch.randn(B, V, H, W, 3, generator=g),
        points_conf=torch.rand(B, V, H, W, generator=g) + 1.0,
        tokens=torch.randn(B, V, 10, 8, generator=g),
        cls=torch.randn(B, 8, generator=g),
    )
    batch = Batch(
        images=torch.rand(B, V, 3, H, W, generator=g),
        cameras=Cameras(viewmats, Ks, (H, W)),
        n_context=V,
        view_ids=torch.arange(V).repeat(B, 1),
        keys=[f"k{i}" for i in range(B)],
    )
    return output, batch


class ViewedTask(LightningModule):
    """The smallest task honouring RerunTrainingView's contract: training_step returns its output and batch."""

    def __init__(self, store: bool = True) -> None:
        super().__init__()
        self.layer = torch.nn.Linear(1, 1)
        self.store = store

    def training_step(self, batch, batch_idx):
        loss = self.layer(batch[0]).pow(2).mean()
        self.log("loss/total", loss)
        self.log("loss/constant", 1.0)
        if not self.store:
            return loss
        output, view_batch = fabricated_step(self.global_step)
        return {"loss": loss, "output": output.detach(), "batch": view_batch}

    def validation_step(self, batch, batch_idx):
        self.log("val/psnr", 20.0 + self.current_epoch)

    def configure_optimizers(self):
        return torch.optim.SGD(self.parameters(), lr=0.01)


def fit(task: LightningModule, callback: RerunTrainingView, tmp_path, steps: int = 3, epochs: int = 1) -> Trainer:
    """``epochs`` of ``steps`` training batches, each epoch followed by one validation batch."""
    trainer = Trainer(
        max_epochs=epochs,
        limit_train_batches=steps,
        limit_val_batches=1,
        num_sanity_val_steps=0,
        accelerator="cpu",
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        default_root_dir=tmp_path,
        callbacks=[callback],
    )
    data = DataLoader(TensorDataset(torch.randn(8, 1)), batch_size=1)
    trainer.fit(task, data, data)
    return trainer


def test_recording_holds_every_entity(tmp_path, capsys):
    task = ViewedTask()
    view = RerunTrainingView(every_n_steps=2, max_gaussians=50)
    fit(task, view, tmp_path, steps=3, epochs=2)
    assert view._viewed_step == 4  # steps 0, 2, 4 of 6 are viewed
    path = tmp_path / "training_view.rrd"
    assert view.recording_path == str(path)
    assert str(path) in capsys.readouterr().out
    rec = read_recording(path)
    expected = {
        "views/input/{i}/rgb": "Image",
        "views/input/{i}/enc_mask": "SegmentationImage",
        "views/render/{i}/rgb": "Image",
        "views/depth/{i}/depth": "DepthImage",
        "views/semantic/{i}/pca": "Image",
        "views/importance/{i}/J": "Image",
        "views/importance/{i}/geometry_mask": "SegmentationImage",
        "world/points/{i}": "Points3D",
        "world/cams/coarse/{i}": "Pinhole",
        "world/cams/final/{i}": "Pinhole",
        "world/cams/gt/{i}": "Pinhole",
    }
    for template, archetype in expected.items():
        for i in range(V):
            entity = template.format(i=i)
            assert archetype in archetypes(rec[entity]), entity
    for name in ("app", "sem"):
        cols = rec[f"world/gaussians/{name}"]
        assert archetypes(cols) == {"Ellipsoids3D"}
        assert len(cols["Ellipsoids3D:centers"]) == 3  # steps 0, 2, 4
        assert len(cols["Ellipsoids3D:centers"][0]) == 50  # subsampled
    assert len(rec["world/points/0"]["Points3D:positions"][0]) == H * W
    assert len(rec["curves/loss/total"]["Scalars:scalars"]) == 6  # every step
    assert rec["curves/loss/constant"]["Scalars:scalars"] == [[1.0]]  # unchanged values are logged once
    assert rec["curves/val/psnr"]["Scalars:scalars"] == [[20.0], [21.0]]  # once per validation


def test_final_frusta_follow_decoded_pose(tmp_path):
    fit(ViewedTask(), RerunTrainingView(every_n_steps=10), tmp_path, steps=1)
    rec = read_recording(tmp_path / "training_view.rrd")
    output, _ = fabricated_step(0)
    _, Ks = decode_pose(output.pose_enc_final[-1][0], (H, W))
    for name, enc in (("final", output.pose_enc_final[-1][0]), ("coarse", output.pose_enc_coarse[-1][0])):
        viewmats, _ = decode_pose(enc, (H, W))
        translation = np.asarray(rec[f"world/cams/{name}/1"]["Transform3D:translation"][0][0])
        np.testing.assert_allclose(translation, viewmats[1, :3, 3].numpy(), atol=1e-5)
    k = np.asarray(rec["world/cams/final/0"]["Pinhole:image_from_camera"][0][0]).reshape(3, 3).T
    np.testing.assert_allclose(k, Ks[0].numpy(), rtol=1e-5)
    assert not math.isclose(
        rec["world/cams/coarse/1"]["Transform3D:translation"][0][0][0],
        rec["world/cams/final/1"]["Transform3D:translation"][0][0][0],
    )


def test_missing_contract_raises_clearly(tmp_path):
    with pytest.raises(RuntimeError, match="ViewedTask.training_step returned output=NoneType.*return"):
        fit(ViewedTask(store=False), RerunTrainingView(every_n_steps=1), tmp_path / "b", steps=1)


def test_the_loss_curve_is_the_step_loss_also_with_gradient_accumulation(tmp_path):
    """Lightning hands callbacks the loss divided by accumulate_grad_batches; the curve shows the loss itself."""

    class ConstantLoss(ViewedTask):
        def training_step(self, batch, batch_idx):
            output, view_batch = fabricated_step(self.global_step)
            return {"loss": torch.full((), 8.0) + 0 * self.layer(batch[0]).sum(), "output": output, "batch": view_batch}

    for accumulate in (1, 4):
        view = RerunTrainingView(every_n_steps=1000, path=str(tmp_path / f"acc{accumulate}.rrd"))
        Trainer(max_steps=2, accumulate_grad_batches=accumulate, accelerator="cpu", logger=False,
                enable_checkpointing=False, enable_progress_bar=False, enable_model_summary=False,
                default_root_dir=tmp_path, callbacks=[view]).fit(
            ConstantLoss(), DataLoader(TensorDataset(torch.ones(16, 1)), batch_size=1))  # fmt: skip
        assert read_recording(view.recording_path)["curves/loss"]["Scalars:scalars"] == [[8.0]], accumulate


def test_other_ranks_write_nothing(tmp_path):
    view = RerunTrainingView(every_n_steps=1, path=str(tmp_path / "v.rrd"))
    task = ViewedTask()
    trainer = SimpleNamespace(
        is_global_zero=False, global_step=0, log_dir=None, default_root_dir=str(tmp_path), callback_metrics={}
    )
    view.setup(trainer, task, "fit")
    view.on_fit_start(trainer, task)
    view.on_train_batch_start(trainer, task, None, 0)
    view.on_train_batch_end(trainer, task, None, None, 0)
    view.on_fit_end(trainer, task)
    assert list(tmp_path.iterdir()) == [] and view.recording_path is None


def test_rejects_bad_intervals():
    with pytest.raises(ValueError, match="every_n_steps"):
        RerunTrainingView(every_n_steps=0)
