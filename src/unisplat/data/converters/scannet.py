"""Format ``scannet``: ScanNet's SensReader export and LSM's processed training and test layouts.

SRC is one scene folder or a folder of scene folders; each scene's layout is recognised by its files:

- **SensReader export** (ScanNet's ``reader.py`` / LSM's ``export.py``): ``color/<N>.jpg``, optional
  ``depth/<N>.png`` (uint16 millimetres, from the depth camera), ``pose/<N>.txt`` (4x4 camera-to-world; ScanNet
  writes ``-inf`` where tracking failed), ``intrinsic/intrinsic_color.txt`` and ``intrinsic/intrinsic_depth.txt``
  (4x4, the top-left 3x3 is K), optional ``label-filt/<N>.png`` (raw ScanNet label ids, from the separate
  ``<scene>_2d-label-filt.zip``). The depth camera shares the colour camera's pose (the export's depth is
  registered; ``extrinsic_*.txt`` are not read) but has its own intrinsics: depth is resampled into the colour
  image through ``intrinsic_depth`` and ``intrinsic_color`` (``frames.register_to_image``), as are labels whose
  image has the depth image's size. Frames are ordered by their number.
- **LSM training layout** (``data_process/scannet/scannet_processor.py``): ``color/<%06d>.png`` (.jpg accepted),
  ``depth/<%06d>.png`` (uint16 mm, same camera as the colour image) and ``pose/<%06d>.npz`` with
  ``camera_intrinsics`` (3x3) and ``camera_pose`` (4x4 camera-to-world). LSM's own loader holds out the last
  150 scenes (sorted by name) for validation; this converter converts the scenes it is given.
- **LSM test layout** (``large_spatial_model/datasets/testdata.py``): ``images/<id>.jpg`` with ``images/<id>.npz``
  (``camera_pose`` c2w, ``camera_intrinsics``), ``depths/<id>.png`` (uint16 mm), ``labels/<id>.png`` (raw ids),
  optional ``SRC/selected_seqs_<split>.json`` (``{scene: [frame id, ...]}``).

Cameras: c2w -> world-to-camera by inversion (OpenCV axes already); ScanNet's intrinsics put pixel centres at
integers, so cx, cy move by +0.5 to this project's convention (as the ``embodiedscan`` converter does). Poses that
are non-finite or not rigid are skipped and counted (``nonfinite_pose`` / ``nonrigid_pose``).

Labels: raw ids -> ``scannetv2-labels.combined.tsv`` ``nyu40class`` -> LSM's classes (``labels.LabelMap``; 0 ->
ignore, unknown -> ``other``). The tsv is looked for in SRC, then in SRC's parent; a layout with labels and no tsv
is refused.

**LSM's test view choice** (written into ``evaluation_index.json`` with ``--split test``; frames sorted as LSM
sorts them: Python's ``sorted`` of the ids as the json gives them, or of the ``images/*.jpg`` file names):

- with ``selected_seqs_<split>.json`` (LSM's ``TestDataset``, ``llff_hold=8``, ``test_ids=[1, 4]``, from its
  first release 7018179): every position i of a scene's sorted frames with ``i % 8`` in {1, 4} is a target, its
  neighbours i-1 and i+1 the context; each such triple is one clip (positions 0, 1, 2 = frames i-1, i, i+1)
  with ``context [0, 2]``, ``target [1]``. ``--views 3``. (Which views LSM's loader actually hands its model as
  inputs depends on its deque order: commit 653f5a1's ``(target, source2, source1)`` gives (i-1, i+1) -> i, as
  here; the earlier ``(source2, target, source1)`` gave (i-1, i) -> i+1, which is not followed.) A target
  without a next frame (LSM clamps it onto the target itself) is left out and counted
  (``lsm_target_without_next_frame``). LSM drops ``scene0696_02``; so does this converter (``lsm_ignored_scene``).
- without it (LSM's ``TestDataset`` since commit 653f5a1, the one ``scripts/test.sh`` runs): the first 2N-1 sorted
  images of each scene are one clip with context at the even positions 0, 2, ..., 2N-2 and targets at the odd
  ones; ``--views 2N-1`` (3 for two context views: context [0, 2], target [1]; LSM's loader lists the views in
  this order, context first, for N = 3; its N = 2 branch re-indexes into (0, 1) -> 2, which is not followed).

A clip holding a frame with a non-finite pose (LSM swaps in a random valid neighbour) is not written: the frame is
counted as ``nonfinite_pose`` and the clip as ``lsm_clip_with_bad_frame``. Each entry gets the overlap measured
from depth as well (``overlap``, ``tag``, ``overlap_source``), kept even outside NoPoSplat's bins.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from unisplat.classes import CLASSES

from .labels import LABELS_TSV, LabelMap
from .source import MISSING_IMAGE, FormatError, Frame, FrameSkip, Scene, natural_key, pose_problem, read_json

IMAGE_SUFFIXES = (".jpg", ".png", ".jpeg", ".JPG", ".PNG")
LLFF_HOLD, TEST_IDS = 8, (1, 4)  # LSM TestDataset defaults (commit 7018179)
LSM_IGNORED_SCENES = ("scene0696_02",)
SENS, LSM_TRAIN, LSM_TEST = "sensreader", "lsm_train", "lsm_test"


def layout_of(folder: Path) -> str | None:
    """Which of the three layouts a scene folder is in (None: not a scene folder)."""
    if (folder / "images").is_dir() and any((folder / "images").glob("*.npz")):
        return LSM_TEST
    if (folder / "pose").is_dir():
        if any((folder / "pose").glob("*.npz")):
            return LSM_TRAIN
        if any((folder / "pose").glob("*.txt")):
            return SENS
    return None


def scene_folders(src: Path) -> list[tuple[Path, str]]:
    """(folder, layout) of SRC itself or of its sub-folders, sorted by name."""
    if not src.is_dir():
        raise FormatError(f"scannet: {src}: no such folder")
    own = layout_of(src)
    if own is not None:
        return [(src, own)]
    found = [(d, layout_of(d)) for d in sorted(src.iterdir(), key=lambda p: p.name) if d.is_dir()]
    found = [(d, lay) for d, lay in found if lay is not None]
    if not found:
        raise FormatError(
            f"scannet: {src}: no scene folder (expected color/ + pose/<N>.txt + intrinsic/ (SensReader export), "
            "color/ + pose/<N>.npz (LSM training layout) or images/<id>.jpg + images/<id>.npz (LSM test layout))"
        )
    return found


def _label_map(src: Path, where: Path) -> LabelMap:
    tried = [src / LABELS_TSV, src.parent / LABELS_TSV]
    for path in tried:
        if path.is_file():
            return LabelMap.from_tsv(path, CLASSES)
    raise FormatError(f"scannet: {where} has labels but no {LABELS_TSV} was found (looked at {', '.join(map(str, tried))})")


def scannet_K(matrix: np.ndarray, where: str) -> np.ndarray:
    """3x3 pixel K (pixel centres at +0.5) of a ScanNet 3x3 / 4x4 intrinsic matrix (centres at integers)."""
    m = np.asarray(matrix, dtype=np.float64)
    if m.shape not in ((3, 3), (4, 4)):
        raise FormatError(f"{where}: expected a 3x3 or 4x4 intrinsic matrix, got shape {list(m.shape)}")
    K = m[:3, :3].copy()
    if not np.isfinite(K).all() or K[0, 0] <= 0 or K[1, 1] <= 0 or not np.allclose(K[2], [0, 0, 1]):
        raise FormatError(f"{where}: expected pinhole intrinsics [[fx, 0, cx], [0, fy, cy], [0, 0, 1]], got {K.tolist()}")
    K[:2, 2] += 0.5
    return K


def _loadtxt(path: Path) -> np.ndarray:
    try:
        return np.loadtxt(path, dtype=np.float64)
    except (OSError, ValueError) as err:
        raise FormatError(f"scannet: {path}: unreadable matrix ({err})") from err


def _npz(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(camera_pose c2w, camera_intrinsics) of an LSM ``.npz``."""
    try:
        with np.load(path, allow_pickle=False) as data:
            missing = [k for k in ("camera_pose", "camera_intrinsics") if k not in data.files]
            if missing:
                raise FormatError(f"scannet: {path}: missing key {missing[0]!r} (expected camera_pose and camera_intrinsics)")
            pose, K = np.asarray(data["camera_pose"], np.float64), np.asarray(data["camera_intrinsics"], np.float64)
    except (OSError, ValueError) as err:
        raise FormatError(f"scannet: {path}: unreadable npz ({err})") from err
    if pose.shape != (4, 4):
        raise FormatError(f"scannet: {path}: camera_pose must be 4x4, got shape {list(pose.shape)}")
    return pose, K


