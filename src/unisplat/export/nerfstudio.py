"""Cameras as a nerfstudio / instant-ngp ``transforms.json``.

nerfstudio stores camera-to-world matrices in OpenGL/Blender camera axes (x right, y up, z backward), so
each world-to-camera OpenCV pose becomes ``inv(viewmat) · diag(1, −1, −1, 1)``; the world frame itself is
kept (nerfstudio's own COLMAP conversion additionally swaps world axes, which changes nothing a trainer
needs). Intrinsics go per frame (``fl_x fl_y cx cy w h``), since the views may differ in size; nerfstudio's
pixel centres sit at +0.5 as here, and ``camera_model: OPENCV`` with zero distortion is a pinhole.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any, Sequence

import numpy as np
from jaxtyping import Float

from unisplat.files import write_text_atomic

OPENCV_TO_OPENGL = np.diag([1.0, -1.0, -1.0, 1.0])  # flips the camera's y and z axes (its own frame)


def opencv_w2c_to_opengl_c2w(viewmats: Float[np.ndarray, "v 4 4"]) -> np.ndarray:
    """World-to-camera OpenCV poses to camera-to-world OpenGL poses (float64)."""
    return np.linalg.inv(np.asarray(viewmats, dtype=np.float64)) @ OPENCV_TO_OPENGL


def opengl_c2w_to_opencv_w2c(c2w: Float[np.ndarray, "v 4 4"]) -> np.ndarray:
    """The inverse of :func:`opencv_w2c_to_opengl_c2w`."""
    return np.linalg.inv(np.asarray(c2w, dtype=np.float64) @ OPENCV_TO_OPENGL)


def transforms_json(
    file_paths: Sequence[str],
    viewmats: Float[np.ndarray, "v 4 4"],
    Ks: Float[np.ndarray, "v 3 3"],
    sizes: Sequence[tuple[int, int]],
    ply_file_path: str | None = None,
) -> dict[str, Any]:
    """The ``transforms.json`` content of ``v`` views (paths relative to the json's folder).

    Args:
        file_paths: each view's image path relative to the ``transforms.json`` folder.
        viewmats: world-to-camera poses, OpenCV axes.
        Ks: pixel intrinsics at each image's own size.
        sizes: (height, width) of each image.
        ply_file_path: a point cloud nerfstudio's splatfacto may start from (``x y z red green blue``).
    """
    T = np.asarray(viewmats, dtype=np.float64)
    K = np.asarray(Ks, dtype=np.float64)
    v = len(file_paths)
    if T.shape != (v, 4, 4) or K.shape != (v, 3, 3) or len(sizes) != v:
        raise ValueError(
            f"transforms.json: {v} frames need viewmats [{v}, 4, 4], Ks [{v}, 3, 3] and {v} sizes; "
            f"got {T.shape}, {K.shape}, {len(sizes)}"
        )
    if not (np.isfinite(T).all() and np.isfinite(K).all()):
        raise ValueError("transforms.json: cameras hold NaN or Inf")
    c2w = opencv_w2c_to_opengl_c2w(T)
    frames = []
    for i, path in enumerate(file_paths):
        h, w = int(sizes[i][0]), int(sizes[i][1])
        frames.append({
            "file_path": str(path),
            "fl_x": float(K[i, 0, 0]), "fl_y": float(K[i, 1, 1]), "cx": float(K[i, 0, 2]), "cy": float(K[i, 1, 2]),
            "w": w, "h": h,
            "transform_matrix": c2w[i].tolist(),
        })  # fmt: skip
    out: dict[str, Any] = {"camera_model": "OPENCV", "k1": 0.0, "k2": 0.0, "p1": 0.0, "p2": 0.0, "frames": frames}
    if ply_file_path is not None:
        out["ply_file_path"] = ply_file_path
    return out


def write_transforms_json(path: str | os.PathLike, *args, **kwargs) -> Path:
    """Write :func:`transforms_json` (same arguments) to ``path`` atomically."""
    return write_text_atomic(path, json.dumps(transforms_json(*args, **kwargs), indent=2) + "\n")


__all__ = ["opencv_w2c_to_opengl_c2w", "opengl_c2w_to_opencv_w2c", "transforms_json", "write_transforms_json"]
