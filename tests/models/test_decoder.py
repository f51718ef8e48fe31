"""Decoder: full patch grid with mask tokens at hidden positions, shapes, intermediate layers, gradients."""

import torch

from unisplat.models.attention import grid_sincos
from unisplat.models.decoder import MultiViewDecoder, default_out_layers
from unisplat.models.masking import croco_mask, geometry_aware_mask, mask_generator, random_mask
from unisplat.registry import ENCODERS


def setup(b=1, v=2, mask=None):
    torch.manual_seed(0)
    enc = ENCODERS.build("vit_tiny_test", image_size=(32, 32), gaussian_grid=(4, 4)).eval()
    dec = MultiViewDecoder(96, embed_dim=64, depth=3, num_heads=4).eval()
    images = torch.rand(b, v, 3, 32, 32)
    return enc, dec, images


def test_shapes_layers_and_every_parameter_gets_a_gradient():
    enc, dec, images = setup(b=2, v=3)
    enc_mask = random_mask(2, 3, 16, 0.5, mask_generator(0))
    dec_mask = geometry_aware_mask(torch.rand(2, 3, 16), enc_mask, 0.5)
    out = dec(enc(images, enc_mask), enc_mask | dec_mask)
    assert out.camera.shape == (2, 3, 64)
    assert out.gaussian.shape == (2, 3, 16, 64)
    assert out.patches.shape == (2, 3, 16, 64)
    assert dec.out_layers == default_out_layers(3) == [0, 1, 2, 2]
    assert len(out.layers) == 4 and all(layer.shape == (2, 3, 16, 64) for layer in out.layers)
    assert torch.isfinite(out.patches).all()
    (out.camera.sum() + out.gaussian.square().mean() + sum(layer.square().mean() for layer in out.layers)).backward()
    missing = [n for n, p in dec.named_parameters() if p.grad is None or not p.grad.abs().sum() > 0]
    assert not missing


def test_hidden_positions_hold_the_mask_token_and_shown_ones_the_encoder_token():
    enc, dec, images = setup(v=3)
    enc_mask = croco_mask(1, 3, 16, 0.75, mask_generator(2))
    dec_mask = geometry_aware_mask(torch.rand(1, 3, 16), enc_mask, 0.5)
    hidden = enc_mask | dec_mask
    e = enc(images, enc_mask)
    grid = dec.full_grid(e, hidden) - grid_sincos((4, 4), 64)
    embedded = dec.embed(e.patches)
    for view in range(3):
        for slot, idx in enumerate(e.patch_index[0, view].tolist()):
            if not e.patch_valid[0, view, slot]:
                continue
            want = dec.mask_token if hidden[0, view, idx] else embedded[0, view, slot]
            assert torch.allclose(grid[0, view, idx], want, atol=1e-5)
    assert torch.allclose(grid[hidden], dec.mask_token.expand(int(hidden.sum()), -1), atol=1e-6)


def test_decoder_masked_tokens_do_not_reach_the_decoder():
    enc, dec, images = setup()
    enc_mask = random_mask(1, 2, 16, 0.25, mask_generator(0))
    dec_mask = geometry_aware_mask(torch.rand(1, 2, 16), enc_mask, 0.5)
    e = enc(images, enc_mask)
    out = dec(e, enc_mask | dec_mask)
    dropped = dec_mask.gather(2, e.patch_index)[..., None]  # encoder outputs the decoder must ignore
    e.patches = torch.where(dropped, torch.randn_like(e.patches), e.patches)
    out2 = dec(e, enc_mask | dec_mask)
    assert torch.allclose(out.patches, out2.patches, atol=1e-5)
    assert torch.allclose(out.camera, out2.camera, atol=1e-5)
