"""``unisplat data inspect SHARDS [--rerun out.rrd]``: validate every sample of a shard set and summarise it.

Reads with :func:`unisplat.data.shards.iter_samples` (every sample validated against the schema, every
shard's count checked against ``index.json``), reports the schema version it read (per sample, and the
index's), counts per shard, the fields present, views and resolution, the class histogram of the labels and the
boxes, checks the counts against ``index.json``, and optionally writes a Rerun recording of the first
scenes (views, depth as a point cloud, labels with class colours, camera frusta, boxes) on a ``scene``
timeline. Heavy libraries (rerun, torch) are imported only when a recording is asked for.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections import Counter
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from unisplat.data.schema import CLASSES, SampleError
from unisplat.data.shards import (
    INDEX_FILE,
    SkipCounter,
    class_counts,
    expand_urls,
    index_urls,
    iter_samples,
    read_index,
)
from unisplat.files import write_text_atomic


class _ErrorLog(SkipCounter):
    """A skip counter that also keeps each skipped sample's message (in this process)."""

    def __init__(self) -> None:
        super().__init__()
        self.errors: list[str] = []

    def add(self, err: Exception) -> None:
        super().add(err)
        self.errors.append(str(err))


def resolve_shards(specs: Sequence[str]) -> tuple[list[str], dict[str, Any] | None]:
    """Shard URLs from folders (their ``index.json``) and webdataset specs, plus the first index found."""
    urls: list[str] = []
    index = None
    for spec in specs:
        if os.path.isdir(spec):
            index = index or read_index(spec)
            urls += index_urls(spec)
        else:
            urls += expand_urls(spec)
            sibling = Path(spec).parent / INDEX_FILE
            if index is None and not spec.startswith("pipe:") and sibling.is_file():
                index = read_index(sibling.parent)
    return urls, index


def inspect_shards(
    urls: list[str], rerun_path: str | None = None, max_scenes: int = 8, skip_bad: bool = False
) -> dict[str, Any]:
    """Validate every sample of ``urls`` (shard files, webdataset specs or shard-set folders); return a report.

    Args:
        urls: shard paths/specs, or folders holding ``index.json``.
        rerun_path: write a Rerun recording of the first ``max_scenes`` valid scenes there (atomically).
        max_scenes: how many scenes the recording holds.
        skip_bad: skip and count bad samples instead of raising :class:`SampleError` (shard, key, field).

    Returns:
        ``{"shards": [{"url", "samples", "skipped"}], "samples", "skipped", "errors", "schema_versions" (samples
        read per schema version), "index_schema_version", "fields", "teacher_fields",
        "views", "resolutions", "sem_dims", "datasets", "classes", "class_pixels", "boxes", "box_classes",
        "index", "index_problems", "recording"}``.
    """
    shard_urls, index = resolve_shards(urls)
    classes = list(index["classes"]) if index else list(CLASSES)
    class_args = class_counts(index)
    stats = _Stats(classes)
    errors = _ErrorLog()
    recording = _SceneRecording(rerun_path, classes, max_scenes) if rerun_path else None
    try:
        for url in shard_urls:
            before_ok, before_bad = stats.samples, errors.count
            for sample in iter_samples(url, skip_bad=skip_bad, counter=errors, **class_args):
                stats.add(sample)
                if recording is not None:
                    recording.add(sample)
            counts = {"samples": stats.samples - before_ok, "skipped": errors.count - before_bad}
            stats.shards.append({"url": url, **counts})
    except BaseException:
        if recording is not None:
            recording.close(publish=False)
        raise
    report = stats.report()
    report.update(skipped=errors.count, errors=errors.errors, index=index)
    report["index_schema_version"] = index.get("schema_version") if index else None
    report["index_problems"] = _index_problems(index, report, len(shard_urls)) if index else []
    report["recording"] = recording.close(publish=True) if recording is not None else None
    return report


