"""Streaming multi-view DataModule over webdataset shard sets (DESIGN §4.1, §8).

Two reading modes, chosen by the split's view sampler:

- ``random`` (training): shards are split by rank, then by DataLoader worker (as ``wds.split_by_node`` /
  ``wds.split_by_worker``, with the rank captured in the main process so spawn-started workers split
  right too); each worker loops over its shards without end (``resampled``: draws them with
  replacement), shuffles samples in a seeded buffer, and the loader cuts every epoch at the same number
  of batches on every rank. Without ``resampled`` no sample is read on two ranks.
- ``index`` (evaluation): the non-null keys of ``evaluation_index.json`` are dealt to ranks by sample
  (key i -> rank i mod world), each rank's list is padded to the same length with repeats flagged
  ``valid=False``, and every sample is seen exactly once. Every worker reads every shard but decodes only
  its own keys.

All randomness derives from ``seed`` and the epoch, so equal seeds give equal batches.
"""

from __future__ import annotations

import itertools
import logging
import math
import random
from collections.abc import Callable, Iterator
from itertools import islice
from pathlib import Path
from typing import Literal

import lightning as L
import torch
from torch.utils.data import DataLoader, IterableDataset, get_worker_info
from webdataset.filters import shuffle as wds_shuffle

from unisplat.types import Batch

from .schema import CLASSES, SampleError
from .shards import SkipCounter, expand_urls, index_urls, iter_shard, read_evaluation_index, read_index
from .views import IndexViewSampler, RandomViewSampler, ViewSelection, collate_clips, prepare_clip

log = logging.getLogger(__name__)
SPLITS = ("train", "val", "test")


