"""Photos in, standard files out, through ``unisplat.load_model`` and the ``unisplat reconstruct`` command: every
file read back by an independent reader gives the model's own Gaussians, cameras (at the photos' resolution),
depth and query scores, and re-rendering the re-read .ply reproduces the model's render."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

import unisplat
from unisplat.export.ply import read_gaussians_ply, read_ply_fields, gaussians_to_ply_fields
from unisplat.render import render
from unisplat.viz.recording import read_recording

from export.readers import colmap_camera, nerfstudio_cameras, read_colmap_text
from models.tiny import tiny_model
from viz.test_rerun_log import image_buffer

PHOTO_SIZES = [(48, 64), (40, 40), (70, 50)]  # (h, w): landscape, square, portrait


def save_checkpoint(path: Path, seed: int = 0) -> Path:
    """A checkpoint in the layout ``unisplat fit`` writes for PretrainTask (hyper-parameters + ``model.`` weights)."""
    model = tiny_model(seed)
    state = {f"model.{k}": v for k, v in model.state_dict().items()}
    torch.save({"hyper_parameters": {"model_config": model.config}, "state_dict": state}, path)
    return path


def write_photos(folder: Path) -> list[Path]:
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(0)
    paths = []
    for i, (h, w) in enumerate(PHOTO_SIZES):
        y, x = np.mgrid[0:h, 0:w]
        rgb = np.stack([x * 4 % 256, y * 5 % 256, rng.integers(0, 256, (h, w))], -1).astype(np.uint8)
        paths.append(folder / f"photo_{i}.png")
        Image.fromarray(rgb).save(paths[-1])
    return paths


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    root = tmp_path_factory.mktemp("reconstruct")
    ckpt = save_checkpoint(root / "tiny.ckpt")
    photos = write_photos(root / "photos")
    model = unisplat.load_model(ckpt)
    rec = model.reconstruct(root / "photos", queries=["red chair", "floor"])
    out = root / "out"
    rec.save(out)
    return model, rec, out, photos


@pytest.fixture(scope="module")
def network_output(scene):
    """The network's own forward pass on the prepared views (eval mode: the same pass reconstruct ran)."""
    model, rec, _, _ = scene
    with torch.no_grad():
        return model.network(rec.inputs.images[None])


