"""Format ``transforms``: instant-ngp / nerfstudio ``transforms.json`` (``ns-process-data``, NeRF-synthetic,
DL3DV, ScanNet++'s nerfstudio export).

Conventions handled (each is recorded in the report):

- ``transform_matrix`` is an OpenGL/Blender camera-to-world (x right, y up, z backward); it becomes an
  OpenCV world-to-camera by flipping camera y and z and inverting.
- nerfstudio's ``applied_transform`` (the world change ``ns-process-data`` made, c2w_file = A · c2w) is undone,
  so poses are in the capture's original world frame (the COLMAP model's, for COLMAP-made sets).
- Intrinsics ``fl_x fl_y cx cy w h`` shared at the top level or per frame (a frame's own values win), or
  ``camera_angle_x`` [``camera_angle_y``] alone (centred principal point, size from the image).
- Distortion by ``camera_model``: ``OPENCV`` (k1 k2 p1 p2 [k3], ``cv2.undistort`` family),
  ``OPENCV_FISHEYE`` (k1..k4, ``cv2.fisheye``), ``PINHOLE`` / ``SIMPLE_PINHOLE`` (none); instant-ngp files
  without ``camera_model``: k1 k2 p1 p2 -> OPENCV, ``is_fisheye`` -> fisheye. Other models are refused.
- ``file_path`` (and ``depth_file_path``) relative to the json's folder, with or without an extension.
- ``--split test`` reads ScanNet++'s ``test_frames`` when the file has them.
- Frames are sorted by ``file_path`` (natural order: frame_2 before frame_10) to form sequences.
- ``mask_path`` and training hints (``aabb_scale``, ``scale``, ``offset``) are not used.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image, UnidentifiedImageError

from unisplat.export.nerfstudio import opengl_c2w_to_opencv_w2c

from .source import (
    MISSING_IMAGE,
    UNREADABLE_IMAGE,
    Distortion,
    FormatError,
    Frame,
    FrameSkip,
    Scene,
    focal_from_fov,
    natural_key,
    pinhole_K,
    pose_problem,
    read_json,
)

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".PNG", ".JPG", ".JPEG")
INTRINSIC_KEYS = ("fl_x", "fl_y", "cx", "cy", "w", "h", "camera_angle_x", "camera_angle_y",
                  "k1", "k2", "k3", "k4", "p1", "p2", "camera_model", "is_fisheye")  # fmt: skip
PINHOLE_MODELS = ("PINHOLE", "SIMPLE_PINHOLE")


def transforms_files(src: Path, split: str) -> list[tuple[str, Path]]:
    """(scene name, json path) of every scene under ``src``: a json file, a scene folder holding
    ``transforms_<split>.json`` or ``transforms.json``, or a folder of such scene folders."""
    if src.is_file():
        return [(src.parent.name or src.stem, src)]
    if not src.is_dir():
        raise FormatError(f"transforms: {src}: no such file or folder")

    def in_folder(folder: Path) -> Path | None:
        for name in (f"transforms_{split}.json", "transforms.json"):
            if (folder / name).is_file():
                return folder / name
        return None

    own = in_folder(src)
    if own is not None:
        return [(src.name, own)]
    found = [(d.name, in_folder(d)) for d in sorted(src.iterdir(), key=lambda p: natural_key(p.name)) if d.is_dir()]
    found = [(name, path) for name, path in found if path is not None]
    if not found:
        raise FormatError(
            f"transforms: {src}: no transforms_{split}.json or transforms.json in it or in its sub-folders"
        )
    return found


def _resolve(folder: Path, rel: str) -> Path | None:
    """The file ``rel`` names, trying image extensions when it has none; None when nothing exists."""
    path = folder / rel
    if path.is_file():
        return path
    for suffix in IMAGE_SUFFIXES:
        candidate = path.with_name(path.name + suffix)
        if candidate.is_file():
            return candidate
    return None


def _number(where: str, values: dict, name: str, default: Any = None) -> float:
    value = values.get(name, default)
    if value is None:
        raise FormatError(f"{where}: missing field {name!r}")
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise FormatError(f"{where}: field {name!r} must be a number, got {value!r}")
    return float(value)


def distortion_of(where: str, values: dict) -> Distortion | None:
    """The frame's distortion from ``camera_model`` and its coefficients (see the module docstring)."""
    k = {name: _number(where, values, name, 0.0) for name in ("k1", "k2", "k3", "k4", "p1", "p2")}
    model = values.get("camera_model")
    if (model == "OPENCV" or (model is None and not values.get("is_fisheye"))) and not any(k.values()):
        return None  # all coefficients zero: a pinhole (what exporters write for undistorted images); a fisheye
        # with k1..k4 = 0 is still the equidistant model (r = f·θ) and is undistorted below
    if model is None:
        if values.get("is_fisheye"):
            return Distortion("fisheye", (k["k1"], k["k2"], k["k3"], k["k4"]), "is_fisheye without camera_model")
        if k["k4"]:
            raise FormatError(f"{where}: k4 = {k['k4']} without camera_model (fisheye?): set camera_model or is_fisheye")
        if any(k[n] for n in ("k1", "k2", "k3", "p1", "p2")):
            return Distortion("opencv", (k["k1"], k["k2"], k["p1"], k["p2"], k["k3"]), "k1 k2 p1 p2 without camera_model")
        return None
    if model == "OPENCV":
        if k["k4"]:
            raise FormatError(f"{where}: camera_model OPENCV has no k4 (got {k['k4']}); fisheye is OPENCV_FISHEYE")
        return Distortion("opencv", (k["k1"], k["k2"], k["p1"], k["p2"], k["k3"]), "OPENCV")
    if model == "OPENCV_FISHEYE":
        return Distortion("fisheye", (k["k1"], k["k2"], k["k3"], k["k4"]), "OPENCV_FISHEYE")
    if model in PINHOLE_MODELS:
        if any(k.values()):
            raise FormatError(f"{where}: camera_model {model} but non-zero distortion coefficients {k}")
        return None
    raise FormatError(
        f"{where}: camera_model {model!r} is not supported; expected OPENCV, OPENCV_FISHEYE, PINHOLE or SIMPLE_PINHOLE"
    )


