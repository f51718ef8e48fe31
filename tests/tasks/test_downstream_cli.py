"""Downstream tasks the way a user runs them: ``unisplat fit`` of the real config (loggers, callbacks) from a
pretraining checkpoint, ``unisplat test`` writing results.json / results.md, the checkpoint reloading, and
``unisplat export`` of the fine-tuned encoder."""

from __future__ import annotations

import json
from pathlib import Path

import torch

from unisplat.cli import main, make_cli
from unisplat.export.encoder import load_encoder
from unisplat.models.unisplat import UniSplat
from unisplat.tasks.downstream import DepthTask

CONFIGS = Path(__file__).resolve().parents[2] / "configs" / "downstream"


def _args(tmp_path: Path, config: str) -> list[str]:
    synthetic = '{"scenes_per_split": {"train": 2, "val": 1, "test": 2}, "views": 3, "res": 64}'
    return [
        "--config", str(CONFIGS / config),
        f"--trainer.default_root_dir={tmp_path / 'run'}", f"--trainer.logger.init_args.save_dir={tmp_path / 'logs'}",
        "--trainer.max_steps=2",
        f"--data.root={tmp_path / 'synth'}", f"--data.synthetic={synthetic}", "--data.batch_size=1",
        "--data.batches_per_epoch=2", "--model.total_steps=2", "--model.print_results=false",
    ]  # fmt: skip


def test_fit_from_a_pretraining_checkpoint_test_reload_and_export(tmp_path, capsys):
    with torch.device("cpu"):
        cli = make_cli(_args(tmp_path, "depth_tiny.yaml"), run=False)
    config = cli.model.backbone.model.config
    torch.manual_seed(3)
    pretrained = UniSplat.from_config(config)
    state = {f"model.{k}": t for k, t in pretrained.state_dict().items()}
    torch.save({"state_dict": state, "hyper_parameters": {"model_config": config}}, tmp_path / "pre.ckpt")

    main(["fit", *_args(tmp_path, "depth_tiny.yaml"), f"--model.pretrained={tmp_path / 'pre.ckpt'}"])
    last = next((tmp_path / "logs").rglob("last.ckpt"))
    summary = capsys.readouterr().out
    assert f"unisplat test --config {CONFIGS / 'depth_tiny.yaml'} --ckpt_path {last}" in summary, summary
    (tmp_path / "pre.ckpt").unlink()  # reloading and testing need only the downstream checkpoint
    task = DepthTask.load_downstream(str(last))
    assert task.hparams.pretrained == str(tmp_path / "pre.ckpt") and task.hparams.freeze == "encoder"
    weights = torch.load(last, map_location="cpu", weights_only=True)["state_dict"]
    for name, t in task.state_dict().items():
        assert torch.equal(t, weights[name]), name
    for name, t in pretrained.encoder.state_dict().items():  # the frozen encoder is the pretrained one
        assert torch.equal(task.backbone.model.encoder.state_dict()[name], t), name
    assert any(not torch.equal(t, pretrained.decoder.state_dict()[n]) for n, t in task.backbone.model.decoder.state_dict().items())

    main(["test", *_args(tmp_path, "depth_tiny.yaml"), f"--ckpt_path={last}", f"--model.results_dir={tmp_path / 'res'}"])
    results = json.loads((tmp_path / "res" / "results.json").read_text())
    assert results["schema"] == "unisplat-downstream-results-v1" and results["checkpoint"] == str(last)
    assert results["pretrained"] == str(tmp_path / "pre.ckpt")
    assert results["protocol"]["freeze"] == "encoder" and results["num_images"] == 4  # 2 test scenes x 2 context views
    for align in ("median", "none"):
        assert 0 <= results["source"]["depth"][align]["rel"] and 0 <= results["source"]["depth"][align]["tau"] <= 100
    markdown = (tmp_path / "res" / "results.md").read_text()
    assert "Source View DE rel" in markdown and "(median-aligned)" in markdown and "(unaligned)" in markdown

    main(["export", str(last), "--out", str(tmp_path / "enc")])
    encoder = load_encoder(tmp_path / "enc")
    images = torch.rand(1, 2, 3, 32, 32)  # the size it was trained at (other sizes are resized to it first)
    with torch.no_grad():
        torch.testing.assert_close(encoder(images), task.backbone.model.encoder(images).pooled(), atol=1e-6, rtol=0)
