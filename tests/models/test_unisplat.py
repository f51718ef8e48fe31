"""UniSplat end to end on the tiny encoder: outputs, masks per switch, gradients per switch, overfitting."""

import inspect

import pytest
import torch

from unisplat.losses import UniSplatObjective
from unisplat.models.masking import geometry_aware_mask, patch_importance
from unisplat.models.unisplat import UniSplat

from .tiny import tiny_batch, tiny_model

# Table 5 rows and the mask knobs of Table 8: (model switches, objective switches)
SWITCHES = {
    "full": ({}, {}),
    "enc_croco": ({"enc_mask": "croco", "enc_mask_ratio": 0.75}, {}),
    "wo_dual_mask": ({"enc_mask": "none", "dec_mask": "none"}, {}),
    "dec_mask_none": ({"dec_mask": "none"}, {}),
    "wo_coarse_to_fine": ({"coarse_to_fine": False}, {}),
    "wo_self_sup": ({}, {"lambda_rgb": 0.0}),
    "wo_recalib": ({}, {"lambda_recalib_geo": 0.0, "lambda_recalib_sem": 0.0}),
    "wo_sem": ({}, {"lambda_sem": 0.0}),
    "wo_geo": ({}, {"lambda_geo": 0.0}),
    "no_local_gaussian_skip": ({"local_gaussian_skip": False}, {}),
    "view_flow": ({"view_flow": "view_flow"}, {}),
}
# parameters a switch leaves without any signal (only the listed loss reads them)
INACTIVE = {"wo_sem": ("sem_expand.",), "wo_dual_mask": ("decoder.mask_token",)}


def objective(**kw) -> UniSplatObjective:
    return UniSplatObjective(lambda_lpips=0.0, **kw)


