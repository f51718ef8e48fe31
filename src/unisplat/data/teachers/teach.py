"""Write a teacher's pseudo labels into a shard set, shard by shard, atomically and resumably (DESIGN §4.4).

:func:`teach_set` reads every clip of ``IN_DIR`` (its ``index.json`` shards), runs the teacher on the
clip's full, unmasked views, merges the fields into the clip's ``teacher.npz`` (:func:`merge_teacher_fields`:
the teacher's groups are replaced, the others kept), validates the sample and writes each shard to
``<shard>.tmp`` then renames it over ``OUT/<shard>`` (``OUT`` defaults to ``IN_DIR``: in place). A state
file ``OUT/.teach-state.json`` lists the shards already done; a run that is killed and started again
skips them and gives the same bytes as an uninterrupted run (the tars are written deterministically).
``index.json`` is written last, with the teachers recorded under ``"teachers"`` ({group: {name, version,
fields}}) and, when the teacher wrote semantics, the text encoder matching them (``text_encoder``,
``text_encoder_version``, ``text_encoder_args``: :mod:`unisplat.text.record`); with a separate ``OUT`` the set is therefore incomplete (no index) until the run finishes (an ``index.json`` already in ``OUT`` is removed at the start). A resumed run must use the interrupted run's teacher and ``sem_storage``.
"""

from __future__ import annotations

import json
import logging
import os
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import torch

from unisplat.data.schema import CLASSES, SCHEMA_VERSION, SampleError, validate_sample
from unisplat.data.shards import (
    EVALUATION_INDEX_FILE,
    INDEX_FILE,
    class_counts,
    iter_shard,
    read_index,
    write_index,
    write_shard,
)
from unisplat.data.teachers.base import Provenance, Teacher, index_record, merge_teacher_fields, parse_provenance
from unisplat.files import write_text_atomic
from unisplat.text.record import index_fields

TEXT_ENCODER_KEYS = ("text_encoder", "text_encoder_version", "text_encoder_args")

log = logging.getLogger(__name__)

STATE_FILE = ".teach-state.json"


def clip_images(sample: dict) -> torch.Tensor:
    """A sample's uint8 views [V, H, W, 3] as float images [V, 3, H, W] in [0, 1]."""
    return torch.from_numpy(sample["rgb"]).permute(0, 3, 1, 2).float() / 255.0


def write_shard_atomic(
    path: Path, samples: Sequence[dict], num_classes: int = len(CLASSES), occupancy_classes: int | None = None
) -> None:
    """Write validated ``samples`` as one shard tar at ``path`` (``unisplat.data.shards.write_shard``:
    webdataset's TarWriter, temp file, fsync, rename; deterministic bytes)."""
    write_shard(path, samples, num_classes, occupancy_classes)


def iter_batches(samples: Iterator[dict], size: int) -> Iterator[list[dict]]:
    batch: list[dict] = []
    for sample in samples:
        batch.append(sample)
        if len(batch) == size:
            yield batch
            batch = []
    if batch:
        yield batch


def _read_state(out_dir: Path, record: dict, sem_storage: str) -> dict[str, Any]:
    """What a previous, interrupted run of the same teacher (and ``sem_storage``) finished; an error for another
    teacher's run or another storage, whose shards would be mixed with this run's."""
    path = out_dir / STATE_FILE
    if not path.is_file():
        return {"teachers": record, "done": [], "kept": {}, "sem_dim": None, "sem_storage": sem_storage}
    state = json.loads(path.read_text())
    stored = state.get("sem_storage", sem_storage)  # state files before sem_storage was recorded: unknown
    if state.get("teachers") != record or stored != sem_storage:
        ran = state.get("teachers") if state.get("teachers") != record else f"--sem-storage {stored}"
        raise RuntimeError(
            f"{path}: an interrupted teach run with {ran} left this set half rewritten; "
            f"rerun it the same way to finish it, or delete {path} to start over (the shards {state.get('done')} "
            "keep its fields)"
        )
    state["sem_storage"] = sem_storage
    return state


def teach_sample(teacher: Teacher, batch: list[dict], where: str, num_classes: int,
                 sem_storage: str = "fp16", occupancy_classes: int | None = None) -> list[dict]:
    """The samples of ``batch`` with the teacher's fields merged in (``sem`` in ``sem_storage``), validated
    (class counts: ``unisplat.data.shards.class_counts``)."""
    from unisplat.data.teachers.sem_convert import store_sem

    for sample in batch:
        teacher.check_sample(sample, where)
    outputs = teacher.teach_batch([clip_images(s) for s in batch], batch)
    if sem_storage != "fp16":
        outputs = [{**f, "sem": store_sem(f["sem"], sem_storage)} if "sem" in f else f for f in outputs]
    provenance = teacher.provenance()
    out = []
    for sample, fields in zip(batch, outputs):
        key = sample["__key__"]
        new = {k: v for k, v in sample.items() if k != "__url__"}
        new["teacher"] = merge_teacher_fields(sample.get("teacher"), fields, provenance, where, key)
        out.append(validate_sample(new, where, num_classes, occupancy_classes))
    return out


