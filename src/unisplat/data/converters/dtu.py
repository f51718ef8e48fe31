"""Format ``dtu``: DTU in MVSNet's layout (as MVSplat / matchnerf distribute it), with the cameras MVSplat's
``convert_dtu.py`` writes into its pixelSplat chunks, so a converted scan equals MVSplat's chunk converted by
``chunks`` (MVSplat's DTU evaluation, the paper's Table 4 cross-dataset protocol).

Layout (SRC)::

    Cameras/train/00000000_cam.txt ... 00000048_cam.txt   # MVSNet camera files, one per view, shared by every scan
    Rectified/<scan>_train/rect_001_3_r5000.png ...        # view v is rect_{v+1:03d}_3_r5000.png (lighting 3)
    evaluation_index_dtu_nctx2.json                        # optional (val / test): MVSplat's / NoPoSplat's index

An MVSNet camera file holds ``extrinsic`` (4 rows: the 4x4 world-to-camera, OpenCV axes, DTU millimetre units),
``intrinsic`` (3 rows: K for the images downsampled 4x) and ``depth_min depth_interval``. MVSplat's conventions,
applied here (``convert_dtu.py``):

- **scale**: K's first two rows x 4 (the 640x512 rectified images); the translation x 1/200 (DTU units -> the
  scene scale pixelSplat-family models use; near/far are scaled alike and not kept);
- **principal point**: the chunk stores ``fx / (2 cx), fy / (2 cy)`` and ``cx = cy = 0.5``: the principal point
  is moved to the image centre and the focal length scaled by ``W / (2 cx)`` (``H / (2 cy)``) of the decoded
  image, i.e. K = [[fx W / (2 cx), 0, W / 2], [0, fy H / (2 cy), H / 2]]. This is MVSplat's approximation, not
  DTU's true calibration (cx of the x4 K is ~ 331.6 px where W / 2 = 320); it is kept so scores compare with
  MVSplat's and NoPoSplat's.

Frame ids are view numbers 0..48 (chunk positions, what MVSplat's index counts). With ``--split val`` / ``test``
and one ``evaluation_index*.json`` in SRC, each non-null entry for a scan (``<scan>_train`` or MVSplat's repeats
``<scan>_train_00`` ... ``_03``) becomes one clip of exactly its frames, as for ``chunks``; scans the index does not
name are counted (MVSplat evaluates 16 scans: 1, 8, 21, 30, 31, 34, 38, 40, 41, 45, 55, 63, 82, 103, 110, 114).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from PIL import Image, UnidentifiedImageError

from .chunks import NOT_IN_INDEX, NULL_ENTRY, entries_for, index_entry
from .source import (
    MISSING_IMAGE, UNREADABLE_IMAGE, FormatError, Frame, FrameSkip, Scene, natural_key, pinhole_K, read_json,
)

VIEWS = 49
INTRINSIC_SCALE = 4.0  # MVSNet's cameras are for the 4x downsampled images
TRANSLATION_SCALE = 1.0 / 200.0  # MVSplat's scale_factor


def read_cam_file(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(world-to-camera 4x4, K 3x3) of an MVSNet ``*_cam.txt`` as written (no scaling)."""
    try:
        lines = [line.strip() for line in path.read_text().splitlines()]
    except OSError as err:
        raise FormatError(f"dtu: {path}: unreadable ({err})") from err
    try:
        e, i = lines.index("extrinsic"), lines.index("intrinsic")
        w2c = np.array([[float(x) for x in lines[e + 1 + r].split()] for r in range(4)], dtype=np.float64)
        K = np.array([[float(x) for x in lines[i + 1 + r].split()] for r in range(3)], dtype=np.float64)
    except (ValueError, IndexError) as err:
        raise FormatError(
            f"dtu: {path}: expected MVSNet's camera file ('extrinsic' + 4 rows of 4 numbers, 'intrinsic' + 3 rows of 3)"
        ) from err
    if w2c.shape != (4, 4) or K.shape != (3, 3):
        raise FormatError(f"dtu: {path}: extrinsic must be 4x4 and intrinsic 3x3, got {list(w2c.shape)}, {list(K.shape)}")
    return w2c, K


