"""Shard sets: written with ``webdataset.TarWriter``, read through webdataset's pipeline stages.

A shard set is a folder of ``<split>-%06d.tar`` files plus ``index.json`` (schema version, sample count
per shard and in all, views, resolution, class list, ``sem_dim``, shard names; DESIGN §4.1) and, for
evaluation splits, ``evaluation_index.json``. Any webdataset reader reads the tars
(``webdataset.WebDataset(urls)`` gives ``meta.json``, ``rgb.0.png``, ``intrinsics.npy``, ... per sample;
see :mod:`unisplat.data.schema` for the files).

Writer API (what converters and teachers use; small and stable):

- ``with ShardWriter(out_dir, split, samples_per_shard=256, meta={...}, classes=CLASSES) as w:
  w.write(sample)`` — validates each sample dict, writes ``<split>-%06d.tar`` through
  ``webdataset.TarWriter`` as ``<name>.tmp`` + fsync + rename, and ``index.json`` last on a clean exit.
  An existing ``index.json`` is removed on entry and an exception inside the block leaves no index,
  so an interrupted write never looks complete.
- ``write_evaluation_index(out_dir, {key: None | {"context": [...], "target": [...], "overlap": ..., "tag": ...}})``
  — write it before the writer's block ends (the index marks a set complete).
- ``iter_shard(url)`` — the decoded, validated sample dicts of one shard (the form ``write`` takes).
- ``write_shard(path, samples)`` — one shard written atomically from sample dicts (e.g. a teacher's
  output for the samples of one input shard, computed in batches).
- ``rewrite_shard(src, transform, dst=None)`` — one shard rewritten atomically in schema v2, each sample
  through ``transform(sample) -> sample`` (same key, same order; e.g. teacher fields added); then
  ``update_index(shard_dir, {...})`` records what changed (``sem_dim``, teachers, ``schema_version``).
- ``read_index``, ``write_index``, ``read_evaluation_index``, ``index_urls``, ``shard_name``; ``class_counts(index)``
  gives the class counts samples are validated against (the readers take them from the ``index.json`` beside
  the shards by default, :func:`index_class_counts`; ``iter_shard(url, **class_counts(index))`` names them).

Reading (:func:`iter_samples`, and the DataModule) is a ``webdataset.DataPipeline`` of webdataset's
stages: a shard list, :func:`read_shards` (``webdataset.tarfile_to_samples`` with a handler, one shard
at a time), ``webdataset.decode`` with :func:`unisplat.data.schema.webdataset_decoder` (no pickle, no
torch.load: webdataset's default handlers are not used) and a validating ``webdataset.map``. A shard
cut between two samples is caught by comparing the samples read with ``index.json``'s per-shard count
(``shard_samples``); where no ``index.json`` lies beside the shards (``pipe:`` or other URLs) a
warning says, once, that a clean cut cannot be detected there. URL specs: paths, ``pipe:`` commands,
brace patterns (``train-{000000..000009}.tar``), ``::``-joined strings and lists.
"""

from __future__ import annotations

import json
import logging
import multiprocessing
import os
import re
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import Any

import webdataset as wds
from webdataset.autodecode import DecodingError
from webdataset.shardlists import expand_urls as _wds_expand_urls

from unisplat.files import write_text_atomic

from .schema import (
    CLASSES,
    READABLE_VERSIONS,
    SCHEMA_VERSION,
    SampleError,
    assemble,
    check_key,
    encode,
    validate_sample,
    webdataset_decoder,
)

log = logging.getLogger(__name__)

INDEX_FILE = "index.json"
EVALUATION_INDEX_FILE = "evaluation_index.json"


def shard_name(split: str, index: int) -> str:
    return f"{split}-{index:06d}.tar"


def _write_json_atomic(path: Path, obj: Any) -> None:
    write_text_atomic(path, json.dumps(obj, indent=1, sort_keys=True))