class _Stats:
    """Running counts over valid samples."""

    def __init__(self, classes: list[str]) -> None:
        self.classes = classes
        self.samples = 0
        self.shards: list[dict[str, Any]] = []
        self.fields: Counter = Counter()
        self.teacher_fields: Counter = Counter()
        self.views: Counter = Counter()
        self.resolutions: Counter = Counter()
        self.sem_dims: Counter = Counter()
        self.datasets: Counter = Counter()
        self.versions: Counter = Counter()
        self.class_pixels = np.zeros(len(classes) + 1, dtype=np.int64)
        self.box_classes = np.zeros(len(classes) + 1, dtype=np.int64)

    def add(self, sample: dict) -> None:
        self.samples += 1
        self.versions[int(sample["__schema__"])] += 1
        self.fields.update(k for k in sample if not k.startswith("__"))
        meta = sample["meta"]
        self.views[int(meta["views"])] += 1
        self.resolutions[f"{meta['height']}x{meta['width']}"] += 1
        self.datasets[meta["dataset"]] += 1
        teacher = sample.get("teacher")
        if teacher:
            self.teacher_fields.update(list(teacher))  # names, not a mapping of counts
            if "sem" in teacher:
                self.sem_dims[int(teacher["sem"].shape[1])] += 1
        if "label" in sample:
            self.class_pixels += np.bincount(sample["label"].ravel(), minlength=len(self.classes) + 1)
        if "boxes" in sample and len(sample["boxes"]):
            ids = sample["boxes"][:, 9].astype(np.int64)
            self.box_classes += np.bincount(ids, minlength=len(self.classes) + 1)

    def report(self) -> dict[str, Any]:
        names = ["ignore", *self.classes]
        return {
            "shards": self.shards,
            "samples": self.samples,
            "schema_versions": dict(sorted(self.versions.items())),
            "fields": dict(sorted(self.fields.items())),
            "teacher_fields": dict(sorted(self.teacher_fields.items())),
            "views": dict(sorted(self.views.items())),
            "resolutions": dict(self.resolutions),
            "sem_dims": dict(self.sem_dims),
            "datasets": dict(self.datasets),
            "classes": self.classes,
            "class_pixels": {n: int(c) for n, c in zip(names, self.class_pixels)},
            "boxes": int(self.box_classes.sum()),
            "box_classes": {n: int(c) for n, c in zip(names, self.box_classes) if c},
        }


def _index_problems(index: dict[str, Any], report: dict[str, Any], n_shards: int) -> list[str]:
    """Disagreements between ``index.json`` and what the shards hold."""
    problems = []
    found = report["samples"] + report["skipped"]
    if index["samples"] != found and n_shards == len(index["shards"]):
        problems.append(f"index.json lists {index['samples']} samples, the shards hold {found} readable ones")
    v1 = report["schema_versions"].get(1, 0)
    if index.get("schema_version") == 2 and v1:
        problems.append(f"index.json says schema v2, {v1} samples are in schema v1")
    for name, value in (("views", index["views"]), ("resolution", f"{index['height']}x{index['width']}")):
        seen = report["views" if name == "views" else "resolutions"]
        if seen and set(seen) != {value}:
            problems.append(f"index.json says {name} {value}, the samples have {sorted(seen)}")
    return problems


