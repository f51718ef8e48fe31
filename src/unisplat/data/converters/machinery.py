"""The conversion machinery (DESIGN §4.3): format scenes -> clips -> shards, resumable per scene.

A format is a module with ``read_scenes(src, split, depth_scale) -> list[Scene]`` (see ``source.py``;
a format that picks its own clip frames also takes ``views``, and may set ``CLASSES``, its class list, and
``index_meta()``, extra ``index.json`` entries);
:data:`FORMATS` names them. :func:`convert` does the rest for every format:

- frames are read and cropped/resized in order (worker threads with ``workers > 1``); bad ones are
  skipped and counted by reason;
- the usable frames are cut into clips (``clips.window_starts``); evaluation splits get
  ``evaluation_index.json`` entries (``clips.evaluation_entry``), or the scene's own ``Scene.evaluation``
  entry when the source gives one (a scene that does is exactly one clip);
- each scene is written as its own shard set in ``<out>/<split>/.scenes/<scene>/`` by the project's
  ``ShardWriter``; its finished tars move to ``<out>/<split>/<scene>-<split>-%06d.tar`` and an atomic
  ``scene_report.json`` closes it; a rerun with the same options skips scenes whose report and shards are
  there, so a conversion killed midway and rerun gives the same set;
- ``<out>/<split>/index.json`` (listing every scene's shards, written last), ``evaluation_index.json``
  and ``convert_report.json`` (counts of everything skipped, by reason, and the conventions applied).
"""

from __future__ import annotations

import hashlib
import importlib
import inspect
import json
import logging
import os
import re
from collections import Counter, deque
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from unisplat.data.schema import CLASSES
from unisplat.data.shards import INDEX_FILE, ShardWriter, read_index, write_evaluation_index, write_index
from unisplat.files import write_text_atomic

from .clips import evaluation_entry, measured_overlap, window_starts
from .frames import ViewData, process_frame
from .source import FrameSkip, Scene

log = logging.getLogger(__name__)

CONVERTER_VERSION = "unisplat-convert-1"
FORMATS = {
    "transforms": "unisplat.data.converters.transforms",
    "colmap": "unisplat.data.converters.colmap",
    "embodiedscan": "unisplat.data.converters.embodiedscan",
    "chunks": "unisplat.data.converters.chunks",
    "scannet": "unisplat.data.converters.scannet",
    "scannetpp": "unisplat.data.converters.scannetpp",
    "dtu": "unisplat.data.converters.dtu",
}
EVALUATION_SPLITS = ("val", "test")
REPORT_FILE = "convert_report.json"
SCENE_REPORT = "scene_report.json"
SCENES_DIR = ".scenes"  # per-scene staging folders and reports, under the split folder
NOT_IN_A_CLIP = "not_in_a_clip"  # usable frames no clip holds: a scene shorter than a clip, or --limit


@dataclass(frozen=True)
class ConvertOptions:
    """What a conversion produces (all of it is recorded in the report and checked when resuming).

    Args:
        res: (H, W) of the stored views; every frame is cropped around its principal point and resized.
        views: frames per clip (training: at least the largest ``context_gap`` + 1).
        split: split name; the shard set goes to ``<out>/<split>``; ``val`` / ``test`` get an evaluation index.
        limit: at most this many clips in total (a quick try); None = all.
        workers: threads reading frames (0 or 1 = the calling thread).
        depth_scale: metres per stored depth unit; None = 1e-3 for 16-bit images, 1 for float files.
        n_context: context views per evaluation entry.
        samples_per_shard: clips per tar file.
        background: RGB in [0, 1] that RGBA frames are composited over.
    """

    res: tuple[int, int] = (256, 256)
    views: int = 8
    split: str = "train"
    limit: int | None = None
    workers: int = 0
    depth_scale: float | None = None
    n_context: int = 2
    samples_per_shard: int = 32
    background: tuple[float, float, float] = (1.0, 1.0, 1.0)

    def __post_init__(self) -> None:
        if len(self.res) != 2 or min(self.res) < 2:
            raise ValueError(f"convert: res must be (H, W) of at least 2 pixels, got {self.res!r}")
        if self.views < 1:
            raise ValueError(f"convert: views must be >= 1, got {self.views}")
        if self.split in EVALUATION_SPLITS and self.views <= self.n_context:
            raise ValueError(
                f"convert: split {self.split!r} needs views > n_context ({self.n_context}) for target views, got {self.views}"
            )
        if self.limit is not None and self.limit < 1:
            raise ValueError(f"convert: limit must be >= 1, got {self.limit}")
        if self.depth_scale is not None and not self.depth_scale > 0:
            raise ValueError(f"convert: depth_scale must be > 0, got {self.depth_scale}")

    def fingerprint(self) -> dict[str, Any]:
        """The options that change what is written (``workers`` does not)."""
        out = asdict(self)
        out.pop("workers")
        out["res"], out["background"] = list(self.res), list(self.background)
        return out


