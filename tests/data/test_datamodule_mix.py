"""Mixed-dataset training (``MultiViewDataModule(train_mix=...)``, webdataset's RandomMix): the share of each set
over many draws, determinism, and the config that names the paper's two converted sets."""

from __future__ import annotations

import math
import random
from pathlib import Path

import pytest
import yaml
from conftest import plane_sample, write_set

from unisplat.data.datamodule import MultiViewDataModule

REPO = Path(__file__).resolve().parents[2]
SLIM = ("teacher", "boxes", "occ", "refer")


def slim(key: str, seed: int) -> dict:
    sample = plane_sample(key, views=2, hw=(8, 8), seed=seed)
    return {k: v for k, v in sample.items() if k not in SLIM}


@pytest.fixture(scope="module")
def two_sets(tmp_path_factory):
    root = tmp_path_factory.mktemp("mix")
    write_set(root / "scannet" / "train", "train", [slim(f"scannet_{i}", i) for i in range(6)], samples_per_shard=2)
    write_set(root / "scannetpp" / "train", "train", [slim(f"scannetpp_{i}", 10 + i) for i in range(4)], samples_per_shard=2)
    return root


def keys_drawn(dm: MultiViewDataModule) -> list[str]:
    return [key for batch in dm.train_dataloader() for key in batch.keys]


@pytest.mark.parametrize("resampled, batches", [(True, 25), (False, 10)])
def test_mixing_ratio_over_many_draws_is_within_binomial_tolerance(two_sets, resampled, batches):
    weights = {str(two_sets / "scannet"): 3.0, str(two_sets / "scannetpp"): 1.0}
    dm = MultiViewDataModule(train_mix=weights, batch_size=16, batches_per_epoch=batches, n_context=1, n_target=1,
                             resampled=resampled, shuffle_buffer=4, seed=3)
    state = random.getstate()
    keys = keys_drawn(dm)
    assert random.getstate() == state  # the mix's draws leave the global generator alone
    n, p = len(keys), 0.75
    first = sum(k.startswith("scannet_") for k in keys)
    assert n == 16 * batches and first + sum(k.startswith("scannetpp_") for k in keys) == n
    assert abs(first - n * p) <= 4 * math.sqrt(n * p * (1 - p)), (first, n)  # 4 sigma: 0.75 ± 0.09 / 0.14 (1:1 is 0.5)
    assert len(set(keys)) == 10  # every clip of both sets is drawn
    again = MultiViewDataModule(train_mix=weights, batch_size=16, batches_per_epoch=5, n_context=1, n_target=1,
                                resampled=resampled, shuffle_buffer=4, seed=3)
    assert keys_drawn(again) == keys[:80]  # equal seeds, equal batches


def test_train_mix_refuses_bad_weights_and_different_class_lists(two_sets, tmp_path):
    with pytest.raises(ValueError, match="weight > 0"):
        MultiViewDataModule(train_mix={str(two_sets / "scannet"): 0.0})
    with pytest.raises(ValueError, match="not both"):
        MultiViewDataModule(train_mix={str(two_sets / "scannet"): 1.0}, train_urls="x.tar")
    from unisplat.data.shards import ShardWriter

    with ShardWriter(tmp_path / "other" / "train", "train", 2, classes=["a", "b", "c", "d", "e", "f", "g", "h"]) as w:
        w.write(slim("other_0", 0))
    dm = MultiViewDataModule(train_mix={str(two_sets / "scannet"): 1.0, str(tmp_path / "other"): 1.0}, batch_size=2,
                             batches_per_epoch=1)
    with pytest.raises(ValueError, match="different class lists"):
        dm.train_dataloader()


def test_train_mix_refuses_sets_with_different_occupancy_class_lists(two_sets, tmp_path):
    from unisplat.classes import CLASSES
    from unisplat.data.shards import ShardWriter

    own = tmp_path / "own" / "train"
    with ShardWriter(own, "train", 1, meta={"occupancy_classes": ["chair", "table"]}) as w:
        for i in range(2):
            w.write(slim(f"own_{i}", i))
    dm = MultiViewDataModule(train_mix={str(two_sets / "scannet"): 1.0, str(tmp_path / "own"): 1.0}, batch_size=2,
                             batches_per_epoch=1)
    with pytest.raises(ValueError, match="different occupancy class lists: .*'chair', 'table'"):
        dm.train_dataloader()
    with ShardWriter(own, "train", 1, meta={"occupancy_classes": list(CLASSES)}) as w:  # the same list, stated
        for i in range(2):
            w.write(slim(f"own_{i}", i))
    assert len(keys_drawn(dm)) == 2


def test_paper_scannet_mix_config_names_the_two_converted_sets_and_single_set_configs_are_unchanged():
    config = yaml.safe_load((REPO / "configs" / "pretrain" / "paper_scannet_mix.yaml").read_text())
    data = config["data"]["init_args"]
    assert set(data["train_mix"]) == {"data/scannet", "data/scannetpp"}
    assert all(w > 0 for w in data["train_mix"].values()) and data["root"] == "data/scannet"
    for name in ("tiny.yaml", "small_128.yaml", "paper_vitl.yaml"):
        other = yaml.safe_load((REPO / "configs" / "pretrain" / name).read_text())
        assert "train_mix" not in other["data"].get("init_args", {})


def test_a_mixed_set_with_fewer_shards_than_readers_is_refused_without_resampling(two_sets):
    weights = {str(two_sets / "scannet"): 1.0, str(two_sets / "scannetpp"): 1.0}  # 3 and 2 shards
    dm = MultiViewDataModule(train_mix=weights, batch_size=2, batches_per_epoch=1, resampled=False, num_workers=3)
    with pytest.raises(ValueError, match="2 shards for 1 ranks x 3 workers"):
        dm.train_dataloader()