def _image_beside(folder: Path, stem: str) -> Path | None:
    for suffix in IMAGE_SUFFIXES:
        if (folder / f"{stem}{suffix}").is_file():
            return folder / f"{stem}{suffix}"
    return None


def _frame(frame_id: str, image: Path | None, c2w: np.ndarray, K: np.ndarray, where: str,
           skipped: list[FrameSkip], **extra) -> Frame | None:
    """A frame, or None after recording why it cannot be used (bad pose, missing image)."""
    bad = pose_problem(c2w)
    if bad is not None:
        skipped.append(FrameSkip(frame_id, bad[0], f"{where}: camera-to-world {bad[1]}"))
        return None
    if image is None:
        skipped.append(FrameSkip(frame_id, MISSING_IMAGE, f"{where}: no colour image for frame {frame_id}"))
        return None
    return Frame(frame_id, image, np.linalg.inv(c2w), K, **extra)


def _label_camera(label_dir: Path, depth_dir: Path, depth_K: np.ndarray | None) -> np.ndarray | None:
    """``depth_K`` when the label images have the depth images' size (they are then in the depth camera's
    pixels and are registered like depth), else None (they span the colour image's field of view)."""
    if depth_K is None:
        return None
    from PIL import Image

    for label in sorted(label_dir.glob("*.png")):
        depth = depth_dir / label.name
        if depth.is_file():
            with Image.open(label) as a, Image.open(depth) as b:
                return depth_K if a.size == b.size else None
    return None


