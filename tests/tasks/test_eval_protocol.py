"""Evaluation protocols: pose sources (+ PnP), the metric path on perfect predictions, result files, and a
tiny checkpoint evaluated end to end on synthetic shards."""

import json
import math
from pathlib import Path
from types import SimpleNamespace

import lightning as L
import pytest
import torch

from unisplat.geometry.camera import encode_pose, intrinsics_from_fov, relative_viewmats
from unisplat.losses import UniSplatObjective
from unisplat.tasks import PretrainTask, eval_pose
from unisplat.tasks.eval_pose import POSE_SOURCES, PnPSettings, pnp_available, pnp_viewmats, pose_sources
from unisplat.tasks.eval_protocol import EvalProtocolTask
from unisplat.metrics import write_results
from unisplat.tasks.eval_results import build_results, results_markdown
from unisplat.tasks.eval_scores import ProtocolScores, overlap_tag
from unisplat.models.unisplat import decode_cameras
from unisplat.types import Gaussians

from models.tiny import TINY_GRID, tiny_model

from .test_eval_views import random_viewmats, similar_frame

HW = (24, 32)
CONFIGS = Path(__file__).resolve().parents[2] / "configs" / "eval"
needs_cv2 = pytest.mark.skipif(not pnp_available(), reason="PnP needs opencv-python-headless (unisplat[pnp])")


def cameras(b: int, v: int, seed: int = 0):
    """Ground-truth cameras relative to view 0 and a moved copy (view 0 not the identity), with their Ks."""
    gen = torch.Generator().manual_seed(seed)
    gt = relative_viewmats(random_viewmats(b, v, gen), 0)
    fov = torch.full((b, v), 0.9, dtype=torch.float64)
    Ks = intrinsics_from_fov(fov, 1.2 * fov, HW)
    s, R = 1.0 + torch.rand(b, generator=gen, dtype=torch.float64), random_viewmats(b, 1, gen)[:, 0, :3, :3]
    moved = similar_frame(gt, s, R, torch.randn(b, 3, generator=gen, dtype=torch.float64))
    return gt, moved, Ks


def unprojected_gaussians(viewmats, Ks, per_view: int = 40, seed: int = 0) -> Gaussians:
    """G_geo-like Gaussians: random pixels of each view unprojected at random depths with that view's camera."""
    gen = torch.Generator().manual_seed(seed)
    b, v = viewmats.shape[:2]
    size = torch.tensor([HW[1], HW[0]], dtype=torch.float64)
    px = torch.rand(b, v, per_view, 2, generator=gen, dtype=torch.float64) * size
    depth = 1 + 4 * torch.rand(b, v, per_view, generator=gen, dtype=torch.float64)
    focal, centre = Ks[..., None, [0, 1], [0, 1]], Ks[..., None, :2, 2]
    rays = torch.cat([(px - centre) / focal, torch.ones_like(depth[..., None])], -1)
    cam = rays * depth[..., None]
    c2w = torch.linalg.inv(viewmats)
    means = cam @ c2w[..., :3, :3].transpose(-1, -2) + c2w[..., None, :3, 3]
    n = v * per_view
    return Gaussians(
        means=means.reshape(b, n, 3).float(), quats=torch.tensor([1.0, 0, 0, 0]).expand(b, n, 4),
        scales=torch.full((b, n, 3), 0.01), opacities=torch.full((b, n), 0.9),
        view_ids=torch.arange(v).repeat_interleave(per_view).expand(b, n), source_px=px.reshape(b, n, 2).float(),
    )  # fmt: skip


def fake_output(pose_final, pose_coarse, gaussians):
    """The ModelOutput fields pose_sources reads (the cameras decoded from the given encodings)."""
    return SimpleNamespace(
        cameras_final=decode_cameras(pose_final, HW), cameras_coarse=decode_cameras(pose_coarse, HW),
        g_geo=gaussians, g_anchor=gaussians, g_app=gaussians,
    )