def _note_kept(state: dict[str, Any], samples: Sequence[dict], groups: Sequence[str], where: str) -> None:
    """Record in ``state`` the provenance of the groups the teacher keeps, and the semantic dimension."""
    for s in samples:
        teacher = s.get("teacher", {})
        for g, p in parse_provenance(teacher, where, s["__key__"]).items():
            if g not in groups and [p.name, p.version] not in state["kept"].setdefault(g, []):
                state["kept"][g].append([p.name, p.version])
        if "sem" in teacher:
            state["sem_dim"] = int(teacher["sem"].shape[1])


def _teachers_entry(state: dict[str, Any], record: dict) -> dict[str, Any]:
    """``index.json``'s ``"teachers"``: this teacher's groups, and the kept ones (a list where they differ)."""
    out: dict[str, Any] = dict(record)
    for g, pairs in state["kept"].items():
        recs = [index_record({g: Provenance(n, v)})[g] for n, v in sorted(pairs)]
        out[g] = recs[0] if len(recs) == 1 else recs
    return {g: out[g] for g in sorted(out)}


def teach_set(
    in_dir: str | os.PathLike,
    teacher: Teacher,
    out_dir: str | os.PathLike | None = None,
    batch: int = 1,
    progress: bool = True,
    sem_storage: str = "fp16",
) -> dict[str, Any]:
    """Rewrite the shard set ``in_dir`` (into ``out_dir``, default in place) with ``teacher``'s fields.

    Args:
        in_dir: shard-set folder with ``index.json``.
        teacher: a :class:`Teacher` (``TEACHERS`` entry).
        out_dir: where the taught set goes (default ``in_dir``: each shard replaced atomically).
        batch: clips per teacher call.
        progress: show a progress bar (stderr).
        sem_storage: how a semantic teacher's ``sem`` is stored: ``fp16`` (2 bytes per value: 512-d at H/2 of
            256² is 16 MiB per view before compression) or ``int8`` (each pixel's direction scaled to ±127,
            half that; read back as unit vectors). Recorded in ``index.json`` as ``sem_storage``.

    Returns:
        the new ``index.json`` contents.
    """
    from tqdm.auto import tqdm

    if batch < 1:
        raise ValueError(f"teach: --batch must be >= 1, got {batch}")
    from unisplat.data.teachers.sem_convert import SEM_STORAGE

    if sem_storage not in SEM_STORAGE:
        raise ValueError(f"teach: --sem-storage must be one of {SEM_STORAGE}, got {sem_storage!r}")
    in_dir = Path(in_dir)
    out_dir = Path(out_dir) if out_dir is not None else in_dir
    in_place = out_dir.resolve() == in_dir.resolve()
    index = read_index(in_dir)
    teacher.bind(index)
    record = index_record(teacher.provenance())
    out_dir.mkdir(parents=True, exist_ok=True)
    state = _read_state(out_dir, record, sem_storage)
    if not in_place:  # a separate OUT has no index until the run finishes, even over an older taught set
        (out_dir / INDEX_FILE).unlink(missing_ok=True)
    class_args = class_counts(index)
    counts = dict(zip(index["shards"], index.get("shard_samples", [None] * len(index["shards"]))))
    bar = tqdm(total=index["samples"], unit="clip", desc=f"teach {teacher.name}", disable=not progress)
    for name in index["shards"]:
        src, dst = in_dir / name, out_dir / name
        if name in state["done"] and dst.is_file():
            bar.update(counts.get(name) or 0)
            continue
        samples: list[dict] = []
        for chunk in iter_batches(iter_shard(str(src), **class_args), batch):
            samples += teach_sample(teacher, chunk, str(src), sem_storage=sem_storage, **class_args)
            bar.update(len(chunk))
        if counts.get(name) is not None and len(samples) != counts[name]:
            raise SampleError(str(src), "?", "tar", f"index.json lists {counts[name]} samples, the shard holds "
                                                    f"{len(samples)}")
        write_shard_atomic(dst, samples, **class_args)
        _note_kept(state, samples, teacher.groups, str(dst))
        state["done"].append(name)
        write_text_atomic(out_dir / STATE_FILE, json.dumps(state, indent=1))
    bar.close()
    # every shard is rewritten by write_shard, in the current schema: a v1 set comes out as v2
    new_index = {**index, "teachers": _teachers_entry(state, record), "schema_version": SCHEMA_VERSION}
    if state["sem_dim"] is not None or "semantics" in record:
        new_index["sem_dim"] = state["sem_dim"]
    if "semantics" in record:  # the query encoder that matches the new features (or none known)
        for key in TEXT_ENCODER_KEYS:
            new_index.pop(key, None)
        matching = teacher.text_encoder_record()
        if matching is not None:
            new_index.update(index_fields(matching))
        new_index["sem_storage"] = sem_storage
    if not in_place and (in_dir / EVALUATION_INDEX_FILE).is_file():
        write_text_atomic(out_dir / EVALUATION_INDEX_FILE, (in_dir / EVALUATION_INDEX_FILE).read_text())
    write_index(out_dir, new_index)
    (out_dir / STATE_FILE).unlink(missing_ok=True)
    log.info("taught %d clips of %s with %s into %s", index["samples"], in_dir, teacher.name, out_dir)
    return new_index


__all__ = ["STATE_FILE", "clip_images", "iter_batches", "teach_sample", "teach_set", "write_shard_atomic"]