def load_format(name: str):
    """The format module registered as ``name``."""
    if name not in FORMATS:
        raise KeyError(f"convert: unknown format {name!r}; known: {', '.join(sorted(FORMATS))}")
    return importlib.import_module(FORMATS[name])


def scene_slug(name: str) -> str:
    """A file- and key-safe version of a scene name (letters, digits, _ and -); altered names get a hash."""
    slug = re.sub(r"[^A-Za-z0-9_-]+", "_", name).strip("_-") or "scene"  # keys start with a letter or digit
    if slug != name:
        slug = f"{slug}-{hashlib.sha1(name.encode()).hexdigest()[:8]}"
    return slug


class _FrameReader:
    """Processed frames of a scene, in order, read in this thread or by ``workers`` threads.

    Threads, not processes: decoding, resampling (PIL, OpenCV) and PNG encoding release the GIL, and forking
    a process that runs torch can deadlock its children. At most ``2 * workers`` frames are in flight.
    """

    def __init__(self, workers: int, out_hw: tuple[int, int], background) -> None:
        self.out_hw, self.background, self.workers = out_hw, background, workers
        self.pool = ThreadPoolExecutor(workers, thread_name_prefix="convert") if workers > 1 else None

    def __call__(self, frames) -> Iterator[ViewData | FrameSkip]:
        if self.pool is None:
            yield from (process_frame(frame, self.out_hw, self.background) for frame in frames)
            return
        pending: deque = deque()
        for frame in frames:
            pending.append(self.pool.submit(process_frame, frame, self.out_hw, self.background))
            if len(pending) >= 2 * self.workers:
                yield pending.popleft().result()
        while pending:
            yield pending.popleft().result()

    def close(self) -> None:
        if self.pool is not None:
            self.pool.shutdown(wait=True, cancel_futures=True)


def _sample(scene: Scene, key: str, clip: list[ViewData]) -> dict:
    views = len(clip)
    h, w = clip[0].rgb.shape[:2]
    sample = {
        "__key__": key,
        "meta": {
            "scene": scene.name, "dataset": scene.dataset, "views": views, "height": h, "width": w,
            "frames": [v.id for v in clip], "source": scene.source, "converter": CONVERTER_VERSION,
        },
        "rgb": np.stack([v.rgb for v in clip]),
        "cams": np.stack([v.w2c for v in clip]).astype(np.float32),
        "K": np.stack([v.K for v in clip]).astype(np.float32),
    }  # fmt: skip
    if all(v.depth is not None for v in clip):
        sample["depth"] = np.stack([v.depth for v in clip]).astype(np.float16)
    if all(v.label is not None for v in clip):
        sample["label"] = np.stack([v.label for v in clip]).astype(np.uint8)
    sample["meta"].update(scene.meta)
    sample.update(scene.fields)
    return sample


