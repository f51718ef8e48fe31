"""Streaming multi-view DataModule over webdataset shard sets (DESIGN §4.1, §8).

Every split is read by a ``webdataset.DataPipeline`` of webdataset's own stages, built inside each
DataLoader worker. Two reading modes, chosen by the split's view sampler:

- ``random`` (training): ``wds.SimpleShardList`` → ``wds.split_by_node`` (with the rank captured in the
  main process, so spawn-started workers split right too) → ``wds.split_by_worker`` → a seeded
  ``wds.shuffle`` of the worker's shards, repeated pass after pass; or, with ``resampled``,
  ``wds.ResampledShards`` (shards drawn with replacement, seeded per rank, worker and epoch). Then
  :func:`unisplat.data.shards.read_shards` (``wds.tarfile_to_samples`` with a handler, truncation checked
  against ``index.json``), a seeded ``wds.shuffle`` buffer, ``wds.decode`` + validation, view
  selection and ``wds.batched``. The loader cuts every epoch at the same number of batches on every
  rank (``DataPipeline.with_epoch``). Without ``resampled`` no sample is read on two ranks, and an epoch reads
  each sample once only when the shards deal evenly to the ranks x workers (a warning says otherwise).
- ``index`` (evaluation): the non-null keys of ``evaluation_index.json`` are dealt to ranks by sample
  (key i -> rank i mod world), each rank's list is padded to the same length with repeats flagged
  ``valid=False``, and every sample is seen exactly once. Every worker reads every shard but decodes only
  its own keys (``wds.select`` before ``wds.decode``).

Mixed training sets (``train_mix``, the paper's ScanNet + ScanNet++ pretraining): each set gets its own shard
stages and reader (as above, per set), and ``wds.RandomMix`` draws every training sample from set s with
probability w_s / Σ w (:func:`seeded_mix` feeds its draws from the stream's seeded generator). Decoding, view
selection and batching follow the mix, so a batch can hold clips of several sets.

All randomness derives from ``seed`` and the epoch, so equal seeds give equal batches.
"""

from __future__ import annotations

import logging
import math
import multiprocessing
import os
import random
import re
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Literal

import lightning as L
import torch
import webdataset as wds
from torch.utils.data import DataLoader, IterableDataset, get_worker_info

from unisplat.types import Batch

from .schema import CLASSES, SampleError
from .shards import (
    BadSamples,
    SkipCounter,
    class_counts,
    decode_samples,
    expand_urls,
    index_class_counts,
    index_urls,
    read_evaluation_index,
    read_index,
    read_shards,
    shard_counts,
)
from .views import IndexViewSampler, RandomViewSampler, collate_clips, prepare_clip

log = logging.getLogger(__name__)
SPLITS = ("train", "val", "test")


@contextmanager
def _rank_environment(rank: int, world_size: int):
    """webdataset reads the rank from ``RANK`` / ``WORLD_SIZE`` before torch.distributed; set them for the
    moment ``wds.split_by_node`` looks (a spawn-started worker has no process group to ask)."""
    old = {name: os.environ.get(name) for name in ("RANK", "WORLD_SIZE")}
    os.environ["RANK"], os.environ["WORLD_SIZE"] = str(rank), str(world_size)
    try:
        yield
    finally:
        for name, value in old.items():
            if value is None:
                os.environ.pop(name, None)
            else:
                os.environ[name] = value


def split_by_node(rank: int, world_size: int) -> Callable[[Iterable[dict]], Iterator[dict]]:
    """``wds.split_by_node`` for the given (captured) rank, whatever the process it runs in."""

    def stage(src: Iterable[dict]) -> Iterator[dict]:
        shards = wds.split_by_node(src)
        with _rank_environment(rank, world_size):  # split_by_node reads the rank at its first step
            first = next(shards, None)
        if first is None:
            return
        yield first
        yield from shards

    return stage


