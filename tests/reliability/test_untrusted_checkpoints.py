"""A checkpoint carrying a malicious pickle is refused — and does nothing — on every CLI path that reads one."""

from __future__ import annotations

import pytest
import torch

from unisplat.cli import main
from unisplat.models.unisplat import load_unisplat
from unisplat.safeload import UnsafeFileError

from reliability.conftest import SMALL, TINY, eval_args, fit_args
from reliability.test_safeload import CreatesAFile


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A checkpoint in PretrainTask's layout (hyper_parameters.model_config + model.* weights) of the small model."""
    from unisplat.grid import merged_config
    from unisplat.models.unisplat import UniSplat

    config = merged_config([TINY, SMALL])["model"]["init_args"]["model"]  # the nested YAML merge LightningCLI does
    model = UniSplat.from_config(config)
    path = tmp_path_factory.mktemp("trained") / "last.ckpt"
    state = {f"model.{k}": t for k, t in model.state_dict().items()}
    torch.save({"epoch": 0, "global_step": 2, "state_dict": state, "hyper_parameters": {"model_config": model.config}}, path)
    return path


def _poisoned(trained, tmp_path):
    """The checkpoint with one object in its hyper-parameters whose unpickling creates a file."""
    marker = tmp_path / "pwned"
    ckpt = torch.load(trained, weights_only=True)
    ckpt["hyper_parameters"]["note"] = CreatesAFile(marker)
    path = tmp_path / "downloaded.ckpt"
    torch.save(ckpt, path)
    return path, marker


@pytest.mark.slow
def test_a_checkpoint_unisplat_fit_writes_needs_no_unsafe_unpickling(tmp_path, small_data):
    from unisplat.safeload import unsafe_globals

    main(fit_args(tmp_path, small_data, "--trainer.max_steps=2"))
    (last,) = tmp_path.rglob("last.ckpt")
    assert unsafe_globals(last) == []
    assert load_unisplat(str(last)).config["image_size"] == [32, 32]


def test_unisplat_test_refuses_a_malicious_model_checkpoint(trained, small_data, tmp_path):
    path, marker = _poisoned(trained, tmp_path)
    with pytest.raises(UnsafeFileError) as err:
        main(eval_args(small_data, tmp_path / "eval", path))
    assert str(path) in str(err.value) and "--model.init_args.trust_checkpoint=true" in str(err.value)
    assert "io.open" in str(err.value)
    assert not marker.exists()


def test_fit_ckpt_path_refuses_a_malicious_resume_checkpoint(trained, small_data, tmp_path):
    path, marker = _poisoned(trained, tmp_path)
    with pytest.raises(UnsafeFileError) as err:
        main(fit_args(tmp_path / "run", small_data, f"--ckpt_path={path}"))
    assert str(path) in str(err.value) and "--weights_only=false" in str(err.value)
    assert not marker.exists()
    assert not list((tmp_path / "run").rglob("*.ckpt"))  # refused before the first step


def test_load_unisplat_trusts_only_when_told(trained, tmp_path):
    path, marker = _poisoned(trained, tmp_path)
    with pytest.raises(UnsafeFileError, match="pass trust=True to load_unisplat"):
        load_unisplat(str(path))
    assert not marker.exists()
    model = load_unisplat(str(path), trust=True)
    assert marker.exists() and model.config["init_args"]["image_size"] == [32, 32]