class _AtomicTar:
    """A ``webdataset.TarWriter`` into ``<path>.tmp``; :meth:`commit` fsyncs and renames it to ``path``."""

    def __init__(self, path: Path) -> None:
        self.path, self.tmp = path, path.with_name(path.name + ".tmp")
        self.file = open(self.tmp, "wb")
        # fixed metadata: the same samples give the same bytes on every run
        self.writer = wds.TarWriter(self.file, encoder=False, mtime=0, mode=0o644, user="unisplat", group="unisplat")

    def write(self, sample: dict) -> None:
        self.writer.write({"__key__": sample["__key__"], **encode(sample)})

    def commit(self) -> None:
        self.writer.close()
        self.file.flush()
        os.fsync(self.file.fileno())
        self.file.close()
        os.replace(self.tmp, self.path)

    def abort(self) -> None:
        try:
            self.writer.close()
        finally:
            self.file.close()
            self.tmp.unlink(missing_ok=True)


def _layout(sample: dict) -> dict[str, Any]:
    meta, sem = sample["meta"], sample.get("teacher", {}).get("sem")
    return {
        "views": meta["views"],
        "height": meta["height"],
        "width": meta["width"],
        "sem_dim": None if sem is None else int(sem.shape[1]),
    }


def _check_layout(expected: dict[str, Any] | None, sample: dict, where: str) -> dict[str, Any]:
    layout = _layout(sample)
    for name, value in layout.items():
        if expected is not None and value != expected[name]:
            raise SampleError(where, sample["__key__"], name, f"expected {expected[name]} as in this set, got {value}")
    return expected or layout


class ShardWriter:
    """Write validated samples into ``<out_dir>/<split>-%06d.tar`` shards (``webdataset.TarWriter``), atomically.

    Use as a context manager. Each tar is written as ``<name>.tmp``, fsynced and renamed when full or on
    exit; ``index.json`` (schema version, counts per shard and in all, views, resolution, classes,
    ``sem_dim``, shard names, plus ``meta``) is written last. An existing ``index.json`` is removed on
    entry, and an exception inside the ``with`` block removes the partial tar and writes no index, so an
    interrupted generation never looks complete. Stale shards of the split from an earlier write are
    removed on a clean exit.

    Args:
        out_dir: folder of the shard set (created if missing).
        split: split name, the shard file prefix (``train``, ``val``, ``test``).
        samples_per_shard: samples per tar.
        meta: extra entries for ``index.json`` (e.g. ``{"dataset": "synthetic", "seed": 0}``); an
            ``occupancy_classes`` list there is the one occupancy labels are checked against.
        classes: the class list label ids refer to (label k >= 1 is ``classes[k - 1]``).
    """

    def __init__(
        self,
        out_dir: str | os.PathLike,
        split: str,
        samples_per_shard: int = 256,
        meta: dict[str, Any] | None = None,
        classes: Iterable[str] = CLASSES,
    ) -> None:
        if samples_per_shard < 1:
            raise ValueError(f"ShardWriter: samples_per_shard must be >= 1, got {samples_per_shard}")
        if not re.fullmatch(r"[A-Za-z0-9_\-]+", split):
            raise ValueError(f"ShardWriter: split must be a plain name (letters, digits, _ -), got {split!r}")
        self.out_dir, self.split, self.samples_per_shard = Path(out_dir), split, samples_per_shard
        self.meta, self.classes = dict(meta or {}), list(classes)
        if "occupancy_classes" in self.meta:
            _check_occupancy_classes(self.meta["occupancy_classes"], f"ShardWriter({self.out_dir}, {split!r}): meta")
        self._counts = class_counts({**self.meta, "classes": self.classes})
        self.shards: list[str] = []
        self.shard_samples: list[int] = []
        self._tar: _AtomicTar | None = None
        self._in_shard = 0
        self._keys: set[str] = set()
        self._layout: dict[str, Any] | None = None

    def __enter__(self) -> "ShardWriter":
        self.out_dir.mkdir(parents=True, exist_ok=True)
        (self.out_dir / INDEX_FILE).unlink(missing_ok=True)
        return self

    def write(self, sample: dict) -> None:
        """Validate ``sample`` (raises :class:`SampleError`) and append it to the current shard."""
        where = str(self.out_dir / shard_name(self.split, len(self.shards)))
        validate_sample(sample, where, **self._counts)
        self._layout = _check_layout(self._layout, sample, where)
        if sample["__key__"] in self._keys:
            raise SampleError(where, sample["__key__"], "__key__", "duplicate key in this shard set")
        self._keys.add(sample["__key__"])
        if self._tar is None:
            self._tar = _AtomicTar(self.out_dir / shard_name(self.split, len(self.shards)))
        self._tar.write(sample)
        self._in_shard += 1
        if self._in_shard == self.samples_per_shard:
            self._close_shard()

    def _close_shard(self) -> None:
        assert self._tar is not None
        self._tar.commit()
        self.shards.append(self._tar.path.name)
        self.shard_samples.append(self._in_shard)
        self._tar, self._in_shard = None, 0

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is not None:
            if self._tar is not None:
                self._tar.abort()
            return
        if self._tar is not None:
            self._close_shard()
        if not self.shards:
            raise ValueError(f"ShardWriter({self.out_dir}, {self.split!r}): no samples were written")
        stale = re.compile(rf"^{re.escape(self.split)}-\d{{6}}\.tar$")
        for path in self.out_dir.iterdir():
            if stale.match(path.name) and path.name not in self.shards:
                path.unlink()
        index = {
            "schema_version": SCHEMA_VERSION,
            "split": self.split,
            "samples": sum(self.shard_samples),
            "classes": self.classes,
            "shards": self.shards,
            "shard_samples": self.shard_samples,
            **(self._layout or {}),
        }
        clash = set(self.meta) & set(index)
        if clash:
            raise ValueError(f"ShardWriter: meta must not set computed index entries {sorted(clash)}")
        write_index(self.out_dir, {**index, **self.meta})


