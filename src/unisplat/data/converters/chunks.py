"""Format ``chunks``: pixelSplat's ``.torch`` chunks (RE10K, ACID as pixelSplat / MVSplat / NoPoSplat ship them)
and NoPoSplat's evaluation index files.

A stage folder (``re10k/test``) holds ``*.torch`` chunks and ``index.json`` (``{key: chunk file name}``). A chunk
is a ``torch.save`` list of dicts, loaded with ``torch.load(weights_only=True)`` (``unisplat.safeload``; a chunk
that needs anything else is refused):

- ``key`` (str): the sequence name; it becomes the scene name;
- ``url`` (str, optional): the video the sequence was cut from (kept in each clip's ``meta.url``);
- ``timestamps`` (int tensor [V]): frame times (kept in ``meta.timestamps`` of evaluation clips);
- ``cameras`` (float tensor [V, 18]): ``fx/W fy/H cx/W cy/H`` (intrinsics normalised by the image size),
  two unused zeros, then the row-major 3x4 world-to-camera in OpenCV axes;
- ``images`` (list of V uint8 tensors): the encoded JPEG/PNG bytes of each frame.

Conventions: the pixel intrinsics are the normalised ones times the decoded image's width / height (the
normalised image spans [0, 1], so pixel centres stay at +0.5); frame ids are the positions in the chunk's
frame list (what NoPoSplat's indices count), kept in ``meta.frames``.

Training (any split without an index): every sequence is a scene whose frames are cut into clips as for
every format. Evaluation (``--split val`` / ``test`` with one ``evaluation_index*.json`` in the stage
folder, NoPoSplat's ``{key: null | {"context": [...], "target": [...], "overlap": ...}}``): each non-null
entry becomes one clip holding exactly its frames (context and target, sorted, each once), so ``--views``
must equal that count; its ``evaluation_index.json`` entry is the source's, every field kept as given, with
``context`` / ``target`` remapped to positions in the clip (the chunk positions are ``meta.frames``). An index
that names a sequence several times as ``<key>_00``, ``<key>_01``, ... (MVSplat's ``test_times_per_scene``, its DTU
index) gives one clip per such entry, named by the entry (``meta.index_key``). Null
entries, index keys no chunk holds and sequences the index does not name are counted in the report's
``format_counts``. Images stay in the chunk files until a frame is read (each chunk is loaded once to read
the image sizes and once more while its frames are converted).
"""

from __future__ import annotations

import io
import re
import threading
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image, UnidentifiedImageError

from unisplat.safeload import load_torch_file

from .source import FormatError, Frame, FrameSkip, Scene, UNREADABLE_IMAGE, natural_key, pinhole_K, read_json

INDEX_FILE = "index.json"
REQUIRED = ("key", "timestamps", "cameras", "images")
NULL_ENTRY = "index_null_entry"
KEY_NOT_IN_CHUNKS = "index_key_not_in_chunks"
NOT_IN_INDEX = "sequence_not_in_index"


class _ChunkCache:
    """The last chunk loaded (frames are read in order, chunk after chunk), shared by the reading threads."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.path: Path | None = None
        self.items: dict[str, dict] = {}

    def get(self, path: Path) -> dict[str, dict]:
        with self.lock:
            if self.path != path:
                self.items = {item["key"]: item for item in _load_chunk(path)}
                self.path = path
            return self.items


def _load_chunk(path: Path) -> list[dict]:
    """The chunk's examples, every required field checked."""
    data = load_torch_file(path)
    if not isinstance(data, list):
        raise FormatError(f"chunks: {path}: expected a list of examples, got {type(data).__name__}")
    for i, item in enumerate(data):
        where = f"chunks: {path}: example {i}"
        if not isinstance(item, dict):
            raise FormatError(f"{where}: expected a dict, got {type(item).__name__}")
        for name in REQUIRED:
            if name not in item:
                raise FormatError(f"{where}: missing field {name!r} (expected {', '.join(REQUIRED)})")
        if not isinstance(item["key"], str):
            raise FormatError(f"{where}: field 'key' must be a string, got {type(item['key']).__name__}")
        where = f"chunks: {path}: example {item['key']!r}"
        cams = item["cameras"]
        if not hasattr(cams, "shape") or cams.ndim != 2 or cams.shape[1] != 18:
            raise FormatError(f"{where}: field 'cameras' must be a [V, 18] tensor, got {getattr(cams, 'shape', type(cams))}")
        views = cams.shape[0]
        if not isinstance(item["images"], (list, tuple)) or len(item["images"]) != views:
            raise FormatError(f"{where}: field 'images' must be a list of {views} encoded images (one per camera)")
        if len(item["timestamps"]) != views:
            raise FormatError(f"{where}: field 'timestamps' has {len(item['timestamps'])} entries, 'cameras' {views}")
    return data


