"""EmbodiedScan's release as the project sees it: the info ``.pkl``, posed images, occupancy and grounding json.

What is read, and how EmbodiedScan itself reads it (``embodiedscan/datasets/embodiedscan_dataset.py`` and
``mv_3dvg_dataset.py``):

- the info ``.pkl`` (``metainfo.categories``: name -> raw category id; ``data_list``: one item per scan with
  ``sample_idx`` ("scannet/scene0000_00", "3rscan/<id>", "matterport3d/<building>/<region>",
  "arkitscenes/<split>/<id>"), ``axis_align_matrix``, ``cam2img`` / ``depth_cam2img`` (scan-level or per
  image, 4×4), ``images`` (``img_path``, ``depth_path``, ``cam2global``, ``visible_instance_ids``) and
  ``instances`` (``bbox_3d`` = centre, size, Euler ZXY; ``bbox_label_3d`` = raw category id; ``bbox_id``)),
  loaded with :func:`unisplat.safeload.load_plain_pickle` (plain containers and numpy arrays only);
- extrinsics ``inv(axis_align_matrix @ cam2global)`` (world-to-camera in the gravity-aligned frame the
  boxes and occupancy live in, OpenCV axes); intrinsics ``cam2img[:3, :3]`` with the principal point moved
  by +0.5 px (EmbodiedScan/OpenCV put pixel centres at integers, DESIGN §3 at +0.5);
- depth PNGs divided by the depth shift: 4000 for Matterport3D, 1000 otherwise;
- boxes: raw categories mapped by name onto :data:`DETECTION_CLASSES` (class id = index + 1); instances whose
  category is not in the list are dropped and counted (EmbodiedScan's "dontcare", label −1);
- occupancy: ``occupancy.npy`` rows (i, j, k, raw category) with categories mapped onto
  :data:`OCCUPANCY_CLASSES` (1-based, 0 = empty); unmapped ones and every voxel outside the union of the
  clip's ``visible_occupancy`` masks become 255 (ignored) — the grid is 40 × 40 × 16 voxels of 0.16 m from
  (−3.2, −3.2, −0.78) m (its occupancy config's ``point_cloud_range``);
- grounding items (``scan_id``, ``text``, ``target_id`` int or list, ``distractor_ids``, ``anchors`` /
  ``anchor_ids``, ``tokens_positive``) become ``{"text", "target", "distractors", "anchors"}`` prompts with
  box indices; an item whose scan is not in the pkl, or a target id that does not name exactly one box,
  is skipped and counted (a known issue of the release);
- views per clip: EmbodiedScan's test rule (``MultiViewPipeline(ordered=True)``: every
  ((n − 1) // (V − 1))-th image, the first V) for evaluation splits; for training, seeded draws of V images
  without replacement (its training pipeline draws with ``np.random.choice`` per epoch). Its configs use
  V = 20 train / 50 test for detection and grounding, 10 / 20 for occupancy.
"""

from __future__ import annotations

import json
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image

from unisplat.data.converters.embodiedscan_classes import DETECTION_CLASSES, DETECTION_SPLITS, OCCUPANCY_CLASSES
from unisplat.data.converters.source import FormatError, Frame, Scene, read_json
from unisplat.safeload import load_plain_pickle

CLASSES = DETECTION_CLASSES  # the shard set's class list (box class ids); occupancy has its own, in index.json
INFO_FILE = "embodiedscan_infos_{split}.pkl"
GROUNDING_FILE = "embodiedscan_{split}_vg.json"
EVALUATION_SPLITS = ("val", "test")
DEPTH_CAMERA_DIFFERS = "depth_camera_differs"

OCC_GRID_SHAPE = (40, 40, 16)
OCC_VOXEL = 0.16
OCC_ORIGIN = (-3.2, -3.2, -0.78)
OCC_IGNORE = 255
DEPTH_SHIFT = {"matterport3d": 4000.0}
DEFAULT_DEPTH_SHIFT = 1000.0


class EmbodiedScanError(FormatError):
    """A file of the release is missing a required key or holds something else than expected; names both."""


@dataclass
class ScanImage:
    """One posed image of a scan, in the project's conventions."""

    img_path: Path
    depth_path: Path | None
    w2c: np.ndarray  # float64 [4, 4] world-to-camera (gravity-aligned frame, OpenCV axes)
    K: np.ndarray  # float64 [3, 3] pixel intrinsics of the colour image, pixel centres at +0.5
    depth_K: np.ndarray  # float64 [3, 3] of the depth image, same convention
    visible_ids: np.ndarray  # bbox_id of the instances visible in this image


