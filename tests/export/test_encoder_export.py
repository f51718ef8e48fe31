"""Encoder export: the exported encoder equals the one inside the model, loads in a fresh process without
Lightning / webdataset / Rerun, follows the SPA / VC-1 input convention and rejects bad input clearly."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
import torch.nn.functional as F

import unisplat
from unisplat.export.command import export_encoder, main as export_main
from unisplat.export.encoder import PolicyEncoder, encoder_config, load_encoder
from unisplat.models.encoder import MultiViewEncoder

from models.tiny import tiny_model

SRC = Path(__file__).resolve().parents[2] / "src"


def pretrain_checkpoint(path: Path, seed: int = 0):
    """A checkpoint in the layout a PretrainTask writes (``model.`` weights + ``model_config``)."""
    model = tiny_model(seed).eval()
    state = {f"model.{k}": t for k, t in model.state_dict().items()}
    torch.save({"state_dict": state, "hyper_parameters": {"model_config": dict(model.config)}}, path)
    return model


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    root = tmp_path_factory.mktemp("export")
    model = pretrain_checkpoint(root / "pre.ckpt")
    out = export_encoder(root / "pre.ckpt", root / "enc")
    return model, out


def test_exported_encoder_gives_the_in_model_encoder_outputs(exported):
    model, out = exported
    encoder = unisplat.load_encoder(out)
    assert isinstance(encoder, PolicyEncoder) and not any(p.requires_grad for p in encoder.parameters())
    images = torch.rand(3, 2, 3, 32, 32, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        ref = model.encoder(images)
        pooled = encoder(images)
        tokens, fmap = encoder.forward_features(images)
        single = encoder(images[:, 0])
        single_tokens, single_map = encoder.forward_features(images[:, 0])
        ref_single = model.encoder(images[:, :1])
    assert pooled.shape == (3, 96) and tokens.shape == (3, 2, 16, 96) and fmap.shape == (3, 2, 96, 4, 4)
    torch.testing.assert_close(pooled, ref.pooled(), atol=1e-6, rtol=0)
    torch.testing.assert_close(tokens, ref.patches, atol=1e-6, rtol=0)
    assert torch.equal(fmap[:, 1, :, 2, 3], tokens[:, 1, 2 * 4 + 3])  # row-major patch grid
    assert single.shape == (3, 96) and single_tokens.shape == (3, 16, 96) and single_map.shape == (3, 96, 4, 4)
    torch.testing.assert_close(single, ref_single.pooled(), atol=1e-6, rtol=0)
    torch.testing.assert_close(single_tokens, ref_single.patches[:, 0], atol=1e-6, rtol=0)


def test_images_are_resized_inside_and_the_config_describes_the_convention(exported):
    model, out = exported
    encoder = load_encoder(out)
    big = torch.rand(2, 3, 48, 40)
    with torch.no_grad():
        want = model.encoder(F.interpolate(big, size=(32, 32), mode="bilinear", antialias=True)[:, None]).pooled()
        torch.testing.assert_close(encoder(big), want, atol=1e-6, rtol=0)
    config = json.loads((out / "encoder.json").read_text())
    assert config["input"]["size"] == [32, 32] and config["output"]["embed_dim"] == 96
    assert config["encoder"] == encoder_config(model.encoder) and config["source"]["kind"] == "pretrain"
    rebuilt = MultiViewEncoder(**config["encoder"])
    assert sum(p.numel() for p in rebuilt.parameters()) == sum(p.numel() for p in model.encoder.parameters())


@pytest.mark.parametrize(
    "images, message",
    [
        (torch.rand(2, 32, 32, 3), r"\[B, 3, H, W\]"),
        (torch.rand(2, 1, 32, 32), r"\[B, 3, H, W\]"),
        (torch.rand(32, 32), r"\[B, 3, H, W\]"),
        (torch.randint(0, 255, (2, 3, 32, 32), dtype=torch.uint8), "divide uint8 images by 255"),
        (torch.rand(2, 3, 32, 32) * 255, r"in \[0, 1\]"),
        (torch.rand(2, 3, 32, 32) - 0.5, r"in \[0, 1\]"),
    ],
)
def test_wrong_shape_or_range_is_rejected_clearly(exported, images, message):
    encoder = load_encoder(exported[1])
    with pytest.raises(ValueError, match=message):
        encoder(images)


def test_load_encoder_in_a_fresh_process_imports_no_lightning_webdataset_or_rerun(exported):
    code = (
        "import sys, torch, unisplat\n"
        f"enc = unisplat.load_encoder({str(exported[1])!r})\n"
        "print(tuple(enc(torch.rand(1, 3, 32, 32)).shape))\n"
        "bad = sorted(m for m in sys.modules if m.split('.')[0] in ('lightning', 'pytorch_lightning', 'webdataset', 'rerun'))\n"
        "print('heavy:', bad)\n"
    )
    env = {**os.environ, "PYTHONPATH": str(SRC)}
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120)
    assert done.returncode == 0, done.stderr
    assert "(1, 96)" in done.stdout and "heavy: []" in done.stdout, done.stdout


def test_export_command_and_errors_name_the_file(tmp_path, capsys):
    pretrain_checkpoint(tmp_path / "pre.ckpt")
    export_main([str(tmp_path / "pre.ckpt"), "--out", str(tmp_path / "enc")])
    assert "load_encoder" in capsys.readouterr().out
    assert (tmp_path / "enc" / "encoder.safetensors").is_file()
    torch.save({"state_dict": {}, "hyper_parameters": {}}, tmp_path / "other.ckpt")
    with pytest.raises(ValueError, match="other.ckpt.*neither a UniSplat pretraining checkpoint"):
        export_encoder(tmp_path / "other.ckpt", tmp_path / "x")
    (tmp_path / "junk.ckpt").write_text("not a checkpoint")
    with pytest.raises(ValueError, match="junk.ckpt.*not a loadable torch checkpoint"):
        export_encoder(tmp_path / "junk.ckpt", tmp_path / "x")
    with pytest.raises(FileNotFoundError, match="encoder.json"):
        load_encoder(tmp_path)
    (tmp_path / "enc" / "encoder.json").write_text(json.dumps({"format": "something-else"}))
    with pytest.raises(ValueError, match="'format' must be 'unisplat-encoder-v1'"):
        load_encoder(tmp_path / "enc")
