"""Format ``colmap``: a COLMAP sparse model (``cameras``, ``images``, ``points3D``, ``.bin`` or ``.txt``) and its
image folder, read with pycolmap (``pip install 'unisplat[colmap]'``).

Layouts found under SRC (each model is a scene): ``SRC/sparse/<n>/`` or ``SRC/sparse/`` or SRC itself holding
the model files, with the images in the nearest ``images/`` folder at or above the model's parent (COLMAP's
project layout: ``SRC/images``, ``SRC/sparse/0``); or a folder of such projects.

- Poses: COLMAP's ``cam_from_world`` is already an OpenCV world-to-camera; pixel centres are at +0.5 as here.
- Camera models: ``SIMPLE_PINHOLE`` / ``PINHOLE`` directly; ``SIMPLE_RADIAL``, ``RADIAL``, ``OPENCV`` undistorted
  with OpenCV's radial-tangential model (the same polynomial), ``OPENCV_FISHEYE`` with ``cv2.fisheye``; any
  other model is refused by name.
- Each frame keeps the ids of the 3-D points it observes, so evaluation entries measure overlap as track
  covisibility. Images in the folder that the model did not register are counted as ``not_registered``.
- Not kept: the points themselves, dense depth maps, rig/frame structure (each image is a view).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .source import Distortion, FormatError, Frame, FrameSkip, Scene, natural_key, pinhole_K, pose_problem

NOT_REGISTERED = "not_registered"
MODEL_FILES = ("cameras", "images", "points3D")
IMAGE_SUFFIXES = {".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp"}


def _has_model(folder: Path) -> bool:
    return all((folder / f"{n}.bin").is_file() for n in MODEL_FILES) or all(
        (folder / f"{n}.txt").is_file() for n in MODEL_FILES
    )


def _images_folder(model: Path, top: Path) -> Path | None:
    for folder in [model, *model.parents]:
        if (folder / "images").is_dir():
            return folder / "images"
        if folder == top.parent:
            break
    return None


def find_models(src: Path) -> list[tuple[str, Path, Path]]:
    """(scene name, model folder, image folder) of every COLMAP model under ``src``."""
    if not src.is_dir():
        raise FormatError(f"colmap: {src}: no such folder")

    def project(folder: Path) -> list[tuple[str, Path]]:
        if _has_model(folder):
            return [(folder.name, folder)]
        sparse = folder / "sparse"
        if _has_model(sparse):
            return [(folder.name, sparse)]
        numbered = sorted((d for d in sparse.iterdir() if _has_model(d)), key=lambda d: natural_key(d.name)) if sparse.is_dir() else []
        if len(numbered) == 1:
            return [(folder.name, numbered[0])]
        return [(f"{folder.name}-{d.name}", d) for d in numbered]

    models = project(src)
    if not models:
        subs = sorted((d for d in src.iterdir() if d.is_dir()), key=lambda d: natural_key(d.name))
        models = [m for d in subs for m in project(d)]
    if not models:
        raise FormatError(
            f"colmap: {src}: no sparse model (cameras, images, points3D as .bin or .txt) in it, in {src}/sparse[/N], "
            "or in its sub-folders"
        )
    out = []
    for name, model in models:
        images = _images_folder(model, src)
        if images is None:
            raise FormatError(f"colmap: {model}: no images/ folder next to the model or above it")
        out.append((name, model, images))
    return out


def camera_intrinsics(camera, where: str) -> tuple[np.ndarray, Distortion | None]:
    """Pixel K and the distortion of a pycolmap camera; refuses models other than the supported ones."""
    K, distortion = _camera_model(camera, where)
    return K, None if distortion is None or distortion.is_identity else distortion


def _camera_model(camera, where: str) -> tuple[np.ndarray, Distortion | None]:
    model, p = camera.model.name, [float(x) for x in camera.params]
    if model == "SIMPLE_PINHOLE":
        return pinhole_K(p[0], p[0], p[1], p[2]), None
    if model == "PINHOLE":
        return pinhole_K(*p[:4]), None
    if model == "SIMPLE_RADIAL":
        return pinhole_K(p[0], p[0], p[1], p[2]), Distortion("opencv", (p[3], 0.0, 0.0, 0.0), model)
    if model == "RADIAL":
        return pinhole_K(p[0], p[0], p[1], p[2]), Distortion("opencv", (p[3], p[4], 0.0, 0.0), model)
    if model == "OPENCV":
        return pinhole_K(*p[:4]), Distortion("opencv", tuple(p[4:8]), model)
    if model == "OPENCV_FISHEYE":
        return pinhole_K(*p[:4]), Distortion("fisheye", tuple(p[4:8]), model)
    raise FormatError(
        f"{where}: camera model {model} is not supported; expected SIMPLE_PINHOLE, PINHOLE, SIMPLE_RADIAL, RADIAL, "
        "OPENCV or OPENCV_FISHEYE"
    )


def _load(model: Path):
    try:
        import pycolmap
    except ImportError as err:
        raise ImportError("the colmap format reads models with pycolmap: pip install 'unisplat[colmap]'") from err
    try:
        return pycolmap.Reconstruction(str(model))
    except Exception as err:  # pycolmap raises its own runtime errors for malformed files
        raise FormatError(f"colmap: {model}: unreadable model ({type(err).__name__}: {err})") from err


def read_model(name: str, model: Path, images: Path, depth_scale: float | None = None) -> Scene:
    """One scene from a COLMAP model and its image folder."""
    rec = _load(model)
    cameras = {}
    for camera_id, camera in rec.cameras.items():
        cameras[camera_id] = (*camera_intrinsics(camera, f"colmap: {model}: camera {camera_id}"),
                              (int(camera.height), int(camera.width)))  # fmt: skip
    frames, skipped, names = [], [], set()
    for image_id, image in rec.images.items():
        names.add(image.name)
        if not image.has_pose:
            skipped.append(FrameSkip(image.name, NOT_REGISTERED, f"image {image_id} has no pose in {model}"))
            continue
        w2c = np.eye(4)
        w2c[:3] = np.asarray(image.cam_from_world().matrix(), dtype=np.float64)
        bad = pose_problem(w2c)
        if bad is not None:
            skipped.append(FrameSkip(image.name, bad[0], f"colmap: {model}: image {image_id}: {bad[1]}"))
            continue
        K, distortion, size = cameras[image.camera_id]
        observed = frozenset(int(p.point3D_id) for p in image.points2D if p.has_point3D())
        frames.append(Frame(image.name, images / image.name, w2c, K, size, distortion, None, depth_scale, observed))
    frames.sort(key=lambda f: natural_key(f.id))
    on_disk = sorted(str(p.relative_to(images)) for p in images.rglob("*") if p.suffix.lower() in IMAGE_SUFFIXES)
    skipped += [FrameSkip(n, NOT_REGISTERED, f"{images / n} is not in the model {model}") for n in on_disk if n not in names]
    notes = ["COLMAP cam_from_world is OpenCV world-to-camera (no axis change)"]
    notes += [f"distortion {m}: undistorted" for m in sorted({f.distortion.source for f in frames if f.distortion})]
    return Scene(name, str(model), frames, skipped, notes)


def read_scenes(src: Path, split: str = "train", depth_scale: float | None = None) -> list[Scene]:
    """Every COLMAP model under ``src`` (see :func:`find_models`); ``split`` does not change what is read."""
    return [read_model(name, model, images, depth_scale) for name, model, images in find_models(Path(src))]


__all__ = ["camera_intrinsics", "find_models", "read_model", "read_scenes"]