def test_overlap_tags_from_fractions_and_tags():
    tags = [overlap_tag(x) for x in (0.05, 0.2, 0.3, 0.31, 0.55, 0.6, 0.8)]
    assert tags == ["small"] * 3 + ["medium"] * 2 + ["large"] * 2
    assert overlap_tag(0.01) is None and overlap_tag(0.9) is None and overlap_tag(None) is None
    assert overlap_tag("medium") == "medium"
    with pytest.raises(ValueError, match="unknown overlap tag"):
        overlap_tag("huge")


def test_camera_sources_give_the_relative_pose_without_assuming_view0_is_identity():
    gt, moved, Ks = cameras(3, 2)
    enc = encode_pose(moved, Ks, HW).float()
    assert not torch.allclose(moved[:, 0], torch.eye(4, dtype=torch.float64))
    poses = pose_sources(fake_output(enc, enc, None), HW, pnp=None)
    assert set(poses) == set(POSE_SOURCES) and all(poses[s] is None for s in eval_pose.PNP_SOURCES)
    scores = ProtocolScores()
    valid = torch.ones(3, dtype=torch.bool)
    err_R, err_t = scores.update_pose("C_final", valid, ["small"] * 3, poses["C_final"], gt.float())
    assert err_R.max() < 0.05 and err_t.max() < 0.05  # float32 encoding round trip
    assert scores.update_pose("PnP G_app", valid, [None] * 3, poses["PnP G_app"], gt) is None
    pose = scores.compute()["pose"]
    assert pose["C_final"]["overall"]["auc"] == pytest.approx([1.0, 1.0, 1.0], abs=0.02)
    assert pose["PnP G_app"] is None and pose["C_coarse"] is None  # never fed: not measured


@needs_cv2
def test_pnp_recovers_the_cameras_that_unprojected_the_gaussians():
    _, moved, Ks = cameras(2, 2, seed=3)
    g = unprojected_gaussians(moved, Ks)
    noise = torch.randn(g.means.shape, generator=torch.Generator().manual_seed(1)) * 5
    transparent = torch.arange(g.means.shape[1]) % 4 == 0  # low-opacity junk must not take part
    g = Gaussians(torch.where(transparent[:, None], g.means + noise, g.means), g.quats, g.scales,
                  torch.where(transparent, 0.1, g.opacities), {}, g.view_ids, g.source_px)  # fmt: skip
    poses = pnp_viewmats(g, Ks.float(), PnPSettings(reprojection_px=0.5))
    assert torch.allclose(poses, moved, atol=1e-3)
    too_few = pnp_viewmats(g, Ks.float(), PnPSettings(min_points=100))
    assert torch.isnan(too_few).all()
    scores = ProtocolScores()
    gt = relative_viewmats(moved, 0)
    scores.update_pose("PnP G_geo", torch.ones(2, dtype=torch.bool), [None, None], too_few[:, :2], gt)
    assert scores.compute()["pose"]["PnP G_geo"]["overall"]["auc"] == [0.0, 0.0, 0.0]  # failures count


@needs_cv2
def test_pnp_on_g_geo_reproduces_c_coarse_by_construction():
    from models.tiny import tiny_batch

    model, batch = tiny_model().eval(), tiny_batch(b=1, v=2)
    with torch.no_grad():
        output = model(batch.images)
    poses = pose_sources(output, batch.hw)
    assert torch.allclose(poses["PnP G_geo"].float(), poses["C_coarse"], atol=1e-3)
    assert poses["PnP G_anchor"].shape == poses["PnP G_app"].shape == (1, 2, 4, 4)


def test_pnp_rows_are_unavailable_without_opencv(monkeypatch):
    monkeypatch.setattr(eval_pose, "pnp_available", lambda: False)
    gt, moved, Ks = cameras(1, 2)
    enc = encode_pose(moved, Ks, HW).float()
    poses = pose_sources(fake_output(enc, enc, unprojected_gaussians(moved, Ks)), HW)
    assert all(poses[s] is None for s in eval_pose.PNP_SOURCES) and poses["C_coarse"] is not None
    with pytest.raises(ImportError, match="opencv"):
        pnp_viewmats(unprojected_gaussians(moved, Ks), Ks)


