"""Cameras and points as a COLMAP text model (``cameras.txt``, ``images.txt``, ``points3D.txt``), the sparse
model COLMAP, gsplat's trainer and nerfstudio's ``ns-process-data`` read.

COLMAP shares this project's conventions (DESIGN §3): OpenCV camera axes, world-to-camera poses, pixel
intrinsics with the centre of the top-left pixel at (0.5, 0.5). So each view becomes one ``PINHOLE`` camera
``fx fy cx cy`` at its image's size and one image line ``QW QX QY QZ TX TY TZ`` of its world-to-camera
rotation (unit quaternion, w ≥ 0) and translation. The points carry no tracks (no 2-D observations) and
a reprojection error of 0: they seed a reconstruction, they were not triangulated.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Sequence

import numpy as np
import torch
from jaxtyping import Float, UInt8
from kornia.geometry.conversions import rotation_matrix_to_quaternion

from unisplat.files import write_text_atomic

FILES = ("cameras.txt", "images.txt", "points3D.txt")


def rotation_to_colmap_quaternion(R: Float[np.ndarray, "v 3 3"]) -> np.ndarray:
    """Unit quaternions (w, x, y, z) with w ≥ 0 of rotation matrices, in float64."""
    q = rotation_matrix_to_quaternion(torch.as_tensor(np.asarray(R, dtype=np.float64)).contiguous(), eps=1e-12)
    q = q / q.norm(dim=-1, keepdim=True)
    return (q * torch.where(q[..., :1] < 0, -1.0, 1.0).to(q)).numpy()


def _num(x: float) -> str:
    """The shortest text that reads back to exactly this float64."""
    return repr(float(x))


def _check_views(names: Sequence[str], viewmats: np.ndarray, Ks: np.ndarray, sizes: Sequence[tuple[int, int]]):
    v = len(names)
    if viewmats.shape != (v, 4, 4) or Ks.shape != (v, 3, 3) or len(sizes) != v:
        raise ValueError(
            f"COLMAP export: {v} names need viewmats [{v}, 4, 4], Ks [{v}, 3, 3] and {v} sizes; got "
            f"{viewmats.shape}, {Ks.shape}, {len(sizes)}"
        )
    for name in names:
        if not name or any(c.isspace() for c in name):
            raise ValueError(f"COLMAP export: image name {name!r} must be non-empty without whitespace")
    if len(set(names)) != v:
        raise ValueError(f"COLMAP export: image names must be unique, got {list(names)}")
    if not (np.isfinite(viewmats).all() and np.isfinite(Ks).all()):
        raise ValueError("COLMAP export: cameras hold NaN or Inf")


def write_colmap_text(
    directory: str | os.PathLike,
    names: Sequence[str],
    viewmats: Float[np.ndarray, "v 4 4"],
    Ks: Float[np.ndarray, "v 3 3"],
    sizes: Sequence[tuple[int, int]],
    points: Float[np.ndarray, "n 3"] | None = None,
    colors: UInt8[np.ndarray, "n 3"] | None = None,
) -> dict[str, Path]:
    """Write a COLMAP text model into ``directory`` (atomically, file by file).

    Args:
        directory: the sparse model folder (conventionally ``<scene>/sparse/0``).
        names: image file names, relative to the image folder COLMAP is pointed at (no whitespace).
        viewmats: world-to-camera poses, OpenCV axes.
        Ks: pixel intrinsics of each image at its own size (a zero skew and no distortion are assumed).
        sizes: (height, width) of each image.
        points: 3-D points in the same world frame (written with ids 1..n); None writes an empty list.
        colors: uint8 RGB of the points; grey when None.

    Returns:
        {"cameras.txt": path, "images.txt": path, "points3D.txt": path}.
    """
    T = np.asarray(viewmats, dtype=np.float64)
    K = np.asarray(Ks, dtype=np.float64)
    _check_views(names, T, K, sizes)
    quats = rotation_to_colmap_quaternion(T[:, :3, :3])
    cams = ["# Camera list with one line of data per camera:", "#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]"]
    cams.append(f"# Number of cameras: {len(names)}")
    imgs = ["# Image list with two lines of data per image:", "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME"]
    imgs += ["#   POINTS2D[] as (X, Y, POINT3D_ID)", f"# Number of images: {len(names)}, mean observations per image: 0"]
    for i, name in enumerate(names):
        h, w = int(sizes[i][0]), int(sizes[i][1])
        params = " ".join(_num(x) for x in (K[i, 0, 0], K[i, 1, 1], K[i, 0, 2], K[i, 1, 2]))
        cams.append(f"{i + 1} PINHOLE {w} {h} {params}")
        pose = " ".join(_num(x) for x in (*quats[i], *T[i, :3, 3]))
        imgs.append(f"{i + 1} {pose} {i + 1} {name}")
        imgs.append("")  # no 2-D points
    pts = ["# 3D point list with one line of data per point:"]
    pts.append("#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)")
    xyz = np.zeros((0, 3)) if points is None else np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if not np.isfinite(xyz).all():
        raise ValueError("COLMAP export: points hold NaN or Inf")
    rgb = np.full((len(xyz), 3), 128, np.uint8) if colors is None else np.asarray(colors)
    if rgb.shape != xyz.shape or rgb.dtype != np.uint8:
        raise ValueError(f"COLMAP export: colors must be uint8 {xyz.shape}, got {rgb.dtype} {rgb.shape}")
    pts.append(f"# Number of points: {len(xyz)}, mean track length: 0")
    x32 = xyz.astype(np.float32)  # the Gaussians' own precision: shortest round-trip text of each float32
    pts += [
        f"{j + 1} {float(p[0])!r} {float(p[1])!r} {float(p[2])!r} {c[0]} {c[1]} {c[2]} 0"
        for j, (p, c) in enumerate(zip(x32.tolist(), rgb.tolist()))
    ]
    directory = Path(directory)
    texts = {"cameras.txt": cams, "images.txt": imgs, "points3D.txt": pts}
    return {name: write_text_atomic(directory / name, "\n".join(lines) + "\n") for name, lines in texts.items()}


__all__ = ["FILES", "rotation_to_colmap_quaternion", "write_colmap_text"]
