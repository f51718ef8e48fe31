"""Shard sets on disk (DESIGN §4.1): atomic webdataset tar writing, ``index.json``, and a validating reader.

A shard set is a folder of ``<split>-%06d.tar`` files plus ``index.json`` (written last, so its presence
means the set is complete) and, for evaluation splits, ``evaluation_index.json``. Every tar ends with a
``__end__`` member holding its sample count (webdataset skips ``__*__`` names), so a truncated tar is
detected even when it was cut between two samples. Readers take webdataset URL specs: paths, ``pipe:``
commands, brace patterns (``train-{000000..000009}.tar``), ``::``-joined strings and lists.
"""

from __future__ import annotations

import io
import json
import logging
import multiprocessing
import os
import re
import tarfile
import zlib
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

from webdataset.gopen import gopen
from webdataset.shardlists import expand_urls as _wds_expand_urls

from unisplat.files import write_text_atomic

from .schema import CLASSES, SCHEMA_VERSION, SampleError, decode, encode, validate_sample

log = logging.getLogger(__name__)

END_MARKER = "__end__"
INDEX_FILE = "index.json"
EVALUATION_INDEX_FILE = "evaluation_index.json"
_TAR_ERRORS = (tarfile.TarError, OSError, EOFError, zlib.error)


def shard_name(split: str, index: int) -> str:
    return f"{split}-{index:06d}.tar"


def _write_json_atomic(path: Path, obj: Any) -> None:
    write_text_atomic(path, json.dumps(obj, indent=1, sort_keys=True))


def _tar_add(tar: tarfile.TarFile, name: str, data: bytes) -> None:
    info = tarfile.TarInfo(name)
    info.size, info.mtime, info.mode = len(data), 0, 0o644  # fixed metadata: identical bytes per run
    tar.addfile(info, io.BytesIO(data))


class ShardWriter:
    """Write validated samples into ``<out_dir>/<split>-%06d.tar`` shards, atomically.

    Use as a context manager. Each tar is written as ``<name>.tmp`` and renamed when full or on exit;
    ``index.json`` (counts, views, resolution, classes, ``sem_dim``, schema version, shard names) is written
    last. An existing ``index.json`` is removed on entry, and an exception inside the ``with`` block removes
    the partial tar and writes no index, so an interrupted generation never looks complete.

    Args:
        out_dir: folder of the shard set (created if missing).
        split: split name, the shard file prefix (``train``, ``val``, ``test``).
        samples_per_shard: samples per tar.
        meta: extra entries for ``index.json`` (e.g. ``{"dataset": "synthetic", "seed": 0}``).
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
        self.shards: list[str] = []
        self.shard_samples: list[int] = []
        self._tar: tarfile.TarFile | None = None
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
        validate_sample(sample, where, num_classes=len(self.classes))
        self._check_layout(sample, where)
        if sample["__key__"] in self._keys:
            raise SampleError(where, sample["__key__"], "__key__", "duplicate key in this shard set")
        self._keys.add(sample["__key__"])
        if self._tar is None:
            self._tar = tarfile.open(self._tmp_path(), mode="w", format=tarfile.USTAR_FORMAT)
        for suffix, data in encode(sample).items():
            _tar_add(self._tar, f"{sample['__key__']}.{suffix}", data)
        self._in_shard += 1
        if self._in_shard == self.samples_per_shard:
            self._close_shard()

    def _check_layout(self, sample: dict, where: str) -> None:
        meta = sample["meta"]
        sem = sample.get("teacher", {}).get("sem")
        layout = {
            "views": meta["views"],
            "height": meta["height"],
            "width": meta["width"],
            "sem_dim": None if sem is None else int(sem.shape[1]),
        }
        self._layout = self._layout or layout
        for name, value in layout.items():
            if value != self._layout[name]:
                raise SampleError(where, sample["__key__"], name, f"expected {self._layout[name]} as in this set")

    def _tmp_path(self) -> Path:
        return self.out_dir / (shard_name(self.split, len(self.shards)) + ".tmp")

    def _close_shard(self) -> None:
        assert self._tar is not None
        _tar_add(self._tar, END_MARKER, json.dumps({"samples": self._in_shard}).encode())
        self._tar.close()
        name = shard_name(self.split, len(self.shards))
        os.replace(self._tmp_path(), self.out_dir / name)
        self.shards.append(name)
        self.shard_samples.append(self._in_shard)
        self._tar, self._in_shard = None, 0

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is not None:
            if self._tar is not None:
                self._tar.close()
                self._tmp_path().unlink(missing_ok=True)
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
    """The ``index.json`` of a shard set, checked for the schema version and the entries readers need."""
    path = Path(shard_dir) / INDEX_FILE
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no shard index (an incomplete or missing shard set?)")
    index = json.loads(path.read_text())
    if index.get("schema_version") != SCHEMA_VERSION:
        raise ValueError(f"{path}: schema_version {index.get('schema_version')!r}, this reader needs {SCHEMA_VERSION}")
    for name in ("samples", "shards", "classes", "views", "height", "width"):
        if name not in index:
            raise ValueError(f"{path}: missing entry {name!r}")
    return index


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


def _split_name(name: str) -> tuple[str, str] | None:
    """(key, suffix): webdataset's grouping rule, split at the first dot of the basename."""
    match = re.match(r"^((?:.*/|)[^.]+)[.]([^/]*)$", name)
    return (match.group(1), match.group(2).lower()) if match else None


