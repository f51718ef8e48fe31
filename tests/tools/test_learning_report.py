"""The learning report (tools/bench/learning_report.py): its baselines against numbers computed straight from the
shards with numpy, the 'clearly better' rule, the curve helpers, and one scoring of a 2-step checkpoint."""

import json
import math
from pathlib import Path

import lightning as L
import numpy as np
import pytest

from unisplat.data.shards import index_urls, iter_shard, read_index
from unisplat.data.synthetic import ensure_synthetic
from unisplat.losses import UniSplatObjective
from unisplat.tasks import PretrainTask

from models.tiny import tiny_model



@pytest.fixture(scope="module")
def report(tool_loader):
    return tool_loader("learning_report")


@pytest.fixture(scope="module")
def synth(tmp_path_factory) -> Path:
    return ensure_synthetic(tmp_path_factory.mktemp("lr") / "synth", {"train": 3, "val": 3}, views=3, res=32)


def context_samples(root: Path, split: str = "val"):
    """(sample, context view ids) of every scored scene of ``split``, read without the DataModule."""
    entries = json.loads((root / split / "evaluation_index.json").read_text())
    for url in index_urls(root / split):
        for sample in iter_shard(url):
            if entries.get(sample["__key__"]):
                yield sample, entries[sample["__key__"]]["context"]


def test_baselines_match_numbers_computed_from_the_shards(report, synth):
    constants = report.training_constants(synth)
    train_labels = np.concatenate([s["label"].ravel() for url in index_urls(synth / "train") for s in iter_shard(url)])
    counts = np.bincount(train_labels, minlength=9)
    counts[0] = 0
    assert constants["majority_class"] == counts.argmax()
    assert constants["majority_name"] == read_index(synth / "train")["classes"][counts.argmax() - 1]

    entries = json.loads((synth / "val" / "evaluation_index.json").read_text())
    psnrs, target_psnrs, rels, rots, hits, labelled = [], [], [], [], 0, 0
    target_hits, target_labelled = 0, 0
    for sample, ctx in context_samples(synth):
        for v in entries[sample["__key__"]]["target"]:
            img = sample["rgb"][v].astype(np.float64) / 255.0
            target_psnrs.append(-10 * math.log10(((img - img.mean(axis=(0, 1))) ** 2).mean()))
        for v in ctx:
            img = sample["rgb"][v].astype(np.float64) / 255.0
            psnrs.append(-10 * math.log10(((img - img.mean(axis=(0, 1))) ** 2).mean()))
            d = sample["depth"][v].astype(np.float64)
            d = d[(d > 0) & np.isfinite(d)]
            rels.append(100 * np.mean(np.abs(constants["median_depth"] - d) / d))
            lab = sample["label"][v]
            hits, labelled = hits + int((lab == constants["majority_class"]).sum()), labelled + int((lab > 0).sum())
        for v in entries[sample["__key__"]]["target"]:
            lab = sample["label"][v]
            target_hits += int((lab == constants["majority_class"]).sum())
            target_labelled += int((lab > 0).sum())
        R0, R1 = (sample["cams"][v, :3, :3].astype(np.float64) for v in ctx[:2])
        rots.append(math.degrees(math.acos(np.clip((np.trace(R1 @ R0.T) - 1) / 2, -1, 1))))

    base = report.baselines(report.eval_datamodule(synth, "val", None, 2), constants, 8)
    assert base["psnr"] == pytest.approx(np.mean(psnrs), abs=1e-3)
    assert base["target_psnr"] == pytest.approx(np.mean(target_psnrs), abs=1e-3)
    assert base["depth_rel"]["none"] == pytest.approx(np.mean(rels), rel=1e-3)
    assert base["rot_deg"]["mean"] == pytest.approx(np.mean(rots), abs=1e-3)
    assert base["rot_deg"]["median"] == pytest.approx(np.median(rots), abs=1e-3)
    assert base["ovss"]["acc"] == pytest.approx(hits / labelled, abs=1e-6)
    assert base["ovss_target"]["acc"] == pytest.approx(target_hits / target_labelled, abs=1e-6)  # the target views'
    assert 0 < base["depth_rel"]["median"] < base["depth_rel"]["none"] + 1e-6  # the image's own median is no worse