def perfect_scores() -> ProtocolScores:
    """Ground truth fed through the protocol's metric path (one padded repeat flagged invalid)."""
    gen = torch.Generator().manual_seed(0)
    b, v, t = 3, 2, 2
    valid = torch.tensor([True, True, False])
    tags = ["small", "large", "large"]
    gt_depth = 0.5 + 3 * torch.rand(b, v, *HW, generator=gen)
    gt_depth[:, :, :2] = 0  # invalid pixels
    labels = torch.randint(0, 9, (b, v, *HW), generator=gen)
    rgb = torch.rand(b, v, 3, *HW, generator=gen)
    scores = ProtocolScores()
    scores.update_source(valid, rgb, rgb, labels.clamp_min(1), labels, 4 * gt_depth, gt_depth, gt_depth)
    target_rgb, target_labels = torch.rand(b, t, 3, *HW, generator=gen), torch.randint(1, 9, (b, t, *HW), generator=gen)
    scores.update_target(valid, tags, target_rgb, target_rgb, target_labels, target_labels)
    gt, moved, _ = cameras(b, 2)
    for source in POSE_SOURCES[:-1]:
        scores.update_pose(source, valid, tags, moved, gt)
    scores.update_time(0.5, 2)
    return scores


def test_perfect_prediction_scores_perfectly_through_the_metric_path():
    out = perfect_scores().compute()
    depth = out["source"]["depth"]
    for which in ("rendered", "point_head"):
        assert depth[which]["rel"] == pytest.approx(0.0, abs=1e-9) and depth[which]["tau"] == 100.0
        assert depth[which]["count"] == 4  # 2 valid scenes × 2 views
    assert depth["align"] == "median"  # the rendered depth was 4× the truth (exact in float)
    for split in ("source", "target"):
        assert out[split]["ovss"] == {"miou": 1.0, "acc": 1.0, "macc": 1.0}
        assert out[split]["nvs"]["psnr"] == math.inf and out[split]["nvs"]["ssim"] == pytest.approx(1.0)
        assert out[split]["nvs"]["lpips"] is None
    assert out["target"]["nvs"]["count"] == 4
    by_overlap = out["target"]["nvs_by_overlap"]
    assert by_overlap["small"]["count"] == 2 and by_overlap["large"]["count"] == 2
    assert by_overlap["medium"] == {"psnr": None, "ssim": None, "lpips": None, "count": 0}
    for source in POSE_SOURCES[:-1]:
        pose = out["pose"][source]
        assert pose["overall"]["auc"] == pytest.approx([1.0, 1.0, 1.0]) and pose["overall"]["count"] == 2
        assert pose["small"]["count"] == 1 and pose["large"]["count"] == 1 and pose["medium"]["count"] == 0
    assert out["pose"][POSE_SOURCES[-1]] is None
    assert out["recon_time_s"] == pytest.approx(0.5) and out["lpips"] == "unavailable"


def test_a_known_rotation_error_scores_the_trapezoid_auc():
    gt, _, _ = cameras(2, 2)
    pred = gt.clone()
    angle = math.radians(7.5)  # rotate view 1 by 7.5° about its optical axis: error 7.5° (the translation too)
    Rz = torch.tensor(
        [[math.cos(angle), -math.sin(angle), 0], [math.sin(angle), math.cos(angle), 0], [0, 0, 1]], dtype=torch.float64
    )
    pred[1, 1, :3, :3] = Rz @ gt[1, 1, :3, :3]
    pred[1, 1, :3, 3] = Rz @ gt[1, 1, :3, 3]
    scores = ProtocolScores()
    err_R, _ = scores.update_pose("C_final", torch.ones(2, dtype=torch.bool), [None, None], pred, gt)
    assert err_R[1] == pytest.approx(7.5)
    # errors (0, 7.5): AUC@5 = 0.5, AUC@10 = (0.75·7.5 + 2.5) / 10, AUC@20 = (0.75·7.5 + 12.5) / 20
    assert scores.compute()["pose"]["C_final"]["overall"]["auc"] == pytest.approx([0.5, 0.8125, 0.90625])


def protocol_options(**kw):
    alignment = dict(
        pose_alignment=False, pose_alignment_steps=100, pose_alignment_lr=5e-3, pose_alignment_lpips_weight=0.05
    )
    pnp = dict(pnp=True, pnp_available=False, pnp_min_opacity=0.3, pnp_reprojection_px=2.0, pnp_intrinsics="predicted")
    return {"target_scale": "baseline", "classes": ["wall"], "text_encoder": "builtin", **alignment, **pnp, **kw}