def read_sensreader(folder: Path, src: Path, depth_scale: float | None) -> Scene:
    """One scene of the SensReader export (see the module docstring)."""
    K = scannet_K(_loadtxt(folder / "intrinsic" / "intrinsic_color.txt"), str(folder / "intrinsic" / "intrinsic_color.txt"))
    depth_dir, label_dir = folder / "depth", folder / "label-filt"
    has_depth, has_labels = depth_dir.is_dir(), label_dir.is_dir()
    depth_K = None
    if has_depth:
        path = folder / "intrinsic" / "intrinsic_depth.txt"
        if not path.is_file():
            raise FormatError(f"scannet: {path}: missing (needed to register {depth_dir} to the colour images)")
        depth_K = scannet_K(_loadtxt(path), str(path))
    label_map = _label_map(src, label_dir) if has_labels else None
    label_K = _label_camera(label_dir, depth_dir, depth_K) if has_labels else None
    frames, skipped = [], []
    for pose_path in sorted((folder / "pose").glob("*.txt"), key=lambda p: natural_key(p.stem)):
        stem = pose_path.stem
        frame = _frame(stem, _image_beside(folder / "color", stem), _loadtxt(pose_path), K, str(pose_path), skipped,
                       depth=depth_dir / f"{stem}.png" if has_depth else None, depth_scale=depth_scale,
                       depth_K=depth_K, label=label_dir / f"{stem}.png" if has_labels else None, label_map=label_map,
                       label_K=label_K)
        if frame is not None:
            frames.append(frame)
    notes = ["pose/<N>.txt camera-to-world inverted", "intrinsic_color cx, cy +0.5 (ScanNet centres at integers)"]
    if has_depth:
        notes.append("depth registered to the colour image through intrinsic_depth")
    if has_labels:
        notes.append(f"labels: raw id -> nyu40class ({label_map.source}) -> LSM classes")
    return Scene(folder.name, str(folder), frames, skipped, notes, dataset="scannet", meta={"layout": SENS})