def _clips(views: Iterator[ViewData], n: int, size: int, budget: int | None) -> Iterator[list[ViewData]]:
    """Windows of ``size`` consecutive views of a stream of ``n`` expected frames (see clips.window_starts):
    non-overlapping windows, then one ending on the last view; at most ``budget`` of them."""
    window: deque[ViewData] = deque(maxlen=size)
    since_clip, made, seen = 0, 0, 0
    for view in views:
        window.append(view)
        seen += 1
        since_clip += 1
        if since_clip == size:
            yield list(window)
            made, since_clip = made + 1, 0
            if budget is not None and made >= budget:
                return
    if 0 < since_clip < size and seen >= size and (budget is None or made < budget):
        yield list(window)


def _file_state(path: Path | None) -> list:
    if path is None:
        return [None]
    try:
        st = Path(path).stat()
    except OSError:
        return [str(path), None]
    return [str(path), st.st_size, st.st_mtime_ns]


def scene_identity(scene: Scene, fmt: str) -> str:
    """What a finished scene was converted from: the format, the scene's source and every frame's id, image,
    depth and label files (path, size, modification time). A resumed scene must match it, so converting another
    source, another format or changed files into the same ``--out`` redoes the scene instead of keeping the old."""
    frames = [[f.id, _file_state(f.image), _file_state(f.depth), _file_state(f.label)] for f in scene.frames]
    skipped = [[s.id, s.reason] for s in scene.skipped]
    blob = json.dumps([fmt, scene.name, scene.source, frames, skipped], sort_keys=True, default=str)
    return hashlib.sha1(blob.encode()).hexdigest()


class _SceneJob:
    """Convert one scene into ``folder`` (a shard set) and close it with ``scene_report.json``."""

    def __init__(self, scene: Scene, folder: Path, options: ConvertOptions, budget: int | None, reader, progress,
                 classes=CLASSES, index_meta: dict | None = None, identity: str = ""):
        self.scene, self.folder, self.options, self.budget = scene, folder, options, budget
        self.identity = identity
        self.classes, self.index_meta = list(classes), dict(index_meta or {})
        self.reader, self.progress = reader, progress
        self.skipped: list[FrameSkip] = list(scene.skipped)
        self.conventions: Counter[str] = Counter()
        self.used: set[str] = set()
        self.usable = 0

    def _views(self) -> Iterator[ViewData]:
        for result in self.reader(self.scene.frames):
            self.progress.update(1)
            if isinstance(result, FrameSkip):
                self.skipped.append(result)
                continue
            self.usable += 1
            self.conventions.update(result.conventions)
            yield result

    def run(self) -> dict:
        slug, opts = scene_slug(self.scene.name), self.options
        (self.folder / SCENE_REPORT).unlink(missing_ok=True)
        entries: dict[str, dict | None] = {}
        sources: Counter[str] = Counter()
        writer = None
        clips = 0
        try:
            for clip in _clips(self._views(), len(self.scene.frames), opts.views, self.budget):
                key = f"{slug}_{clips:05d}"
                if writer is None:
                    meta = {"dataset": self.scene.dataset, "converter": CONVERTER_VERSION, "scene": self.scene.name,
                            **self.index_meta}
                    writer = ShardWriter(self.folder, opts.split, opts.samples_per_shard, meta=meta, classes=self.classes)
                    writer.__enter__()
                writer.write(_sample(self.scene, key, clip))
                self.used.update(v.id for v in clip)
                if opts.split in EVALUATION_SPLITS and self.scene.evaluation is not None:
                    entries[key] = dict(self.scene.evaluation)  # the source's own entry, positions in this clip
                    if "overlap" not in entries[key]:  # a protocol's fixed views: the overlap is measured, never nulls it
                        entries[key].update(measured_overlap(clip, list(entries[key]["context"])))
                    sources[entries[key].get("overlap_source", "source_index")] += 1
                elif opts.split in EVALUATION_SPLITS:
                    entries[key], source = evaluation_entry(clip, opts.n_context)
                    sources[source] += 1
                clips += 1
        except BaseException as err:
            if writer is not None:
                writer.__exit__(type(err), err, err.__traceback__)
            raise
        index = None
        if writer is not None:
            writer.__exit__(None, None, None)
            index = self._publish()
        unused = self.usable - len(self.used)
        report = {
            "scene": self.scene.name, "slug": slug, "source": self.scene.source, "source_identity": self.identity,
            "options": opts.fingerprint(),
            "budget": self.budget, "clips": clips, "frames_listed": len(self.scene.frames) + len(self.scene.skipped),
            "frames_in_clips": len(self.used), "frames_not_in_a_clip": unused,
            "skipped": [asdict(s) for s in self.skipped], "conventions": dict(self.conventions),
            "notes": list(self.scene.notes), "format_counts": dict(self.scene.counts), "evaluation": entries, "overlap_sources": dict(sources), "index": index,
        }  # fmt: skip
        write_text_atomic(self.folder / SCENE_REPORT, json.dumps(report, indent=1, sort_keys=True))
        return report

    def _publish(self) -> dict:
        """Move the scene's finished shards into the split folder as ``<scene>-<split>-%06d.tar``; return the
        scene's index with those names (its own index.json, which names the old places, is removed)."""
        index = read_index(self.folder)
        split_dir = self.folder.parent.parent
        names = [f"{scene_slug(self.scene.name)}-{name}" for name in index["shards"]]
        for old, new in zip(index["shards"], names):
            os.replace(self.folder / old, split_dir / new)
        (self.folder / INDEX_FILE).unlink()
        return {**index, "shards": names}