def write_index(out_dir: str | os.PathLike, index: dict[str, Any]) -> None:
    """Write ``index.json`` atomically (temp file + rename)."""
    _write_json_atomic(Path(out_dir) / INDEX_FILE, index)


def read_index(shard_dir: str | os.PathLike) -> dict[str, Any]:
    """The ``index.json`` of a shard set, checked for a readable schema version and the entries readers need."""
    path = Path(shard_dir) / INDEX_FILE
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no shard index (an incomplete or missing shard set?)")
    try:
        index = json.loads(path.read_text())
    except ValueError as err:
        raise ValueError(f"{path}: unreadable JSON ({err})") from err
    if not isinstance(index, dict) or index.get("schema_version") not in READABLE_VERSIONS:
        version = index.get("schema_version") if isinstance(index, dict) else None
        raise ValueError(f"{path}: schema_version {version!r}, this reader reads {list(READABLE_VERSIONS)}")
    for name in ("samples", "shards", "classes", "views", "height", "width"):
        if name not in index:
            raise ValueError(f"{path}: missing entry {name!r}")
    counts = index.get("shard_samples")
    if counts is not None and (
        not isinstance(counts, list)
        or len(counts) != len(index["shards"])
        or not all(isinstance(n, int) and n >= 0 for n in counts)
    ):
        raise ValueError(f"{path}: 'shard_samples' must list one sample count per shard, got {counts!r}")
    if "occupancy_classes" in index:
        _check_occupancy_classes(index["occupancy_classes"], str(path))
    return index


def _check_occupancy_classes(names: Any, where: str) -> None:
    if not isinstance(names, list) or not names or not all(isinstance(n, str) for n in names):
        raise ValueError(f"{where}: 'occupancy_classes' must be a non-empty list of class names, got {names!r}")


def class_counts(index: dict[str, Any] | None) -> dict[str, int | None]:
    """The class counts a set's samples are validated against, as keyword arguments of :func:`validate_sample`
    and the readers: ``num_classes`` = len(``classes``), ``occupancy_classes`` = len(``occupancy_classes``)
    where the set has its own occupancy list, else None (occupancy labels use ``classes``, as in the synthetic
    sets). Without an index: :data:`CLASSES`."""
    if index is None:
        return {"num_classes": len(CLASSES), "occupancy_classes": None}
    occupancy = index.get("occupancy_classes")
    return {"num_classes": len(index["classes"]), "occupancy_classes": None if occupancy is None else len(occupancy)}


