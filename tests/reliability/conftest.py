"""Helpers of the reliability tests: the real tiny config shrunk to seconds, run through the real CLI."""

from __future__ import annotations

from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
TINY = ROOT / "configs" / "pretrain" / "tiny.yaml"
EVAL = ROOT / "configs" / "eval" / "synth.yaml"
SMALL = Path(__file__).resolve().parent / "small.yaml"


def fit_args(run_dir: Path, data_dir: Path, *extra: str) -> list[str]:
    """``unisplat fit`` arguments: tiny.yaml + small.yaml, logs/checkpoints under ``run_dir``, data in ``data_dir``."""
    return [
        "fit", "--config", str(TINY), "--config", str(SMALL),
        f"--trainer.default_root_dir={run_dir}", f"--trainer.logger.init_args.save_dir={run_dir}",
        f"--data.init_args.root={data_dir}", *extra,
    ]  # fmt: skip


def eval_args(data_dir: Path, out_dir: Path, checkpoint: Path, *extra: str) -> list[str]:
    """``unisplat test`` arguments: the synthetic evaluation config on the small data set."""
    return [
        "test", "--config", str(EVAL), f"--model.init_args.checkpoint={checkpoint}",
        f"--trainer.default_root_dir={out_dir}", f"--trainer.logger.init_args.save_dir={out_dir}",
        f"--data.init_args.root={data_dir}", "--data.init_args.image_size=[32, 32]",
        "--data.init_args.eval_batch_size=1", "--model.init_args.record=false", "--model.init_args.pnp=false",
        '--data.init_args.synthetic={"scenes_per_split": {"train": 2, "val": 1, "test": 2}, "views": 3, "res": 32}',
        *extra,
    ]  # fmt: skip


@pytest.fixture(scope="session")
def small_data(tmp_path_factory) -> Path:
    """The small synthetic set (generated once per session)."""
    from unisplat.data.synthetic import ensure_synthetic

    root = tmp_path_factory.mktemp("reliability_data") / "synth"
    ensure_synthetic(str(root), scenes_per_split={"train": 2, "val": 1, "test": 2}, views=3, res=32)
    return root