def _resumable(folder: Path, options: ConvertOptions, budget: int | None, identity: str) -> dict | None:
    """The scene's report when it was completed from the same source files (:func:`scene_identity`) with the same
    options (and its shard set is intact)."""
    path = folder / SCENE_REPORT
    if not path.is_file():
        return None
    try:
        report = json.loads(path.read_text())
    except ValueError:  # a report from an interrupted or foreign write: redo the scene
        return None
    if not isinstance(report, dict) or report.get("source_identity") != identity:
        return None
    if report.get("options") != options.fingerprint() or report.get("budget") != budget:
        return None
    split_dir = folder.parent.parent
    if report["clips"] and not all((split_dir / name).is_file() for name in report["index"]["shards"]):
        return None
    return report


def _finish_split(
    split_dir: Path, fmt: str, src: str, options: ConvertOptions, reports: list[dict], beyond_limit: int
) -> dict:
    """Write the split's evaluation index, report and (last) index.json listing every scene's shards."""
    shards, counts, layout, index = [], [], None, None
    for r in reports:
        if not r["clips"]:
            continue
        index = r["index"]
        shards += list(index["shards"])
        counts += list(index["shard_samples"])
        layout = layout or {k: index[k] for k in ("views", "height", "width")}
    skipped = Counter(s["reason"] for r in reports for s in r["skipped"])
    not_in_clip = sum(r["frames_not_in_a_clip"] for r in reports)
    conventions = Counter()
    for r in reports:
        conventions.update(r["conventions"])
    notes = sorted({n for r in reports for n in r["notes"]})
    entries = {k: e for r in reports for k, e in r["evaluation"].items()}
    report = {
        "format": fmt, "source": src, "split": options.split, "converter": CONVERTER_VERSION,
        "options": options.fingerprint(), "clips": sum(r["clips"] for r in reports),
        "scenes": {"total": len(reports), "with_clips": sum(1 for r in reports if r["clips"]),
                   "resumed": sum(1 for r in reports if r.get("resumed")), "beyond_limit": beyond_limit},
        "frames": {"listed": sum(r["frames_listed"] for r in reports),
                   "in_clips": sum(r["frames_in_clips"] for r in reports),
                   "skipped": sum(skipped.values()), NOT_IN_A_CLIP: not_in_clip},
        "skipped_by_reason": dict(sorted(skipped.items())), "conventions": dict(sorted(conventions.items())),
        "notes": notes,
        "format_counts": dict(sum((Counter(r.get("format_counts", {})) for r in reports), Counter())),
        "per_scene": [{k: r[k] for k in ("scene", "slug", "clips", "frames_listed", "frames_in_clips",
                                          "frames_not_in_a_clip", "skipped", "conventions", "notes")}
                      for r in reports],
    }  # fmt: skip
    if options.split in EVALUATION_SPLITS:
        sources = Counter()
        for r in reports:
            sources.update(r["overlap_sources"])
        report["evaluation"] = {
            "entries": len(entries), "null": sum(1 for e in entries.values() if e is None),
            "overlap_sources": dict(sources),
            "tags": dict(Counter(e["tag"] for e in entries.values() if e is not None and "tag" in e)),
        }
    write_text_atomic(split_dir / REPORT_FILE, json.dumps(report, indent=1, sort_keys=True))
    if not shards:
        raise ValueError(
            f"convert: no clip of {options.views} views could be made from {src} ({report['frames']}, skipped "
            f"{report['skipped_by_reason']}); see {split_dir / REPORT_FILE}"
        )
    if options.split in EVALUATION_SPLITS:
        write_evaluation_index(split_dir, entries)
    stale = re.compile(rf"^.+-{re.escape(options.split)}-\d{{6}}\.tar$")
    for path in split_dir.iterdir():  # shards of scenes an earlier conversion held and this one does not
        if stale.match(path.name) and path.name not in shards:
            path.unlink()
    merged = {k: v for k, v in index.items() if k not in ("scene",)}
    merged.update(layout, shards=shards, shard_samples=counts, samples=sum(counts), source=src, split=options.split)
    write_index(split_dir, merged)
    return report