def test_clearly_better_uses_the_stated_margins(report):
    def verdicts(**model):
        base = {"psnr": 13.0, "depth_rel": {"median": 40.0, "none": 50.0}, "rot_deg": {"mean": 30.0, "median": 20.0},
                "ovss": {"acc": 0.45, "miou": 0.05}}  # fmt: skip
        values = {"psnr": 14.0, "depth_rel": {f"{k}/{a}": 30.0 for k in ("rendered", "point_head") for a in ("median", "none")},
                  "rot_deg": {"mean": 24.0, "median": 16.0}, "ovss": {"acc": 0.5, "miou": 0.1}}  # fmt: skip
        values.update(model)
        return {row["metric"]: row["clearly_better"] for row in report.comparison_rows(values, base)}

    assert all(verdicts().values())  # every value exactly at its margin passes
    assert not verdicts(psnr=13.99)["context-view PSNR (dB) ↑"]
    assert not verdicts(rot_deg={"mean": 24.01, "median": 16.0})["C_final rotation error, mean (°) ↓"]
    assert not verdicts(ovss={"acc": 0.49, "miou": 0.1})["semantic pixel accuracy ↑"]
    depth = {f"{k}/{a}": 30.0 for k in ("rendered", "point_head") for a in ("median", "none")} | {"rendered/none": None}
    assert not verdicts(depth_rel=depth)["depth AbsRel (%) ↓, ED of G_app, unaligned"]  # a missing number never passes


def test_curve_helpers(report, tmp_path):
    csv_path = tmp_path / "metrics.csv"
    csv_path.write_text("epoch,step,train/loss/total,time/elapsed_min,val/psnr\n0,1,3.0,0.1,\n0,2,2.5,0.5,\n"
                        "0,3,2.0,1.2,\n0,5,1.5,2.9,12.0\n")  # fmt: skip
    curves = report.read_curves(csv_path)
    assert curves["train/loss/total"] == [[1, 3.0], [2, 2.5], [3, 2.0], [5, 1.5]] and curves["val/psnr"] == [[5, 12.0]]
    assert report.steps_per_minute(curves) == [3, 1, 2]  # logged steps are 0-based: step 2 = 3 steps done
    summary = report.curve_summary(curves, window=2)["train/loss/total"]
    assert summary == {"first": 2.75, "last": 1.75, "points": 4}
    svg = report.curves_svg(curves)
    assert svg.count("<polyline") == 3 and "train/loss/total" in svg


def test_the_wall_clock_schedule_honours_warmup_fraction_as_a_fraction_of_the_budget(report, monkeypatch):
    """A config with warmup_fraction (no step count in a time budget) warms up over that part of the time."""
    from types import SimpleNamespace

    clock = {"t": 0.0}
    monkeypatch.setattr(report.time, "monotonic", lambda: clock["t"])
    schedule = report.WallClockSchedule(seconds=100.0)
    module = SimpleNamespace(hparams={"warmup_steps": 1000, "warmup_fraction": 0.1, "min_lr_ratio": 0.0})
    schedule.on_train_start(SimpleNamespace(lr_scheduler_configs=[]), module)
    factors = []
    for t in (5.0, 10.0, 55.0, 100.0):
        clock["t"] = t
        factors.append(schedule.factor(step=10**6))
    assert factors == pytest.approx([0.5, 1.0, 0.5, 0.0], abs=1e-9)  # half-way up, peak, half-way down, floor
    steps = report.WallClockSchedule(seconds=100.0)
    steps.on_train_start(SimpleNamespace(lr_scheduler_configs=[]), SimpleNamespace(hparams={"warmup_steps": 4}))
    assert steps.factor(step=1) == pytest.approx(0.5)  # without warmup_fraction: the warm-up steps, as before