def test_the_ply_is_the_models_gaussians_and_renders_as_the_model_does(scene, network_output):
    model, rec, out, _ = scene
    fields = read_ply_fields(out / "gaussians.ply")
    stored = gaussians_to_ply_fields(rec.gaussians)
    assert list(fields) == list(stored)
    for name in stored:  # the stored parameters come back bit-exactly
        np.testing.assert_array_equal(fields[name], stored[name], err_msg=name)
    back = read_gaussians_ply(out / "gaussians.ply")
    g = network_output.g_app  # the model's own G_app
    assert back.means.shape == g.means.shape == rec.gaussians.means.shape
    q = g.quats / g.quats.norm(dim=-1, keepdim=True)
    for name, a, b in [("means", back.means, g.means), ("quats", back.quats, q), ("scales", back.scales, g.scales),
                       ("opacities", back.opacities, g.opacities), ("rgb", back.features["rgb"], g.features["rgb"])]:  # fmt: skip
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6, msg=name)
    again = render(back, network_output.cameras_final, channels=("rgb",), mode="RGB+ED")
    torch.testing.assert_close(again.features["rgb"], network_output.render_rgb, rtol=0, atol=1e-5)
    torch.testing.assert_close(again.depth, network_output.render_depth, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(rec.render_rgb, network_output.render_rgb[0], rtol=0, atol=0)


def test_colmap_and_nerfstudio_cameras_are_the_predicted_ones_at_the_photos_resolution(scene):
    model, rec, out, photos = scene
    colmap = read_colmap_text(out / "sparse" / "0")
    ns = nerfstudio_cameras(out / "transforms.json")
    viewmats, Ks, sizes = rec.original_cameras()
    assert sizes == PHOTO_SIZES
    for i, photo in enumerate(photos):
        T, K, hw = colmap_camera(colmap, photo.name)
        assert hw == PHOTO_SIZES[i] == Image.open(out / "images" / photo.name).size[::-1]
        np.testing.assert_allclose(T, rec.cameras.viewmats[0, i].double().numpy(), atol=1e-6)
        np.testing.assert_allclose(K, Ks[i], rtol=1e-12)
        assert K[0, 2] == pytest.approx(hw[1] / 2) and K[1, 2] == pytest.approx(hw[0] / 2)  # centred on the photo
        # the model-resolution focal length scaled by the crop: the same field of view over the crop window
        x0, y0, x1, y1 = rec.inputs.views[i].box
        assert K[0, 0] == pytest.approx(float(rec.cameras.Ks[0, i, 0, 0]) * (x1 - x0) / model.image_size[1])
        T_ns, K_ns, hw_ns = ns[f"images/{photo.name}"]
        np.testing.assert_allclose(T_ns, T, atol=1e-9)
        np.testing.assert_allclose(K_ns, K, rtol=1e-12)
        assert hw_ns == hw
        assert (out / "images" / photo.name).read_bytes() == photo.read_bytes()
    xyz = np.stack([p[0] for p in colmap["points"].values()])
    np.testing.assert_allclose(xyz, rec.gaussians.means[0].double().numpy(), rtol=1e-6, atol=1e-7)


def test_depth_semantics_queries_and_recording_are_written(scene):
    model, rec, out, photos = scene
    v, (h, w) = len(photos), model.image_size
    for i, photo in enumerate(photos):
        np.testing.assert_array_equal(np.load(out / "depth" / f"{photo.stem}.npy"), rec.depth[i].numpy())
        assert Image.open(out / "depth" / f"{photo.stem}.png").size == (w, h)
    sem = np.load(out / "semantics.npy")
    n = rec.gaussians.means.shape[1]
    assert sem.shape == (n, model.semantic_width)
    # the per-Gaussian semantics are the model's 1×1 expansion applied to each Gaussian's γ
    gamma = rec.gaussians.features["sem"][0].T[None, :, :, None]  # [1, sem_dim, n, 1] as an image
    expanded = model.network.sem_expand(gamma)[0, :, :, 0].T
    np.testing.assert_allclose(sem, expanded.numpy(), rtol=1e-5, atol=1e-6)
    meta = json.loads((out / "queries.json").read_text())
    assert meta["queries"] == ["red chair", "floor"] and meta["text_encoder"].startswith("builtin@")
    per_g = np.load(out / "relevance_gaussians.npy")
    per_px = np.load(out / "relevance_pixels.npy")
    assert per_g.shape == (2, n) and per_px.shape == (2, v, h, w)
    text = model.text_encoder().encode(["floor"])[0].numpy()
    expect = expanded.numpy() @ text / (np.linalg.norm(expanded.numpy(), axis=1) * np.linalg.norm(text))
    np.testing.assert_allclose(per_g[1], expect, rtol=1e-4, atol=1e-5)
    assert np.abs(per_px).max() <= 1.0 + 1e-5
    views = json.loads((out / "views.json").read_text())
    assert [tuple(v["original_hw"]) for v in views["views"]] == PHOTO_SIZES and views["model_hw"] == [h, w]
    entities = read_recording(out / "recording.rrd")
    assert "world/cameras/0" in entities and "world/cameras/2/depth" in entities
    assert "world/gaussians_app" in entities and "world/cameras/1/relevance_floor" in entities
    # every image under a camera fills its pinhole's image space (the H/2 semantic PCA is upsampled to it)
    for name in ("rgb", "render", "sem_pca"):
        assert image_buffer(entities[f"world/cameras/1/{name}"], "Image").shape[:2] == (h, w), name


def test_other_gaussian_sets_and_sh_degree_zero(scene, network_output, tmp_path):
    model, rec, out, photos = scene
    geo = model.reconstruct(photos, gaussians="geo")
    torch.testing.assert_close(geo.gaussians.means, network_output.g_geo.means, rtol=0, atol=0)
    assert geo.gaussian_semantics is None
    paths = geo.save(tmp_path / "geo", sh_degree=0, recording=False)
    assert "semantics" not in paths and not (tmp_path / "geo" / "recording.rrd").exists()
    assert not any(k.startswith("f_rest") for k in read_ply_fields(paths["gaussians"]))
    anchor = model.reconstruct(photos, gaussians="anchor")
    torch.testing.assert_close(anchor.gaussians.means, network_output.g_anchor.means, rtol=0, atol=0)
    assert anchor.gaussian_semantics is not None
    with pytest.raises(ValueError, match="gaussians must be one of"):
        model.reconstruct(photos, gaussians="all")


def test_bad_inputs_are_errors_naming_the_file(scene, tmp_path):
    model, rec, out, photos = scene
    with pytest.raises(ValueError, match=r"1 image\(s\) given \(.*photo_0\.png\) but at least 2"):
        model.reconstruct([photos[0]])
    broken = tmp_path / "broken.jpg"
    broken.write_bytes(b"\xff\xd8\xff\xe0 definitely not a JPEG")
    with pytest.raises(ValueError, match=r"cannot read image .*broken\.jpg"):
        model.reconstruct([photos[0], broken])
    not_ours = tmp_path / "other.ckpt"
    torch.save({"state_dict": {"layer.weight": torch.zeros(2)}, "hyper_parameters": {"lr": 1e-3}}, not_ours)
    with pytest.raises(ValueError, match=r"other\.ckpt.* is not a UniSplat checkpoint"):
        unisplat.load_model(not_ours)
    text = tmp_path / "notes.ckpt"
    text.write_text("this is not a checkpoint")
    with pytest.raises(ValueError, match=r"notes\.ckpt.* is not a UniSplat checkpoint"):
        unisplat.load_model(text)
    with pytest.raises(FileNotFoundError, match=r"missing\.ckpt"):
        unisplat.load_model(tmp_path / "missing.ckpt")


def test_the_reconstruct_command_writes_the_outputs(scene, tmp_path, capsys):
    from unisplat.cli import main

    model, rec, out, photos = scene
    ckpt = save_checkpoint(tmp_path / "tiny.ckpt")
    args = ["reconstruct", str(photos[0].parent), "--checkpoint", str(ckpt), "--out", str(tmp_path / "cli"),
            "--views", "2", "--query", "floor", "--no-recording"]  # fmt: skip
    main(args)
    printed = capsys.readouterr().out
    assert "using 2 of 3 images: photo_0.png, photo_2.png" in printed and "seconds     : load" in printed
    model_cli = read_colmap_text(tmp_path / "cli" / "sparse" / "0")
    assert set(model_cli["images"]) == {"photo_0.png", "photo_2.png"}
    assert (tmp_path / "cli" / "gaussians.ply").is_file() and (tmp_path / "cli" / "relevance_pixels.npy").is_file()
    with pytest.raises(SystemExit, match=r"photo_0\.png\) but at least 2"):
        main([args[0], str(photos[0]), *args[2:]])
    with pytest.raises(SystemExit, match=r"nope\.ckpt"):
        main([*args[:3], str(tmp_path / "nope.ckpt"), *args[4:]])


def test_reconstruct_help_answers_without_importing_torch():
    code = "import sys; from unisplat.cli import main\ntry:\n    main(['reconstruct', '--help'])\nexcept SystemExit:\n    pass\nassert 'torch' not in sys.modules, 'torch imported'"
    env = {**os.environ, "PYTHONPATH": str(Path(unisplat.__file__).parents[1])}
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120)
    assert done.returncode == 0, done.stderr
    assert "--gaussians {app,sem,anchor,geo}" in done.stdout and "--sh-degree" in done.stdout


