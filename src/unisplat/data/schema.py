"""The shard sample schema (DESIGN §4.1): validation and the webdataset per-file encoding of one clip.

A sample is a plain dict of numpy arrays for one scene clip of V views::

    {"__key__": str, "meta": {...}, "rgb": uint8 [V,H,W,3], "cams": float32 [V,4,4], "K": float32 [V,3,3],
     optional "depth", "label", "teacher": {...}, "boxes", "occ", "refer"}

(see DESIGN §4.1 for the table). :func:`validate_sample` checks dtypes, shapes and geometric sanity and
raises :class:`SampleError` naming the shard, the key and the field; :func:`encode` maps the dict to the
``{suffix: bytes}`` files webdataset groups by key (``<key>.<suffix>`` inside a tar) and
:func:`decode` maps them back (through :func:`decode_file` per file, then :func:`assemble`).

Schema version 2 (written now) stores every field under a lower-case file name, so webdataset's
reader (which lower-cases suffixes) and any other tar reader see the names as written:

=========  ==========================  =====================================
field      v2 file                     v1 file (still read)
=========  ==========================  =====================================
meta       ``<key>.meta.json``         ``<key>.json``
rgb        ``<key>.rgb.<i>.png|jpg``   same
cams       ``<key>.cams.npy``          same
K          ``<key>.intrinsics.npy``    ``<key>.K.npy`` (read as ``k.npy``)
depth      ``<key>.depth.npy``         same
label      ``<key>.label.npy``         same
teacher    ``<key>.teacher.npz``       same
boxes      ``<key>.boxes.npy``         same
occ        ``<key>.occ.npy``           same
refer      ``<key>.refer.json``        same
=========  ==========================  =====================================

v1 shards also end in an ``__end__`` member, which every reader skips. The version a sample was read
in is kept in its ``__schema__`` entry. Sample keys are checked by :func:`check_key`: letters, digits,
``_`` and ``-`` only (no ``/``, no dots, nothing a file name cannot hold), because webdataset splits the
key at the first dot and later writers use keys as output file names.
"""

from __future__ import annotations

import io
import json
import re
from typing import Any

import numpy as np
from PIL import Image

from unisplat.classes import CLASSES

SCHEMA_VERSION = 2
READABLE_VERSIONS = (1, 2)

ARRAY_FIELDS = ("cams", "K", "depth", "label", "boxes", "occ")  # stored as <key>.<file>.npy
TEACHER_ARRAYS = ("pose_enc", "points", "conf", "sem")
TEACHER_STRINGS = ("names", "versions")
OPTIONAL_FIELDS = ("depth", "label", "teacher", "boxes", "occ", "refer")
REQUIRED_FIELDS = ("meta", "rgb", "cams", "K")
FILES_V2: dict[str, str] = {
    "meta": "meta.json", "cams": "cams.npy", "K": "intrinsics.npy", "depth": "depth.npy", "label": "label.npy",
    "teacher": "teacher.npz", "boxes": "boxes.npy", "occ": "occ.npy", "refer": "refer.json",
}  # fmt: skip
FILES_V1: dict[str, str] = {**FILES_V2, "meta": "json", "K": "k.npy"}  # as webdataset's reader names them
SAMPLE_FILES_KEY = "sample_files"  # meta.json: the file suffixes encode wrote for the sample (read back, dropped)
KEY_PATTERN = re.compile(r"[A-Za-z0-9][A-Za-z0-9_\-]{0,199}")
_RGB_FILE = re.compile(r"^rgb\.(\d+)\.(png|jpg|jpeg)$")
_ROTATION_TOL = 1e-3
OCC_IGNORE = 255  # occupancy label of voxels that are not scored (unmapped classes, unseen voxels)


