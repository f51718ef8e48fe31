"""Faults under DDP (2 gloo processes, the real ``unisplat fit``): a NaN batch on one rank skips that step on
both ranks, which end with equal steps and identical parameters; NaN on every step stops both ranks with the
error instead of hanging; shards split unevenly across ranks still give both ranks the same steps. (A dying
DataLoader worker is tests/data/test_datamodule.py::test_a_worker_that_dies_is_an_error_naming_its_shard.)"""

from __future__ import annotations

import json

import pytest

from reliability.test_resume import _fit, _record

DDP = ("--trainer.strategy=ddp", "--trainer.devices=2", "--trainer.accelerator=cpu")


def _poison(steps: list[int], rank: int) -> list[str]:
    spec = {"class_path": "reliability.faults.PoisonBatch", "init_args": {"steps": steps, "rank": rank}}
    return [f"--trainer.callbacks+={json.dumps(spec)}"]


def test_a_nan_batch_on_one_rank_is_skipped_on_both(tmp_path, small_data):
    run = _fit(tmp_path / "run", small_data, *DDP, "--trainer.max_steps=3", *_poison([1], rank=1),
               *_record(tmp_path / "out"), timeout=400)  # fmt: skip
    assert run.returncode == 0, run.stderr[-4000:]
    ranks = [json.loads((tmp_path / "out" / f"rank{r}.json").read_text()) for r in (0, 1)]
    assert [r["global_step"] for r in ranks] == [3, 3] and [r["skipped"] for r in ranks] == [1, 1]
    assert all(r["finite"] for r in ranks)
    assert ranks[0]["param_sum"] == ranks[1]["param_sum"] and ranks[0]["param_abs_sum"] == ranks[1]["param_abs_sum"]
    assert "step 1: NaN/Inf in the loss; optimiser step skipped" in run.stderr  # rank 1's own account


@pytest.mark.slow
def test_nan_on_every_step_of_one_rank_stops_both_ranks_with_the_error(tmp_path, small_data):
    run = _fit(tmp_path / "run", small_data, *DDP, "--trainer.max_steps=8", "--nonfinite_guard.max_consecutive=2",
               *_poison(list(range(8)), rank=0), timeout=400)  # fmt: skip
    assert run.returncode != 0
    assert "NonFiniteTrainingError" in run.stderr and "2 optimiser steps in a row (steps 0..1" in run.stderr


@pytest.fixture(scope="module")
def uneven_data(tmp_path_factory):
    """A train split of 5 clips in shards of 4 and 1 (rank 0 reads 4 clips, rank 1 one) and a val split."""
    from unisplat.data.synthetic.split import write_synthetic_split

    root = tmp_path_factory.mktemp("uneven") / "synth"
    write_synthetic_split(root / "train", "train", scenes=5, views=3, res=32, samples_per_shard=4)
    write_synthetic_split(root / "val", "val", scenes=1, views=3, res=32)
    return root


@pytest.mark.slow
def test_uneven_shards_per_rank_give_equal_steps_on_both_ranks(tmp_path, uneven_data):
    shards = sorted(p.name for p in (uneven_data / "train").glob("*.tar"))
    assert len(shards) == 2
    run = _fit(tmp_path / "run", uneven_data, *DDP, "--trainer.max_steps=4", "--data.init_args.resampled=false",
               "--data.init_args.batches_per_epoch=null", "--data.init_args.synthetic=null", *_record(tmp_path / "out"),
               timeout=400)  # fmt: skip
    assert run.returncode == 0, run.stderr[-4000:]
    ranks = [json.loads((tmp_path / "out" / f"rank{r}.json").read_text()) for r in (0, 1)]
    assert [r["global_step"] for r in ranks] == [4, 4] and [r["batches"] for r in ranks] == [4, 4]
    assert [r["epoch"] for r in ranks] == [2, 2]  # 5 clips // (2 ranks x batch 1) = 2 batches per epoch
    assert ranks[0]["param_sum"] == ranks[1]["param_sum"]