def test_result_files_hold_every_field_and_the_paper_tables(tmp_path):
    results = build_results(perfect_scores().compute(), protocol_options(), "ckpt.ckpt", {"root": "data/x"}, {}, [])
    markdown = results_markdown(results)
    json_path, md_path = write_results(tmp_path, results, markdown)
    loaded = json.loads(json_path.read_text())
    fields = ("checkpoint", "git_revision", "protocol", "data", "model_config", "recon_time_s", "source", "target")
    assert all(key in loaded for key in (*fields, "pose", "scenes", "num_scenes", "lpips"))
    assert loaded["target"]["nvs"]["psnr"] == "inf" and loaded["pose"]["PnP G_app"] is None
    assert md_path.read_text() == markdown
    assert "Table 1 layout" in markdown and "Table A1 layout" in markdown and "Tables 3 / A3 layout" in markdown
    pnp_row = next(line for line in markdown.splitlines() if line.startswith("| PnP G_app"))
    assert pnp_row.count("unavailable") == 12
    assert "opencv-python-headless is not installed" in markdown and "Target pose alignment: off." in markdown
    on = results_markdown({**results, "protocol": protocol_options(pose_alignment=True)})
    assert "on (NoPoSplat: frozen Gaussians, 100 Adam steps, lr 0.005, MSE only)" in on
    assert "| UniSplat + target pose alignment (depth: ED of G_app) |" in on


def handmade_checkpoint(path: Path, **overrides) -> str:
    """A PretrainTask-style checkpoint (model_config + ``model.`` weights) without training."""
    model = tiny_model(**overrides)
    state = {f"model.{k}": v for k, v in model.state_dict().items()}
    torch.save({"hyper_parameters": {"model_config": model.config}, "state_dict": state}, path)
    return str(path)