def test_a_checkpoint_is_scored_end_to_end(report, synth, tmp_path):
    from unisplat.data.datamodule import MultiViewDataModule

    data = MultiViewDataModule(root=str(synth), batch_size=2, image_size=(32, 32), n_context=2, batches_per_epoch=2)
    task = PretrainTask(tiny_model(teacher_sem_dim=64), UniSplatObjective(lambda_lpips=0.0), warmup_steps=1, total_steps=2)
    ckpt = L.pytorch.callbacks.ModelCheckpoint(dirpath=tmp_path / "ckpt", save_last=True)
    trainer = L.Trainer(accelerator="cpu", max_steps=2, limit_val_batches=0, logger=False, enable_progress_bar=False,
                        enable_model_summary=False, default_root_dir=tmp_path, callbacks=[ckpt])  # fmt: skip
    trainer.fit(task, datamodule=data)

    out = tmp_path / "report"
    result = report.main(["--checkpoint", str(tmp_path / "ckpt" / "last.ckpt"), "--data-root", str(synth),
                          "--out", str(out), "--batch", "2", "--no-pnp"])  # fmt: skip
    on_disk = json.loads((out / "learning_report.json").read_text())
    assert on_disk["comparison"] == result["comparison"] and len(result["comparison"]) == 10
    assert result["model"]["num_scenes"] == sum(1 for _ in context_samples(synth)) > 0
    for row in result["comparison"]:
        assert isinstance(row["model"], float) and isinstance(row["baseline"], float), row
    assert (out / "learning_report.md").read_text().startswith("# UniSplat learning report")
    assert json.loads((out / "protocol" / "results.json").read_text())["num_scenes"] == result["model"]["num_scenes"]

    # shards stored at 48² are scored at the checkpoint's 32² (as `unisplat verdict` does), not at their native size
    big = ensure_synthetic(tmp_path / "synth48", {"train": 3, "val": 3}, views=3, res=48)
    at48 = report.main(["--checkpoint", str(tmp_path / "ckpt" / "last.ckpt"), "--data-root", str(big),
                        "--out", str(tmp_path / "report48"), "--batch", "2", "--no-pnp"])  # fmt: skip
    assert at48["model"]["num_scenes"] == sum(1 for _ in context_samples(big)) > 0

    # the one pass's unaligned depth equals a separate protocol run with depth_align="none"
    from unisplat.tasks.eval_protocol import EvalProtocolTask

    separate = EvalProtocolTask(str(tmp_path / "ckpt" / "last.ckpt"), depth_align="none", pnp=False, record=False,
                                print_results=False, results_dir=str(tmp_path / "none"))  # fmt: skip
    L.Trainer(accelerator="cpu", logger=False, enable_progress_bar=False, enable_model_summary=False).test(
        separate, datamodule=report.eval_datamodule(synth, "val", None, 2), verbose=False
    )
    for which in ("rendered", "point_head"):
        assert result["model"]["depth_rel"][f"{which}/none"] == pytest.approx(
            separate.results["source"]["depth"][which]["rel"], rel=1e-6
        )


def test_train_runs_the_unisplat_fit_cli(report, tmp_path, monkeypatch):
    """``train`` builds its run with unisplat.cli.make_cli (the CLI of ``unisplat fit``): tiny.yaml shrunk by the
    reliability tests' small.yaml, 4 steps, its checkpoint and metrics.csv written where the report reads them."""
    import unisplat.cli

    root = Path(__file__).resolve().parents[2]
    built = []
    make_cli = unisplat.cli.make_cli
    monkeypatch.setattr(unisplat.cli, "make_cli", lambda *a, **k: built.append(make_cli(*a, **k)) or built[-1])
    small = root / "tests" / "reliability" / "small.yaml"
    run = report.train(root / "configs" / "pretrain" / "tiny.yaml", 120.0, tmp_path / "run",
                       [f"config={small}", f"data.init_args.root={tmp_path / 'synth'}"])  # fmt: skip
    assert len(built) == 1 and "nonfinite_guard" in built[0].config  # the guard rides on every unisplat fit
    assert run["steps"] == 4 and Path(run["checkpoint"]).is_file() and Path(run["metrics_csv"]).is_file()
    assert run["image_size"] == [32, 32] and run["data_root"] == str(tmp_path / "synth")
