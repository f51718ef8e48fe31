"""Bad configuration fails before any work starts, with an error naming the argument (the real CLI)."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from unisplat.cli import main

from reliability.conftest import ROOT, eval_args, fit_args
from reliability.test_untrusted_checkpoints import trained  # noqa: F401 - the PretrainTask-layout checkpoint fixture

DOWNSTREAM = ROOT / "configs" / "downstream" / "depth_tiny.yaml"


def _fails_before_training(tmp_path: Path, data: Path, *overrides: str, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        main(fit_args(tmp_path / "run", data, *overrides))
    assert not list((tmp_path / "run").rglob("*.ckpt")) and not list((tmp_path / "run").rglob("metrics.csv"))


@pytest.mark.parametrize(
    "override, match",
    [
        ("--model.init_args.model.init_args.enc_mask_ratio=1.0", r"UniSplat.enc_mask_ratio must be in \[0, 1\), got 1.0"),
        ("--model.init_args.model.init_args.dec_mask_ratio=-0.1", r"UniSplat.dec_mask_ratio must be in \[0, 1\), got -0.1"),
        ("--model.init_args.model.init_args.encoder.init_args.gaussian_grid=[3, 3]", r"UniSplat.gaussian_grid \[3, 3\] must divide the patch grid \[4, 4\]"),
    ],
)
def test_model_settings_that_cannot_work_fail_before_training(tmp_path, small_data, override, match):
    _fails_before_training(tmp_path, small_data, override, match=match)


def test_a_model_image_size_unlike_the_datamodule_s_fails(tmp_path, small_data):
    _fails_before_training(
        tmp_path, small_data, "--model.init_args.model.init_args.image_size=[64, 64]",
        "--model.init_args.model.init_args.encoder.init_args.gaussian_grid=[8, 8]",
        match=r"UniSplat.image_size \[64, 64\] differs from the DataModule's image_size \[32, 32\]",
    )  # fmt: skip


def test_a_model_image_size_unlike_the_shards_native_size_fails_when_the_datamodule_s_is_null(tmp_path, small_data):
    _fails_before_training(
        tmp_path, small_data, "--data.init_args.image_size=null", "--model.init_args.model.init_args.image_size=[64, 64]",
        "--model.init_args.model.init_args.encoder.init_args.gaussian_grid=[8, 8]",
        match=r"UniSplat.image_size \[64, 64\] differs from the shards' native size \[32, 32\] \(.*train/index.json",
    )  # fmt: skip


def test_an_eval_text_encoder_unlike_the_checkpoint_s_width_fails(tmp_path, small_data, trained):  # noqa: F811
    ckpt = torch.load(trained, weights_only=True)
    config = ckpt["hyper_parameters"]["model_config"]["init_args"]
    assert config["teacher_sem_dim"] == 64  # the builtin encoder is 64-d here
    config["teacher_sem_dim"] = 16
    from unisplat.models.unisplat import UniSplat

    net = UniSplat.from_config(ckpt["hyper_parameters"]["model_config"])
    ckpt["state_dict"] = {f"model.{k}": t for k, t in net.state_dict().items()}
    torch.save(ckpt, tmp_path / "sem16.ckpt")
    with pytest.raises(ValueError, match="expands semantics to 16 dims"):
        main(eval_args(small_data, tmp_path / "eval", tmp_path / "sem16.ckpt"))


def test_a_downstream_pretrained_file_that_is_no_pretraining_checkpoint_fails(tmp_path):
    not_pretraining = tmp_path / "other.ckpt"
    torch.save({"state_dict": {"head.weight": torch.zeros(2)}, "hyper_parameters": {"lr": 1.0}}, not_pretraining)
    synthetic = '{"scenes_per_split": {"train": 2, "val": 1, "test": 2}, "views": 3, "res": 64}'
    with pytest.raises(Exception, match="pretrained") as err:
        main([
            "fit", "--config", str(DOWNSTREAM), f"--trainer.default_root_dir={tmp_path / 'run'}",
            f"--trainer.logger.init_args.save_dir={tmp_path / 'logs'}", "--trainer.max_steps=1",
            f"--data.root={tmp_path / 'synth'}", f"--data.synthetic={synthetic}", "--data.batch_size=1",
            f"--model.pretrained={not_pretraining}",
        ])  # fmt: skip
    assert str(not_pretraining) in str(err.value)
    assert list(tmp_path.rglob("*.ckpt")) == [not_pretraining]  # no training step ran
