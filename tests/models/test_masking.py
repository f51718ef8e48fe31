"""Encoder and decoder masks: exact counts, CroCo's whole first view, geometry-aware top patches, seeding."""

import pytest
import torch

from unisplat.models.masking import (
    croco_mask,
    encoder_mask,
    geometry_aware_mask,
    mask_generator,
    patch_importance,
    random_mask,
)


@pytest.mark.parametrize("ratio", [0.0, 0.25, 0.5, 0.75, 0.9])
def test_random_mask_hides_exactly_round_ratio_p_per_view(ratio):
    mask = random_mask(3, 4, 64, ratio, mask_generator(0))
    assert mask.shape == (3, 4, 64) and mask.dtype == torch.bool
    assert (mask.sum(-1) == round(ratio * 64)).all()


def test_random_mask_differs_between_views_and_is_seeded():
    a = random_mask(2, 3, 64, 0.5, mask_generator(7))
    b = random_mask(2, 3, 64, 0.5, mask_generator(7))
    c = random_mask(2, 3, 64, 0.5, mask_generator(8))
    assert torch.equal(a, b) and not torch.equal(a, c)
    assert not torch.equal(a[0, 0], a[0, 1])


def test_croco_leaves_view_zero_whole_and_masks_the_others_at_ratio():
    mask = croco_mask(2, 3, 100, 0.9, mask_generator(0))
    assert not mask[:, 0].any()
    assert (mask[:, 1:].sum(-1) == 90).all()


def test_encoder_mask_none_and_bad_kind():
    assert not encoder_mask("none", 2, 2, 16, 0.5).any()
    with pytest.raises(ValueError, match="kind must be one of"):
        encoder_mask("block", 2, 2, 16, 0.5)
    with pytest.raises(ValueError, match="masking ratio"):
        random_mask(1, 1, 16, 1.0)


def test_patch_importance_pools_each_patch():
    imp = torch.zeros(1, 1, 1, 16, 16)
    imp[..., 8:, :8] = 2.0  # patch (1, 0) of a 2×2 grid of 8-pixel patches
    imp[..., 0, 15] = 64.0  # one pixel of patch (0, 1): mean 1
    scores = patch_importance(imp, 8)
    assert torch.allclose(scores, torch.tensor([[[0.0, 1.0, 2.0, 0.0]]]))


def test_geometry_aware_mask_picks_exactly_the_top_visible_patches():
    p = 16
    scores = torch.randperm(p, generator=torch.Generator().manual_seed(0)).float().view(1, 1, p)
    scores = torch.cat([scores, scores.flip(-1)], dim=1)  # two views, different orders
    enc = torch.zeros(1, 2, p, dtype=torch.bool)
    enc[0, 0, scores[0, 0].argmax()] = True  # the encoder already hid view 0's best patch
    enc[0, 1, :4] = True
    dec = geometry_aware_mask(scores, enc, 0.5)
    for view in range(2):
        visible = (~enc[0, view]).nonzero().squeeze(-1)
        k = int(torch.floor(torch.tensor(len(visible) * 0.5) + 0.5))
        top = visible[scores[0, view, visible].argsort(descending=True)[:k]]
        expected = torch.zeros(p, dtype=torch.bool)
        expected[top] = True
        assert torch.equal(dec[0, view], expected)
    assert not (dec & enc).any()


def test_geometry_aware_mask_on_a_rendered_map_with_croco_counts():
    imp = torch.rand(2, 2, 1, 32, 32, generator=torch.Generator().manual_seed(1))
    enc = croco_mask(2, 2, 16, 0.75, mask_generator(3))
    dec = geometry_aware_mask(patch_importance(imp, 8), enc, 0.5)
    assert (dec.sum(-1) == torch.tensor([[8, 2], [8, 2]])).all()
    assert not (dec & enc).any()


def test_geometry_aware_mask_rejects_mismatched_shapes():
    with pytest.raises(ValueError, match="must match"):
        geometry_aware_mask(torch.rand(1, 2, 16), torch.zeros(1, 2, 8, dtype=torch.bool), 0.5)