def _is_local(url: str) -> bool:
    return "://" not in url and not url.startswith("pipe:")


def _indexes_beside(urls: Iterable[str], strict: bool = True) -> dict[Path, dict | None]:
    """The ``index.json`` of each local shard URL's folder, in first-seen order; None where the folder has none,
    or (``strict`` False) where it is unreadable, which ``strict`` raises (:func:`read_index`)."""
    indexes: dict[Path, dict | None] = {}
    for url in urls:
        folder = Path(url).parent
        if not _is_local(url) or folder in indexes:
            continue
        try:
            indexes[folder] = read_index(folder) if (folder / INDEX_FILE).is_file() else None
        except ValueError:
            if strict:
                raise
            indexes[folder] = None
    return indexes


def index_class_counts(urls: Iterable[str]) -> dict[str, int | None]:
    """The class counts (:func:`class_counts`) of the shard set ``urls`` belong to, read from the ``index.json``
    beside each local shard; :data:`CLASSES`' where no shard has one (``pipe:`` and remote URLs, loose tars).

    Raises:
        ValueError: an ``index.json`` there is unreadable (see :func:`read_index`), or the shards come from
            sets whose class lists differ in length (their samples cannot be checked against one count).
    """
    found = [(folder, class_counts(index)) for folder, index in _indexes_beside(urls).items() if index is not None]
    for folder, counts in found[1:]:
        if counts != found[0][1]:
            raise ValueError(
                f"{folder / INDEX_FILE}: class counts {counts} differ from {found[0][0] / INDEX_FILE}'s {found[0][1]}; "
                "read the two sets separately, or pass num_classes (and occupancy_classes) explicitly"
            )
    return found[0][1] if found else class_counts(None)


def _class_counts_or_index(
    urls: list[str], num_classes: int | None, occupancy_classes: int | None
) -> tuple[int, int | None]:
    """The counts given, or (``num_classes`` None) :func:`index_class_counts`'s; an ``occupancy_classes`` given wins."""
    if num_classes is not None:
        return num_classes, occupancy_classes
    counts = index_class_counts(urls)
    return counts["num_classes"], counts["occupancy_classes"] if occupancy_classes is None else occupancy_classes


def update_index(shard_dir: str | os.PathLike, entries: dict[str, Any]) -> dict[str, Any]:
    """Merge ``entries`` into ``<shard_dir>/index.json`` (e.g. ``sem_dim``, a teacher list, ``schema_version``
    after :func:`rewrite_shard` rewrote every shard) and write it atomically; returns the new index."""
    index = {**read_index(shard_dir), **entries}
    if index["schema_version"] not in READABLE_VERSIONS:
        raise ValueError(f"update_index: schema_version must be one of {list(READABLE_VERSIONS)}")
    write_index(shard_dir, index)
    return read_index(shard_dir)


def index_urls(shard_dir: str | os.PathLike) -> list[str]:
    """Paths of the shards listed in ``<shard_dir>/index.json``."""
    return [str(Path(shard_dir) / name) for name in read_index(shard_dir)["shards"]]


def write_evaluation_index(out_dir: str | os.PathLike, entries: dict[str, dict | None]) -> None:
    """Write ``evaluation_index.json`` ({key: null | {"context": [...], "target": [...], "overlap": ...}}) atomically."""
    for key, entry in entries.items():
        _check_evaluation_entry(f"{out_dir}/{EVALUATION_INDEX_FILE}", key, entry)
    _write_json_atomic(Path(out_dir) / EVALUATION_INDEX_FILE, entries)


