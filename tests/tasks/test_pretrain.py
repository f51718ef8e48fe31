"""PretrainTask: schedule, PSNR, no ground-truth leak, setup check, fit → checkpoint → reload → resume."""

import dataclasses
import math
from pathlib import Path

import lightning as L
import pytest
import torch

from unisplat.losses import UniSplatObjective
from unisplat.models.unisplat import load_unisplat
from unisplat.tasks import PretrainTask
from unisplat.tasks.pretrain import warmup_cosine
from unisplat.types import Cameras

from models.tiny import TINY_GRID, tiny_batch, tiny_model

CONFIG = Path(__file__).resolve().parents[2] / "configs" / "pretrain" / "tiny.yaml"


def task(**model_kw) -> PretrainTask:
    return PretrainTask(tiny_model(**model_kw), UniSplatObjective(lambda_lpips=0.0), warmup_steps=2, total_steps=10)


def test_warmup_then_cosine_schedule():
    assert warmup_cosine(0, 4, 20, 0.1) == pytest.approx(0.25)
    assert warmup_cosine(3, 4, 20, 0.1) == pytest.approx(1.0)
    assert warmup_cosine(4, 4, 20, 0.1) == pytest.approx(1.0)
    assert warmup_cosine(12, 4, 20, 0.1) == pytest.approx(0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi / 2)))
    assert warmup_cosine(20, 4, 20, 0.1) == pytest.approx(0.1)
    assert warmup_cosine(50, 0, 20, 0.0) == pytest.approx(0.0)


def test_output_and_loss_ignore_the_ground_truth_cameras():
    module, batch = task().train(), tiny_batch()
    viewmats, Ks = batch.cameras.viewmats, batch.cameras.Ks
    perturbed = dataclasses.replace(batch, cameras=Cameras(viewmats + 0.3 * torch.randn_like(viewmats), Ks * 1.2, batch.hw))
    with torch.no_grad():
        a, b = module(batch, mask_seed=5), module(perturbed, mask_seed=5)
        loss_a, _ = module.objective(a, batch)
        loss_b, _ = module.objective(b, perturbed)
    fields = [f.name for f in dataclasses.fields(a) if isinstance(getattr(a, f.name), torch.Tensor)]
    assert "render_rgb" in fields and "points" in fields
    for name in fields:
        assert torch.equal(getattr(a, name), getattr(b, name)), name
    assert all(torch.equal(x, y) for x, y in zip(a.pose_enc_final, b.pose_enc_final))
    assert torch.equal(a.g_app.means, b.g_app.means)
    assert torch.equal(loss_a, loss_b)


def test_setup_fails_before_training_when_lpips_weights_are_missing(monkeypatch, tmp_path):
    monkeypatch.setenv("TORCH_HOME", str(tmp_path))
    module = PretrainTask(tiny_model(), UniSplatObjective(lambda_lpips=0.05))
    with pytest.raises(FileNotFoundError):
        module.setup("fit")
    task().setup("fit")  # λ_LPIPS = 0 needs nothing


def test_weight_decay_skips_norms_biases_and_tokens():
    module = task()
    decay, no_decay = module.parameter_groups()
    names = {id(p): n for n, p in module.model.named_parameters()}
    assert all(p.ndim >= 2 for p in decay["params"])
    skipped = {names[id(p)] for p in no_decay["params"]}
    assert "encoder.camera_token" in skipped and "decoder.mask_token" in skipped and "encoder.pos_embed" in skipped
    # 2-D but an embedding and a bias: the child heads' offsets pattern must not decay towards 0
    assert {f"gaussian_{h}.child_{k}" for h in ("sem", "app") for k in ("embed", "bias")} <= skipped
    assert all(names[id(p)].endswith(".weight") for p in decay["params"])
    assert len(decay["params"]) + len(no_decay["params"]) == len(list(module.model.parameters()))


def _synthetic(tmp_path):
    from unisplat.data.datamodule import MultiViewDataModule

    return MultiViewDataModule(
        root=str(tmp_path / "synth"), batch_size=2, image_size=(32, 32), n_context=2, n_target=1,
        batches_per_epoch=2, synthetic={"scenes_per_split": {"train": 4, "val": 2, "test": 2}, "views": 3, "res": 32},
    )  # fmt: skip


def _trainer(tmp_path, max_steps):
    ckpt = L.pytorch.callbacks.ModelCheckpoint(dirpath=tmp_path / "ckpt", save_last=True)
    return L.Trainer(
        accelerator="cpu", max_steps=max_steps, limit_val_batches=1, logger=False, enable_progress_bar=False,
        enable_model_summary=False, default_root_dir=tmp_path, callbacks=[ckpt],
    )  # fmt: skip


def test_fit_saves_a_checkpoint_that_reloads_and_resumes(tmp_path):
    module, data = task(teacher_sem_dim=64), _synthetic(tmp_path)  # the synthetic teacher is 64-d
    trainer = _trainer(tmp_path, max_steps=2)
    trainer.fit(module, datamodule=data)
    metrics = trainer.callback_metrics
    for key in ("train/loss/total", "train/loss/l1", "train/loss/sem", "train/psnr", "val/loss/total", "val/psnr"):
        assert key in metrics and torch.isfinite(metrics[key]), key
    last = tmp_path / "ckpt" / "last.ckpt"
    assert last.is_file()
    reloaded = load_unisplat(str(last))
    for (name, p), q in zip(module.model.state_dict().items(), reloaded.state_dict().values()):
        assert torch.equal(p, q), name
    assert reloaded.config == module.model.config and reloaded.gaussian_grid == TINY_GRID
    again = PretrainTask.load_from_checkpoint(
        str(last), model=tiny_model(seed=1, teacher_sem_dim=64), objective=UniSplatObjective(lambda_lpips=0.0)
    )
    assert again.hparams.total_steps == 10
    assert all(torch.equal(p, q) for p, q in zip(again.model.parameters(), module.model.parameters()))

    resumed = task(teacher_sem_dim=64)
    trainer2 = _trainer(tmp_path, max_steps=4)
    trainer2.fit(resumed, datamodule=data, ckpt_path=str(last))
    assert trainer2.global_step == 4
    assert trainer2.optimizers[0].state  # AdamW moments came back with the checkpoint
    moved = any(not torch.equal(p, q) for p, q in zip(resumed.model.parameters(), reloaded.parameters()))
    assert moved


def test_tiny_config_parses_and_builds_the_design_tiny_model():
    from lightning.pytorch.cli import LightningCLI

    import unisplat.data.datamodule  # noqa: F401 - short class names in the YAML

    cli = LightningCLI(
        model_class=None, datamodule_class=None, subclass_mode_model=True, subclass_mode_data=True,
        args=["--config", str(CONFIG), "--trainer.logger=false"], run=False, auto_configure_optimizers=False,
        save_config_kwargs={"overwrite": True},
    )  # fmt: skip
    model = cli.model
    assert isinstance(model, PretrainTask)
    net = model.model
    assert net.image_size == (32, 32) and net.patch_size == 4 and net.gaussian_grid == (8, 8)
    assert 96 <= net.encoder.embed_dim <= 128 and len(net.encoder.blocks.blocks) == 4
    assert len(net.decoder.blocks.blocks) == 2
    assert net.gaussian_sem.children_per_parent == 4 and net.gaussian_app.children_per_parent == 4
    assert model.objective.weights["lpips"] == 0.0
    assert cli.datamodule.batch_size == 4 and cli.datamodule.n_context == 2