@dataclass
class Scan:
    """A scan of the info ``.pkl``: its images, its boxes and the counts of what was dropped."""

    sample_idx: str
    images: list[ScanImage]
    boxes: np.ndarray  # float32 [M, 10]: centre, size, euler ZXY, class id (1-based, DETECTION_CLASSES)
    bbox_ids: np.ndarray  # int64 [M]: the release's bbox_id of each box
    depth_shift: float
    dropped: Counter = field(default_factory=Counter)

    @property
    def dataset(self) -> str:
        return self.sample_idx.split("/")[0]


def _need(container: Any, key: str, where: str, kind: type | tuple[type, ...] | None = None) -> Any:
    if not isinstance(container, dict) or key not in container:
        raise EmbodiedScanError(f"{where}: missing key {key!r}")
    value = container[key]
    if kind is not None and not isinstance(value, kind):
        raise EmbodiedScanError(f"{where}: {key!r} must be {kind}, got {type(value).__name__}")
    return value


def _matrix(value: Any, shape: tuple[int, int], where: str) -> np.ndarray:
    arr = np.asarray(value, dtype=np.float64)
    if arr.shape != shape or not np.isfinite(arr).all():
        raise EmbodiedScanError(f"{where}: expected a finite {shape[0]}x{shape[1]} matrix, got shape {list(arr.shape)}")
    return arr


def pixel_intrinsics(cam2img: Any, where: str) -> np.ndarray:
    """3×3 K from EmbodiedScan's 4×4 (or 3×3) ``cam2img`` with the principal point moved to the +0.5 convention."""
    arr = np.asarray(cam2img, dtype=np.float64)
    K = _matrix(arr[:3, :3] if arr.shape == (4, 4) else arr, (3, 3), where).copy()
    K[:2, 2] += 0.5
    return K


def depth_shift(sample_idx: str) -> float:
    """Stored depth units per metre: 4000 for Matterport3D, 1000 otherwise (EmbodiedScan's rule)."""
    return DEPTH_SHIFT.get(sample_idx.split("/")[0], DEFAULT_DEPTH_SHIFT)


def class_mapping(categories: dict[str, int], names: tuple[str, ...], where: str) -> dict[int, int]:
    """Raw category id -> 1-based index into ``names`` (categories not in ``names`` are absent)."""
    if not isinstance(categories, dict) or not all(isinstance(v, (int, np.integer)) for v in categories.values()):
        raise EmbodiedScanError(f"{where}: metainfo.categories must map names to integer ids")
    index = {name: k + 1 for k, name in enumerate(names)}
    return {int(raw): index[name] for name, raw in categories.items() if name in index}


def read_info(path: str | Path) -> tuple[dict[str, int], list[dict]]:
    """``(metainfo.categories, data_list)`` of an info ``.pkl``, read without running code from it."""
    path = Path(path)
    info = load_plain_pickle(path)
    meta = _need(info, "metainfo", str(path), dict)
    categories = _need(meta, "categories", f"{path}: metainfo", dict)
    data_list = _need(info, "data_list", str(path), list)
    return categories, data_list


def parse_scan(item: dict, root: Path, label_map: dict[int, int], where: str) -> Scan:
    """A ``data_list`` item as a :class:`Scan` (paths under ``root``; see the module docstring)."""
    sample_idx = str(_need(item, "sample_idx", where, str))
    where = f"{where} ({sample_idx})"
    align = _matrix(item.get("axis_align_matrix", np.eye(4)), (4, 4), f"{where}: axis_align_matrix")
    images_raw = _need(item, "images", where, list)
    scan_K = item.get("cam2img")
    scan_depth_K = item.get("depth_cam2img", scan_K)
    images = []
    for i, img in enumerate(images_raw):
        w = f"{where}: images[{i}]"
        c2g = _matrix(_need(img, "cam2global", w), (4, 4), f"{w}: cam2global")
        cam2img = img.get("cam2img", scan_K)
        if cam2img is None:
            raise EmbodiedScanError(f"{w}: no cam2img, neither on the image nor on the scan")
        depth_cam2img = img.get("depth_cam2img", scan_depth_K if scan_depth_K is not None else cam2img)
        depth_rel = img.get("depth_path")
        images.append(ScanImage(
            img_path=root / str(_need(img, "img_path", w, str)),
            depth_path=None if depth_rel is None else root / str(depth_rel),
            w2c=np.linalg.inv(align @ c2g),
            K=pixel_intrinsics(cam2img, f"{w}: cam2img"),
            depth_K=pixel_intrinsics(depth_cam2img, f"{w}: depth_cam2img"),
            visible_ids=np.asarray(img.get("visible_instance_ids", []), dtype=np.int64).reshape(-1),
        ))  # fmt: skip
    rows, ids, dropped = [], [], Counter()
    for j, inst in enumerate(item.get("instances", [])):
        w = f"{where}: instances[{j}]"
        box = np.asarray(_need(inst, "bbox_3d", w), dtype=np.float64).reshape(-1)
        if box.shape != (9,) or not np.isfinite(box).all() or (box[3:6] < 0).any():
            raise EmbodiedScanError(f"{w}: bbox_3d must be 9 finite numbers (centre, size >= 0, euler ZXY), got {box.tolist()}")
        label = label_map.get(int(_need(inst, "bbox_label_3d", w)))
        if label is None:
            dropped["box_class_not_in_list"] += 1
            continue
        rows.append([*box, label])
        ids.append(int(_need(inst, "bbox_id", w)))
    boxes = np.asarray(rows, dtype=np.float32).reshape(-1, 10)
    return Scan(sample_idx, images, boxes, np.asarray(ids, dtype=np.int64), depth_shift(sample_idx), dropped)


