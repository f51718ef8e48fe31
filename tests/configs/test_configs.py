"""Every YAML in configs/ parses and instantiates offline (paper sizes on the meta device)."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from unisplat.cli import make_cli

CONFIGS = Path(__file__).resolve().parents[2] / "configs"
TINY = CONFIGS / "pretrain" / "tiny.yaml"
# Configs for GPU clusters: instantiate their modules on `meta`, with a CPU trainer in place of theirs.
CPU_TRAINER = ["--trainer.accelerator=cpu", "--trainer.devices=1", "--trainer.strategy=auto",
               "--trainer.precision=32-true", "--trainer.num_nodes=1"]


def _full_configs() -> list[Path]:
    return sorted(p for p in CONFIGS.rglob("*.yaml") if "ablations" not in p.parts)


def _ablations() -> list[Path]:
    return sorted((CONFIGS / "ablations").rglob("*.yaml"))


def _instantiate(configs: list[Path], extra: list[str] = ()):
    args = [a for c in configs for a in ("--config", str(c))] + list(extra)
    text = configs[-1].read_text()
    on_gpu = "accelerator: gpu" in "".join(c.read_text() for c in configs)
    if on_gpu:
        args += CPU_TRAINER
    device = torch.device("meta") if on_gpu or "vit_large" in text or "vit_small" in text else torch.device("cpu")
    with device:
        return make_cli(args, run=False)


@pytest.mark.parametrize("path", _full_configs(), ids=lambda p: str(p.relative_to(CONFIGS)))
def test_every_config_instantiates(path, tmp_path):
    cli = _instantiate([path], [f"--trainer.default_root_dir={tmp_path}"])
    assert cli.model is not None and cli.datamodule is not None and cli.trainer is not None


@pytest.fixture(scope="module")
def base(tmp_path_factory):
    return _instantiate([TINY], [f"--trainer.default_root_dir={tmp_path_factory.mktemp('base')}"])


@pytest.mark.parametrize("path", _ablations(), ids=lambda p: str(p.relative_to(CONFIGS)))
def test_every_ablation_overrides_the_tiny_config(path, base, tmp_path):
    cli = _instantiate([TINY, path], [f"--trainer.default_root_dir={tmp_path}"])
    changed = {k for k in cli.model.model.config if cli.model.model.config[k] != base.model.model.config[k]}
    objective = {k: v for k, v in vars(cli.model.objective).items() if not k.startswith("_")}
    objective_base = {k: v for k, v in vars(base.model.objective).items() if not k.startswith("_")}
    data_changed = cli.datamodule.n_context != base.datamodule.n_context
    assert changed or objective != objective_base or data_changed or path.stem in ("full", "random50_geo50"), (
        f"{path} changes nothing in the tiny config"
    )


def test_paper_config_is_the_paper_model():
    cli = _instantiate([CONFIGS / "pretrain" / "paper_vitl.yaml"])
    model = cli.model.model
    assert next(model.parameters()).device.type == "meta"
    n = sum(p.numel() for p in model.encoder.parameters())
    assert 290e6 < n < 320e6, n  # ViT-L/16 encoder
    cfg = model.config
    assert cfg["gaussian_grid"] == [16, 16] or tuple(cfg["gaussian_grid"]) == (16, 16)
    assert (cfg["sem_children"], cfg["app_children"]) == (10, 10)
    assert (cfg["enc_mask_ratio"], cfg["dec_mask_ratio"]) == (0.5, 0.5)
    assert cli.model.hparams.lr == 1e-4 and cli.model.objective.weights["lpips"] == 0.05
    assert cli.datamodule.n_context == 2 and cli.datamodule.n_context_max == 8