def read_evaluation_index(path: str | os.PathLike) -> dict[str, dict | None]:
    """Entries of an ``evaluation_index.json`` (a file, or the shard-set folder holding one), checked."""
    path = Path(path)
    if path.is_dir():
        path = path / EVALUATION_INDEX_FILE
    entries = json.loads(path.read_text())
    if not isinstance(entries, dict):
        raise ValueError(f"{path}: expected a JSON object {{key: entry | null}}")
    for key, entry in entries.items():
        _check_evaluation_entry(str(path), key, entry)
    return entries


def _check_evaluation_entry(where: str, key: str, entry: dict | None) -> None:
    problem = check_key(key)
    if problem:
        raise ValueError(f"{where}: entry {key!r}: key {problem}")
    if entry is None:
        return
    ok = isinstance(entry, dict) and all(
        isinstance(entry.get(name), list) and entry[name] and all(isinstance(i, int) and i >= 0 for i in entry[name])
        for name in ("context", "target")
    )
    if not ok:
        raise ValueError(
            f"{where}: entry {key!r}: expected null or {{'context': [int, ...], 'target': [int, ...], ...}}, got {entry!r}"
        )


def expand_urls(urls: str | Iterable[str]) -> list[str]:
    """A flat shard list from a webdataset URL spec (brace expansion, ``::`` joins) or a list of specs."""
    specs = [urls] if isinstance(urls, str) else list(urls)
    out = [url for spec in specs for url in _wds_expand_urls(spec)]
    if not out:
        raise ValueError(f"no shard URLs in {urls!r}")
    return out


_WARNED_UNCOUNTED: set[str] = set()


def shard_counts(urls: Iterable[str], warn: bool = True) -> dict[str, int]:
    """Expected sample count of each shard URL whose folder holds an ``index.json`` listing it.

    URLs without one (``pipe:`` commands, remote URLs, loose tars) are left out. A local tar is still
    checked for its end-of-archive blocks (:func:`tar_ends_cleanly`), which catches any cut; for the
    others, with ``warn``, a warning says once per process and first URL that a tar cut cleanly between
    two samples cannot be detected there.
    """
    urls = list(urls)
    counts: dict[str, int] = {}
    indexes = _indexes_beside(urls, strict=False)
    uncounted = []
    for url in urls:
        local = _is_local(url)
        index = indexes.get(Path(url).parent) if local else None
        name = Path(url).name
        if index is not None and index.get("shard_samples") is not None and name in index["shards"]:
            counts[url] = index["shard_samples"][index["shards"].index(name)]
        elif not local or not Path(url).is_file():
            uncounted.append(url)
    if warn and uncounted and uncounted[0] not in _WARNED_UNCOUNTED:
        _WARNED_UNCOUNTED.add(uncounted[0])
        log.warning(
            "%d shard(s) (%s%s) are not local files with an index.json beside them listing their sample counts: "
            "a tar cut cleanly between two samples cannot be detected there",
            len(uncounted), uncounted[0], ", ..." if len(uncounted) > 1 else "",
        )  # fmt: skip
    return counts


class SkipCounter:
    """Counts (and logs) skipped bad samples; shared with DataLoader worker processes."""

    def __init__(self) -> None:
        self._value = multiprocessing.get_context("spawn").Value("q", 0)

    def add(self, err: Exception) -> None:
        with self._value.get_lock():
            self._value.value += 1
        log.warning("skipping bad sample (%d so far): %s", self.count, err)

    @property
    def count(self) -> int:
        return int(self._value.value)


class BadSamples:
    """What a reader does with a :class:`SampleError`: raise it, or (``skip_bad``) count it in ``counter``
    and go on. Also a webdataset stage ``handler``: it turns webdataset's errors into SampleErrors first."""

    def __init__(self, skip_bad: bool = False, counter: SkipCounter | None = None) -> None:
        self.skip_bad, self.counter = skip_bad, counter

    def __call__(self, exn: Exception) -> bool:
        err = _as_sample_error(exn)
        if err is None:
            raise exn
        if not self.skip_bad:
            raise err from exn
        if self.counter is not None:
            self.counter.add(err)
        else:
            log.warning("skipping bad sample: %s", err)
        return True