class _SceneRecording:
    """Logs the first ``max_scenes`` scenes, one per step of the ``scene`` timeline."""

    def __init__(self, path: str, classes: list[str], max_scenes: int) -> None:
        from unisplat.viz.recording import RecordingFile

        self.file = RecordingFile(path, application_id="unisplat_data_inspect")
        self.classes, self.max_scenes, self.logged = classes, max_scenes, 0

    def add(self, sample: dict) -> None:
        if self.logged >= self.max_scenes:
            return
        import rerun as rr

        from unisplat.viz import rerun_log as rl

        rec = self.file.stream
        rec.set_time("scene", sequence=self.logged)
        rec.log("world", rr.Clear(recursive=True))  # drop the previous scene's optional fields
        meta = sample["meta"]
        hw = (int(meta["height"]), int(meta["width"]))
        rec.log("info", rr.TextDocument(f"{sample['__key__']}: {meta['dataset']} / {meta['scene']}"))
        rl.log_cameras(rec, "world/cams", sample["cams"], sample["K"], hw)
        rl.log_views(rec, "world/cams", sample["rgb"])
        if "label" in sample:
            rl.log_labels(rec, "world/cams", sample["label"], classes=self.classes)
        if "depth" in sample:
            rl.log_depth_as_points(rec, "world/points", sample["depth"], sample["K"], sample["cams"], sample["rgb"])
        if "boxes" in sample and len(sample["boxes"]):
            rl.log_boxes(rec, "world/boxes", sample["boxes"], classes=self.classes)
        self.logged += 1

    def close(self, publish: bool) -> str | None:
        path = self.file.close(publish=publish)
        return str(path) if path is not None else None


def format_report(report: dict[str, Any]) -> str:
    """The report as the lines ``unisplat data inspect`` prints."""
    lines = [f"samples: {report['samples']} valid, {report['skipped']} skipped, in {len(report['shards'])} shard(s)"]
    for s in report["shards"]:
        lines.append(f"  {s['url']}: {s['samples']} samples" + (f", {s['skipped']} skipped" if s["skipped"] else ""))
    versions = ", ".join(f"v{v} ({n} samples)" for v, n in report["schema_versions"].items()) or "none"
    stated = report["index_schema_version"]
    lines.append(f"schema: read {versions}" + (f"; index.json says v{stated}" if stated is not None else "; no index.json"))
    lines.append(f"datasets: {report['datasets']}")
    lines.append(f"views: {report['views']}   resolution (HxW): {report['resolutions']}")
    lines.append(f"fields (samples holding each): {report['fields']}")
    if report["teacher_fields"]:
        lines.append(f"teacher fields: {report['teacher_fields']}   sem dims: {report['sem_dims']}")
    total = sum(report["class_pixels"].values())
    if total:
        lines.append("label pixels per class:")
        lines += [f"  {name:<10} {n:>12d}  {100.0 * n / total:6.2f}%" for name, n in report["class_pixels"].items()]
    lines.append(f"boxes: {report['boxes']} {report['box_classes'] or ''}".rstrip())
    lines += [f"skipped: {e}" for e in report["errors"]]
    lines += [f"PROBLEM: {p}" for p in report["index_problems"]]
    if report["recording"]:
        lines.append(f"recording: {report['recording']}   (view with: rerun {report['recording']})")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> None:
    """Entry point of ``unisplat data inspect``; exits 1 on an invalid sample or an index mismatch."""
    parser = argparse.ArgumentParser(prog="unisplat data inspect", description=__doc__.split("\n")[0])
    parser.add_argument("shards", nargs="+", help="shard-set folders (with index.json), tar files or webdataset specs")
    parser.add_argument("--rerun", metavar="OUT.rrd", help="write a Rerun recording of the first scenes")
    parser.add_argument("--max-scenes", type=int, default=8, help="scenes in the recording (default 8)")
    parser.add_argument("--skip-bad", action="store_true", help="skip and count bad samples instead of stopping")
    parser.add_argument("--json", metavar="REPORT.json", help="also write the report as JSON")
    args = parser.parse_args(argv)
    try:
        report = inspect_shards(args.shards, args.rerun, args.max_scenes, args.skip_bad)
    except (SampleError, FileNotFoundError, ValueError) as err:
        print(f"unisplat data inspect: invalid data: {err}", file=sys.stderr)
        raise SystemExit(1) from err
    print(format_report(report))
    if args.json:
        write_text_atomic(args.json, json.dumps(report, indent=1))
    if report["index_problems"]:
        raise SystemExit(1)


if __name__ == "__main__":
    main()
