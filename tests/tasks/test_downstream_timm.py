"""A timm ViT from local weights as the comparison backbone of the same probe (skipped without timm)."""

from __future__ import annotations

import functools

import pytest
import torch

timm = pytest.importorskip("timm")

from unisplat.tasks.downstream import DepthLoss, DepthTask, LinearDepthHead  # noqa: E402
from unisplat.tasks.downstream.timm_backbone import TimmBackbone  # noqa: E402

from models.tiny import tiny_batch  # noqa: E402

ARCH = "vit_tiny_patch16_224"


def test_local_timm_weights_load_and_the_probe_reads_their_patch_tokens(tmp_path):
    from safetensors.torch import save_file

    torch.manual_seed(0)
    reference = timm.create_model(ARCH, pretrained=False, num_classes=10, img_size=224)  # a checkpoint at 224²
    save_file({k: t.contiguous() for k, t in reference.state_dict().items()}, str(tmp_path / "vit.safetensors"))
    backbone = TimmBackbone(ARCH, weights=str(tmp_path / "vit.safetensors"), layers=[5, -1], image_size=(32, 32))
    assert torch.equal(backbone.model.blocks[3].attn.qkv.weight, reference.blocks[3].attn.qkv.weight)
    images = tiny_batch(b=1).images  # [1, 2, 3, 32, 32]
    with torch.no_grad():
        feats = backbone(images)
        x = (images[0] - backbone.pixel_mean) / backbone.pixel_std
        want = backbone.model.forward_features(x)[:, backbone.model.num_prefix_tokens :]
    assert feats.grid_hw == (2, 2) and [tuple(f.shape) for f in feats.layers] == [(1, 2, 4, 192), (1, 2, 4, 192)]
    torch.testing.assert_close(feats.layers[1][0], want)

    probe = DepthTask(backbone, functools.partial(LinearDepthHead, init_depth=2.5), DepthLoss(lambda_grad=0),
                      lr=5e-2, warmup_steps=0, total_steps=10)  # fmt: skip
    probe.setup("fit")
    assert {id(p) for g in probe.parameter_groups() for p in g["params"]} == {id(p) for p in probe.head.parameters()}
    batch = tiny_batch(b=1)
    loss, _ = probe.loss(probe(batch.images), batch)
    loss.backward()
    assert all(p.grad is None for p in backbone.parameters()) and probe.head.linear.weight.grad is not None


def test_timm_backbone_errors_name_the_problem(tmp_path):
    torch.save({"model": {"nothing.weight": torch.zeros(1)}}, tmp_path / "bad.pth")
    with pytest.raises(ValueError, match="bad.pth.*does not fit 'vit_tiny_patch16_224'"):
        TimmBackbone(ARCH, weights=str(tmp_path / "bad.pth"), image_size=(32, 32))
    backbone = TimmBackbone(ARCH, image_size=(32, 32))
    with pytest.raises(ValueError, match="DepthTask: pretrained=.*backbone.weights"):
        DepthTask(backbone, LinearDepthHead, DepthLoss(), pretrained=str(tmp_path / "x.ckpt")).setup("fit")