def mvsplat_camera(w2c: np.ndarray, K: np.ndarray, hw: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """(world-to-camera, pixel K of an image of size ``hw``) by MVSplat's conventions (module docstring)."""
    K4 = K.copy()
    K4[:2] *= INTRINSIC_SCALE
    fx, fy, cx, cy = K4[0, 0], K4[1, 1], K4[0, 2], K4[1, 2]
    H, W = hw
    out = w2c.copy()
    out[:3, 3] *= TRANSLATION_SCALE
    return out, pinhole_K(fx / (2 * cx) * W, fy / (2 * cy) * H, 0.5 * W, 0.5 * H)


def _frames(scan: Path, cams: list[tuple[np.ndarray, np.ndarray]], views: list[int]) -> tuple[list[Frame], list[FrameSkip]]:
    frames, skipped = [], []
    for v in views:
        image = scan / f"rect_{v + 1:03d}_3_r5000.png"
        if not image.is_file():
            skipped.append(FrameSkip(str(v), MISSING_IMAGE, f"{image}: no such file"))
            continue
        try:
            with Image.open(image) as img:
                hw = (img.height, img.width)
        except (OSError, UnidentifiedImageError) as err:
            skipped.append(FrameSkip(str(v), UNREADABLE_IMAGE, f"{image}: {err}"))
            continue
        w2c, K = mvsplat_camera(*cams[v], hw)
        frames.append(Frame(str(v), image, w2c, K, size=hw))
    return frames, skipped


def _evaluation_index(src: Path, split: str) -> tuple[Path, dict] | None:
    if split not in ("val", "test"):
        return None
    found = sorted(src.glob("evaluation_index*.json"))
    if not found:
        return None
    if len(found) > 1:
        raise FormatError(f"dtu: {src} holds several evaluation indexes ({[p.name for p in found]}); keep one")
    entries = read_json(found[0], "dtu")
    if not isinstance(entries, dict):
        raise FormatError(f"dtu: {found[0]}: expected {{key: null | {{context, target, ...}}}}")
    return found[0], entries


def read_scenes(src: Path, split: str = "train", depth_scale: float | None = None, views: int = 8) -> list[Scene]:
    """Every scan under ``SRC/Rectified`` (see the module docstring)."""
    src = Path(src)
    cam_dir, rect = src / "Cameras" / "train", src / "Rectified"
    if not cam_dir.is_dir() or not rect.is_dir():
        raise FormatError(f"dtu: {src}: expected Cameras/train/*_cam.txt and Rectified/<scan>_train/ (MVSNet's layout)")
    cams = []
    for v in range(VIEWS):
        path = cam_dir / f"{v:08d}_cam.txt"
        if not path.is_file():
            raise FormatError(f"dtu: {path}: missing (DTU has {VIEWS} views, 00000000..00000048)")
        cams.append(read_cam_file(path))
    evaluation = _evaluation_index(src, split)
    notes = ["MVSplat convert_dtu: K x4, translation x 1/200, principal point at the image centre with the focal "
             "scaled by W / (2 cx), H / (2 cy)"]
    scenes, counts, claimed = [], {}, set()
    for scan in sorted((d for d in rect.iterdir() if d.is_dir()), key=lambda p: natural_key(p.name)):
        meta = {"scan": scan.name}
        if evaluation is None:
            frames, skipped = _frames(scan, cams, list(range(VIEWS)))
            scenes.append(Scene(scan.name, str(scan), frames, skipped, list(notes), dataset="dtu", meta=meta))
            continue
        index_path, entries = evaluation
        names = entries_for(scan.name, entries)
        if not names:
            counts[NOT_IN_INDEX] = counts.get(NOT_IN_INDEX, 0) + 1
        for name in names:
            claimed.add(name)
            if entries[name] is None:
                counts[NULL_ENTRY] = counts.get(NULL_ENTRY, 0) + 1
                continue
            used, entry = index_entry(f"dtu: {index_path}: entry {name!r}", entries[name], views, VIEWS)
            frames, skipped = _frames(scan, cams, used)
            scenes.append(Scene(name, str(scan), frames, skipped, [*notes, f"evaluation entries from {index_path.name}"],
                                dataset="dtu", meta={**meta, "index_key": name}, evaluation=entry))
    if evaluation is not None:
        missing = sum(1 for k in evaluation[1] if k not in claimed)
        if missing:
            counts["index_key_without_scan"] = missing
    if scenes and counts:
        scenes[0].counts.update(counts)
    return scenes


__all__ = ["mvsplat_camera", "read_cam_file", "read_scenes"]