def check_key(key: Any) -> str | None:
    """Why ``key`` cannot be a sample key (None if it can): 1–200 letters, digits, ``_`` or ``-``, starting
    with a letter or digit (no ``/``, ``..``, dots, spaces or other characters unsafe in a file name)."""
    if not isinstance(key, str) or not KEY_PATTERN.fullmatch(key):
        return (
            "expected 1-200 letters, digits, '_' or '-' starting with a letter or digit (no '/', dots or other "
            f"characters unsafe in a file name; webdataset splits keys at the first dot), got {key!r}"
        )
    return None


class SampleError(ValueError):
    """A sample that breaks the schema; the message names the shard, the key and the field."""

    def __init__(self, shard: str, key: str, field: str, problem: str) -> None:
        self.shard, self.key, self.field, self.problem = shard, key, field, problem
        super().__init__(f"{shard}: sample {key!r}: field {field!r}: {problem}")

    def __reduce__(self):  # picklable across DataLoader worker processes
        return (SampleError, (self.shard, self.key, self.field, self.problem))


def _check_array(
    value: Any, field: str, dtype: np.dtype | str, shape: tuple[int | None, ...], fail
) -> np.ndarray:
    """``value`` must be an ndarray of ``dtype`` whose shape matches ``shape`` (None = any size)."""
    if not isinstance(value, np.ndarray):
        fail(field, f"expected a numpy array of {np.dtype(dtype)} {_shape_str(shape)}, got {type(value).__name__}")
    if value.dtype != np.dtype(dtype):
        fail(field, f"expected dtype {np.dtype(dtype)}, got {value.dtype}")
    if value.ndim != len(shape) or any(s is not None and s != d for s, d in zip(shape, value.shape)):
        fail(field, f"expected shape {_shape_str(shape)}, got {list(value.shape)}")
    return value


def _shape_str(shape: tuple[int | None, ...]) -> str:
    return "[" + ", ".join("*" if s is None else str(s) for s in shape) + "]"


def _check_finite(arr: np.ndarray, field: str, fail) -> None:
    bad = ~np.isfinite(arr)
    if bad.any():
        where = tuple(int(i) for i in np.argwhere(bad)[0])
        fail(field, f"expected finite values, found {int(bad.sum())} NaN/inf (first at index {list(where)})")


def _check_meta(sample: dict, fail) -> tuple[int, int, int]:
    meta = sample["meta"]
    if not isinstance(meta, dict):
        fail("meta", f"expected a dict, got {type(meta).__name__}")
    for name in ("scene", "dataset"):
        if not isinstance(meta.get(name), str):
            fail(f"meta.{name}", f"expected a string, got {meta.get(name)!r}")
    sizes = []
    for name in ("views", "height", "width"):
        value = meta.get(name)
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
            fail(f"meta.{name}", f"expected a positive integer, got {value!r}")
        sizes.append(int(value))
    try:
        json.dumps(meta)
    except (TypeError, ValueError) as err:
        fail("meta", f"expected JSON-serialisable values ({err})")
    return sizes[0], sizes[1], sizes[2]


def _check_cameras(sample: dict, V: int, H: int, W: int, fail) -> None:
    cams = _check_array(sample["cams"], "cams", np.float32, (V, 4, 4), fail)
    _check_finite(cams, "cams", fail)
    if not np.allclose(cams[:, 3], [0, 0, 0, 1], atol=1e-6):
        fail("cams", "expected world-to-camera rigid transforms with last row [0, 0, 0, 1]")
    R = cams[:, :3, :3].astype(np.float64)
    det = np.linalg.det(R)
    ortho = np.abs(R @ R.transpose(0, 2, 1) - np.eye(3)).max(axis=(1, 2))
    bad = np.flatnonzero((np.abs(det - 1.0) > _ROTATION_TOL) | (ortho > _ROTATION_TOL))
    if bad.size:
        i = int(bad[0])
        fail("cams", f"view {i}: rotation is not invertible/orthonormal (det R = {det[i]:.6g}, expected 1)")
    K = _check_array(sample["K"], "K", np.float32, (V, 3, 3), fail)
    _check_finite(K, "K", fail)
    if (K[:, 0, 0] <= 0).any() or (K[:, 1, 1] <= 0).any():
        fail("K", "expected positive focal lengths fx, fy")
    if not np.allclose(K[:, 2], [0, 0, 1]) or not np.allclose(K[:, 1, 0], 0) or (
        np.abs(K[:, 0, 1]) > 1e-4 * K[:, 0, 0]
    ).any():
        fail("K", "expected pinhole intrinsics [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] (no skew)")
    cx, cy = K[:, 0, 2], K[:, 1, 2]
    if ((cx <= 0) | (cx >= W) | (cy <= 0) | (cy >= H)).any():
        fail("K", f"expected the principal point inside the {W}x{H} image")


