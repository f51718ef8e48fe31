"""The streaming DataModule: index coverage, DDP splits with equal batch counts, determinism, skip-and-count."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import plane_sample, write_set

from unisplat.data.datamodule import ClipStream, MultiViewDataModule
from unisplat.data.schema import SampleError
from unisplat.data.shards import ShardWriter, update_index, write_evaluation_index
from unisplat.data.views import IndexViewSampler
from unisplat.types import Batch

N_TRAIN, N_VAL = 8, 7


@pytest.fixture(scope="module")
def root(tmp_path_factory) -> Path:
    """train: 8 clips in 4 shards; val/test: 7 clips in 3 shards, evaluation index with 2 null entries."""
    root = tmp_path_factory.mktemp("plane_set")
    write_set(root / "train", "train", [plane_sample(f"train_{i}", seed=i) for i in range(N_TRAIN)], 2)
    for split in ("val", "test"):
        samples = [plane_sample(f"{split}_{i}", seed=100 + i) for i in range(N_VAL)]
        write_set(root / split, split, samples, 3)
        entries = {s["__key__"]: {"context": [i % 2, 2], "target": [3], "overlap": 0.1 * i} for i, s in enumerate(samples)}
        entries[f"{split}_1"] = entries[f"{split}_4"] = None
        write_evaluation_index(root / split, entries)
    return root


def _keys(loader) -> list[str]:
    return [k for batch in loader for k in batch.keys]


@pytest.mark.parametrize("num_workers", [0, 2])
def test_index_sampler_covers_every_sample_once_and_skips_null_entries(root, num_workers):
    dm = MultiViewDataModule(root=str(root), eval_batch_size=2, num_workers=num_workers, image_size=(8, 12))
    loader = dm.val_dataloader()
    batches = list(loader)
    assert len(batches) == len(loader) and all(isinstance(b, Batch) for b in batches)
    keys = [k for b in batches for k in b.keys]
    assert sorted(keys) == sorted(f"val_{i}" for i in range(N_VAL) if i not in (1, 4))
    assert dm.null_entries == {"val": 2} and all(b.valid.all() for b in batches)
    for b in batches:
        for key, ids, overlap in zip(b.keys, b.view_ids.tolist(), b.overlap):
            i = int(key.split("_")[1])
            assert ids == [i % 2, 2, 3] and overlap == pytest.approx(0.1 * i)
        assert b.n_context == 2 and b.images.shape[1:] == (3, 3, 8, 12)


def test_index_mode_splits_by_sample_and_pads_with_invalid_repeats(root):
    sampler = IndexViewSampler(json.loads((root / "test/evaluation_index.json").read_text()))
    urls = [str(root / "test" / f"test-00000{i}.tar") for i in range(3)]
    per_rank = []
    for rank in range(2):
        stream = ClipStream(urls, sampler, batch_size=2, image_size=(8, 12), rank=rank, world_size=2)
        batches = list(stream)
        assert len(batches) == stream.num_index_batches(0) == 2
        per_rank.append([(k, v) for b in batches for k, v in zip(b.keys, b.valid.tolist())])
    assert [len(items) for items in per_rank] == [3, 3]
    valid = [k for items in per_rank for k, v in items if v]
    assert sorted(valid) == sorted(sampler.keys) and len(valid) == len(set(valid)) == 5
    assert [v for _, v in per_rank[1]].count(False) == 1


def test_random_sampler_without_resampling_gives_ranks_disjoint_shards_and_equal_counts(root):
    dms = []
    for rank in range(2):
        dm = MultiViewDataModule(root=str(root), batch_size=2, resampled=False, image_size=(8, 12), seed=1)
        dm.trainer = type("FakeTrainer", (), {"global_rank": rank, "world_size": 2, "current_epoch": 0})()
        dms.append(dm)
    loaders = [dm.train_dataloader() for dm in dms]
    keys = [_keys(loader) for loader in loaders]
    assert len(loaders[0]) == len(loaders[1]) == N_TRAIN // (2 * 2)
    assert [len(k) for k in keys] == [4, 4] and not set(keys[0]) & set(keys[1])
    assert len(set(keys[0]) | set(keys[1])) == N_TRAIN


def test_explicit_urls_take_their_own_sample_count_not_the_roots(root, tmp_path):
    """train_urls beside root: the epoch is the named shards' length (their index.json), not <root>/train's."""
    shards = write_set(tmp_path / "small", "train", [plane_sample(f"small_{i}", seed=50 + i) for i in range(4)], 2)
    dm = MultiViewDataModule(root=str(root), train_urls=shards, batch_size=2, resampled=False, image_size=(8, 12))
    loader = dm.train_dataloader()
    keys = _keys(loader)
    assert len(loader) == 4 // 2 and sorted(keys) == [f"small_{i}" for i in range(4)]
    (tmp_path / "small" / "index.json").unlink()  # no index beside them: the count is unknown, not the root's
    dm = MultiViewDataModule(root=str(root), train_urls=shards, batch_size=2, resampled=False, image_size=(8, 12))
    with pytest.raises(ValueError, match="sample count is unknown"):
        dm.train_dataloader()


def test_shards_that_do_not_deal_evenly_to_the_readers_are_warned_about(root, tmp_path, caplog):
    """Without resampling, readers with unequal shares repeat or drop samples every epoch: say so, with the shares."""
    shards = write_set(tmp_path / "odd", "train", [plane_sample(f"odd_{i}", seed=70 + i) for i in range(12)], 4)

    def loader(urls, rank=0):
        dm = MultiViewDataModule(root=str(root), train_urls=urls, batch_size=2, resampled=False, image_size=(8, 12))
        dm.trainer = type("FakeTrainer", (), {"global_rank": rank, "world_size": 2, "current_epoch": 0})()
        return dm.train_dataloader()

    with caplog.at_level("WARNING", logger="unisplat.data.datamodule"):
        loader(shards)  # 3 shards of 4 over 2 ranks: 8 and 4 samples
    assert "3 shards over 2 ranks x 1 workers give the readers [8, 4] samples" in caplog.text
    caplog.clear()
    with caplog.at_level("WARNING", logger="unisplat.data.datamodule"):
        keys = [_keys(loader(shards[:2], rank)) for rank in range(2)]  # 2 shards: one each, read once
    assert "give the readers" not in caplog.text and sorted(keys[0] + keys[1]) == sorted(f"odd_{i}" for i in range(8))


def test_training_is_deterministic_given_the_seed(root):
    def run(seed: int) -> list[list]:
        dm = MultiViewDataModule(root=str(root), batch_size=3, batches_per_epoch=3, seed=seed, image_size=(8, 12),
                                 shuffle_buffer=4)
        loader = dm.train_dataloader()
        return [[(b.keys, b.view_ids.tolist(), b.images.sum().item()) for b in loader] for _epoch in range(2)]

    first = run(seed=5)
    assert first == run(seed=5)
    assert first[0] != first[1]  # a new epoch draws new shards, order and views
    assert first != run(seed=6)
    assert all(len(epoch) == 3 for epoch in first)


def test_training_batch_fields(root):
    dm = MultiViewDataModule(root=str(root), batch_size=2, n_context=2, n_target=2, image_size=(8, 12))
    batch = next(iter(dm.train_dataloader()))
    assert batch.images.shape == (2, 4, 3, 8, 12) and batch.n_context == 2
    torch.testing.assert_close(batch.cameras.viewmats[:, 0], torch.eye(4).expand(2, 4, 4), atol=1e-6, rtol=0)
    assert batch.teacher.pose_enc.shape == (2, 4, 9) and batch.teacher.sem.shape == (2, 4, 8, 4, 6)
    assert batch.depth.dtype == torch.float32 and batch.labels.dtype == torch.long and batch.valid.all()
    assert batch.context().images.shape[1] == 2 and batch.target().images.shape[1] == 2


def test_context_view_count_varies_per_batch_within_the_range(root):
    def counts(seed: int) -> list[int]:
        dm = MultiViewDataModule(root=str(root), batch_size=2, n_context=1, n_context_max=3, n_target=1,
                                 batches_per_epoch=12, image_size=(8, 12), seed=seed)
        out = []
        for batch in dm.train_dataloader():
            assert batch.images.shape[1] == batch.n_context + 1 and batch.view_ids.shape[1] == batch.n_context + 1
            torch.testing.assert_close(batch.cameras.viewmats[:, 0], torch.eye(4).expand(2, 4, 4), atol=1e-6, rtol=0)
            out.append(batch.n_context)
        return out

    first = counts(seed=3)
    assert set(first) == {1, 2, 3} and first == counts(seed=3)
    with pytest.raises(ValueError, match="n_context_max"):
        MultiViewDataModule(root=str(root), n_context=3, n_context_max=2)


def test_context_gap_reaches_the_batches_and_bad_ranges_fail_at_construction(root):
    dm = MultiViewDataModule(root=str(root), batch_size=2, n_context=2, n_target=1, context_gap=(3, 3),
                             batches_per_epoch=4, image_size=(8, 12))  # fmt: skip
    for batch in dm.train_dataloader():
        ids = batch.view_ids
        assert (ids[:, 1] - ids[:, 0] == 3).all() and ((ids[:, 2] > ids[:, 0]) & (ids[:, 2] < ids[:, 1])).all()
    with pytest.raises(ValueError, match="context_gap must be"):
        MultiViewDataModule(root=str(root), context_gap=(0, 2))


def test_bad_shards_fail_clearly_or_are_skipped_and_counted(tmp_path):
    urls = write_set(tmp_path / "train", "train", [plane_sample(f"t_{i}", seed=i) for i in range(4)], 2)
    data = Path(urls[1]).read_bytes()
    Path(urls[1]).write_bytes(data[: len(data) // 2])
    common = dict(root=str(tmp_path), batch_size=1, resampled=False, shuffle_buffer=0, image_size=(8, 12))
    with pytest.raises(SampleError, match="train-000001.tar.*truncated"):
        _keys(MultiViewDataModule(**common).train_dataloader())
    dm = MultiViewDataModule(**common, skip_bad=True, batches_per_epoch=6)
    keys = _keys(dm.train_dataloader())
    assert len(keys) == 6 and set(keys) <= {"t_0", "t_1", "t_2"}
    assert dm.skipped["train"] >= 1


@pytest.mark.parametrize("split", ["train", "val"])
def test_occupancy_labels_are_checked_against_the_sets_occupancy_classes(tmp_path, split):
    """A label within the 284 box classes but above the set's 80 occupancy classes is refused, naming the shard."""
    samples = [plane_sample(f"s_{i}", seed=i) for i in range(2)]
    samples[1]["occ"] = np.array([[1, 2, 3, 80], [0, 0, 0, 81]], np.int16)
    with ShardWriter(tmp_path / split, split, 1, classes=[f"box_{k}" for k in range(284)]) as writer:
        for sample in samples:
            writer.write(sample)
    write_evaluation_index(tmp_path / split, {s["__key__"]: {"context": [0, 1], "target": [2]} for s in samples})
    common = dict(root=str(tmp_path), batch_size=2, eval_batch_size=2, resampled=False, image_size=(8, 12))
    loader = getattr(MultiViewDataModule(**common), f"{split}_dataloader")
    assert {"s_0", "s_1"} <= set(_keys(loader()))  # no own occupancy list: 81 is a class of the set's classes
    update_index(tmp_path / split, {"occupancy_classes": [f"occ_{k}" for k in range(80)]})
    with pytest.raises(SampleError) as info:
        _keys(getattr(MultiViewDataModule(**common), f"{split}_dataloader")())
    assert str(info.value) == (
        f"{tmp_path / split / (split + '-000001.tar')}: sample 's_1': field 'occ': expected voxel indices >= 0 and "
        "labels in [0, 80] or 255 (ignored) for index.json's occupancy_classes (80), found label 81"
    )


