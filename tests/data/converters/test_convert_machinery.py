"""The conversion machinery: clips, resumable per-scene writing, the report, the CLI, and reading the result."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from captures import make_capture, write_transforms

from unisplat.data.converters import ConvertOptions, convert
from unisplat.data.converters import machinery
from unisplat.data.converters.machinery import scene_slug
from unisplat.data.converters.clips import pose_overlap, tracks_overlap, window_starts
from unisplat.data.datamodule import MultiViewDataModule
from unisplat.data.shards import index_urls, iter_samples
from unisplat.data.synthetic.cameras import look_at


def three_scenes(root: Path) -> Path:
    for k, views in enumerate((5, 4, 2)):  # the last is shorter than a clip
        write_transforms(root / f"scene_{k}", make_capture(seed=10 + k, views=views), depth=False)
    return root


def tar_bytes(split_dir: Path) -> dict[str, bytes]:
    return {url: Path(url).read_bytes() for url in index_urls(split_dir)}


def test_scene_names_become_safe_distinct_keys():
    assert scene_slug("room_0") == "room_0"
    odd = [scene_slug(n) for n in ("-my scene.v2", "_my scene v2", "my/scene.v2")]
    assert len(set(odd)) == 3 and all(re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9_-]*", s) for s in odd)


def test_windows_cover_every_frame_and_end_on_the_last():
    assert window_starts(7, 3) == [0, 3, 4]
    assert window_starts(6, 3) == [0, 3]
    assert window_starts(2, 3) == []
    assert window_starts(3, 3) == [0]


def test_covisibility_and_pose_overlap_follow_their_definitions():
    assert tracks_overlap([frozenset({1, 2, 3, 4}), frozenset({9}), frozenset({3, 4, 5})], [0, 2]) == pytest.approx(
        (2 / 4 + 2 / 3) / 2
    )
    K = np.array([[40.0, 0, 32], [0, 40.0, 24], [0, 0, 1]])
    centre = np.array([0.0, 0.0, 1.0])

    def orbit(deg: float) -> np.ndarray:  # a camera 4 m from the centre, ``deg`` around it, looking at it
        a = np.deg2rad(deg)
        return look_at(centre + 4 * np.array([np.cos(a), np.sin(a), 0.0]), centre)

    overlaps = [pose_overlap(np.stack([K, K]), np.stack([orbit(0), orbit(d)]), (48, 64), [0, 1]) for d in (1, 20, 40)]
    assert overlaps[0] > 0.95 and overlaps[0] > overlaps[1] > overlaps[2] > 0
    parallel = np.stack([orbit(0), orbit(0)])
    parallel[1, 0, 3] += 0.5  # same direction, shifted sideways: the axes never meet
    assert pose_overlap(np.stack([K, K]), parallel, (48, 64), [0, 1]) is None  # unknown, not a guess


def test_scenes_are_written_resumably_and_a_killed_run_rerun_gives_the_same_set(tmp_path, monkeypatch):
    src = three_scenes(tmp_path / "src")
    opts = ConvertOptions(res=(16, 16), views=2)
    clean = convert("transforms", src, tmp_path / "clean", opts, progress=False)
    assert clean["clips"] == 3 + 2 + 1 and clean["scenes"] == {"total": 3, "with_clips": 3, "resumed": 0, "beyond_limit": 0}
    reference = {Path(u).relative_to(tmp_path / "clean"): b for u, b in tar_bytes(tmp_path / "clean" / "train").items()}

    real = machinery.process_frame
    calls = {"n": 0}

    def dies_midway(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 8:  # inside the second scene
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    monkeypatch.setattr("unisplat.data.converters.machinery.process_frame", dies_midway)
    with pytest.raises(KeyboardInterrupt):
        convert("transforms", src, tmp_path / "out", opts, progress=False)
    assert not (tmp_path / "out" / "train" / "index.json").exists()  # an unfinished set never looks complete
    monkeypatch.setattr("unisplat.data.converters.machinery.process_frame", real)
    again = convert("transforms", src, tmp_path / "out", opts, progress=False)
    assert again["scenes"]["resumed"] == 1  # the first scene was complete and is not redone
    got = {Path(u).relative_to(tmp_path / "out"): b for u, b in tar_bytes(tmp_path / "out" / "train").items()}
    assert got == reference
    third = convert("transforms", src, tmp_path / "out", opts, progress=False)
    assert third["scenes"]["resumed"] == 3 and tar_bytes(tmp_path / "out" / "train").keys() == {
        str(tmp_path / "out" / k) for k in reference
    }
    changed = convert("transforms", src, tmp_path / "out", ConvertOptions(res=(8, 8), views=2), progress=False)
    assert changed["scenes"]["resumed"] == 0  # other options: every scene is redone
    assert all(s["meta"]["height"] == 8 for s in iter_samples(index_urls(tmp_path / "out" / "train")))


def test_a_scene_is_resumed_only_from_the_same_source_files(tmp_path):
    """Another source, or changed files, converted into the same --out redo the scene (same name, same options)."""
    opts = ConvertOptions(res=(16, 16), views=2)
    write_transforms(tmp_path / "A" / "room", make_capture(seed=0, views=4), depth=False)
    write_transforms(tmp_path / "B" / "room", make_capture(seed=5, views=4), depth=False)

    def cameras(out: Path) -> list:
        return [s["cams"].tolist() for s in iter_samples(index_urls(out / "train"))]

    convert("transforms", tmp_path / "B", tmp_path / "b_only", opts, progress=False)
    first = convert("transforms", tmp_path / "A", tmp_path / "out", opts, progress=False)
    assert first["scenes"]["resumed"] == 0 and cameras(tmp_path / "out") != cameras(tmp_path / "b_only")
    assert convert("transforms", tmp_path / "A", tmp_path / "out", opts, progress=False)["scenes"]["resumed"] == 1
    other = convert("transforms", tmp_path / "B", tmp_path / "out", opts, progress=False)
    assert other["scenes"]["resumed"] == 0 and cameras(tmp_path / "out") == cameras(tmp_path / "b_only")
    image = next(p for p in sorted((tmp_path / "B" / "room").rglob("*.png")))
    stat = image.stat()
    os.utime(image, ns=(stat.st_atime_ns, stat.st_mtime_ns + 10**9))  # the file was rewritten
    assert convert("transforms", tmp_path / "B", tmp_path / "out", opts, progress=False)["scenes"]["resumed"] == 0


def test_limit_and_the_report_account_for_every_frame(tmp_path):
    src = three_scenes(tmp_path / "src")
    report = convert("transforms", src, tmp_path / "out", ConvertOptions(res=(16, 16), views=4, limit=1), progress=False)
    assert report["clips"] == 1 and report["scenes"]["beyond_limit"] == 2
    full = convert("transforms", src, tmp_path / "full", ConvertOptions(res=(16, 16), views=4), progress=False)
    # scene 0: 5 frames -> windows 0-3 and 1-4; scene 1: 4 frames -> one; scene 2: 2 frames, no clip
    assert full["clips"] == 3
    assert full["frames"] == {"listed": 11, "in_clips": 9, "skipped": 0, "not_in_a_clip": 2}
    saved = json.loads((tmp_path / "full" / "train" / "convert_report.json").read_text())
    assert saved["frames"] == full["frames"] and saved["per_scene"][2]["frames_not_in_a_clip"] == 2
    convert("transforms", src, tmp_path / "full", ConvertOptions(res=(16, 16), views=4, limit=1), progress=False)
    on_disk = sorted(p.name for p in (tmp_path / "full" / "train").glob("*.tar"))
    assert on_disk == sorted(Path(u).name for u in index_urls(tmp_path / "full" / "train")) == ["scene_0-train-000000.tar"]


def test_the_cli_converts_with_a_progress_bar_and_inspect_validates_the_result(tmp_path, capsys):
    write_transforms(tmp_path / "scene", make_capture(seed=30, views=4))
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(Path(__file__).parents[3] / "src"), os.environ.get("PYTHONPATH", "")])}
    run = subprocess.run(
        [sys.executable, "-m", "unisplat.cli", "data", "convert", "transforms", str(tmp_path / "scene"), "--out",
         str(tmp_path / "out"), "--res", "16", "24", "--views", "3", "--split", "test", "--limit", "1"],
        capture_output=True, text=True, env=env, timeout=300,
    )  # fmt: skip
    assert run.returncode == 0, run.stderr
    assert "converted 1 clips of 3 views at 16x24" in run.stdout and "frame" in run.stderr  # tqdm's bar
    from unisplat.cli import main

    main(["data", "inspect", str(tmp_path / "out" / "test")])  # raises on any invalid sample
    assert "samples: 1 valid, 0 skipped" in capsys.readouterr().out
    with pytest.raises(SystemExit) as exit_info:
        main(["data", "convert", "nosuch", str(tmp_path), "--out", str(tmp_path / "x")])
    assert exit_info.value.code == 2 and "unknown format 'nosuch'" in capsys.readouterr().err


def test_the_datamodule_reads_a_converted_set_with_bounded_context_sampling(tmp_path):
    write_transforms(tmp_path / "scene", make_capture(seed=31, views=6))
    convert("transforms", tmp_path / "scene", tmp_path / "data", ConvertOptions(res=(16, 16), views=6), progress=False)
    convert("transforms", tmp_path / "scene", tmp_path / "data", ConvertOptions(res=(16, 16), views=3, split="val"),
            progress=False)
    dm = MultiViewDataModule(root=str(tmp_path / "data"), batch_size=1, image_size=(16, 16), context_gap=(2, 5),
                             batches_per_epoch=2)
    batch = next(iter(dm.train_dataloader()))
    assert batch.images.shape == (1, 3, 3, 16, 16) and batch.depth is not None
    assert np.allclose(batch.cameras.viewmats[0, 0].numpy(), np.eye(4), atol=1e-5)
    gap = int(batch.view_ids[0, 1] - batch.view_ids[0, 0])
    assert 2 <= gap <= 5
    val = list(dm.val_dataloader())
    assert len(val) == sum(e is not None for e in json.loads((tmp_path / "data/val/evaluation_index.json").read_text()).values())


def test_worker_threads_write_the_same_bytes_as_one_thread(tmp_path):
    write_transforms(tmp_path / "scene", make_capture(seed=32, views=4), depth=True)
    one = convert("transforms", tmp_path / "scene", tmp_path / "one", ConvertOptions(res=(16, 16), views=2), progress=False)
    two = convert("transforms", tmp_path / "scene", tmp_path / "two", ConvertOptions(res=(16, 16), views=2, workers=2),
                  progress=False)
    assert one["clips"] == two["clips"] == 2
    strip = lambda d: {Path(u).relative_to(d): b for u, b in tar_bytes(d / "train").items()}  # noqa: E731
    assert strip(tmp_path / "one") == strip(tmp_path / "two")


@pytest.mark.slow
def test_tiny_pretraining_runs_on_a_converted_set_with_only_data_and_teacher_switches_changed(tmp_path):
    from unisplat.cli import make_cli

    for k in range(2):
        write_transforms(tmp_path / "train_src" / f"room_{k}", make_capture(seed=40 + k, views=8, hw=(72, 96)))
    write_transforms(tmp_path / "val_src" / "room", make_capture(seed=50, views=6, hw=(72, 96)))
    convert("transforms", tmp_path / "train_src", tmp_path / "data", ConvertOptions(res=(64, 64), views=4), progress=False)
    convert("transforms", tmp_path / "val_src", tmp_path / "data", ConvertOptions(res=(64, 64), views=3, split="val"),
            progress=False)
    objective = "--model.init_args.objective.init_args"
    config = Path(__file__).parents[3] / "configs" / "pretrain" / "tiny.yaml"
    cli = make_cli([
        "fit", "--config", str(config), "--data.init_args.root", str(tmp_path / "data"),
        "--data.init_args.synthetic", "null", f"{objective}.lambda_sem", "0", f"{objective}.lambda_geo", "0",
        f"{objective}.lambda_imp", "0",
        "--trainer.max_steps", "2", "--trainer.limit_val_batches", "1", "--trainer.default_root_dir", str(tmp_path / "runs"),
        "--trainer.logger.init_args.save_dir", str(tmp_path / "runs"), "--trainer.callbacks", "[]",
    ])  # fmt: skip
    assert cli.trainer.global_step == 2
    assert np.isfinite(float(cli.trainer.callback_metrics["train/loss/total"]))