def seeded_mix(pipelines: list, weights: list[float], rng: random.Random) -> Iterator[dict]:
    """``wds.RandomMix(pipelines, weights)``: each sample from pipeline i with probability w_i / Σ w.

    webdataset 1.0.2 draws with the global ``random.random()``; each draw here runs with ``rng``'s state swapped
    in (and the caller's global state put back), so the mix follows the stream's seed and leaves the global
    generator alone.
    """
    mix = iter(wds.RandomMix(pipelines, list(weights)))
    state = rng.getstate()
    while True:
        outer = random.getstate()
        random.setstate(state)
        try:
            sample = next(mix)
        except StopIteration:
            return
        finally:
            state = random.getstate()
            random.setstate(outer)
        yield sample


class ShardProgress:
    """Which shard each DataLoader worker is reading, in memory shared with the workers, so that a worker
    that dies (killed, out of memory, a crash in native code) is reported with the shard it was in."""

    def __init__(self, urls: list[str], num_workers: int) -> None:
        self.urls = list(urls)
        self._position = {url: i for i, url in enumerate(self.urls)}
        self._slots = multiprocessing.get_context("spawn").Array("q", [-1] * (2 * max(1, num_workers)), lock=False)

    def reading(self, worker: int, url: str) -> None:
        """Record (in the worker) that ``worker`` now reads ``url``."""
        self._slots[2 * worker] = os.getpid()
        self._slots[2 * worker + 1] = self._position.get(url, -1)

    def describe(self, pids: set[int] | None = None) -> str:
        """``worker i (pid p) was reading URL`` for the workers with those pids (all if none match)."""
        rows = []
        for worker in range(len(self._slots) // 2):
            pid, shard = self._slots[2 * worker], self._slots[2 * worker + 1]
            if pid >= 0 and shard >= 0:
                rows.append((pid, f"worker {worker} (pid {pid}) was reading {self.urls[shard]}"))
        chosen = [text for pid, text in rows if pids and pid in pids] or [text for _, text in rows]
        return "; ".join(chosen) or "no worker had opened a shard yet"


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
        expected: dict[str, int] | None = None,
        sources: list[list[str]] | None = None,
        weights: list[float] | None = None,
        occupancy_classes: int | None = None,
    ) -> None:
        super().__init__()
        self.context_range = context_range
        if sources is not None:
            if weights is None or len(weights) != len(sources) or not all(w > 0 for w in weights):
                raise ValueError(f"ClipStream: one weight > 0 per source is needed, got {weights!r} for {len(sources)}")
            urls = [url for source in sources for url in source]
        self.sources, self.weights = sources, weights
        self.urls, self.sampler, self.batch_size, self.image_size = urls, sampler, batch_size, image_size
        self.rank, self.world_size = rank, world_size
        self.resampled, self.shardshuffle, self.shuffle_buffer, self.seed = resampled, shardshuffle, shuffle_buffer, seed
        self.skip_bad, self.counter, self.num_classes = skip_bad, counter, num_classes
        self.occupancy_classes = occupancy_classes
        self.expected = shard_counts(urls) if expected is None else expected
        self.epoch = 0
        self.index_mode = isinstance(sampler, IndexViewSampler)
        self.progress: ShardProgress | None = None  # set by EpochLoader when it starts worker processes

    def _on_shard(self, worker: int) -> Callable[[str], None] | None:
        progress = self.progress
        return None if progress is None else (lambda url: progress.reading(worker, url))

    def _rng(self, worker: int, *extra: object) -> random.Random:
        return random.Random("-".join(map(str, (self.seed, self.epoch, self.rank, worker, *extra))))

    def _bad(self) -> BadSamples:
        return BadSamples(self.skip_bad, self.counter)

    def _shards(self, worker: int, urls: list[str] | None = None, *tag: object) -> list:
        """The shard-list stages: resampled (with replacement), or split by rank and worker and shuffled."""
        urls = self.urls if urls is None else urls
        if self.resampled:
            worker_seed = self._rng(worker, "resampled", *tag).getrandbits(31)
            return [wds.ResampledShards(urls, seed=self.seed, worker_seed=lambda: worker_seed, deterministic=True)]
        stages = [wds.SimpleShardList(urls), split_by_node(self.rank, self.world_size), wds.split_by_worker]
        if self.shardshuffle:
            n = len(urls)
            stages.append(wds.shuffle(n, initial=n, rng=self._rng(worker, "shards", *tag)))
        return stages

    def _read(self, worker: int, bad: BadSamples, urls: list[str] | None = None, *tag: object) -> wds.DataPipeline:
        """Raw samples of ``urls`` (default: all), shard after shard, pass after pass, through the shuffle buffer."""
        urls = self.urls if urls is None else urls
        buffer = self.shuffle_buffer
        pipeline = wds.DataPipeline(
            *self._shards(worker, urls, *tag),
            read_shards(self.expected, bad, max_empty=2 * len(urls) + 1, on_shard=self._on_shard(worker)),
            wds.shuffle(buffer, initial=buffer, rng=self._rng(worker, "buffer", *tag)) if buffer > 1 else None,
        )
        return pipeline if self.resampled else pipeline.repeat()  # passes over this worker's shards

    def _random_clips(self, worker: int) -> Iterator[dict]:
        bad = self._bad()
        if self.sources is None or len(self.sources) == 1:
            raw = self._read(worker, bad)
        else:
            pipelines = [self._read(worker, bad, urls, "source", i) for i, urls in enumerate(self.sources)]
            raw = wds.DataPipeline(lambda: seeded_mix(pipelines, self.weights, self._rng(worker, "mix")))
        decode = decode_samples(bad, self.num_classes, self.occupancy_classes)
        pipeline = wds.DataPipeline(raw, *decode, self._select_views(worker, bad))
        return iter(pipeline)

    def _select_views(self, worker: int, bad: BadSamples) -> Callable[[Iterable[dict]], Iterator[dict]]:
        def stage(samples: Iterable[dict]) -> Iterator[dict]:
            clips_made = 0
            for sample in samples:
                try:
                    n_context = self._batch_context_views(worker, clips_made)
                    selection = self.sampler(sample["__key__"], int(sample["meta"]["views"]), self.epoch, n_context)
                except ValueError as err:
                    bad(SampleError(sample.get("__url__", "?"), sample["__key__"], "views", str(err)))
                    continue
                clips_made += 1
                yield prepare_clip(sample, selection, self.image_size)

        return stage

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
        bad = self._bad()
        pipeline = wds.DataPipeline(
            wds.SimpleShardList(self.urls),
            read_shards(self.expected, bad, on_shard=self._on_shard(worker)),
            wds.select(lambda s: s["__key__"] in wanted and s["__key__"] not in seen),
            *decode_samples(bad, self.num_classes, self.occupancy_classes),
        )
        last = None
        for sample in pipeline:
            seen.add(sample["__key__"])
            views = int(sample["meta"]["views"])
            last = prepare_clip(sample, self.sampler(sample["__key__"], views), self.image_size)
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
        clips = self._index_clips(worker, num_workers) if self.index_mode else self._random_clips(worker)
        return iter(wds.batched(self.batch_size, collation_fn=collate_clips, partial=self.index_mode)(clips))