def test_unisplat_predict_writes_every_clip_of_a_shard_set_under_its_key(tmp_path):
    """The real predict config through the CLI, on a 3-scene synthetic test split at 48² (the tiny model: 32²)."""
    from unisplat.cli import make_cli
    from unisplat.data.shards import read_index
    from unisplat.data.synthetic import ensure_synthetic

    root = ensure_synthetic(tmp_path / "synth", {"test": 3}, views=3, res=48)
    ckpt = save_checkpoint(tmp_path / "tiny.ckpt")
    out = tmp_path / "predictions"
    config = Path(__file__).resolve().parents[2] / "configs" / "predict" / "reconstruct.yaml"
    make_cli(["predict", "--config", str(config), f"--model.checkpoint={ckpt}", f"--model.output_dir={out}",
              "--model.recording=false", f"--data.root={root}", "--data.synthetic=null", "--data.eval_batch_size=2",
              f"--trainer.default_root_dir={tmp_path}"])  # fmt: skip
    model = unisplat.load_model(ckpt)
    with torch.no_grad():  # G_app of a 2-view clip
        per_clip = model.network(torch.zeros(1, 2, 3, *model.image_size)).g_app.means.shape[1]
    keys = sorted(p.name for p in out.iterdir())
    assert len(keys) == read_index(root / "test")["samples"] == 3
    index = json.loads((root / "test" / "evaluation_index.json").read_text())
    for key in keys:
        clip = out / key
        names = [f"view_{i:03d}.png" for i in index[key]["context"]]
        colmap = read_colmap_text(clip / "sparse" / "0")
        assert sorted(colmap["images"]) == sorted(names)
        for name in names:
            assert colmap_camera(colmap, name)[2] == (48, 48)  # cameras at the shards' resolution
            assert Image.open(clip / "images" / name).size == (48, 48)
        assert read_gaussians_ply(clip / "gaussians.ply").means.shape[1] == per_clip
        assert np.load(clip / "relevance_pixels.npy").shape == (3, 2, *model.image_size)  # chair, table, floor
        assert (clip / "transforms.json").is_file() and (clip / "semantics.npy").is_file()