def _chunk_files(src: Path) -> tuple[list[Path], dict[str, str] | None]:
    """The stage's chunk files (those ``index.json`` names, else every ``*.torch``) and the index, if any."""
    if src.is_file():
        return [src], None
    if not src.is_dir():
        raise FormatError(f"chunks: {src}: no such file or folder")
    index = None
    if (src / INDEX_FILE).is_file():
        index = read_json(src / INDEX_FILE, "chunks")
        if not isinstance(index, dict) or not all(isinstance(v, str) for v in index.values()):
            raise FormatError(f"chunks: {src / INDEX_FILE}: expected {{key: chunk file name}}")
        files = [src / name for name in sorted(set(index.values()), key=natural_key)]
        for path in files:
            if not path.is_file():
                raise FormatError(f"chunks: {src / INDEX_FILE} names {path.name!r}, which is not in {src}")
    else:
        files = sorted(src.glob("*.torch"), key=lambda p: natural_key(p.name))
    if not files:
        raise FormatError(f"chunks: {src}: no *.torch chunk files")
    return files, index


def _evaluation_index(src: Path, split: str) -> tuple[Path, dict] | None:
    if split not in ("val", "test") or not src.is_dir():
        return None
    found = sorted(src.glob("evaluation_index*.json"))
    if not found:
        return None
    if len(found) > 1:
        raise FormatError(f"chunks: {src} holds several evaluation indexes ({[p.name for p in found]}); keep one")
    entries = read_json(found[0], "chunks")
    if not isinstance(entries, dict):
        raise FormatError(f"chunks: {found[0]}: expected {{key: null | {{context, target, ...}}}}")
    return found[0], entries


def _image_size(data: bytes) -> tuple[int, int] | None:
    try:
        with Image.open(io.BytesIO(data)) as img:
            return img.height, img.width
    except (OSError, UnidentifiedImageError, SyntaxError):
        return None


def _frames(path: Path, item: dict, cache: _ChunkCache, positions: list[int]) -> tuple[list[Frame], list[FrameSkip]]:
    key = item["key"]
    cams = np.asarray(item["cameras"].double().numpy() if hasattr(item["cameras"], "double") else item["cameras"],
                      dtype=np.float64)
    frames, skipped = [], []
    for i in positions:
        name = Path(f"{path}#{key}/{i}")
        data = bytes(item["images"][i].numpy().tobytes()) if hasattr(item["images"][i], "numpy") else bytes(item["images"][i])
        hw = _image_size(data)
        if hw is None:
            skipped.append(FrameSkip(str(i), UNREADABLE_IMAGE, f"{name}: not a decodable JPEG/PNG"))
            continue
        H, W = hw
        fx, fy, cx, cy = cams[i, :4]
        w2c = np.eye(4)
        w2c[:3] = cams[i, 6:].reshape(3, 4)

        def encoded(path=path, key=key, i=i) -> bytes:
            return cache.get(path)[key]["images"][i].numpy().tobytes()

        frames.append(Frame(id=str(i), image=name, w2c=w2c, K=pinhole_K(fx * W, fy * H, cx * W, cy * H),
                            size=(H, W), encoded=encoded))
    return frames, skipped