def select_views(num_images: int, views: int, ordered: bool, rng: np.random.Generator | None = None) -> list[int]:
    """Image indices of a clip: EmbodiedScan's ordered rule (evaluation) or a seeded draw (training).

    Ordered: every ``step = (n − 1) // (V − 1)``-th image, the first V of them (EmbodiedScan's test rule;
    ``V = 1`` takes image 0). Fewer than V images (or a step that yields fewer) cannot make a clip: [].
    """
    if views < 1:
        raise ValueError(f"select_views: views must be >= 1, got {views}")
    if num_images < views:
        return []
    if not ordered:
        if rng is None:
            raise ValueError("select_views: a training draw needs rng")
        return sorted(int(i) for i in rng.choice(num_images, views, replace=False))
    step = max(1, (num_images - 1) // (views - 1)) if views > 1 else 1
    ids = list(range(0, num_images, step))[:views]
    return ids if len(ids) == views else []


def occupancy_paths(root: Path, sample_idx: str) -> tuple[Path, Path] | None:
    """(occupancy.npy, visible_occupancy.pkl) of a scan as EmbodiedScan lays them out; None for ARKitScenes."""
    parts = sample_idx.split("/")
    if parts[0] == "scannet":
        folder = root / "scannet" / "scans" / parts[1] / "occupancy"
        return folder / "occupancy.npy", folder / "visible_occupancy.pkl"
    if parts[0] == "3rscan":
        folder = root / "3rscan" / parts[1] / "occupancy"
        return folder / "occupancy.npy", folder / "visible_occupancy.pkl"
    if parts[0] == "matterport3d":
        folder = root / "matterport3d" / parts[1] / "occupancy"
        return folder / f"occupancy_{parts[2]}.npy", folder / f"visible_occupancy_{parts[2]}.pkl"
    return None


def read_occupancy(
    occ_path: Path, mask_path: Path, num_images: int, occ_map: dict[int, int]
) -> tuple[np.ndarray, list[np.ndarray]]:
    """(rows int64 [N, 4] with labels mapped, unmapped → 255; per-image visibility masks bool [40, 40, 16])."""
    rows = np.load(occ_path, allow_pickle=False)
    if rows.ndim != 2 or rows.shape[1] != 4 or not np.issubdtype(rows.dtype, np.integer):
        raise EmbodiedScanError(f"{occ_path}: expected integer rows [N, 4] (i, j, k, category), got {rows.dtype} {list(rows.shape)}")
    if len(rows) and ((rows[:, :3] < 0).any() or (rows[:, :3] >= np.array(OCC_GRID_SHAPE)).any()):
        raise EmbodiedScanError(f"{occ_path}: voxel indices outside the {OCC_GRID_SHAPE} grid")
    out = rows.astype(np.int64).copy()
    out[:, 3] = [occ_map.get(int(c), OCC_IGNORE) for c in rows[:, 3]]
    masks_raw = load_plain_pickle(mask_path)
    if not isinstance(masks_raw, list) or len(masks_raw) != num_images:
        raise EmbodiedScanError(f"{mask_path}: expected a list of {num_images} per-image entries, got {type(masks_raw).__name__}")
    masks = []
    for i, entry in enumerate(masks_raw):
        mask = np.asarray(_need(entry, "visible_occupancy", f"{mask_path}[{i}]"))
        if mask.shape != OCC_GRID_SHAPE:
            raise EmbodiedScanError(f"{mask_path}[{i}]: visible_occupancy must be {list(OCC_GRID_SHAPE)}, got {list(mask.shape)}")
        masks.append(mask.astype(bool))
    return out, masks


def clip_occupancy(rows: np.ndarray, masks: list[np.ndarray], ids: list[int]) -> np.ndarray:
    """int16 [K, 4] occupancy of a clip: occupied voxels with their labels, and every voxel outside the union
    of the clip's visibility masks (empty or not) as 255."""
    visible = np.logical_or.reduce([masks[i] for i in ids])
    grid = np.zeros(OCC_GRID_SHAPE, dtype=np.int64)
    grid[rows[:, 0], rows[:, 1], rows[:, 2]] = rows[:, 3]
    grid[~visible] = OCC_IGNORE
    ijk = np.argwhere(grid != 0)
    return np.concatenate([ijk, grid[tuple(ijk.T)][:, None]], axis=1).astype(np.int16)


def read_grounding(path: Path, scans: dict[str, Scan]) -> tuple[dict[str, list[dict]], Counter]:
    """Prompts per scan (box indices into ``Scan.boxes``) and the counts of skipped items by reason."""
    items = read_json(path, "embodiedscan")
    if not isinstance(items, list):
        raise EmbodiedScanError(f"{path}: expected a list of grounding items, got {type(items).__name__}")
    prompts: dict[str, list[dict]] = {}
    skipped: Counter = Counter()
    for n, item in enumerate(items):
        where = f"{path}[{n}]"
        scan = scans.get(str(_need(item, "scan_id", where, str)))
        if scan is None:
            skipped["scan_not_in_pkl"] += 1
            continue
        index = {int(b): k for k, b in enumerate(scan.bbox_ids)}
        ids = _need(item, "target_id", where)
        ids = ids if isinstance(ids, list) else [ids]
        if not ids or any(not isinstance(i, (int, np.integer)) or int(i) not in index for i in ids):
            skipped["target_not_in_pkl"] += 1
            continue
        distractors = item.get("distractor_ids", [])
        anchors = item.get("anchor_ids", [])
        targets = [index[int(i)] for i in ids]
        prompts.setdefault(scan.sample_idx, []).append({
            "text": str(_need(item, "text", where, str)),
            "target": targets[0] if len(targets) == 1 else targets,
            "distractors": len(distractors),
            "anchors": [index[int(a)] for a in anchors if int(a) in index],
        })  # fmt: skip
    return prompts, skipped


def index_meta() -> dict:
    """What the shard set's ``index.json`` records beside the box class list."""
    return {
        "occupancy_classes": list(OCCUPANCY_CLASSES),
        "class_splits": {k: list(v) for k, v in DETECTION_SPLITS.items()},
        "occupancy_grid": {"shape": list(OCC_GRID_SHAPE), "voxel": OCC_VOXEL, "origin": list(OCC_ORIGIN),
                           "empty": 0, "ignore": OCC_IGNORE},
        "world": "EmbodiedScan's gravity-aligned frame (axis_align_matrix applied)",
        "boxes_format": "centre xyz, size xyz, euler ZXY (R = Rz Rx Ry), class id (DETECTION_CLASSES)",
    }  # fmt: skip


def _depth_usable(image: ScanImage) -> bool:
    """Whether the depth image sees through the colour camera (its K scaled to the colour size matches)."""
    if image.depth_path is None or not image.depth_path.is_file() or not image.img_path.is_file():
        return image.depth_path is not None  # missing files: the machinery reports them
    try:
        with Image.open(image.img_path) as rgb, Image.open(image.depth_path) as depth:
            (W, H), (w, h) = rgb.size, depth.size
    except OSError:  # an undecodable file: the machinery's reader skips the frame and counts it by reason
        return True
    scaled = np.diag([W / w, H / h, 1.0]) @ image.depth_K
    return bool(np.allclose(scaled, image.K, rtol=0.01, atol=0.01 * max(W, H)))


def clip_scenes(scan: Scan, root: Path, views: int, ordered: bool, seed: int, prompts: list[dict],
                occupancy: tuple[np.ndarray, list[np.ndarray]] | None) -> list[Scene]:
    """The clips of a scan as one-clip :class:`Scene` s: frames in order, boxes / occupancy / prompts as fields."""
    n = len(scan.images)
    if ordered:
        draws = [select_views(n, views, True)]
    else:
        rng = np.random.default_rng([seed, *scan.sample_idx.encode()])
        draws = [select_views(n, views, False, rng) for _ in range(max(1, n // views))]
    scenes = []
    for c, ids in enumerate(d for d in draws if d):
        frames, notes = [], []
        for i in ids:
            image = scan.images[i]
            depth_ok = _depth_usable(image)
            if not depth_ok and image.depth_path is not None:
                notes.append(DEPTH_CAMERA_DIFFERS)
            frames.append(Frame(
                id=image.img_path.name, image=image.img_path, w2c=image.w2c, K=image.K,
                depth=image.depth_path if depth_ok else None, depth_scale=1.0 / scan.depth_shift,
            ))  # fmt: skip
        visible = set().union(*(set(scan.images[i].visible_ids.tolist()) for i in ids))
        fields: dict[str, Any] = {"boxes": scan.boxes, "refer": prompts}
        if occupancy is not None:
            fields["occ"] = clip_occupancy(*occupancy, ids)
        meta = {"sample_idx": scan.sample_idx, "images": [int(i) for i in ids], "depth_shift": scan.depth_shift,
                "visible_boxes": [k for k, b in enumerate(scan.bbox_ids.tolist()) if b in visible]}
        scenes.append(Scene(
            name=f"{scan.sample_idx}/clip{c}", source=str(root), frames=frames, notes=sorted(set(notes)),
            dataset=f"embodiedscan/{scan.dataset}", fields=fields, meta=meta,
        ))  # fmt: skip
    return scenes


def read_scenes(src: Path, split: str, depth_scale: float | None, views: int = 20, seed: int = 0) -> list[Scene]:
    """Every scan of ``<src>/embodiedscan_infos_<split>.pkl`` as clips of ``views`` images (module docstring).

    ``src`` is EmbodiedScan's data root: the info pkl, the optional ``embodiedscan_<split>_vg.json`` and the
    dataset folders its paths name. ``depth_scale`` must be None: the depth shift is EmbodiedScan's.
    """
    if depth_scale is not None:
        raise FormatError("embodiedscan: --depth-scale does not apply (depth shift 4000 Matterport3D / 1000 others)")
    src = Path(src)
    info_path = src / INFO_FILE.format(split=split)
    if not info_path.is_file():
        raise FormatError(f"embodiedscan: {info_path}: no such file (EmbodiedScan's info pkl for split {split!r})")
    categories, data_list = read_info(info_path)
    label_map = class_mapping(categories, DETECTION_CLASSES, f"{info_path}: metainfo.categories")
    occ_map = class_mapping(categories, OCCUPANCY_CLASSES, f"{info_path}: metainfo.categories")
    scans = {}
    for n, item in enumerate(data_list):
        scan = parse_scan(item, src, label_map, f"{info_path}: data_list[{n}]")
        scans[scan.sample_idx] = scan
    vg_path = src / GROUNDING_FILE.format(split=split)
    prompts, skipped = read_grounding(vg_path, scans) if vg_path.is_file() else ({}, Counter())
    scenes, counts = [], Counter({f"grounding_{k}": v for k, v in skipped.items()})
    for scan in scans.values():
        paths = occupancy_paths(src, scan.sample_idx)
        occupancy = None
        if paths is not None and paths[0].is_file() and paths[1].is_file():
            occupancy = read_occupancy(*paths, len(scan.images), occ_map)
        elif paths is not None:
            counts["scan_without_occupancy_files"] += 1
        clips = clip_scenes(scan, src, views, split in EVALUATION_SPLITS, seed, prompts.get(scan.sample_idx, []), occupancy)
        counts.update(scan.dropped)
        if not clips:
            counts["scan_fewer_images_than_views"] += 1
        scenes += clips
    if scenes:
        scenes[0].counts.update(counts)  # the conversion's totals, reported once
    return scenes


__all__ = [
    "CLASSES",
    "DEFAULT_DEPTH_SHIFT",
    "EmbodiedScanError",
    "OCC_GRID_SHAPE",
    "OCC_IGNORE",
    "OCC_ORIGIN",
    "OCC_VOXEL",
    "Scan",
    "ScanImage",
    "class_mapping",
    "clip_occupancy",
    "depth_shift",
    "occupancy_paths",
    "index_meta",
    "parse_scan",
    "read_scenes",
    "read_grounding",
    "read_info",
    "read_occupancy",
    "select_views",
]
