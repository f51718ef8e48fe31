"""Downstream tasks: losses fall on a fixed batch, frozen parts get no gradient and do not change, layer-wise lr
decay, features and heads, the pretrained-checkpoint check, and the losses against hand computations."""

from __future__ import annotations

import functools
import math
from types import SimpleNamespace

import pytest
import torch

from unisplat.models.decoder import MultiViewDecoder
from unisplat.tasks.downstream import (
    DepthLoss,
    DepthTask,
    DPTDepthHead,
    LinearDepthHead,
    LinearSegmentationHead,
    SegmentationLoss,
    SegmentationTask,
    UniSplatBackbone,
)
from unisplat.tasks.downstream.base import layer_scales
from unisplat.tasks.downstream.losses import gradient_matching_loss, scale_invariant_log_loss

from models.tiny import P, tiny_batch, tiny_model


def depth_task(freeze="encoder", head=None, **kw) -> DepthTask:
    backbone = UniSplatBackbone(tiny_model(), encoder_layers=[1, 3], decoder_layers=[0, 1])
    head = head or functools.partial(DPTDepthHead, features=16, init_depth=2.5)
    task = DepthTask(backbone, head, DepthLoss(), freeze=freeze, lr=2e-3, warmup_steps=0, total_steps=100, **kw)
    task.setup("fit")  # loads ``pretrained`` (as fitting does)
    return task


def fit_fixed_batch(task, batch, steps: int) -> list[float]:
    opt = torch.optim.AdamW(task.parameter_groups(), lr=task.hparams.lr)
    task.train()
    losses = []
    for _ in range(steps):
        context = batch.context()
        loss, _ = task.loss(task(context.images), context)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    return losses


def test_depth_loss_falls_on_a_fixed_batch_and_frozen_encoder_gets_no_gradient_and_does_not_change():
    torch.manual_seed(0)
    task, batch = depth_task("encoder"), tiny_batch(b=1)
    before = {n: p.detach().clone() for n, p in task.named_parameters()}
    losses = fit_fixed_batch(task, batch, 8)
    assert sum(losses[-3:]) < 0.5 * sum(losses[:3]), losses
    assert not task.backbone.model.encoder.training and task.backbone.model.decoder.training
    for name, p in task.named_parameters():
        changed = not torch.equal(p, before[name])
        if name.startswith("backbone.model.encoder.") or not name.startswith(("backbone.model.decoder.", "head.")):
            assert p.grad is None and not changed, name  # frozen encoder, and the heads the backbone never runs
    decoder = [n for n, _ in task.named_parameters() if n.startswith("backbone.model.decoder.blocks")]
    assert decoder and all(not torch.equal(dict(task.named_parameters())[n], before[n]) for n in decoder)
    head = [n for n, _ in task.named_parameters() if n.startswith("head.")]
    assert all(dict(task.named_parameters())[n].grad is not None for n in head)


def test_freeze_encoder_and_decoder_and_none():
    task = depth_task("encoder+decoder")
    assert task.frozen == ("encoder", "decoder")
    assert all(p.requires_grad is False for p in task.backbone.parameters())
    names = {id(p) for g in task.parameter_groups() for p in g["params"]}
    assert names == {id(p) for p in task.head.parameters()}
    open_task = depth_task("none")
    trainable = {n for n, p in open_task.named_parameters() if p.requires_grad}
    assert any(n.startswith("backbone.model.encoder.blocks") for n in trainable)
    assert not any(n.startswith("backbone.model.gaussian_") or n.startswith("backbone.model.camera_") for n in trainable)


def test_layerwise_lr_decay_scales_each_layer():
    task = depth_task("none", layer_decay=0.5)  # 4 encoder + 2 decoder blocks: top = 4 + 3 + 2 = 9
    ids, top = task.backbone.layer_ids()
    assert top == 9
    assert ids["model.encoder.patch_embed.proj.weight"] == 0 and ids["model.encoder.pos_embed"] == 0
    assert ids["model.encoder.blocks.blocks.2.attn.qkv.weight"] == 3 and ids["model.encoder.norm.weight"] == 5
    assert ids["model.decoder.embed.weight"] == 5 and ids["model.decoder.blocks.blocks.1.mlp.fc1.weight"] == 7
    assert ids["model.decoder.norm.weight"] == 8
    scales = layer_scales(task.parameter_groups(), task.hparams.lr)
    assert scales[9] == 1.0 and scales[0] == pytest.approx(0.5**9) and scales[3] == pytest.approx(0.5**6)
    names = {id(p): n for n, p in task.named_parameters()}
    for group in task.parameter_groups():  # the same rule as pretraining (unisplat.tasks.decay)
        assert group["weight_decay"] == 0.0 or all(p.ndim >= 2 and names[id(p)].endswith(".weight")
                                                   for p in group["params"])