def test_skipped_count_is_seen_from_worker_processes(tmp_path):
    urls = write_set(tmp_path / "train", "train", [plane_sample(f"t_{i}", seed=i) for i in range(2)], 1)
    Path(urls[1]).write_bytes(Path(urls[1]).read_bytes()[:3000])
    dm = MultiViewDataModule(root=str(tmp_path), batch_size=1, num_workers=1, resampled=False, skip_bad=True,
                             batches_per_epoch=2, image_size=(8, 12))  # fmt: skip
    assert _keys(dm.train_dataloader()) == ["t_0", "t_0"]
    assert dm.skipped["train"] >= 1


@pytest.mark.slow  # a spawned worker imports torch + lightning afresh: ~8 s on a quiet machine, a minute under load
def test_spawn_started_workers_split_by_the_rank_captured_in_the_main_process(root):
    """A spawned worker has no process group and no RANK in its environment; the split must still be rank 1's."""
    from unisplat.data.datamodule import EpochLoader
    from unisplat.data.views import RandomViewSampler

    urls = [str(root / "train" / f"train-00000{i}.tar") for i in range(4)]

    def keys(**loader_args) -> set[str]:
        stream = ClipStream(urls, RandomViewSampler(2, 1, 0), 1, (8, 12), rank=1, world_size=2)
        return set(_keys(EpochLoader(stream, 4, **loader_args)))

    assert os.environ.get("RANK") is None
    assert keys(num_workers=1, multiprocessing_context="spawn") == keys() == {"train_2", "train_3", "train_6", "train_7"}
    assert os.environ.get("RANK") is None  # the split left the main process's environment as it was