def _as_sample_error(exn: Exception) -> SampleError | None:
    if isinstance(exn, SampleError):
        return exn
    if isinstance(exn, DecodingError):  # a decode handler failed on one file: name it
        cause = exn.__cause__ or exn
        return SampleError(str(exn.url), str(exn.key), str(exn.k), str(cause))
    return None


def _close_stream(source: dict) -> Exception | None:
    """Close the stream webdataset opened for a shard; a ``pipe:`` command's exit status is checked here."""
    stream = source.get("stream")
    if stream is None:
        return None
    try:
        stream.close()
    except Exception as err:  # gopen's Pipe raises IOError for a failed command
        return err
    return None


def _local_path(url: str) -> Path | None:
    if url.startswith("pipe:") or "://" in url:
        return None
    path = Path(url[5:] if url.startswith("file:") else url)
    return path if path.is_file() else None


def tar_ends_cleanly(path: str | os.PathLike) -> bool:
    """Whether a tar file ends in the end-of-archive blocks (two zero blocks) every tar writer adds.

    Python's tarfile (and so webdataset) stops silently when a tar is cut at a member boundary or inside
    a header; this is how a cut inside the last sample of a local shard is caught.
    """
    with open(path, "rb") as f:
        size = f.seek(0, os.SEEK_END)
        if size < 1024 or size % 512:
            return False
        f.seek(size - 1024)
        return not any(f.read(1024))


def _read_one_shard(url: str, expected: int | None, bad: BadSamples) -> Iterator[dict[str, Any]]:
    """Raw samples (``{"__key__", "__url__", suffix: bytes}``) of one shard via ``wds.tarfile_to_samples``.

    The last sample is held back until the shard ends: if the tar fails or holds fewer samples than
    ``expected``, it cannot be proven complete and is dropped with a :class:`SampleError` (field
    ``"tar"``) naming the shard and that sample, passed to ``bad``.
    """
    failures: list[Exception] = []

    def stop(exn: Exception) -> bool:  # any tar/stream error ends this shard
        failures.append(exn)
        return False

    source = {"url": url}
    samples = wds.tarfile_to_samples(handler=stop)(iter([source]))
    count, held, partial, done = 0, None, None, False
    try:
        for sample in samples:
            if failures:  # webdataset flushes the sample it was reading when the tar failed: incomplete
                partial = sample
                break
            if held is not None:
                yield held  # complete: the next sample has begun
            held, count = sample, count + 1
        done = True
    finally:
        closing = _close_stream(source)
    if not done:
        return
    if closing is not None:
        failures.append(closing)
    if partial is not None and held is not None:
        yield held
        held = None
    problem = None
    if failures:
        err = failures[0]
        problem = f"unreadable or truncated tar ({type(err).__name__}: {err.args[0] if err.args else err})"
    elif expected is not None and count != expected:
        problem = f"truncated tar: index.json lists {expected} samples, the tar holds {count}"
        if count > expected:
            problem = f"index.json lists {expected} samples, the tar holds {count}"
    elif (path := _local_path(url)) is not None and not tar_ends_cleanly(path):
        problem = "truncated tar: it lacks the end-of-archive blocks (cut inside its last sample?)"
    if problem is None:
        if held is not None:
            yield held
        return
    if held is not None and expected is not None and count > expected and not failures and problem.startswith("index"):
        yield held  # complete, just more than the index says
        held = None
    unproven = partial if partial is not None else held
    key = unproven["__key__"] if unproven is not None else f"(after {count} samples)"
    bad(SampleError(url, key, "tar", problem))