def convert(fmt: str, src: str | Path, out: str | Path, options: ConvertOptions = ConvertOptions(),
            progress: bool = True) -> dict:
    """Convert ``src`` (format ``fmt``) into the shard set ``<out>/<split>``; returns the conversion report.

    Raises :class:`~unisplat.data.converters.source.FormatError` for a missing required file or field,
    and ``ValueError`` when no clip at all could be made (the report is written first).
    """
    from tqdm import tqdm

    module = load_format(fmt)
    src = Path(src)
    extra = {"views": options.views} if "views" in inspect.signature(module.read_scenes).parameters else {}
    scenes = module.read_scenes(src, options.split, options.depth_scale, **extra)
    if not scenes:
        raise ValueError(f"convert: {src} holds no {fmt} scene")
    names = Counter(scene_slug(s.name) for s in scenes)
    if max(names.values()) > 1:
        raise ValueError(f"convert: scene names repeat in {src}: {[n for n, c in names.items() if c > 1]}")
    split_dir = Path(out) / options.split
    split_dir.mkdir(parents=True, exist_ok=True)
    (split_dir / INDEX_FILE).unlink(missing_ok=True)  # an unfinished conversion never looks complete
    reader = _FrameReader(options.workers, tuple(options.res), options.background)
    bar = tqdm(total=sum(len(s.frames) for s in scenes), unit="frame", desc=f"convert {fmt}", disable=not progress)
    reports, made = [], 0
    try:
        for scene in scenes:
            scene.dataset = scene.dataset or fmt
            budget = None if options.limit is None else options.limit - made
            if budget == 0:
                bar.update(len(scene.frames))
                continue
            folder = split_dir / SCENES_DIR / scene_slug(scene.name)
            identity = scene_identity(scene, fmt)
            report = _resumable(folder, options, budget, identity)
            if report is not None:
                report["resumed"] = True
                bar.update(len(scene.frames))
            else:
                report = _SceneJob(scene, folder, options, budget, reader, bar, getattr(module, "CLASSES", CLASSES),
                                   module.index_meta() if hasattr(module, "index_meta") else None, identity).run()
            made += report["clips"]
            reports.append(report)
    finally:
        bar.close()
        reader.close()
    report = _finish_split(split_dir, fmt, str(src), options, reports, len(scenes) - len(reports))
    return report


__all__ = ["CONVERTER_VERSION", "FORMATS", "ConvertOptions", "convert", "load_format", "scene_slug"]