def test_a_worker_that_dies_is_an_error_naming_its_shard(root):
    """``pipe:kill -9 $PPID`` kills the worker process that opens it: torch's error, plus the shard."""
    from unisplat.data.datamodule import EpochLoader
    from unisplat.data.views import RandomViewSampler

    urls = [str(root / "train" / "train-000000.tar"), "pipe:kill -9 $PPID"]
    stream = ClipStream(urls, RandomViewSampler(2, 1, 0), 1, (8, 12), expected={})
    with pytest.raises(RuntimeError, match=r"DataLoader worker.*worker 1 \(pid \d+\) was reading pipe:kill"):
        list(EpochLoader(stream, 4, num_workers=2))


def test_lightning_trainer_runs_an_epoch_of_typed_batches(root):
    import lightning as L

    class Probe(L.LightningModule):
        def __init__(self):
            super().__init__()
            self.w = torch.nn.Parameter(torch.zeros(()))
            self.seen = Counter()

        def training_step(self, batch, _):
            assert isinstance(batch, Batch)
            self.seen["train"] += 1
            return (self.w - batch.images.mean()) ** 2

        def validation_step(self, batch, _):
            self.seen.update(batch.keys)

        def configure_optimizers(self):
            return torch.optim.SGD(self.parameters(), lr=0.1)

    dm = MultiViewDataModule(root=str(root), batch_size=2, eval_batch_size=4, image_size=(8, 12))
    probe = Probe()
    trainer = L.Trainer(accelerator="cpu", devices=1, max_epochs=1, logger=False, enable_checkpointing=False,
                        enable_progress_bar=False, enable_model_summary=False, num_sanity_val_steps=0)  # fmt: skip
    trainer.fit(probe, datamodule=dm)
    assert probe.seen["train"] == N_TRAIN // 2
    assert {k: v for k, v in probe.seen.items() if k != "train"} == {f"val_{i}": 1 for i in (0, 2, 3, 5, 6)}