def read_shards(
    expected: dict[str, int] | None = None,
    bad: BadSamples | None = None,
    max_empty: int | None = None,
    on_shard: Callable[[str], None] | None = None,
) -> Callable[[Iterable[dict]], Iterator[dict]]:
    """A pipeline stage: shard dicts ``{"url": ...}`` (from ``wds.SimpleShardList`` / ``ResampledShards``) in,
    raw samples out, one shard at a time through ``wds.tarfile_to_samples`` with a handler.

    Args:
        expected: per-URL sample counts (:func:`shard_counts`); a shard that holds fewer is truncated.
        bad: what to do with a truncated or unreadable shard (default: raise :class:`SampleError`).
        max_empty: stop after this many shards in a row yielded nothing (an endless resampled stream over
            bad shards would otherwise never end).
        on_shard: called with each shard's URL before it is opened (e.g. to say which shard a worker reads).
    """
    expected = expected or {}
    bad = bad or BadSamples()

    def stage(src: Iterable[dict]) -> Iterator[dict]:
        empty = 0
        for shard in src:
            if on_shard is not None:
                on_shard(shard["url"])
            got = False
            for sample in _read_one_shard(shard["url"], expected.get(shard["url"]), bad):
                got = True
                yield sample
            empty = 0 if got else empty + 1
            if max_empty is not None and empty >= max_empty:
                return

    return stage


def _assemble_and_validate(num_classes: int, occupancy_classes: int | None = None) -> Callable[[dict], dict]:
    def fn(files: dict) -> dict:
        where = str(files.get("__url__", "?"))
        problem = check_key(files.get("__key__"))
        if problem:
            raise SampleError(where, str(files.get("__key__")), "__key__", problem)
        return validate_sample(assemble(files, where), where, num_classes, occupancy_classes)

    return fn


def decode_samples(
    bad: BadSamples | None = None, num_classes: int = len(CLASSES), occupancy_classes: int | None = None
) -> list:
    """Pipeline stages: ``wds.decode`` with this schema's file decoder only (no pickle / torch.load
    handlers), then a ``wds.map`` assembling and validating each sample dict (class counts: see
    :func:`class_counts`); errors go to ``bad``."""
    bad = bad or BadSamples()
    return [
        wds.decode(webdataset_decoder, pre=[], post=[], handler=bad),
        wds.map(_assemble_and_validate(num_classes, occupancy_classes), handler=bad),
    ]


def sample_pipeline(
    urls: list[str],
    skip_bad: bool = False,
    counter: SkipCounter | None = None,
    num_classes: int | None = None,
    keys: set[str] | None = None,
    expected: dict[str, int] | None = None,
    occupancy_classes: int | None = None,
) -> wds.DataPipeline:
    """A ``wds.DataPipeline`` of the decoded, validated samples of ``urls`` in order (see :func:`iter_samples`)."""
    num_classes, occupancy_classes = _class_counts_or_index(urls, num_classes, occupancy_classes)
    bad = BadSamples(skip_bad, counter)
    return wds.DataPipeline(
        wds.SimpleShardList(urls),
        read_shards(shard_counts(urls) if expected is None else expected, bad),
        wds.select(lambda s: s["__key__"] in keys) if keys is not None else None,
        *decode_samples(bad, num_classes, occupancy_classes),
    )


def iter_shard(
    url: str,
    skip_bad: bool = False,
    counter: SkipCounter | None = None,
    num_classes: int | None = None,
    keys: set[str] | None = None,
    expected: int | None = None,
    occupancy_classes: int | None = None,
) -> Iterator[dict]:
    """The decoded, validated sample dicts of one shard (the form ``ShardWriter.write`` takes).

    ``expected`` is its sample count (default: from the ``index.json`` beside it, if any). See
    :func:`iter_samples` for the other arguments (the class counts too).
    """
    counts = shard_counts([url]) if expected is None else {url: expected}
    return iter(sample_pipeline([url], skip_bad, counter, num_classes, keys, counts, occupancy_classes))


def iter_samples(
    urls: str | Iterable[str],
    skip_bad: bool = False,
    counter: SkipCounter | None = None,
    num_classes: int | None = None,
    keys: set[str] | None = None,
    occupancy_classes: int | None = None,
) -> Iterator[dict]:
    """Decoded, validated samples of every shard in ``urls``, in order.

    Bad samples raise :class:`SampleError` (naming shard, key and field), or with ``skip_bad`` are
    skipped, counted in ``counter`` and logged (a truncated or unreadable shard counts once and its
    remaining samples are lost). ``keys`` limits decoding to those sample keys. Shard counts come from
    the ``index.json`` beside the shards (see :func:`shard_counts`), and so do the class counts labels and
    boxes are checked against when ``num_classes`` is None (:func:`index_class_counts`; ``occupancy_classes``
    None then takes the index's too); pass ``num_classes`` (and ``occupancy_classes``) to check against others.
    """
    return iter(sample_pipeline(expand_urls(urls), skip_bad, counter, num_classes, keys, None, occupancy_classes))