def test_backbone_features_are_the_encoder_and_decoder_layers():
    model = tiny_model().eval()
    backbone = UniSplatBackbone(model, encoder_layers=[0, -1], decoder_layers=[-1])
    images = tiny_batch().images
    with torch.no_grad():
        feats = backbone(images)
        enc = model.encoder(images)
        p = enc.grid_hw[0] * enc.grid_hw[1]
        dec = model.decoder(enc, torch.zeros(2, 2, p, dtype=torch.bool))
    assert backbone.out_dims == [96, 96, 64] and feats.grid_hw == (4, 4)
    assert [tuple(f.shape) for f in feats.layers] == [(2, 2, 16, 96), (2, 2, 16, 96), (2, 2, 16, 64)]
    assert torch.equal(feats.layers[1], enc.patches) and torch.equal(feats.layers[2], dec.patches)
    assert not torch.equal(feats.layers[0], feats.layers[1])
    with pytest.raises(ValueError, match="encoder_layers"):
        UniSplatBackbone(model, encoder_layers=[7])


def test_linear_probes_learn_depth_and_segmentation_on_a_fixed_batch():
    torch.manual_seed(0)
    backbone = UniSplatBackbone(tiny_model(), encoder_layers=[-1])
    probe = DepthTask(backbone, functools.partial(LinearDepthHead, init_depth=2.5), DepthLoss(lambda_grad=0),
                      lr=5e-2, warmup_steps=0, total_steps=50)  # fmt: skip
    assert isinstance(probe.head.linear, torch.nn.Conv2d) and probe.head.linear.kernel_size == (1, 1)
    losses = fit_fixed_batch(probe, tiny_batch(b=1), 8)
    assert sum(losses[-3:]) < 0.7 * sum(losses[:3]), losses
    batch = tiny_batch(b=1)
    batch.labels = (1 + (torch.arange(32)[None, None, None, :] // 8) % 4).expand(1, 2, 32, 32).clone()
    batch.labels[:, :, :2] = 0  # ignored rows
    seg = SegmentationTask(UniSplatBackbone(tiny_model(), encoder_layers=[-1]),
                           functools.partial(LinearSegmentationHead, num_classes=8), SegmentationLoss(),
                           lr=5e-2, warmup_steps=0, total_steps=50)  # fmt: skip
    losses = fit_fixed_batch(seg, batch, 8)
    assert sum(losses[-3:]) < 0.7 * sum(losses[:3]), losses
    with torch.no_grad():
        seg.update_metrics(seg.val_metrics, seg(batch.images), batch)
    scores = seg.scores(seg.val_metrics)["source"]["segmentation"]
    assert 0.0 <= scores["miou"] <= 1.0 and scores["acc"] > 0.25


def test_losses_match_hand_computations():
    pred, gt = torch.tensor([[1.0, 2.0], [4.0, 1.0]]), torch.tensor([[1.0, 1.0], [2.0, 0.0]])
    valid = gt > 0
    g = torch.log(torch.tensor([1.0, 2.0, 2.0]))
    want = (g.square().mean() - 0.5 * g.mean().square()).item()
    assert scale_invariant_log_loss(pred, gt, valid, 0.5).item() == pytest.approx(want, rel=1e-6)
    assert scale_invariant_log_loss(pred * 3, gt, valid, 1.0).item() == pytest.approx(
        scale_invariant_log_loss(pred, gt, valid, 1.0).item(), abs=1e-6
    )  # λ = 1 is blind to a global scale
    # gradient term at one scale: x-differences of g over valid pairs (row 0: log2 - 0), y (col 0: log2 - 0)
    grad = gradient_matching_loss(pred, gt, valid, scales=1).item()
    assert grad == pytest.approx((math.log(2) + math.log(2)) / 2, rel=1e-6)
    assert gradient_matching_loss(gt.clamp_min(1) * 5, gt.clamp_min(1), valid).item() == pytest.approx(0, abs=1e-6)
    logits = torch.zeros(1, 1, 3, 1, 2)
    logits[0, 0, 1, 0, 0] = 2.0
    loss, _ = SegmentationLoss()(logits, SimpleNamespace(labels=torch.tensor([[[[2, 0]]]])))
    assert loss.item() == pytest.approx(-math.log(math.exp(2) / (math.exp(2) + 2)), rel=1e-6)


def test_a_pretrained_checkpoint_that_is_not_a_unisplat_pretraining_one_fails_naming_the_argument(tmp_path):
    torch.save({"state_dict": {"layer.weight": torch.zeros(1)}, "hyper_parameters": {"lr": 1.0}}, tmp_path / "x.ckpt")
    with pytest.raises(ValueError, match=r"DepthTask: pretrained=.*x.ckpt.* is not a UniSplat pretraining checkpoint"):
        depth_task(pretrained=str(tmp_path / "x.ckpt"))
    with pytest.raises(FileNotFoundError, match="DepthTask: pretrained"):
        depth_task(pretrained=str(tmp_path / "missing.ckpt"))
    other = tiny_model(decoder=P(MultiViewDecoder, embed_dim=32, depth=2, num_heads=4))  # another architecture
    state = {f"model.{k}": t for k, t in other.state_dict().items()}
    torch.save({"state_dict": state, "hyper_parameters": {"model_config": other.config}}, tmp_path / "other.ckpt")
    with pytest.raises(ValueError, match=r"DepthTask: pretrained=.*other.ckpt.* does not fit backbone.model"):
        depth_task(pretrained=str(tmp_path / "other.ckpt"))
    with pytest.raises(ValueError, match="freeze must be one of"):
        depth_task(freeze="decoder")