@pytest.mark.parametrize("mode", ["dist", pytest.param("lightning", marks=pytest.mark.slow)])
def test_ddp_two_cpu_ranks_equal_batches_and_disjoint_samples(root, tmp_path, mode):
    out = tmp_path / "ddp.json"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    script = Path(__file__).with_name("ddp_check.py")
    cmd = [sys.executable, str(script), str(root), str(out), mode]
    proc = subprocess.run(cmd, env=env, capture_output=True, timeout=300)
    assert proc.returncode == 0, proc.stderr.decode()[-3000:]
    ranks = json.loads(out.read_text())
    train = [[k for keys, _ in r["train"]["batches"] for k in keys] for r in ranks]
    assert ranks[0]["train"]["len"] == ranks[1]["train"]["len"] == N_TRAIN // 4
    assert [len(r["train"]["batches"]) for r in ranks] == [2, 2] and not set(train[0]) & set(train[1])
    val = [[(k, v) for keys, valid in r["val"]["batches"] for k, v in zip(keys, valid)] for r in ranks]
    assert ranks[0]["val"]["len"] == ranks[1]["val"]["len"] == 2
    valid = [k for items in val for k, v in items if v]
    assert sorted(valid) == sorted(f"val_{i}" for i in (0, 2, 3, 5, 6))
    assert sum(not v for items in val for _, v in items) == 1  # 5 samples on 2 ranks: one padding repeat