class EpochLoader(DataLoader):
    """A DataLoader over a :class:`ClipStream` that yields exactly ``num_batches`` batches per epoch.

    It sets the stream's epoch (``epoch_fn``, else its own iteration count) before each epoch; with
    ``repeat`` the epoch is ``wds.DataPipeline(loader).with_epoch(num_batches)``: the stream restarts if
    it ends early, and an epoch that cannot be filled raises rather than giving one rank fewer batches.
    A worker process that dies raises torch's RuntimeError extended with the shard it was reading.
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
        if num_workers > 0:
            stream.progress = ShardProgress(stream.urls, num_workers)

    def _one_pass(self) -> Iterator[Batch]:
        try:
            yield from DataLoader.__iter__(self)
        except RuntimeError as err:
            progress = self.dataset.progress
            if progress is None or "DataLoader worker" not in str(err):
                raise
            listed = re.search(r"pid(?:\(s\))?\s*([\d,\s]+)", str(err))  # "(pid 12)" or "(pid(s) 12, 13)"
            pids = {int(p) for p in re.findall(r"\d+", listed.group(1))} if listed else set()
            raise RuntimeError(f"{err}; {progress.describe(pids)}") from err

    def __len__(self) -> int:
        return self.num_batches

    def __iter__(self) -> Iterator[Batch]:
        self.dataset.epoch = self.epoch_fn() if self.epoch_fn is not None else self.iterations
        self.iterations += 1
        if not self.repeat:
            yield from self._one_pass()
            return
        produced = 0
        for batch in wds.DataPipeline(self._one_pass).with_epoch(self.num_batches):
            produced += 1
            yield batch
        if produced < self.num_batches:
            raise RuntimeError(
                f"rank {self.dataset.rank}: {len(self.dataset.urls)} shards gave {produced} of "
                f"{self.num_batches} batches (all bad or empty?)"
            )


def _reader_shares(urls: list[str], counts: dict[str, int], world: int, workers: int) -> list[int | None]:
    """Samples each reader (rank-major, then worker) gets without resampling: ``wds.split_by_node`` deals
    shard i to rank i mod world, ``wds.split_by_worker`` a rank's j-th shard to worker j mod workers. None where
    a reader has a shard of unknown count (no ``index.json`` lists it)."""
    shares: list[int | None] = []
    for rank in range(world):
        for worker in range(max(1, workers)):
            shards = urls[rank::world][worker :: max(1, workers)]
            shares.append(sum(counts[u] for u in shards) if all(u in counts for u in shards) else None)
    return shares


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
        train_mix: train on several shard sets mixed by weight, ``{set: weight}``: each training sample comes
            from set s with probability w_s / Σ w (``wds.RandomMix``; the paper pretrains on ScanNet + ScanNet++).
            A set is a converted data root (its ``train/index.json``), a shard-set folder (its ``index.json``)
            or a webdataset URL spec. It replaces ``train_urls`` / ``<root>/train``; val and test still come from
            ``root`` (or ``val_urls`` / ``test_urls``). The sets must share one class list and one occupancy
            class list (``occupancy_classes``, else ``classes``). None: one set.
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
        train_mix: dict[str, float] | None = None,
        synthetic: dict | None = None,
    ) -> None:
        super().__init__()
        self.save_hyperparameters()
        if train_mix is not None:
            if not train_mix or not all(isinstance(w, (int, float)) and w > 0 for w in train_mix.values()):
                raise ValueError(f"MultiViewDataModule: train_mix must map each shard set to a weight > 0, got {train_mix!r}")
            if train_urls is not None:
                raise ValueError("MultiViewDataModule: give train_mix or train_urls, not both")
        self.train_mix = None if train_mix is None else {str(k): float(w) for k, w in train_mix.items()}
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

    def _source(self, split: str) -> tuple[list[str], int | None, dict[str, int | None]]:
        """(shard urls, sample count if known, class counts (:func:`class_counts`)) of ``split``.

        Explicit ``{split}_urls`` win over ``root``, and so do their own counts: the samples the ``index.json``
        beside those shards lists for them (unknown when a shard has none) and that index's classes, never
        ``<root>/<split>``'s, which describe another set."""
        if self.urls[split] is not None:
            urls = expand_urls(self.urls[split])
            counts = shard_counts(urls, warn=False)
            samples = sum(counts.values()) if all(url in counts for url in urls) else None
            return urls, samples, index_class_counts(urls)
        folder = self._split_dir(split)
        if folder is None or not (folder / "index.json").is_file():
            where = f"{folder}/index.json" if folder is not None else "no root"
            raise FileNotFoundError(f"MultiViewDataModule: no shards for split {split!r} ({where}; set {split}_urls)")
        index = read_index(folder)
        return index_urls(folder), index["samples"], class_counts(index)

    def _mix_sources(self) -> tuple[list[list[str]], list[float], int | None, dict[str, int | None]]:
        """(urls per set, weights, total sample count if every set's is known, class counts) of train_mix."""
        sources, samples, classes, occupancy, layouts, first = [], 0, {}, {}, {}, None
        for spec in self.train_mix:
            folder = next((f for f in (Path(spec) / "train", Path(spec)) if (f / "index.json").is_file()), None)
            if folder is None:
                sources.append(expand_urls(spec))
                samples = None
                continue
            index = read_index(folder)
            sources.append(index_urls(folder))
            samples = None if samples is None else samples + int(index["samples"])
            classes[spec] = list(index["classes"])
            occupancy[spec] = list(index.get("occupancy_classes", index["classes"]))  # own list, else classes'
            layouts[spec] = (index.get("height"), index.get("width"))
            first = index if first is None else first
        if len({tuple(c) for c in classes.values()}) > 1:
            raise ValueError(f"MultiViewDataModule: train_mix sets have different class lists: {classes}")
        if len({tuple(c) for c in occupancy.values()}) > 1:
            raise ValueError(f"MultiViewDataModule: train_mix sets have different occupancy class lists: {occupancy}")
        if self.image_size is None and len(set(layouts.values())) > 1:
            raise ValueError(f"MultiViewDataModule: train_mix sets are stored at different sizes {layouts}; set image_size")
        return sources, list(self.train_mix.values()), samples, class_counts(first)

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
        train = split == "train"
        sources = weights = None
        if train and self.train_mix is not None:
            sources, weights, samples, class_args = self._mix_sources()
            urls = [url for source in sources for url in source]
        else:
            urls, samples, class_args = self._source(split)
        sampler = self._sampler(split)
        rank, world = _rank_and_world(self.trainer)
        resampled = train and self.resampled
        batch_size = self.batch_size if train else self.eval_batch_size
        if not resampled and len(urls) < world and not isinstance(sampler, IndexViewSampler):
            raise ValueError(
                f"{split}: {len(urls)} shards cannot be split across {world} ranks; write more shards or use resampled"
            )
        readers = world * max(1, self.num_workers)  # a mixed set must reach every reader, or its share is lost there
        for shards in sources if sources is not None and not resampled else []:
            if len(shards) < readers:
                raise ValueError(
                    f"{split}: train_mix set {shards[0]}, ... has {len(shards)} shards for {world} ranks x "
                    f"{max(1, self.num_workers)} workers; write more shards or use resampled"
                )
        expected = shard_counts(urls)
        if train and not resampled and not isinstance(sampler, IndexViewSampler) and sources is None:
            shares = _reader_shares(urls, expected, world, self.num_workers)
            if len(set(shares)) > 1:  # every reader yields the same number of batches per epoch
                log.warning(
                    "%s: %d shards over %d ranks x %d workers give the readers %s samples: every epoch, readers "
                    "with fewer samples repeat some and readers with more leave some out; use resampled (the "
                    "default) or a shard count and size that split evenly", split, len(urls), world,
                    max(1, self.num_workers), ["?" if n is None else n for n in shares],
                )  # fmt: skip
        counter = self._counters.setdefault(split, SkipCounter())
        stream = ClipStream(
            urls, sampler, batch_size, self.image_size, rank, world, resampled=resampled,
            shardshuffle=train and self.shardshuffle, shuffle_buffer=self.shuffle_buffer if train else 0,
            seed=self.seed, skip_bad=self.skip_bad, counter=counter, **class_args,
            context_range=(self.n_context, self.n_context_max) if train and self.n_context_max else None,
            expected=expected, sources=sources, weights=weights,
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


__all__ = ["ClipStream", "EpochLoader", "MultiViewDataModule", "seeded_mix"]