class ClipStream(IterableDataset):
    """Collated :class:`Batch` es of one split for one rank; see the module docstring for the two modes."""

    def __init__(
        self,
        urls: list[str],
        sampler: RandomViewSampler | IndexViewSampler,
        batch_size: int,
        image_size: tuple[int, int] | None,
        rank: int = 0,
        world_size: int = 1,
        resampled: bool = False,
        shardshuffle: bool = False,
        shuffle_buffer: int = 0,
        seed: int = 0,
        skip_bad: bool = False,
        counter: SkipCounter | None = None,
        num_classes: int = len(CLASSES),
        context_range: tuple[int, int] | None = None,
    ) -> None:
        super().__init__()
        self.context_range = context_range
        self.urls, self.sampler, self.batch_size, self.image_size = urls, sampler, batch_size, image_size
        self.rank, self.world_size = rank, world_size
        self.resampled, self.shardshuffle, self.shuffle_buffer, self.seed = resampled, shardshuffle, shuffle_buffer, seed
        self.skip_bad, self.counter, self.num_classes = skip_bad, counter, num_classes
        self.epoch = 0
        self.index_mode = isinstance(sampler, IndexViewSampler)

    def _rng(self, worker: int, *extra: object) -> random.Random:
        return random.Random("-".join(map(str, (self.seed, self.epoch, self.rank, worker, *extra))))

    def _clip(self, sample: dict, selection: ViewSelection) -> dict:
        return prepare_clip(sample, selection, self.image_size)

    def _samples(self, url: str, keys: set[str] | None = None) -> Iterator[dict]:
        return iter_shard(url, self.skip_bad, self.counter, self.num_classes, keys)

    def _read(self, urls: Iterator[str]) -> Iterator[dict]:
        """Samples of the shards ``urls``; stops if a long run of shards yields nothing (all bad or empty)."""
        empty_run = 0
        for url in urls:
            got = False
            for sample in self._samples(url):
                got = True
                yield sample
            empty_run = 0 if got else empty_run + 1
            if empty_run > 2 * len(self.urls):
                return

    def _passes(self, worker: int, num_workers: int) -> Iterator[Iterator[dict]]:
        """Sample streams shuffled separately: one endless resampled stream, or one per pass over this worker's
        shards (split by rank, then by worker, as ``wds.split_by_node`` / ``wds.split_by_worker``)."""
        if self.resampled:
            rng = self._rng(worker, "resampled")
            yield self._read(rng.choice(self.urls) for _ in itertools.count())
            return
        shards = list(islice(islice(self.urls, self.rank, None, self.world_size), worker, None, num_workers))
        for repeat in itertools.count() if shards else ():
            order = list(shards)
            if self.shardshuffle:
                self._rng(worker, "pass", repeat).shuffle(order)
            yield self._read(iter(order))

    def _random_clips(self, worker: int, num_workers: int) -> Iterator[dict]:
        clips_made = 0
        for repeat, stream in enumerate(self._passes(worker, num_workers)):
            if self.shuffle_buffer > 1:
                rng = self._rng(worker, "buffer", repeat)
                stream = wds_shuffle(self.shuffle_buffer, initial=self.shuffle_buffer, rng=rng)(stream)
            got = False
            for sample in stream:
                got = True
                try:
                    n_context = self._batch_context_views(worker, clips_made)
                    selection = self.sampler(sample["__key__"], int(sample["meta"]["views"]), self.epoch, n_context)
                except ValueError as err:
                    bad = SampleError(sample.get("__url__", "?"), sample["__key__"], "views", str(err))
                    if not self.skip_bad:
                        raise bad from err
                    if self.counter is not None:
                        self.counter.add(bad)
                    continue
                clips_made += 1
                yield self._clip(sample, selection)
            if not got:
                return

    def _batch_context_views(self, worker: int, clips_made: int) -> int | None:
        """Context views for the batch this clip falls in: one uniform draw from ``context_range`` per batch
        (every clip of a batch gets the same count, so it collates); None = the sampler's fixed count."""
        if self.context_range is None:
            return None
        lo, hi = self.context_range
        return self._rng(worker, "views", clips_made // self.batch_size).randint(lo, hi)

    def rank_items(self) -> list[tuple[str, bool]]:
        """This rank's (key, valid) list in index mode, padded with invalid repeats to the same length on all ranks."""
        keys = self.sampler.keys
        if not keys:
            raise ValueError(f"evaluation index for {self.urls[0]}...: no non-null entries")
        per_rank = math.ceil(len(keys) / self.world_size)
        mine = keys[self.rank :: self.world_size]
        fill = mine or keys
        return [(k, True) for k in mine] + [(fill[i % len(fill)], False) for i in range(per_rank - len(mine))]

    def num_index_batches(self, num_workers: int) -> int:
        """Batches per rank in index mode: each worker batches its share of :meth:`rank_items` separately."""
        items, workers = len(self.rank_items()), max(1, num_workers)
        return sum(math.ceil(len(range(w, items, workers)) / self.batch_size) for w in range(workers))

    def _index_clips(self, worker: int, num_workers: int) -> Iterator[dict]:
        wanted: dict[str, list[bool]] = {}
        for key, valid in self.rank_items()[worker::num_workers]:
            wanted.setdefault(key, []).append(valid)
        seen: set[str] = set()
        last = None
        for url in self.urls:
            for sample in self._samples(url, keys=set(wanted) - seen):
                seen.add(sample["__key__"])
                views = int(sample["meta"]["views"])
                last = self._clip(sample, self.sampler(sample["__key__"], views))
                for valid in wanted[sample["__key__"]]:
                    yield {**last, "valid": valid}
        missing = sorted(set(wanted) - seen)
        if not missing:
            return
        if not self.skip_bad or last is None:
            raise ValueError(
                f"evaluation index keys {missing[:5]}{'...' if len(missing) > 5 else ''} are missing or bad in "
                f"{len(self.urls)} shards ({self.urls[0]}, ...)"
            )
        for key in missing:  # keep batch counts equal on every rank: pad for what was lost
            if self.counter is not None:
                self.counter.add(SampleError(self.urls[0], key, "__key__", "in the evaluation index, not readable"))
            for _ in wanted[key]:
                yield {**last, "valid": False}

    def __iter__(self) -> Iterator[Batch]:
        info = get_worker_info()
        worker, num_workers = (info.id, info.num_workers) if info is not None else (0, 1)
        clips = self._index_clips(worker, num_workers) if self.index_mode else self._random_clips(worker, num_workers)
        batch: list[dict] = []
        for clip in clips:
            batch.append(clip)
            if len(batch) == self.batch_size:
                yield collate_clips(batch)
                batch = []
        if batch and self.index_mode:
            yield collate_clips(batch)


class EpochLoader(DataLoader):
    """A DataLoader over a :class:`ClipStream` that yields exactly ``num_batches`` batches per epoch.

    It sets the stream's epoch (``epoch_fn``, else its own iteration count) before each epoch; with
    ``repeat`` it restarts the stream if it ends early (like ``wds.WebLoader.with_epoch``).
    """

    def __init__(
        self,
        stream: ClipStream,
        num_batches: int,
        num_workers: int = 0,
        repeat: bool = True,
        epoch_fn: Callable[[], int] | None = None,
        **kwargs,
    ) -> None:
        super().__init__(stream, batch_size=None, num_workers=num_workers, persistent_workers=False, **kwargs)
        self.num_batches, self.repeat, self.epoch_fn, self.iterations = num_batches, repeat, epoch_fn, 0

    def __len__(self) -> int:
        return self.num_batches

    def __iter__(self) -> Iterator[Batch]:
        self.dataset.epoch = self.epoch_fn() if self.epoch_fn is not None else self.iterations
        self.iterations += 1
        produced = 0
        while produced < self.num_batches:
            fresh = 0
            for batch in super().__iter__():
                yield batch
                produced, fresh = produced + 1, fresh + 1
                if produced == self.num_batches:
                    return
            if not self.repeat:
                return
            if fresh == 0:
                raise RuntimeError(f"rank {self.dataset.rank}: no batches from {len(self.dataset.urls)} shards")


def _rank_and_world(trainer) -> tuple[int, int]:
    if trainer is not None:
        return int(trainer.global_rank), int(trainer.world_size)
    if torch.distributed.is_available() and torch.distributed.is_initialized():
        return torch.distributed.get_rank(), torch.distributed.get_world_size()
    return 0, 1


class MultiViewDataModule(L.LightningDataModule):
    """Multi-view scene clips streamed from webdataset shard sets, collated into :class:`unisplat.types.Batch`.

    Args:
        root: folder with one shard-set folder per split (``<root>/train/index.json``, ``<root>/val``, ...).
        train_urls: shards of the training split as a webdataset spec (path, brace pattern, ``pipe:``
            command, ``::``-joined) or a list; default: the shards listed in ``<root>/train/index.json``.
        val_urls: shards of the validation split (as ``train_urls``); default from ``<root>/val``.
        test_urls: shards of the test split (as ``train_urls``); default from ``<root>/test``.
        val_index: ``evaluation_index.json`` for the ``index`` sampler on val; default ``<root>/val/``'s.
        test_index: ``evaluation_index.json`` for the ``index`` sampler on test; default ``<root>/test/``'s.
        batch_size: clips per training batch (per rank).
        eval_batch_size: clips per validation/test batch; default ``batch_size``.
        num_workers: DataLoader worker processes per rank.
        image_size: model resolution (h, w); each view is cropped around its principal point to this
            aspect ratio and resized. Default: the shards' native resolution.
        n_context: context views per clip for the ``random`` sampler.
        n_target: target views per clip for the ``random`` sampler.
        n_context_max: train with a varying number of context views: each training batch draws its count
            uniformly from [n_context, n_context_max] (the paper's 2–8 views). None: always ``n_context``.
        context_gap: (lo, hi): the ``random`` sampler's context views span a window of lo..hi view indices
            (first to last context id), targets inside it (see ``RandomViewSampler``). None: any views.
        train_sampler: view sampler of the training split, ``random`` or ``index``.
        val_sampler: view sampler of the validation split.
        test_sampler: view sampler of the test split (and predict).
        resampled: training draws shards with replacement (an endless stream) instead of splitting them
            across ranks; without it no sample appears on two ranks.
        batches_per_epoch: training batches per epoch on every rank; default: the split's sample count
            (from ``index.json``) divided by world size × batch size (``random``-sampled evaluation splits
            always use that default).
        shuffle_buffer: training sample-shuffle buffer (0 or 1 = off).
        shardshuffle: permute each worker's shards on every pass (non-resampled training).
        seed: seed of every random choice (shard order, shuffling, view draws); equal seeds, equal batches.
        skip_bad: skip (and count, see ``skipped``) samples that break the schema instead of failing.
        synthetic: keyword arguments of ``unisplat.data.synthetic.ensure_synthetic(root, ...)`` (e.g.
            ``{scenes_per_split: {train: 256, val: 32, test: 32}, views: 4, res: 64}``), called in
            ``prepare_data``: it generates the splits whose ``index.json`` is missing under ``root`` and checks
            the others match. None: never generate.
    """

    def __init__(
        self,
        root: str | None = None,
        train_urls: str | list[str] | None = None,
        val_urls: str | list[str] | None = None,
        test_urls: str | list[str] | None = None,
        val_index: str | None = None,
        test_index: str | None = None,
        batch_size: int = 4,
        eval_batch_size: int | None = None,
        num_workers: int = 0,
        image_size: tuple[int, int] | None = None,
        n_context: int = 2,
        n_target: int = 1,
        n_context_max: int | None = None,
        context_gap: tuple[int, int] | None = None,
        train_sampler: Literal["random", "index"] = "random",
        val_sampler: Literal["random", "index"] = "index",
        test_sampler: Literal["random", "index"] = "index",
        resampled: bool = True,
        batches_per_epoch: int | None = None,
        shuffle_buffer: int = 32,
        shardshuffle: bool = True,
        seed: int = 0,
        skip_bad: bool = False,
        synthetic: dict | None = None,
    ) -> None:
        super().__init__()
        self.save_hyperparameters()
        for name, value in (("batch_size", batch_size), ("eval_batch_size", eval_batch_size or 1)):
            if value < 1:
                raise ValueError(f"MultiViewDataModule: {name} must be >= 1, got {value}")
        for split, sampler in zip(SPLITS, (train_sampler, val_sampler, test_sampler)):
            if sampler not in ("random", "index"):
                raise ValueError(f"MultiViewDataModule: {split}_sampler must be 'random' or 'index', got {sampler!r}")
        if image_size is not None and (len(image_size) != 2 or min(image_size) < 1):
            raise ValueError(f"MultiViewDataModule: image_size must be (h, w) of positive ints, got {image_size!r}")
        if synthetic is not None and root is None:
            raise ValueError("MultiViewDataModule: synthetic generation needs root (the folder to write)")
        self.root = Path(root) if root is not None else None
        self.urls = {"train": train_urls, "val": val_urls, "test": test_urls}
        self.index_files = {"val": val_index, "test": test_index}
        self.samplers_kind = {"train": train_sampler, "val": val_sampler, "test": test_sampler}
        self.batch_size, self.eval_batch_size = batch_size, eval_batch_size or batch_size
        self.num_workers, self.image_size = num_workers, tuple(image_size) if image_size is not None else None
        self.n_context, self.n_target = n_context, n_target
        if n_context_max is not None and n_context_max < n_context:
            raise ValueError(f"MultiViewDataModule: n_context_max ({n_context_max}) < n_context ({n_context})")
        self.n_context_max = n_context_max
        self.context_gap = None if context_gap is None else tuple(context_gap)
        if self.context_gap is not None:
            RandomViewSampler(n_context, n_target, seed, self.context_gap)  # validates the range now, not mid-epoch
        self.resampled, self.batches_per_epoch = resampled, batches_per_epoch
        self.shuffle_buffer, self.shardshuffle, self.seed = shuffle_buffer, shardshuffle, seed
        self.skip_bad, self.synthetic = skip_bad, synthetic
        self.null_entries: dict[str, int] = {}  # per split: null entries of its evaluation index (skipped)
        self._counters: dict[str, SkipCounter] = {}
        self._epochs = 0

    @property
    def skipped(self) -> dict[str, int]:
        """Bad samples skipped so far (``skip_bad``), per split."""
        return {split: counter.count for split, counter in self._counters.items()}

    def _split_dir(self, split: str) -> Path | None:
        return self.root / split if self.root is not None else None

    def prepare_data(self) -> None:
        if self.synthetic is None:
            return
        from unisplat.data.synthetic import ensure_synthetic  # generates missing splits, checks existing ones

        ensure_synthetic(str(self.root), **self.synthetic)

    def _source(self, split: str) -> tuple[list[str], int | None, int]:
        """(shard urls, sample count if known, number of classes) of ``split``."""
        folder = self._split_dir(split)
        index = read_index(folder) if folder is not None and (folder / "index.json").is_file() else None
        if self.urls[split] is not None:
            urls = expand_urls(self.urls[split])
        elif index is not None:
            urls = index_urls(folder)
        else:
            where = f"{folder}/index.json" if folder is not None else "no root"
            raise FileNotFoundError(f"MultiViewDataModule: no shards for split {split!r} ({where}; set {split}_urls)")
        classes = index["classes"] if index is not None else CLASSES
        return urls, (index["samples"] if index is not None else None), len(classes)

    def _sampler(self, split: str) -> RandomViewSampler | IndexViewSampler:
        if self.samplers_kind[split] == "random":
            return RandomViewSampler(self.n_context, self.n_target, self.seed, self.context_gap)
        path = self.index_files.get(split) or self._split_dir(split)
        if path is None:
            raise FileNotFoundError(f"MultiViewDataModule: {split}_sampler='index' needs {split}_index or root")
        sampler = IndexViewSampler(read_evaluation_index(path))
        self.null_entries[split] = sampler.num_null
        if sampler.num_null:
            log.info("%s: skipping %d null entries of the evaluation index (%s)", split, sampler.num_null, path)
        return sampler

    def _epoch(self) -> int:
        trainer = self.trainer
        if trainer is not None:
            return int(trainer.current_epoch)
        self._epochs += 1
        return self._epochs - 1

    def _loader(self, split: str) -> EpochLoader:
        urls, samples, num_classes = self._source(split)
        sampler = self._sampler(split)
        rank, world = _rank_and_world(self.trainer)
        train = split == "train"
        resampled = train and self.resampled
        batch_size = self.batch_size if train else self.eval_batch_size
        if not resampled and len(urls) < world and not isinstance(sampler, IndexViewSampler):
            raise ValueError(
                f"{split}: {len(urls)} shards cannot be split across {world} ranks; write more shards or use resampled"
            )
        counter = self._counters.setdefault(split, SkipCounter())
        stream = ClipStream(
            urls, sampler, batch_size, self.image_size, rank, world, resampled=resampled,
            shardshuffle=train and self.shardshuffle, shuffle_buffer=self.shuffle_buffer if train else 0,
            seed=self.seed, skip_bad=self.skip_bad, counter=counter, num_classes=num_classes,
            context_range=(self.n_context, self.n_context_max) if train and self.n_context_max else None,
        )  # fmt: skip
        if stream.index_mode:
            return EpochLoader(stream, stream.num_index_batches(self.num_workers), self.num_workers, repeat=False)
        num_batches = self.batches_per_epoch if train else None
        if num_batches is None:
            if samples is None:
                raise ValueError(f"{split}: the sample count is unknown (no index.json); set batches_per_epoch")
            num_batches = max(1, samples // (world * batch_size))
        epoch_fn = self._epoch if train else (lambda: 0)
        return EpochLoader(stream, num_batches, self.num_workers, repeat=True, epoch_fn=epoch_fn)

    def train_dataloader(self) -> EpochLoader:
        return self._loader("train")

    def val_dataloader(self) -> EpochLoader:
        return self._loader("val")

    def test_dataloader(self) -> EpochLoader:
        return self._loader("test")

    def predict_dataloader(self) -> EpochLoader:
        return self._loader("test")


__all__ = ["ClipStream", "EpochLoader", "MultiViewDataModule"]
