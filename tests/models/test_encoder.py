"""Multi-view encoder: shapes, masking really drops patches, reference-view slots, sizes, pretrained loading."""

import pytest
import torch

from unisplat.models.encoder import ENCODER_SIZES, MultiViewEncoder, load_pretrained_vit
from unisplat.models.masking import croco_mask, mask_generator, random_mask
from unisplat.registry import ENCODERS


def tiny(**kw) -> MultiViewEncoder:
    torch.manual_seed(0)
    return ENCODERS.build("vit_tiny_test", **{"image_size": (32, 32), "gaussian_grid": (4, 4), **kw})


def test_tiny_encoder_shapes_no_nan_and_every_parameter_gets_a_gradient():
    enc = tiny()
    images = torch.rand(2, 3, 3, 32, 32)
    out = enc(images, random_mask(2, 3, 16, 0.5, mask_generator(0)))
    assert out.camera.shape == (2, 3, 96)
    assert out.registers.shape == (2, 3, 2, 96)
    assert out.gaussian.shape == (2, 3, 16, 96)
    assert out.patches.shape == (2, 3, 8, 96) and out.patch_valid.all()
    assert out.tokens.shape == (2, 3, 1 + 2 + 16 + 8, 96)
    assert torch.isfinite(out.tokens).all()
    (out.tokens.square().mean() + out.pooled().sum()).backward()
    missing = [n for n, p in enc.named_parameters() if p.grad is None or not p.grad.abs().sum() > 0]
    assert not missing


def test_forward_features_and_pooled_output():
    enc = tiny().eval()
    images = torch.rand(1, 2, 3, 32, 32)
    tokens = enc.forward_features(images)
    assert tokens.shape == (1, 2, 1 + 2 + 16 + 16, 96)
    assert torch.allclose(enc.forward_pooled(images), tokens[:, :, 19:].mean(dim=(1, 2)), atol=1e-6)


def test_masked_patches_do_not_influence_the_output_even_with_croco_padding():
    enc = tiny().eval()
    images = torch.rand(1, 3, 3, 32, 32)
    mask = croco_mask(1, 3, 16, 0.75, mask_generator(1))  # view 0: 16 visible, others 4 (padded)
    out = enc(images, mask)
    assert out.patch_valid.sum(-1).tolist() == [[16, 4, 4]]
    pixel_mask = mask.view(1, 3, 4, 4).repeat_interleave(8, 2).repeat_interleave(8, 3)[:, :, None]
    changed = torch.where(pixel_mask, torch.rand_like(images), images)
    out2 = enc(changed, mask)
    valid = out.patch_valid[..., None]
    assert torch.allclose(out.patches * valid, out2.patches * valid, atol=1e-5)
    assert torch.allclose(out.camera, out2.camera, atol=1e-5)
    assert torch.allclose(out.gaussian, out2.gaussian, atol=1e-5)
    kept = torch.gather(torch.arange(16).expand(1, 3, 16), 2, out.patch_index)
    assert (~mask.gather(2, kept) | ~out.patch_valid).all()


def test_reference_view_slot_marks_view_zero_and_other_views_are_permutation_equivariant():
    enc = tiny().eval()
    images = torch.rand(1, 3, 3, 32, 32)
    out = enc(images)
    swapped = enc(images[:, [0, 2, 1]])
    assert torch.allclose(swapped.camera, out.camera[:, [0, 2, 1]], atol=1e-5)
    first_swapped = enc(images[:, [1, 0, 2]])
    assert not torch.allclose(first_swapped.camera, out.camera[:, [1, 0, 2]], atol=1e-3)


def test_grad_checkpointing_gives_the_same_outputs_and_gradients():
    images = torch.rand(1, 2, 3, 32, 32)
    grads = []
    for flag in (False, True):
        enc = tiny(grad_checkpointing=flag).train()
        enc(images).tokens.square().mean().backward()
        grads.append(enc.blocks.blocks[0].attn.qkv.weight.grad.clone())
    assert torch.allclose(grads[0], grads[1], atol=1e-6)


def test_registry_holds_the_tiny_and_the_three_paper_sizes():
    assert set(ENCODERS.names()) == {"vit_tiny_test", "vit_small", "vit_base", "vit_large"}


@pytest.mark.parametrize("name, millions", [("vit_small", 22), ("vit_base", 86), ("vit_large", 304)])
def test_paper_sizes_built_on_meta_have_the_vit_parameter_counts(name, millions):
    with torch.device("meta"):
        enc = ENCODERS.build(name)
    assert enc.patch_size == 16 and ENCODER_SIZES[name]["patch_size"] == 16
    count = sum(p.numel() for p in enc.parameters())
    assert abs(count / 1e6 - millions) / millions < 0.03


def test_image_size_must_be_a_multiple_of_the_patch():
    with pytest.raises(ValueError, match="multiple of the patch size"):
        tiny(image_size=(30, 32))


def test_pretrained_timm_style_checkpoint_loads_with_class_token_and_grid_interpolation(tmp_path):
    src = tiny()
    state = {"cls_token": torch.zeros(1, 1, 96), "head.weight": torch.zeros(10, 96)}
    for k, t in src.state_dict().items():
        if k.startswith("blocks.blocks."):
            state[k.removeprefix("blocks.")] = t
        elif k.startswith(("patch_embed.", "norm.")):
            state[k] = t
    pos = torch.randn(1, 1 + 16, 96)
    state["pos_embed"] = pos
    path = tmp_path / "vit.pth"
    torch.save({"model": state}, path)
    dst = ENCODERS.build("vit_tiny_test", image_size=(32, 32), gaussian_grid=(4, 4), pretrained=str(path))
    for k, t in src.state_dict().items():
        if k.startswith(("blocks.", "patch_embed.", "norm.")):
            assert torch.equal(dst.state_dict()[k], t), k
    assert torch.equal(dst.pos_embed, pos[:, 1:])
    big = ENCODERS.build("vit_tiny_test", image_size=(64, 64))
    report = load_pretrained_vit(big, str(path))
    assert big.pos_embed.shape == (1, 64, 96)
    assert set(report["skipped"]) == {"cls_token", "head.weight"}


def test_pretrained_loading_fails_clearly(tmp_path):
    enc = tiny()
    with pytest.raises(FileNotFoundError, match="no checkpoint file"):
        load_pretrained_vit(enc, str(tmp_path / "missing.pth"))
    torch.save({"foo.weight": torch.zeros(3)}, tmp_path / "other.pth")
    with pytest.raises(ValueError, match="no key"):
        load_pretrained_vit(enc, str(tmp_path / "other.pth"))
    torch.save({"patch_embed.proj.weight": torch.zeros(5, 3, 8, 8)}, tmp_path / "shape.pth")
    with pytest.raises(ValueError, match="expects"):
        load_pretrained_vit(enc, str(tmp_path / "shape.pth"))