def _matrix(where: str, value: Any, name: str) -> np.ndarray:
    try:
        m = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise FormatError(f"{where}: field {name!r} must be a 4x4 (or 3x4) matrix of numbers ({err})") from err
    if m.shape == (3, 4):
        m = np.vstack([m, [0.0, 0.0, 0.0, 1.0]])
    if m.shape != (4, 4):
        raise FormatError(f"{where}: field {name!r} must be a 4x4 (or 3x4) matrix, got shape {list(m.shape)}")
    return m


def _intrinsics(where: str, values: dict, image: Path) -> tuple[np.ndarray, tuple[int, int] | None, str]:
    """(K, size the file states or None, how K was given)."""
    size = None
    if "w" in values or "h" in values:
        size = (int(_number(where, values, "h")), int(_number(where, values, "w")))
    if size is None:
        with Image.open(image) as img:  # header only
            W, H = img.size
    else:
        H, W = size
    if "fl_x" in values or "fl_y" in values:
        fx = _number(where, values, "fl_x", values.get("fl_y"))
        fy = _number(where, values, "fl_y", fx)
        how = "fl_x fl_y cx cy"
    elif "camera_angle_x" in values:
        fx = focal_from_fov(_number(where, values, "camera_angle_x"), W)
        fy = focal_from_fov(_number(where, values, "camera_angle_y"), H) if "camera_angle_y" in values else fx
        how = "camera_angle_x"
    else:
        raise FormatError(f"{where}: no intrinsics: expected fl_x/fl_y (with cx cy w h) or camera_angle_x")
    K = pinhole_K(fx, fy, _number(where, values, "cx", W / 2), _number(where, values, "cy", H / 2))
    return K, size, how