def _check_dense(sample: dict, V: int, H: int, W: int, num_classes: int, fail) -> None:
    if "depth" in sample:
        depth = _check_array(sample["depth"], "depth", np.float16, (V, H, W), fail)
        _check_finite(depth, "depth", fail)
        if (depth < 0).any():
            fail("depth", "expected metric depth >= 0 (0 = invalid)")
    if "label" in sample:
        label = _check_array(sample["label"], "label", np.uint8, (V, H, W), fail)
        if label.size and int(label.max()) > num_classes:
            fail("label", f"expected class ids in [0, {num_classes}] (0 = ignore), found {int(label.max())}")


def _check_teacher(sample: dict, V: int, H: int, W: int, fail) -> None:
    teacher = sample["teacher"]
    if not isinstance(teacher, dict):
        fail("teacher", f"expected a dict, got {type(teacher).__name__}")
    unknown = set(teacher) - set(TEACHER_ARRAYS) - set(TEACHER_STRINGS)
    if unknown:
        fail("teacher", f"unexpected entries {sorted(unknown)}; known: {list(TEACHER_ARRAYS + TEACHER_STRINGS)}")
    for name in TEACHER_STRINGS:
        if not isinstance(teacher.get(name), str):
            fail(f"teacher.{name}", f"expected a string, got {teacher.get(name)!r}")
    specs = {
        "pose_enc": (np.float32, (V, 9)),
        "points": (np.float16, (V, H, W, 3)),
        "conf": (np.float16, (V, H, W)),
        # float16, or int8 = each pixel's direction scaled to ±127 (``data teach --sem-storage int8``, half the bytes)
        "sem": (np.int8 if getattr(teacher.get("sem"), "dtype", None) == np.int8 else np.float16,
                (V, None, H // 2, W // 2)),
    }
    for name, (dtype, shape) in specs.items():
        if name in teacher:
            _check_finite(_check_array(teacher[name], f"teacher.{name}", dtype, shape, fail), f"teacher.{name}", fail)
    if "pose_enc" in teacher:
        fov = teacher["pose_enc"][:, 7:]
        if ((fov <= 0) | (fov >= np.pi)).any():
            fail("teacher.pose_enc", "expected fields of view fov_h, fov_w in (0, pi)")
    if "points" in teacher and "pose_enc" not in teacher:
        fail("teacher.points", "expected teacher.pose_enc as well (points are re-expressed with the teacher's cameras)")
    if "conf" in teacher and (teacher["conf"] < 0).any():
        fail("teacher.conf", "expected confidence >= 0")


def _check_annotations(sample: dict, num_classes: int, occupancy_classes: int | None, fail) -> None:
    if "boxes" in sample:
        boxes = _check_array(sample["boxes"], "boxes", np.float32, (None, 10), fail)
        _check_finite(boxes, "boxes", fail)
        cls = boxes[:, 9]
        if (boxes[:, 3:6] < 0).any() or (cls != np.round(cls)).any() or ((cls < 1) | (cls > num_classes)).any():
            fail("boxes", f"expected sizes >= 0 and integer class ids in [1, {num_classes}] in column 9")
    if "occ" in sample:
        occ = _check_array(sample["occ"], "occ", np.int16, (None, 4), fail)
        labels = occ[:, 3]
        k, source = (num_classes, "classes") if occupancy_classes is None else (occupancy_classes, "occupancy_classes")
        bad = labels[(labels < 0) | ((labels > k) & (labels != OCC_IGNORE))]
        if (occ[:, :3] < 0).any() or bad.size:
            found = f"label {int(bad[0])}" if bad.size else "a negative voxel index"
            fail("occ", f"expected voxel indices >= 0 and labels in [0, {k}] or {OCC_IGNORE} (ignored) "
                        f"for index.json's {source} ({k}), found {found}")
    if "refer" in sample:
        refer = sample["refer"]
        n_boxes = len(sample["boxes"]) if "boxes" in sample else 0
        if not isinstance(refer, list):
            fail("refer", f"expected a list of prompts, got {type(refer).__name__}")
        for i, item in enumerate(refer):
            target = item.get("target") if isinstance(item, dict) else None
            targets = target if isinstance(target, list) and target else [target]
            ok = (
                isinstance(item, dict)
                and isinstance(item.get("text"), str)
                and all(isinstance(t, int) and 0 <= t < n_boxes for t in targets)
                and isinstance(item.get("distractors"), int)
                and item["distractors"] >= 0
            )
            if not ok:
                fail(
                    f"refer[{i}]",
                    f'expected {{"text": str, "target": box index in [0, {n_boxes}) or a non-empty list of them, '
                    f'"distractors": int >= 0}}, got {item!r}',
                )


def validate_sample(
    sample: dict, where: str, num_classes: int = len(CLASSES), occupancy_classes: int | None = None
) -> dict:
    """Check ``sample`` against the schema; raise :class:`SampleError` naming ``where`` (the shard), key, field.

    Returns the sample unchanged. ``num_classes`` is the length of the shard set's class list (box and
    pixel labels); ``occupancy_classes`` that of its ``occupancy_classes`` list where it has its own
    (EmbodiedScan), else occupancy labels are checked against ``num_classes`` too.
    """
    key = sample.get("__key__") if isinstance(sample, dict) else None
    key_str = str(key) if key is not None else "?"

    def fail(field: str, problem: str):
        raise SampleError(where, key_str, field, problem)

    problem = check_key(key)
    if problem:
        fail("__key__", problem)
    for name in REQUIRED_FIELDS:
        if name not in sample:
            fail(name, "missing required field")
    unknown = {k for k in sample if not k.startswith("__")} - set(REQUIRED_FIELDS) - set(OPTIONAL_FIELDS)
    if unknown:
        fail(sorted(unknown)[0], f"unknown field; known: {list(REQUIRED_FIELDS + OPTIONAL_FIELDS)}")
    V, H, W = _check_meta(sample, fail)
    _check_array(sample["rgb"], "rgb", np.uint8, (V, H, W, 3), fail)
    _check_cameras(sample, V, H, W, fail)
    _check_dense(sample, V, H, W, num_classes, fail)
    if "teacher" in sample:
        _check_teacher(sample, V, H, W, fail)
    _check_annotations(sample, num_classes, occupancy_classes, fail)
    return sample


def _npy_bytes(arr: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, np.ascontiguousarray(arr), allow_pickle=False)
    return buf.getvalue()


def _png_bytes(img: np.ndarray) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(img, mode="RGB").save(buf, format="PNG", compress_level=1)
    return buf.getvalue()


def encode(sample: dict) -> dict[str, bytes]:
    """The schema-v2 webdataset files of a (validated) sample: ``{suffix: bytes}``, e.g. ``"rgb.0.png"``,
    ``"intrinsics.npy"`` (:data:`FILES_V2`); ``__`` entries of the sample are not written. ``meta.json`` also
    lists the sample's files (:data:`SAMPLE_FILES_KEY`), so a reader can tell a sample cut short."""
    files: dict[str, bytes] = {}
    for i, img in enumerate(sample["rgb"]):
        files[f"rgb.{i}.png"] = _png_bytes(img)
    for name in ARRAY_FIELDS:
        if name in sample:
            files[FILES_V2[name]] = _npy_bytes(sample[name])
    if "teacher" in sample:
        teacher = sample["teacher"]
        buf = io.BytesIO()
        arrays = {k: np.ascontiguousarray(teacher[k]) for k in TEACHER_ARRAYS if k in teacher}
        arrays.update({k: np.array(teacher[k]) for k in TEACHER_STRINGS})  # 0-d unicode arrays, no pickle
        np.savez_compressed(buf, **arrays)
        files[FILES_V2["teacher"]] = buf.getvalue()
    if "refer" in sample:
        files[FILES_V2["refer"]] = json.dumps(sample["refer"]).encode()
    meta = {**sample["meta"], SAMPLE_FILES_KEY: sorted([*files, FILES_V2["meta"]])}
    files[FILES_V2["meta"]] = json.dumps(meta, sort_keys=True).encode()
    return files


def decode_file(name: str, data: bytes) -> Any:
    """One file of a sample decoded without running code: ``.npy``/``.npz`` with ``allow_pickle=False``
    (npz members as a dict of writable arrays), ``.json``, ``.png``/``.jpg`` as writable uint8 RGB arrays.

    ``name`` is the lower-cased suffix (``"intrinsics.npy"``). Returns None for a name this schema does
    not know (left to :func:`assemble` to report); raises ValueError for an unreadable file.
    """
    ext = name.rsplit(".", 1)[-1]
    try:
        if ext == "npy":
            return np.load(io.BytesIO(data), allow_pickle=False)
        if ext == "npz":
            with np.load(io.BytesIO(data), allow_pickle=False) as npz:
                return {member: npz[member] for member in npz.files}
        if ext == "json":
            return json.loads(data)
        if _RGB_FILE.match(name):
            with Image.open(io.BytesIO(data)) as img:
                mode = img.mode
                image = np.array(img) if mode == "RGB" else None
    except Exception as err:  # zipfile / zlib / PIL / numpy raise their own types for corrupt bytes
        raise ValueError(f"unreadable .{ext} file ({type(err).__name__}: {err})") from err
    if _RGB_FILE.match(name):
        if image is None:
            raise ValueError(f"expected an 8-bit RGB image, got mode {mode}")
        return image
    return None


def webdataset_decoder(key: str, data: bytes) -> Any:
    """:func:`decode_file` as a ``webdataset.decode`` handler (webdataset passes ``"." + suffix``)."""
    return decode_file(key[1:] if key.startswith(".") else key, data)


def sample_version(names) -> int | None:
    """The schema version a sample's file names (lower-cased suffixes) are in, or None if neither."""
    names = set(names)
    v2 = bool(names & {FILES_V2["meta"], FILES_V2["K"]})
    v1 = bool(names & {FILES_V1["meta"], FILES_V1["K"]})
    return None if v1 == v2 else (2 if v2 else 1)


def assemble(files: dict[str, Any], where: str | None = None) -> dict:
    """A sample dict from its files decoded by :func:`decode_file` (``{"__key__", suffix: value}``, suffixes
    lower-cased as webdataset gives them), in schema v1 or v2. ``where`` defaults to ``__url__``.

    Missing or unexpected files raise :class:`SampleError`; the result is not validated here (see
    :func:`validate_sample`). The version read is stored as ``sample["__schema__"]``.
    """
    key = str(files.get("__key__", "?"))
    where = where or str(files.get("__url__", "?"))

    def fail(field: str, problem: str):
        raise SampleError(where, key, field, problem)

    names = [n for n in files if not n.startswith("__")]
    version = sample_version(names)
    if version is None:
        fail("meta", f"expected {key}.{FILES_V2['meta']} (schema 2) or {key}.json (schema 1), found files {names}")
    table = FILES_V2 if version == 2 else FILES_V1
    known = set(table.values())
    for name in names:
        if name not in known and not _RGB_FILE.match(name):
            fail(name, f"unexpected file {key}.{name} (schema {version} files: {sorted(known)}, rgb.<i>.png)")
    for field in ("meta", "cams", "K"):
        if table[field] not in files:
            fail(table[field], f"missing required file {key}.{table[field]}")
    for name in names:
        if isinstance(files[name], (bytes, bytearray)):
            fail(name, "file was not decoded (decode it with unisplat.data.schema.decode_file)")
    meta = files[table["meta"]]
    if not isinstance(meta, dict) or isinstance(meta.get("views"), bool) or not isinstance(meta.get("views"), int):
        fail("meta.views", f"expected a JSON object with an integer 'views', got {meta!r}")
    if SAMPLE_FILES_KEY in meta:  # written by encode: every file of the sample (older shards lack the list)
        meta = dict(meta)
        listed = meta.pop(SAMPLE_FILES_KEY)
        if not isinstance(listed, list) or not all(isinstance(n, str) for n in listed):
            fail(f"meta.{SAMPLE_FILES_KEY}", f"expected a list of file names, got {listed!r}")
        missing = sorted(set(listed) - set(names))
        if missing:
            fail(missing[0], f"missing file {key}.{missing[0]}, which meta.json lists (a tar cut inside this sample?)")
    sample: dict[str, Any] = {"__key__": key, "__schema__": version, "meta": meta}
    sample["rgb"] = _stack_rgb(files, meta["views"], fail)
    if "__url__" in files:
        sample["__url__"] = files["__url__"]
    for name in ARRAY_FIELDS:
        if table[name] in files:
            sample[name] = files[table[name]]
    if table["teacher"] in files:
        teacher = dict(files[table["teacher"]])
        for name in TEACHER_STRINGS:
            if isinstance(teacher.get(name), np.ndarray) and teacher[name].ndim == 0:
                teacher[name] = str(teacher[name])
        sample["teacher"] = teacher
    if table["refer"] in files:
        sample["refer"] = files[table["refer"]]
    return sample


def _stack_rgb(files: dict[str, Any], views: int, fail) -> np.ndarray:
    by_view: dict[int, str] = {}
    for name in files:
        match = _RGB_FILE.match(name)
        if match:
            by_view[int(match.group(1))] = name
    if sorted(by_view) != list(range(views)):
        fail("rgb", f"expected files rgb.0.png .. rgb.{views - 1}.png (meta.views = {views}), found {sorted(by_view)}")
    images = [files[by_view[i]] for i in range(views)]
    if len({im.shape for im in images}) != 1:
        fail("rgb", f"views differ in size: {[im.shape for im in images]}")
    return np.stack(images)


def decode(files: dict[str, Any], where: str | None = None) -> dict:
    """A sample dict (numpy, writable arrays) from webdataset's grouped files ``{"__key__", suffix: bytes}``.

    Suffixes are lower-cased first (as webdataset does), so raw tar names of either schema version work.
    ``where`` defaults to the sample's ``__url__``. Missing, unexpected or unreadable files raise
    :class:`SampleError`; the result is not validated here (see :func:`validate_sample`).
    """
    key = str(files.get("__key__", "?"))
    where = where or str(files.get("__url__", "?"))
    decoded: dict[str, Any] = {}
    for name, data in files.items():
        if name.startswith("__"):
            decoded[name] = data
            continue
        name = name.lower()
        try:
            value = decode_file(name, data)
        except ValueError as err:
            raise SampleError(where, key, name, str(err)) from err
        decoded[name] = data if value is None else value
    return assemble(decoded, where)


__all__ = [
    "CLASSES",
    "FILES_V1",
    "FILES_V2",
    "READABLE_VERSIONS",
    "SAMPLE_FILES_KEY",
    "SCHEMA_VERSION",
    "SampleError",
    "assemble",
    "check_key",
    "decode",
    "decode_file",
    "encode",
    "sample_version",
    "validate_sample",
    "webdataset_decoder",
]