def read_lsm_train(folder: Path, src: Path, depth_scale: float | None) -> Scene:
    """One scene of LSM's processed training layout (see the module docstring)."""
    frames, skipped = [], []
    has_depth = (folder / "depth").is_dir()
    for npz in sorted((folder / "pose").glob("*.npz"), key=lambda p: natural_key(p.stem)):
        pose, K = _npz(npz)
        frame = _frame(npz.stem, _image_beside(folder / "color", npz.stem), pose, scannet_K(K, str(npz)), str(npz),
                       skipped, depth=folder / "depth" / f"{npz.stem}.png" if has_depth else None,
                       depth_scale=depth_scale)
        if frame is not None:
            frames.append(frame)
    notes = ["pose/*.npz camera_pose (camera-to-world) inverted", "camera_intrinsics cx, cy +0.5"]
    return Scene(folder.name, str(folder), frames, skipped, notes, dataset="scannet", meta={"layout": LSM_TRAIN})


def _selected_seqs(src: Path, split: str) -> dict[str, list] | None:
    path = src / f"selected_seqs_{split}.json"
    if not path.is_file():
        return None
    data = read_json(path, "scannet")
    if not isinstance(data, dict) or not all(isinstance(v, list) for v in data.values()):
        raise FormatError(f"scannet: {path}: expected {{scene: [frame id, ...]}}")
    for scene, ids in data.items():
        if not (all(isinstance(i, str) for i in ids) or all(isinstance(i, int) and not isinstance(i, bool) for i in ids)):
            raise FormatError(f"scannet: {path}: scene {scene!r}: frame ids must be all strings or all integers")
    return data


def lsm_test_clips(ids: list, views: int, with_selected_seqs: bool) -> tuple[list[tuple[list, dict]], int]:
    """LSM's test view choice on a scene's sorted frame ids (see the module docstring): ([(clip frame ids,
    entry with context / target as positions in the clip)], targets left out for lacking a next frame)."""
    if with_selected_seqs:
        clips, dropped = [], 0
        for i in range(len(ids)):
            if i % LLFF_HOLD not in TEST_IDS:
                continue
            if i + 1 >= len(ids):
                dropped += 1
                continue
            clips.append(([ids[i - 1], ids[i], ids[i + 1]], {"context": [0, 2], "target": [1]}))
        return clips, dropped
    if len(ids) < views:
        return [], 0
    entry = {"context": list(range(0, views, 2)), "target": list(range(1, views - 1, 2))}
    return [(list(ids[:views]), entry)], 0