def test_setup_rebuilds_the_model_and_rejects_mismatched_prompts(tmp_path, monkeypatch):
    task = EvalProtocolTask(handmade_checkpoint(tmp_path / "a.ckpt", teacher_sem_dim=64), results_dir=str(tmp_path))
    task.setup("test")
    assert not task.model.training and task.text_embeddings.shape == (8, 64)
    assert all(not p.requires_grad for p in task.model.parameters())
    with pytest.raises(ValueError, match="expands semantics to 16 dims"):
        EvalProtocolTask(handmade_checkpoint(tmp_path / "b.ckpt")).setup("test")  # TINY_MODEL: 16-d teacher
    monkeypatch.setattr(
        EvalProtocolTask, "_test_index", lambda self: {"text_encoder_version": "other-v0", "classes": []}
    )
    with pytest.raises(ValueError, match="other-v0"):
        EvalProtocolTask(str(tmp_path / "a.ckpt")).setup("test")


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A tiny checkpoint trained for 2 steps on 32² synthetic shards (3 views; the test split has targets)."""
    from unisplat.data.datamodule import MultiViewDataModule

    tmp = tmp_path_factory.mktemp("eval")
    data = MultiViewDataModule(
        root=str(tmp / "synth"), batch_size=2, eval_batch_size=2, image_size=(32, 32), n_context=2, n_target=1,
        batches_per_epoch=2, synthetic={"scenes_per_split": {"train": 4, "val": 1, "test": 3}, "views": 3, "res": 32},
    )  # fmt: skip
    task = PretrainTask(
        tiny_model(teacher_sem_dim=64), UniSplatObjective(lambda_lpips=0.0), warmup_steps=1, total_steps=2
    )
    ckpt = L.pytorch.callbacks.ModelCheckpoint(dirpath=tmp / "ckpt", save_last=True)
    trainer = L.Trainer(accelerator="cpu", max_steps=2, limit_val_batches=0, logger=False, enable_progress_bar=False,
                        enable_model_summary=False, default_root_dir=tmp, callbacks=[ckpt])  # fmt: skip
    trainer.fit(task, datamodule=data)
    return tmp, str(tmp / "ckpt" / "last.ckpt"), data


def evaluate(tmp, ckpt, data, **kw):
    task = EvalProtocolTask(ckpt, results_dir=str(tmp / "results"), print_results=False, **kw)
    trainer = L.Trainer(accelerator="cpu", logger=False, enable_progress_bar=False, enable_model_summary=False,
                        default_root_dir=tmp)  # fmt: skip
    metrics = trainer.test(task, datamodule=data, verbose=False)[0]
    return task, metrics, json.loads((tmp / "results" / "results.json").read_text())


def test_tiny_checkpoint_evaluates_end_to_end_and_writes_both_files(trained):
    from unisplat.viz import archetypes, read_recording

    tmp, ckpt, data = trained
    task, metrics, results = evaluate(tmp, ckpt, data)
    entries = {k: e for k, e in json.loads((tmp / "synth" / "test" / "evaluation_index.json").read_text()).items() if e}
    assert results["num_scenes"] == len(entries) == len(results["scenes"]) > 0
    assert results["checkpoint"] == ckpt and results["model_config"]["init_args"]["encoder"]["init_args"]["gaussian_grid"] == list(
        TINY_GRID
    )
    assert results["protocol"]["target_scale"] == "baseline" and results["data"]["image_size"] == [32, 32]
    for split in ("source", "target"):
        assert set(results[split]["ovss"]) == {"miou", "acc", "macc"}
        assert all(isinstance(results[split]["ovss"][k], float) for k in ("miou", "acc", "macc"))
        assert isinstance(results[split]["nvs"]["psnr"], float) and results[split]["nvs"]["lpips"] is None
    for which in ("rendered", "point_head"):
        assert isinstance(results["source"]["depth"][which]["rel"], float)
    assert set(results["pose"]) == set(POSE_SOURCES)
    assert all(results["pose"][s] is not None for s in ("C_final", "C_coarse"))
    assert all((results["pose"][s] is None) != pnp_available() for s in eval_pose.PNP_SOURCES)
    assert results["recon_time_s"] > 0 and metrics["test/recon_time_s"] == pytest.approx(results["recon_time_s"])
    scene = results["scenes"][0]
    assert scene["key"] in entries and len(scene["target_psnr"]) == 1 and scene["tag"] in ("small", "medium", "large")
    assert "Table 1 layout" in (tmp / "results" / "results.md").read_text()
    recording = read_recording(tmp / "results" / "eval_recording.rrd")
    for entity, kind in (("views/target/0/render", "Image"), ("views/target/0/error", "Image"),
                         ("views/context/0/labels", "SegmentationImage"), ("world/cams/gt/2", "Pinhole"),
                         ("world/cams/target/0", "Pinhole"), ("world/cams/pred/1", "Pinhole")):  # fmt: skip
        assert kind in archetypes(recording[entity]), entity


@pytest.mark.slow
def test_pose_alignment_and_depth_scale_run_end_to_end(trained):
    tmp, ckpt, data = trained
    _, _, base = evaluate(tmp, ckpt, data, record=False, target_scale="depth")
    _, _, aligned = evaluate(
        tmp, ckpt, data, record=False, target_scale="depth", pose_alignment=True, pose_alignment_steps=20
    )
    assert aligned["protocol"]["pose_alignment"] and aligned["protocol"]["target_scale"] == "depth"
    assert aligned["target"]["nvs"]["psnr"] > base["target"]["nvs"]["psnr"]  # alignment minimises the MSE


@pytest.mark.parametrize("name", ["synth.yaml", "scannet_lsm.yaml", "re10k_pose.yaml"])
def test_eval_configs_parse_and_instantiate_offline(name):
    from lightning.pytorch.cli import LightningCLI

    import unisplat.data.datamodule  # noqa: F401 - short class names in the YAML

    cli = LightningCLI(
        model_class=None, datamodule_class=None, subclass_mode_model=True, subclass_mode_data=True,
        args=["--config", str(CONFIGS / name), "--trainer.logger=false"], run=False, auto_configure_optimizers=False,
        save_config_kwargs={"overwrite": True},
    )  # fmt: skip
    assert isinstance(cli.model, EvalProtocolTask) and cli.model.model is None  # nothing read before setup()
    assert cli.datamodule.samplers_kind["test"] == "index"
