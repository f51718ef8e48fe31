"""Cross-view flow tokens: the layout, the matching recovers known shifts, shapes, gradients, the model switch."""

import pytest
import torch

from unisplat.models.heads.view_flow import ViewFlowTokens, patch_centres, patch_layout, view_flow
from unisplat.registry import HEADS

from .tiny import tiny_batch, tiny_model


def _texture(h: int, w: int, seed: int = 0) -> torch.Tensor:
    """A random smooth-ish colour texture [3, h, w] (distinct everywhere, so patches match uniquely)."""
    gen = torch.Generator().manual_seed(seed)
    coarse = torch.rand(1, 3, h // 4, w // 4, generator=gen)
    return torch.nn.functional.interpolate(coarse, size=(h, w), mode="bilinear", align_corners=False)[0]


def test_layout_and_centres():
    assert patch_layout((64, 64)) == (8, 4, (15, 15))
    assert patch_layout((128, 128)) == (16, 8, (15, 15))
    centres = patch_centres((64, 64))
    assert centres.shape == (225, 2)
    # first patch covers pixels [0, 8): centre u = 4 -> x_n = 2·4/64 − 1
    assert torch.allclose(centres[0], torch.tensor([4 / 32 - 1, 4 / 32 - 1]))
    assert torch.allclose(centres[-1], torch.tensor([60 / 32 - 1, 60 / 32 - 1]))
    with pytest.raises(ValueError, match="smaller than a flow patch"):
        patch_layout((4, 64))


def test_matching_recovers_a_known_shift():
    big = _texture(64, 96)
    shift = 8  # view 1 sees the texture 8 px (two strides) further right: content moves left by 8 px
    images = torch.stack([big[:, :, :64], big[:, :, shift : shift + 64]])[None]  # [1, 2, 3, 64, 64]
    displacement, confidence = view_flow(images, temperature=0.02)
    assert displacement.shape == (1, 2, 225, 2) and confidence.shape == (1, 2, 225)
    assert displacement[0, 0].abs().max() < 1e-3 and (confidence[0, 0] > 0.99).all()  # view 0 matches itself
    # patches of view 1 whose content is inside view 0 (all but the last two columns) sit 8 px to the right there
    inside = (torch.arange(225) % 15) < 13
    dx, dy = displacement[0, 1, inside, 0], displacement[0, 1, inside, 1]
    assert torch.allclose(dx, torch.full_like(dx, 2 * shift / 64), atol=1e-2)
    assert dy.abs().max() < 1e-2


def test_tokens_shapes_gradients_and_checks():
    assert HEADS.get("view_flow") is ViewFlowTokens
    module = ViewFlowTokens((32, 32), dims=(96, 64))
    images = torch.rand(2, 3, 3, 32, 32)
    enc_tokens, dec_tokens = module(images)
    assert enc_tokens.shape == (2, 3, 96) and dec_tokens.shape == (2, 3, 64)
    (enc_tokens * torch.randn_like(enc_tokens)).sum().add((dec_tokens * torch.randn_like(dec_tokens)).sum()).backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in module.parameters())
    with pytest.raises(ValueError, match="images must be"):
        module(torch.rand(1, 2, 3, 16, 16))
    with pytest.raises(ValueError, match="temperature"):
        ViewFlowTokens((32, 32), dims=(8,), temperature=0.0)


def test_model_switch_adds_the_tokens_and_they_move_the_cameras():
    batch = tiny_batch()
    plain, flowing = tiny_model(), tiny_model(view_flow="view_flow")
    assert not hasattr(plain, "view_flow") and isinstance(flowing.view_flow, ViewFlowTokens)
    flowing.eval()
    with torch.no_grad():
        out = flowing(batch.images)
        for p in flowing.view_flow.parameters():
            p.add_(torch.randn_like(p))
        moved = flowing(batch.images)
    assert not torch.allclose(out.pose_enc_final[-1], moved.pose_enc_final[-1])
    assert not torch.allclose(out.pose_enc_coarse[-1], moved.pose_enc_coarse[-1])
