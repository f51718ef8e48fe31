"""NVS, OVSS and pose fine-tuning the way a user runs them: ``unisplat fit`` of the real tiny config (loggers,
checkpointing and the Rerun task view) from a pretraining checkpoint, the checkpoint reloading without it,
``unisplat test`` writing results.json / results.md, and the recording read back."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from unisplat.cli import main, make_cli
from unisplat.models.unisplat import UniSplat
from unisplat.tasks.downstream import NVSTask, OVSSTask, PoseTask
from unisplat.viz.recording import archetypes, read_recording

CONFIGS = Path(__file__).resolve().parents[2] / "configs" / "downstream"
TASKS = {"nvs": NVSTask, "ovss": OVSSTask, "pose": PoseTask}


def _args(tmp_path: Path, config: str) -> list[str]:
    synthetic = '{"scenes_per_split": {"train": 2, "val": 1, "test": 2}, "views": 3, "res": 64}'
    return [
        "--config", str(CONFIGS / config),
        f"--trainer.default_root_dir={tmp_path / 'run'}", f"--trainer.logger.init_args.save_dir={tmp_path / 'logs'}",
        "--trainer.max_steps=2", "--trainer.limit_val_batches=0",
        f"--data.root={tmp_path.parent / 'synth'}", f"--data.synthetic={synthetic}", "--data.batch_size=1",
        "--data.batches_per_epoch=2", "--model.total_steps=2", "--model.print_results=false",
    ]  # fmt: skip


@pytest.fixture(scope="module")
def pretrained(tmp_path_factory) -> Path:
    """A pretraining-format checkpoint of the tiny config's network (random weights, seed 3)."""
    root = tmp_path_factory.mktemp("downstream_model")
    with torch.device("cpu"):
        cli = make_cli(_args(root / "x", "nvs_tiny.yaml"), run=False)
    config = cli.model.backbone.model.config
    torch.manual_seed(3)
    model = UniSplat.from_config(config)
    state = {f"model.{k}": t for k, t in model.state_dict().items()}
    torch.save({"state_dict": state, "hyper_parameters": {"model_config": config}}, root / "pre.ckpt")
    return root / "pre.ckpt"


@pytest.mark.parametrize(
    "name", ["nvs", pytest.param("ovss", marks=pytest.mark.slow), pytest.param("pose", marks=pytest.mark.slow)]
)  # the default suite runs NVS (the render path); OVSS and pose the same way under -m slow
def test_fit_from_pretraining_reload_test_and_the_task_view(name, pretrained, tmp_path):
    tmp_path = pretrained.parent / name
    config = f"{name}_tiny.yaml"
    main(["fit", *_args(tmp_path, config), f"--model.pretrained={pretrained}"])
    last = next((tmp_path / "logs").rglob("last.ckpt"))
    task = TASKS[name].load_downstream(str(last))
    assert task.hparams.pretrained == str(pretrained)
    weights = torch.load(last, map_location="cpu", weights_only=True)["state_dict"]
    assert not any(".lpips_net." in k for k in weights)
    for key, t in task.state_dict().items():
        assert torch.equal(t, weights[key]), key
    source = torch.load(pretrained, map_location="cpu", weights_only=True)["state_dict"]
    for key, t in task.backbone.model.encoder.state_dict().items():  # frozen: still the pretrained encoder
        assert torch.equal(t, source[f"model.encoder.{key}"]), key
    heads = task.backbone.heads
    assert any(
        not torch.equal(t, source[f"model.{h}.{k}"]) for h in heads for k, t in getattr(task.backbone.model, h).state_dict().items()
    )  # fmt: skip

    recording = read_recording(next((tmp_path / "logs").rglob("task_view.rrd")))
    if name == "nvs":
        assert "Image" in archetypes(recording["task/prediction/2/rgb"])
        assert "Image" in archetypes(recording["task/target/2/rgb"])
    elif name == "ovss":
        assert "SegmentationImage" in archetypes(recording["task/prediction/0/label"])
        assert "SegmentationImage" in archetypes(recording["task/target/2/label"])
    else:
        for which in ("final", "coarse", "gt"):
            assert {"Pinhole", "Transform3D"} <= archetypes(recording[f"world/cams/{which}/1"])

    pretrained_copy = pretrained.with_suffix(".moved")
    pretrained.rename(pretrained_copy)  # testing needs only the downstream checkpoint
    try:
        main(["test", *_args(tmp_path, config), f"--ckpt_path={last}", f"--model.results_dir={tmp_path / 'res'}"])
    finally:
        pretrained_copy.rename(pretrained)
    results = json.loads((tmp_path / "res" / "results.json").read_text())
    markdown = (tmp_path / "res" / "results.md").read_text()
    assert results["schema"] == "unisplat-downstream-results-v1" and results["checkpoint"] == str(last)
    if name == "nvs":
        assert results["target"]["nvs"]["count"] == 2 and 0 < results["target"]["nvs"]["psnr"] < 60
        assert sum(g["count"] for g in results["target"]["nvs_by_overlap"].values()) == 2
        assert "Novel view synthesis by overlap" in markdown
    elif name == "ovss":
        for view in ("source", "target"):
            assert 0 <= results[view]["ovss"]["miou"] <= 1 and 0 <= results[view]["ovss"]["macc"] <= 1
        assert results["source"]["ovss"]["pixels"] == 2 * 2 * 32 * 32  # 2 scenes × 2 views at the config's 32²
    else:
        assert results["pose"]["C_final"]["overall"]["count"] == 2
        assert 0 <= results["pose"]["C_final"]["overall"]["auc20"] <= 1
        assert "Relative pose AUC" in markdown or "Tables 3 / A3" in markdown