def read_lsm_test(folder: Path, src: Path, split: str, depth_scale: float | None, views: int,
                  selected: dict[str, list] | None, counts: dict[str, int]) -> list[Scene]:
    """The clips of one scene of LSM's test layout, one Scene each (see the module docstring)."""
    if selected is not None:
        if views != 3:
            raise FormatError(f"scannet: {src / f'selected_seqs_{split}.json'}: LSM's rule makes 3-frame clips "
                              f"(context i-1, i+1, target i); convert with --views 3 (got {views})")
        ids = sorted(selected.get(folder.name, []))
    else:
        if views < 3 or views % 2 == 0:
            raise FormatError(f"scannet: {folder}: LSM's test rule takes 2N-1 frames (N context views at the even "
                              f"positions); convert with an odd --views >= 3, e.g. 3 (got {views})")
        names = sorted(p.name for p in (folder / "images").glob("*.jpg"))  # by file name, as LSM sorts its paths
        ids = [Path(name).stem for name in names]
    label_map = _label_map(src, folder / "labels") if (folder / "labels").is_dir() else None
    clips, dropped = lsm_test_clips(ids, views, selected is not None)
    if dropped:
        counts["lsm_target_without_next_frame"] = counts.get("lsm_target_without_next_frame", 0) + dropped
    if selected is not None and not ids:
        counts["lsm_scene_without_frames"] = counts.get("lsm_scene_without_frames", 0) + 1
    elif not clips:
        counts["lsm_scene_too_short"] = counts.get("lsm_scene_too_short", 0) + 1
    rule = "lsm_selected_seqs_llff8_ids14" if selected is not None else "lsm_first_2n_minus_1"
    scenes = []
    for clip_ids, entry in clips:
        frames, skipped = [], []
        for frame_id in clip_ids:
            stem = str(frame_id)
            npz = folder / "images" / f"{stem}.npz"
            if not npz.is_file():
                raise FormatError(f"scannet: {npz}: missing (the camera of frame {stem!r})")
            pose, K = _npz(npz)
            image = folder / "images" / f"{stem}.jpg"
            frame = _frame(stem, image if image.is_file() else None, pose, scannet_K(K, str(npz)), str(npz), skipped,
                           depth=folder / "depths" / f"{stem}.png" if (folder / "depths").is_dir() else None,
                           depth_scale=depth_scale,
                           label=folder / "labels" / f"{stem}.png" if label_map is not None else None,
                           label_map=label_map)
            if frame is not None:
                frames.append(frame)
        if skipped:
            counts["lsm_clip_with_bad_frame"] = counts.get("lsm_clip_with_bad_frame", 0) + 1
        name = folder.name if selected is None else f"{folder.name}-{clip_ids[1]}"
        notes = ["images/*.npz camera_pose (camera-to-world) inverted", "camera_intrinsics cx, cy +0.5",
                 f"evaluation views: {rule}"]
        if label_map is not None:
            notes.append(f"labels: raw id -> nyu40class ({label_map.source}) -> LSM classes")
        scenes.append(Scene(name, str(folder), frames, skipped, notes, dataset="scannet",
                            meta={"layout": LSM_TEST, "scannet_scene": folder.name, "view_rule": rule},
                            evaluation={**entry, "rule": rule}))
    return scenes


def read_scenes(src: Path, split: str = "train", depth_scale: float | None = None, views: int = 8) -> list[Scene]:
    """Every scene (LSM test layout: every clip) under SRC (see the module docstring)."""
    src = Path(src)
    folders = scene_folders(src)
    root = src if len(folders) > 1 or folders[0][0] != src else src.parent
    selected = _selected_seqs(root, split)
    counts: dict[str, int] = {}
    scenes: list[Scene] = []
    for folder, layout in folders:
        if layout == SENS:
            scenes.append(read_sensreader(folder, root, depth_scale))
        elif layout == LSM_TRAIN:
            scenes.append(read_lsm_train(folder, root, depth_scale))
        elif folder.name in LSM_IGNORED_SCENES:
            counts["lsm_ignored_scene"] = counts.get("lsm_ignored_scene", 0) + 1
        elif selected is not None and folder.name not in selected:
            counts["lsm_scene_not_in_selected_seqs"] = counts.get("lsm_scene_not_in_selected_seqs", 0) + 1
        else:
            scenes.extend(read_lsm_test(folder, root, split, depth_scale, views, selected, counts))
    if selected is not None:
        names = {folder.name for folder, _ in folders}
        missing = sum(1 for name, ids in selected.items() if ids and name not in names)
        if missing:
            counts["lsm_selected_scene_missing"] = missing
    if scenes and counts:
        scenes[0].counts.update(counts)  # conversion-wide counts, reported once
    return scenes


__all__ = ["LSM_IGNORED_SCENES", "layout_of", "lsm_test_clips", "read_scenes", "scannet_K", "scene_folders"]