def test_forward_fills_every_output_field_with_finite_values():
    model, batch = tiny_model().train(), tiny_batch(b=2, v=3)
    out = model(batch.images, mask_seed=0)
    b, v, h, w = 2, 3, 32, 32
    n_geo = v * 16
    assert len(out.pose_enc_coarse) == len(out.pose_enc_final) == 2
    assert all(c.shape == (b, v, 9) for c in out.pose_enc_coarse + out.pose_enc_final)
    assert out.g_geo.means.shape == (b, n_geo, 3) and out.g_geo.features["importance"].shape == (b, n_geo, 1)
    assert out.g_anchor.means.shape == (b, n_geo, 3)
    assert out.g_sem.means.shape == (b, n_geo * 2, 3) and out.g_app.means.shape == (b, n_geo * 4, 3)
    assert out.importance.shape == (b, v, 1, h, w)
    assert out.enc_mask.shape == out.dec_mask.shape == (b, v, 16)
    assert out.render_rgb.shape == (b, v, 3, h, w) and out.render_depth.shape == (b, v, 1, h, w)
    assert out.render_sem.shape == (b, v, 64, h, w) and out.sem_expanded.shape == (b, v, 16, h // 2, w // 2)
    assert out.points.shape == (b, v, h, w, 3) and out.points_conf.shape == (b, v, h, w)
    assert (out.points_conf >= 1).all()
    assert out.tokens.shape == (b, v, 1 + 2 + 16 + 8, 96) and out.cls.shape == (b, 96)
    for name in ("render_rgb", "render_depth", "render_sem", "sem_expanded", "points", "importance", "tokens", "cls"):
        assert torch.isfinite(getattr(out, name)).all(), name
    cams = out.cameras_final
    assert cams.hw == (h, w) and torch.isfinite(cams.viewmats).all()


@pytest.mark.parametrize("coarse_to_fine", [True, False])
def test_cameras_are_decoded_once_and_render_views_reproduces_the_context_renders(coarse_to_fine):
    from unisplat.models.unisplat import decode_cameras

    model, batch = tiny_model(coarse_to_fine=coarse_to_fine).eval(), tiny_batch(b=1, v=2)
    with torch.no_grad():
        out = model(batch.images)
        for cams, enc in ((out.cameras_coarse, out.pose_enc_coarse), (out.cameras_final, out.pose_enc_final)):
            again = decode_cameras(enc[-1], batch.hw)
            torch.testing.assert_close(cams.viewmats, again.viewmats)
            torch.testing.assert_close(cams.Ks, again.Ks)
        views = model.render_views(out, out.cameras_final, ("rgb", "depth", "sem", "sem_expanded"))
        torch.testing.assert_close(views.features["rgb"], out.render_rgb)
        torch.testing.assert_close(views.depth, out.render_depth)
        torch.testing.assert_close(views.features["sem"], out.render_sem)
        torch.testing.assert_close(views.features["sem_expanded"], out.sem_expanded)
        torch.testing.assert_close(views.alpha, out.render_alpha)
        only_depth = model.render_views(out, out.cameras_final, ("depth",))
        assert only_depth.features == {} and torch.allclose(only_depth.depth, out.render_depth)
    with pytest.raises(ValueError, match="subset of"):
        model.render_views(out, out.cameras_final, ("normals",))


def test_bf16_autocast_gives_float32_outputs_and_finite_gradients():
    model, batch = tiny_model().train(), tiny_batch(b=1)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = model(batch.images, mask_seed=0)
        loss, _ = objective()(out, batch)
    loss.backward()
    for name in ("render_rgb", "render_depth", "render_sem", "points", "importance"):
        assert getattr(out, name).dtype == torch.float32 and torch.isfinite(getattr(out, name)).all(), name
    assert all(c.dtype == torch.float32 for c in out.pose_enc_coarse + out.pose_enc_final)
    assert all(torch.isfinite(p.grad).all() for p in model.parameters() if p.grad is not None)


def test_forward_takes_images_only():
    params = list(inspect.signature(UniSplat.forward).parameters)
    assert params == ["self", "images", "mask_seed"]


def test_masks_in_training_follow_the_switches_and_eval_masks_nothing():
    batch = tiny_batch(b=1, v=3)
    model = tiny_model(enc_mask="croco", enc_mask_ratio=0.75, dec_mask_ratio=0.5).train()
    out = model(batch.images, mask_seed=1)
    assert not out.enc_mask[:, 0].any() and (out.enc_mask[:, 1:].sum(-1) == 12).all()
    assert out.dec_mask.sum(-1).tolist() == [[8, 2, 2]]
    want = geometry_aware_mask(patch_importance(out.importance, 8), out.enc_mask, 0.5)
    assert torch.equal(out.dec_mask, want)
    assert not tiny_model(dec_mask="none").train()(batch.images, mask_seed=1).dec_mask.any()
    model.eval()
    with torch.no_grad():
        out = model(batch.images, mask_seed=1)
    assert not out.enc_mask.any() and not out.dec_mask.any()


def test_mask_seed_makes_training_passes_reproducible():
    model, images = tiny_model().train(), tiny_batch(b=1).images
    with torch.no_grad():
        a, b, c = (model(images, mask_seed=s) for s in (3, 3, 4))
    assert torch.equal(a.enc_mask, b.enc_mask) and torch.equal(a.render_rgb, b.render_rgb)
    assert not torch.equal(a.enc_mask, c.enc_mask)


def test_without_coarse_to_fine_the_anchors_render_everything():
    model = tiny_model(coarse_to_fine=False)
    assert not hasattr(model, "gaussian_sem") and not hasattr(model, "gaussian_app")
    out = model.train()(tiny_batch(b=1).images, mask_seed=0)
    assert out.g_sem is out.g_anchor and out.g_app is out.g_anchor
    assert out.render_sem.shape == (1, 2, 64, 32, 32)


def test_wrong_image_size_and_unknown_switches_raise():
    model = tiny_model()
    with pytest.raises(ValueError, match="images must be"):
        model(torch.rand(1, 2, 3, 64, 64))
    with pytest.raises(ValueError, match="enc_mask must be one of"):
        tiny_model(enc_mask="block")
    with pytest.raises(ValueError, match="dec_mask must be one of"):
        tiny_model(dec_mask="random")


@pytest.mark.parametrize("switch", list(SWITCHES))
def test_every_active_parameter_gets_a_gradient_in_one_training_step(switch):
    model_kw, objective_kw = SWITCHES[switch]
    model, batch = tiny_model(**model_kw).train(), tiny_batch()
    loss, _ = objective(**objective_kw)(model(batch.images, mask_seed=0), batch)
    loss.backward()
    inactive = INACTIVE.get(switch, ())
    silent = [
        n for n, p in model.named_parameters()
        if not n.startswith(inactive) and (p.grad is None or not p.grad.abs().sum() > 0)
    ]  # fmt: skip
    assert not silent
    for n, p in model.named_parameters():
        if n.startswith(inactive):
            assert p.grad is None or not p.grad.abs().sum() > 0, n


# L_recalib_sem starts at its trivial minimum (the untrained semantic field is nearly constant, so the
# rendered and reprojected features agree) and may rise while the field becomes informative.
STARTS_AT_MINIMUM = {"loss/recalib_sem"}


def test_overfits_one_batch_with_a_fixed_mask_seed():
    model, batch, loss_fn = tiny_model().train(), tiny_batch(), objective()
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3, weight_decay=0.0)
    history = []
    for _ in range(40):
        loss, logs = loss_fn(model(batch.images, mask_seed=0), batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
        history.append({k: float(v) for k, v in logs.items() if k.startswith("loss/")})
    assert {"loss/total", "loss/l1", "loss/sem", "loss/pose", "loss/point", "loss/imp"} <= set(history[0])
    for term in set(history[0]) - STARTS_AT_MINIMUM:
        first = sum(h[term] for h in history[:5]) / 5
        last = sum(h[term] for h in history[-5:]) / 5
        assert last < 0.7 * first, f"{term}: first-5 mean {first:.4f}, last-5 mean {last:.4f}"


# the first build's flat constructor arguments of tests/models/tiny.py's network
FIRST_BUILD_TINY = dict(
    encoder="vit_tiny_test", image_size=[32, 32], gaussian_grid=[4, 4], num_registers=2, decoder_width=64,
    decoder_depth=2, decoder_heads=4, camera_iterations=2, camera_trunk_depth=1, sem_children=2, app_children=2,
    teacher_sem_dim=16, point_features=16, pretrained_encoder=None,
)  # fmt: skip


def _checkpoint(path, config, model) -> str:
    state = {f"model.{k}": v for k, v in model.state_dict().items()}
    torch.save({"hyper_parameters": {"model_config": config, "lr": 1e-3}, "state_dict": state}, path)
    return str(path)


def test_config_tree_rebuilds_the_model_without_the_yaml(tmp_path):
    from unisplat.models.unisplat import load_unisplat

    model = tiny_model(view_flow="view_flow", coarse_to_fine=False).eval()
    config = model.config
    assert config["class_path"] == "unisplat.models.unisplat.UniSplat"
    assert config["init_args"]["encoder"]["class_path"] == "unisplat.models.encoder.MultiViewEncoder"
    assert "image_size" not in config["init_args"]["encoder"]["init_args"]  # supplied by the model: one knob
    again = load_unisplat(_checkpoint(tmp_path / "a.ckpt", config, model))
    assert again.config == config
    images = tiny_batch(b=1).images
    with torch.no_grad():
        torch.testing.assert_close(again.eval()(images).render_rgb, model(images).render_rgb)
    outside = {**config, "init_args": {**config["init_args"], "decoder": {"class_path": "os.system"}}}
    with pytest.raises(ValueError, match="outside the unisplat package"):
        UniSplat.from_config(outside)


def test_a_first_build_checkpoint_loads_through_the_migration(tmp_path):
    from unisplat.models.unisplat import load_unisplat

    model = tiny_model().eval()  # the same network, composed from parts
    migrated = load_unisplat(_checkpoint(tmp_path / "old.ckpt", FIRST_BUILD_TINY, model)).eval()
    images = tiny_batch(b=1).images
    with torch.no_grad():
        torch.testing.assert_close(migrated(images).render_rgb, model(images).render_rgb)
    broken = _checkpoint(tmp_path / "bad.ckpt", {**FIRST_BUILD_TINY, "decoder_mlp": 3}, model)
    with pytest.raises(ValueError, match="migrate_first_build cannot map.*decoder_mlp"):
        load_unisplat(broken)
