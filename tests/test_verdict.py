"""``unisplat verdict CKPT`` (the end of ``make demo``): the real CLI scores a 2-step checkpoint on the validation
split next to the trivial baselines and applies the learning report's 'clearly' rule to every row."""

import json
import os
import subprocess
import sys
from pathlib import Path

import lightning as L
import pytest

from unisplat.data.synthetic import ensure_synthetic
from unisplat.losses import UniSplatObjective
from unisplat.tasks import PretrainTask
from unisplat.tasks.baselines import CLEAR_MARGIN

from models.tiny import tiny_model

ROOT = Path(__file__).resolve().parents[1]


def test_the_verdict_of_a_two_step_checkpoint(tmp_path):
    from unisplat.data.datamodule import MultiViewDataModule

    # 48² shards, a 32² model: the verdict scores the checkpoint at its own size without being told
    synth = ensure_synthetic(tmp_path / "synth", {"train": 3, "val": 2}, views=3, res=48)
    data = MultiViewDataModule(root=str(synth), batch_size=2, image_size=(32, 32), n_context=2, batches_per_epoch=2)
    task = PretrainTask(tiny_model(teacher_sem_dim=64), UniSplatObjective(lambda_lpips=0.0), warmup_steps=1, total_steps=2)
    ckpt_dir = tmp_path / "run" / "version_0" / "checkpoints"
    trainer = L.Trainer(accelerator="cpu", max_steps=2, limit_val_batches=0, logger=False, enable_progress_bar=False,
                        enable_model_summary=False, default_root_dir=tmp_path,
                        callbacks=[L.pytorch.callbacks.ModelCheckpoint(dirpath=ckpt_dir, save_last=True)])  # fmt: skip
    trainer.fit(task, datamodule=data)

    env = {**os.environ, "PYTHONPATH": f"{ROOT / 'src'}{os.pathsep}{os.environ.get('PYTHONPATH', '')}"}
    cmd = [sys.executable, "-m", "unisplat.cli", "verdict", str(ckpt_dir / "last.ckpt"), "--data-root", str(synth)]
    done = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=tmp_path)
    assert done.returncode == 0, done.stderr[-3000:]
    report = json.loads((tmp_path / "run" / "version_0" / "verdict" / "verdict.json").read_text())
    rows = report["comparison"]
    assert len(rows) == 10 and report["split"] == "val" and report["model"]["num_scenes"] == 2
    assert report["image_size"] == [32, 32]
    metrics = [r["metric"] for r in rows]
    assert metrics[:2] == ["context-view PSNR (dB) ↑", "target-view PSNR (dB) ↑"]
    # one protocol pass scores both depth alignments: they differ (the unaligned baseline is the training median)
    depth = report["model"]["depth_rel"]
    assert set(depth) == {"rendered/median", "rendered/none", "point_head/median", "point_head/none"}
    assert depth["rendered/median"] != depth["rendered/none"]
    for row in rows:
        assert isinstance(row["model"], float) and isinstance(row["baseline"], float), row
        how, margin = CLEAR_MARGIN[row["kind"]]
        clear = row["model"] >= row["baseline"] + margin if how == "add" else row["model"] <= row["baseline"] * margin
        assert row["clearly_better"] == clear, row
        verdict = "yes" if clear else "**no**"
        assert f"| {row['metric']} | {row['model']:.3g} | {row['baseline']:.3g} | {verdict} |" in done.stdout
    assert f"clearly beats {sum(r['clearly_better'] for r in rows)} of 10 trivial baselines" in done.stdout

    from unisplat.data.shards import read_evaluation_index
    from unisplat.tasks.baselines import eval_datamodule

    dm = eval_datamodule(synth, "val", None, 8, scenes=1, out=tmp_path / "one")
    first = sorted(k for k, e in read_evaluation_index(synth / "val").items() if e is not None)[0]
    assert list(read_evaluation_index(tmp_path / "one")) == [first]
    dm.setup("test")
    assert [batch.keys for batch in dm.test_dataloader()] == [[first]]

    missing = subprocess.run([*cmd[:4], str(tmp_path / "nope.ckpt")], capture_output=True, text=True, env=env)
    assert missing.returncode != 0 and "nope.ckpt not found" in missing.stderr