def test_sample_keys_that_could_leave_the_output_folder_are_refused(tmp_path):
    from unisplat.reconstruction.result import output_folder

    assert output_folder(tmp_path, "scene_001/clip-2") == tmp_path / "scene_001" / "clip-2"
    for key in ("../escape", "/abs", "a/../b", "", "a b", "a//b"):
        with pytest.raises(ValueError, match="cannot name an output folder"):
            output_folder(tmp_path, key)


def test_a_checkpoint_that_would_run_code_is_refused_not_loaded(tmp_path):
    from unisplat.safeload import UnsafeFileError

    marker = tmp_path / "code_ran"

    class Payload:  # unpickling it would call Path.touch(marker)
        def __reduce__(self):
            return (Path.touch, (marker,))

    evil = tmp_path / "evil.ckpt"
    torch.save({"hyper_parameters": {"model_config": Payload()}, "state_dict": {}}, evil)
    with pytest.raises((UnsafeFileError, ValueError), match=r"evil\.ckpt"):  # refused, naming the file
        unisplat.load_model(evil)
    assert not marker.exists()


def test_the_projects_own_converters_read_the_export_back_to_the_same_cameras(scene):
    """Developer convert's COLMAP (pycolmap) and transforms.json readers, as ``unisplat data convert`` uses them."""
    pytest.importorskip("pycolmap")
    from unisplat.data.converters.colmap import read_model
    from unisplat.data.converters.transforms import read_transforms

    model, rec, out, photos = scene
    viewmats, Ks, sizes = rec.original_cameras()
    for scene_read in (read_model("s", out / "sparse" / "0", out / "images"), read_transforms(out / "transforms.json", "s")):
        frames = {Path(f.image).name: f for f in scene_read.frames}
        assert sorted(frames) == sorted(p.name for p in photos) and not scene_read.skipped
        for i, photo in enumerate(photos):
            f = frames[photo.name]
            np.testing.assert_allclose(f.w2c, viewmats[i], atol=1e-9)
            np.testing.assert_allclose(f.K, Ks[i], rtol=1e-9)
            assert f.size in (None, sizes[i]) and Path(f.image).is_file()
            assert f.distortion is None  # zero coefficients: read as a pinhole