def entries_for(key: str, entries: dict) -> list[str]:
    """The evaluation-index keys of sequence ``key``: the key itself, else MVSplat's per-scene repeats
    ``<key>_00``, ``<key>_01``, ... (``test_times_per_scene``, as in its ``evaluation_index_dtu_nctx2.json``)."""
    if key in entries:
        return [key]
    repeat = re.compile(rf"{re.escape(key)}_\d+")
    return sorted((k for k in entries if repeat.fullmatch(k)), key=natural_key)


def index_entry(where: str, entry: Any, views: int, n_frames: int) -> tuple[list[int], dict]:
    """(the chunk positions the entry uses, sorted; the entry with context / target as positions among them)."""
    if not isinstance(entry, dict):
        raise FormatError(f"{where}: expected null or {{'context': [...], 'target': [...], ...}}, got {entry!r}")
    for name in ("context", "target"):
        value = entry.get(name)
        if not isinstance(value, list) or not value or not all(isinstance(i, int) and not isinstance(i, bool) for i in value):
            raise FormatError(f"{where}: field {name!r} must be a non-empty list of frame indices, got {value!r}")
        bad = [i for i in value if not 0 <= i < n_frames]
        if bad:
            raise FormatError(f"{where}: field {name!r} has indices {bad} outside the sequence's {n_frames} frames")
    used = sorted(set(entry["context"]) | set(entry["target"]))
    if len(used) != views:
        raise FormatError(f"{where}: the entry uses {len(used)} distinct frames; convert with --views {len(used)} (got {views})")
    at = {f: p for p, f in enumerate(used)}
    out = dict(entry)
    out["context"] = [at[i] for i in entry["context"]]
    out["target"] = [at[i] for i in entry["target"]]
    out.setdefault("overlap_source", "source_index")
    return used, out


def read_scenes(src: Path, split: str = "train", depth_scale: float | None = None, views: int = 8) -> list[Scene]:
    """Scenes of a pixelSplat stage folder or one chunk file (see the module docstring)."""
    files, index = _chunk_files(Path(src))
    evaluation = _evaluation_index(Path(src), split)
    cache = _ChunkCache()
    scenes: list[Scene] = []
    seen: set[str] = set()
    claimed: set[str] = set()  # index keys some sequence holds
    counts: dict[str, int] = {}
    for path in files:
        for item in _load_chunk(path):
            key = item["key"]
            if index is not None and index.get(key) != path.name:
                raise FormatError(f"chunks: {path}: holds sequence {key!r}, which {INDEX_FILE} "
                                  f"{'does not list' if key not in index else 'places in ' + repr(index[key])}")
            if key in seen:
                raise FormatError(f"chunks: {path}: sequence {key!r} appears twice in the stage")
            seen.add(key)
            meta = {"chunk_key": key, "url": str(item.get("url", "")), "chunk": path.name}
            n = len(item["images"])
            if evaluation is None:
                frames, skipped = _frames(path, item, cache, list(range(n)))
                scenes.append(Scene(key, f"{path}#{key}", frames, skipped, meta=meta))
                continue
            index_path, entries = evaluation
            names = entries_for(key, entries)
            if not names:
                counts[NOT_IN_INDEX] = counts.get(NOT_IN_INDEX, 0) + 1
                continue
            for name in names:
                claimed.add(name)
                if entries[name] is None:
                    counts[NULL_ENTRY] = counts.get(NULL_ENTRY, 0) + 1
                    continue
                used, entry = index_entry(f"chunks: {index_path}: entry {name!r}", entries[name], views, n)
                frames, skipped = _frames(path, item, cache, used)
                clip_meta = {**meta, "index_key": name, "timestamps": [int(item["timestamps"][i]) for i in used]}
                scenes.append(Scene(name, f"{path}#{key}", frames, skipped, meta=clip_meta, evaluation=entry,
                                    notes=[f"evaluation entries from {index_path.name}"]))
    if evaluation is not None:
        missing = sum(1 for k in evaluation[1] if k not in claimed)
        if missing:
            counts[KEY_NOT_IN_CHUNKS] = missing
    if scenes and counts:
        scenes[0].counts.update(counts)  # stage-wide counts, reported once
    return scenes


__all__ = ["entries_for", "index_entry", "read_scenes"]