def read_transforms(path: Path, name: str, split: str = "train", depth_scale: float | None = None,
                    image_dir: Path | None = None) -> Scene:
    """One scene from a ``transforms.json``; raises :class:`FormatError` naming a missing file or field.

    ``image_dir``: the folder ``file_path`` is relative to, when it is not the json's (ScanNet++'s
    ``dslr/nerfstudio/transforms_undistorted.json`` names files of ``dslr/resized_undistorted_images``)."""
    data = read_json(path, "transforms")
    list_key = "test_frames" if split == "test" and isinstance(data, dict) and "test_frames" in data else "frames"
    if not isinstance(data, dict) or not isinstance(data.get(list_key), list):
        raise FormatError(f"transforms: {path}: missing field 'frames' (a list of frames)")
    shared = {k: data[k] for k in INTRINSIC_KEYS if k in data}
    applied = None
    notes = ["transform_matrix: OpenGL camera-to-world -> OpenCV world-to-camera"]
    if list_key == "test_frames":
        notes.append("frames from test_frames")
    if "applied_transform" in data:
        applied = np.linalg.inv(_matrix(f"{path}", data["applied_transform"], "applied_transform"))
        notes.append("applied_transform undone: poses in the original world frame")
    frames, skipped, hows = [], [], set()
    folder = path.parent if image_dir is None else Path(image_dir)
    for i, entry in enumerate(data[list_key]):
        where = f"transforms: {path}: {list_key}[{i}]"
        if not isinstance(entry, dict):
            raise FormatError(f"{where}: expected an object, got {type(entry).__name__}")
        for field_name in ("file_path", "transform_matrix"):
            if field_name not in entry:
                raise FormatError(f"{where}: missing field {field_name!r}")
        frame_id = str(entry["file_path"])
        c2w = _matrix(where, entry["transform_matrix"], "transform_matrix")
        if applied is not None:
            c2w = applied @ c2w
        bad = pose_problem(c2w)
        if bad is not None:
            skipped.append(FrameSkip(frame_id, bad[0], f"{where}: transform_matrix: {bad[1]}"))
            continue
        image = _resolve(folder, frame_id)
        if image is None:
            skipped.append(FrameSkip(frame_id, MISSING_IMAGE, f"{folder / frame_id}: no such file (also tried {IMAGE_SUFFIXES})"))
            continue
        values = {**shared, **{k: entry[k] for k in INTRINSIC_KEYS if k in entry}}
        try:
            K, size, how = _intrinsics(where, values, image)
        except (OSError, UnidentifiedImageError) as err:
            skipped.append(FrameSkip(frame_id, UNREADABLE_IMAGE, f"{image}: {err}"))
            continue
        hows.add(how)
        depth = None
        if "depth_file_path" in entry:
            depth = path.parent / str(entry["depth_file_path"])
        frames.append(Frame(frame_id, image, opengl_c2w_to_opencv_w2c(c2w), K, size, distortion_of(where, values),
                            depth, depth_scale))  # fmt: skip
    frames.sort(key=lambda f: natural_key(f.id))
    notes += [f"intrinsics from {how}" for how in sorted(hows)]
    models = sorted({f.distortion.source for f in frames if f.distortion is not None})
    notes += [f"distortion {m}: undistorted" for m in models]
    return Scene(name, str(path), frames, skipped, notes)


def read_scenes(src: Path, split: str = "train", depth_scale: float | None = None) -> list[Scene]:
    """Every scene under ``src`` (see :func:`transforms_files`)."""
    return [read_transforms(path, name, split, depth_scale) for name, path in transforms_files(Path(src), split)]


__all__ = ["distortion_of", "read_scenes", "read_transforms", "transforms_files"]