def _end_marker_count(url: str, data: bytes) -> int:
    try:
        count = json.loads(data)["samples"]
    except (ValueError, TypeError, KeyError) as err:
        raise SampleError(url, END_MARKER, "tar", f"unreadable end marker ({err})") from err
    if not isinstance(count, int):
        raise SampleError(url, END_MARKER, "tar", f"end marker count must be an integer, got {count!r}")
    return count


def iter_tar_groups(url: str) -> Iterator[dict[str, Any]]:
    """The raw files of each sample in one shard: ``{"__key__", "__url__", suffix: bytes}``.

    Raises :class:`SampleError` (field ``"tar"``) for an unreadable or truncated tar, a missing or
    inconsistent end marker, or a failing ``pipe:`` command, naming the shard and the sample being read.
    """
    current: dict[str, Any] | None = None
    count, ended, finished = 0, False, False
    stream = None
    try:
        stream = gopen(url, "rb")
        tar = tarfile.open(fileobj=stream, mode="r|*")
        for info in tar:
            if not info.isreg():
                continue
            data = tar.extractfile(info).read()
            tar.members = []
            if info.name == END_MARKER:
                ended = _end_marker_count(url, data)
                continue
            parts = _split_name(info.name)
            if parts is None or ended is not False:
                raise SampleError(url, info.name, "tar", "unexpected member (no key.suffix, or after the end marker)")
            key, suffix = parts
            if current is not None and key != current["__key__"]:
                count += 1
                yield current
                current = None
            current = current or {"__key__": key, "__url__": url}
            if suffix in current:
                raise SampleError(url, key, suffix, "duplicate file in tar")
            current[suffix] = data
        if current is not None and ended is not False:
            count += 1
            yield current
            current = None
        finished = True
    except _TAR_ERRORS as err:
        key = current["__key__"] if current else "?"
        raise SampleError(url, key, "tar", f"unreadable or truncated tar ({type(err).__name__}: {err})") from err
    finally:
        if stream is not None:
            try:
                stream.close()
            except _TAR_ERRORS as err:
                if finished:
                    raise SampleError(url, "?", "tar", f"reading the shard failed ({err})") from err
    if ended is False:
        key = current["__key__"] if current else f"(after {count} samples)"
        raise SampleError(url, key, "tar", f"truncated tar: no {END_MARKER} marker after {count} complete samples")
    if ended != count:
        raise SampleError(url, "?", "tar", f"end marker says {ended} samples, the tar holds {count}")


def iter_shard(
    url: str,
    skip_bad: bool = False,
    counter: SkipCounter | None = None,
    num_classes: int = len(CLASSES),
    keys: set[str] | None = None,
) -> Iterator[dict]:
    """Decoded, validated samples of one shard (see :func:`iter_samples`)."""
    groups = iter_tar_groups(url)
    while True:
        try:
            files = next(groups)
            if keys is not None and files["__key__"] not in keys:
                continue
            sample = validate_sample(decode(files, url), url, num_classes)
        except StopIteration:
            return
        except SampleError as err:
            if not skip_bad:
                raise
            if counter is not None:
                counter.add(err)
            else:
                log.warning("skipping bad sample: %s", err)
            if err.field == "tar":
                return
            continue
        yield sample


def iter_samples(
    urls: str | Iterable[str],
    skip_bad: bool = False,
    counter: SkipCounter | None = None,
    num_classes: int = len(CLASSES),
    keys: set[str] | None = None,
) -> Iterator[dict]:
    """Decoded, validated samples of every shard in ``urls``, in order.

    Bad samples raise :class:`SampleError`, or with ``skip_bad`` are skipped, counted in ``counter`` and
    logged (a truncated or unreadable shard counts once and its remaining samples are lost). ``keys``
    limits decoding to those sample keys.
    """
    for url in expand_urls(urls):
        yield from iter_shard(url, skip_bad, counter, num_classes, keys)


__all__ = [
    "ShardWriter",
    "SkipCounter",
    "expand_urls",
    "index_urls",
    "iter_samples",
    "iter_shard",
    "iter_tar_groups",
    "read_evaluation_index",
    "read_index",
    "shard_name",
    "write_evaluation_index",
    "write_index",
]
