"""Every YAML in configs/ parses and instantiates offline (paper sizes on the meta device)."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
import yaml

from unisplat.cli import make_cli

CONFIGS = Path(__file__).resolve().parents[2] / "configs"
TINY = CONFIGS / "pretrain" / "tiny.yaml"
FULL = CONFIGS / "ablations" / "table5" / "full.yaml"  # the base of the Table 5 grid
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


def _grid_base(path: Path) -> list[Path]:
    """The base configs a grid stacks ``path`` on (README): Table 5's rows remove one part from the full method."""
    return [TINY, FULL] if path.parent == FULL.parent else [TINY]


@pytest.fixture(scope="module")
def bases(tmp_path_factory):
    """The instantiated grid bases, by their config list."""
    cache = {}

    def get(configs: list[Path]):
        key = tuple(configs)
        if key not in cache:
            cache[key] = _instantiate(configs, [f"--trainer.default_root_dir={tmp_path_factory.mktemp('base')}"])
        return cache[key]

    return get


def _flat(tree, prefix=""):
    """A nested config tree as {dotted.key: leaf}."""
    if isinstance(tree, dict):
        return {k: v for key, sub in tree.items() for k, v in _flat(sub, f"{prefix}{key}.").items()}
    return {prefix[:-1]: tree}


def _leaves(node, prefix=""):
    if isinstance(node, dict):
        for key, sub in node.items():
            yield from _leaves(sub, f"{prefix}{key}.")
    else:
        yield prefix[:-1]


@pytest.mark.parametrize("path", _ablations(), ids=lambda p: str(p.relative_to(CONFIGS)))
def test_every_ablation_overrides_its_grid_base(path, bases, tmp_path):
    assert "class_path" not in path.read_text(), f"{path} changes a class_path (that drops earlier init_args)"
    base = bases(_grid_base(path))
    cli = _instantiate([*_grid_base(path), path], [f"--trainer.default_root_dir={tmp_path}"])
    changed = {k for k, v in _flat(cli.model.model.config).items() if _flat(base.model.model.config).get(k) != v}
    objective = {k: v for k, v in vars(cli.model.objective).items() if not k.startswith("_")}
    objective_base = {k: v for k, v in vars(base.model.objective).items() if not k.startswith("_")}
    data_changed = cli.datamodule.n_context != base.datamodule.n_context
    assert changed or objective != objective_base or data_changed or path.stem == "full", (
        f"{path} changes nothing in its grid base {_grid_base(path)}"
    )
    # what changed in the model's tree is what the override names (and nothing else)
    named = {k.removeprefix("model.init_args.model.") for k in _leaves(yaml.safe_load(path.read_text()))}
    assert changed <= named, f"{path}: the model changed at {sorted(changed - named)}, not named by the override"


# Table 5's loss rows: the terms the paper's row removes (every member of the group), on the grid's base
TABLE5_REMOVED = {"wo_recalib": ("recalib_geo", "recalib_sem", "recalib_depth"), "wo_sem": ("sem",),
                  "wo_geo": ("pose", "point"), "wo_self_sup": ("rgb", "lpips")}  # fmt: skip


@pytest.mark.parametrize("row", sorted(TABLE5_REMOVED))
def test_table5_loss_rows_remove_every_term_of_their_group_on_the_grid_base(row, bases, tmp_path):
    """On tiny + full (the grid), 'w/o L_recalib' trains no recalibration term at all, and so on."""
    path = FULL.parent / f"{row}.yaml"
    base = bases(_grid_base(path))
    cli = _instantiate([*_grid_base(path), path], [f"--trainer.default_root_dir={tmp_path}"])
    removed = TABLE5_REMOVED[row]
    assert all(base.model.objective.active[t] or base.model.objective.weights[t] == 0 for t in removed)
    assert not any(cli.model.objective.active[t] for t in removed), {t: cli.model.objective.active[t] for t in removed}
    kept = {t: on for t, on in base.model.objective.active.items() if t not in removed}
    assert {t: cli.model.objective.active[t] for t in kept} == kept  # and nothing else


def test_paper_config_is_the_paper_model():
    cli = _instantiate([CONFIGS / "pretrain" / "paper_vitl.yaml"])
    model = cli.model.model
    assert next(model.parameters()).device.type == "meta"
    n = sum(p.numel() for p in model.encoder.parameters())
    assert 290e6 < n < 320e6, n  # ViT-L/16 encoder
    assert model.gaussian_grid == (16, 16)
    assert (model.gaussian_sem.children_per_parent, model.gaussian_app.children_per_parent) == (10, 10)
    assert (model.enc_mask_ratio, model.dec_mask_ratio) == (0.5, 0.5)
    assert cli.model.hparams.lr == 1e-4 and cli.model.objective.weights["lpips"] == 0.05
    assert cli.datamodule.n_context == 2 and cli.datamodule.n_context_max == 8


def test_paper_data_mix_config_keeps_the_paper_model_objective_and_trainer():
    """paper_scannet_mix.yaml is paper_vitl.yaml with its data mixed (its header says so): the model section,
    the objective and the trainer (but its run directory) are the same YAML, so a change to one must reach both."""
    vitl = yaml.safe_load((CONFIGS / "pretrain" / "paper_vitl.yaml").read_text())
    mix = yaml.safe_load((CONFIGS / "pretrain" / "paper_scannet_mix.yaml").read_text())
    assert mix["model"] == vitl["model"]
    assert mix["seed_everything"] == vitl["seed_everything"]
    run_dir = ("default_root_dir", "logger")
    assert {k: v for k, v in mix["trainer"].items() if k not in run_dir} == {
        k: v for k, v in vitl["trainer"].items() if k not in run_dir}
    assert mix["trainer"]["logger"]["class_path"] == vitl["trainer"]["logger"]["class_path"]
    other = {k: v for k, v in mix["data"]["init_args"].items() if k not in ("root", "train_mix")}
    assert other == {k: v for k, v in vitl["data"]["init_args"].items() if k not in ("root", "train_mix")}
    assert set(mix["data"]["init_args"]["train_mix"]) == {"data/scannet", "data/scannetpp"}


def test_yaml_picks_the_renderer_and_its_settings(tmp_path):
    override = tmp_path / "renderer.yaml"
    override.write_text(yaml.safe_dump({"model": {"init_args": {"model": {"init_args": {"renderer": {
        "class_path": "unisplat.render.SplatRenderer",
        "init_args": {"settings": {"eps2d": 0.1, "rasterize_mode": "antialiased"}}}}}}}}))
    cli = _instantiate([TINY, override], [f"--trainer.default_root_dir={tmp_path}"])
    settings = cli.model.model.renderer.settings
    assert (settings.eps2d, settings.rasterize_mode, settings.backend) == (0.1, "antialiased", "torch")
    tree = cli.model.model.config["init_args"]["renderer"]["init_args"]["settings"]["init_args"]
    assert tree["eps2d"] == 0.1  # the checkpoint's tree rebuilds the same renderer