def write_shard(
    path: str | os.PathLike,
    samples: Iterable[dict],
    num_classes: int = len(CLASSES),
    occupancy_classes: int | None = None,
) -> dict[str, Any]:
    """Write ``samples`` as one schema-v2 shard at ``path``, atomically (``webdataset.TarWriter`` into
    ``<path>.tmp``, fsync, rename once every sample is written; a failure leaves ``path`` as it was).

    Each sample is validated (class counts: see :func:`class_counts`); keys must be unique and views,
    resolution and ``sem_dim`` equal across the shard. The shard's ``index.json`` is not touched (see
    :func:`update_index`, or use :class:`ShardWriter` for a whole set). Returns ``{"shard": name,
    "samples": n, "views", "height", "width", "sem_dim"}``.
    """
    path = Path(path)
    tar = _AtomicTar(path)
    count, layout, keys = 0, None, set()
    try:
        for sample in samples:
            where = str(path)
            validate_sample(sample, where, num_classes, occupancy_classes)
            layout = _check_layout(layout, sample, where)
            if sample["__key__"] in keys:
                raise SampleError(where, sample["__key__"], "__key__", "duplicate key in this shard")
            keys.add(sample["__key__"])
            tar.write(sample)
            count += 1
        if count == 0:
            raise ValueError(f"write_shard: no samples for {path}")
    except BaseException:
        tar.abort()
        raise
    tar.commit()
    return {"shard": path.name, "samples": count, **(layout or {})}


def rewrite_shard(
    src: str | os.PathLike,
    transform: Callable[[dict], dict],
    dst: str | os.PathLike | None = None,
    num_classes: int | None = None,
    occupancy_classes: int | None = None,
) -> dict[str, Any]:
    """Rewrite one shard atomically in schema v2, every sample through ``transform``.

    Reads ``src`` completely (validated; truncation, and the class counts unless ``num_classes`` is given,
    checked against its ``index.json``) and writes ``transform(sample)`` for each sample, in order, with
    :func:`write_shard` to ``dst`` (default: ``src`` itself); ``dst`` changes only when every sample was read
    and written. ``transform`` must keep the sample's key (it may add, replace or drop fields) and its result
    must pass the schema. The index is not touched: record changes with :func:`update_index` (and
    ``schema_version: 2`` once every shard of a v1 set is rewritten). Returns what :func:`write_shard` returns.
    """
    src = Path(src)
    num_classes, occupancy_classes = _class_counts_or_index([str(src)], num_classes, occupancy_classes)

    def transformed() -> Iterator[dict]:
        for sample in iter_shard(str(src), num_classes=num_classes, occupancy_classes=occupancy_classes):
            out = transform(sample)
            if not isinstance(out, dict) or out.get("__key__") != sample["__key__"]:
                got = out.get("__key__") if isinstance(out, dict) else type(out).__name__
                raise SampleError(str(src), sample["__key__"], "__key__", f"transform must keep the key, got {got!r}")
            yield out

    return write_shard(dst if dst is not None else src, transformed(), num_classes, occupancy_classes)


__all__ = [
    "BadSamples",
    "ShardWriter",
    "SkipCounter",
    "class_counts",
    "decode_samples",
    "expand_urls",
    "index_class_counts",
    "index_urls",
    "iter_samples",
    "iter_shard",
    "read_evaluation_index",
    "read_index",
    "read_shards",
    "rewrite_shard",
    "sample_pipeline",
    "shard_counts",
    "shard_name",
    "update_index",
    "write_evaluation_index",
    "write_shard",
    "write_index",
]
