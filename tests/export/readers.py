"""Independent readers of the exported formats, written from the format specifications (COLMAP's "Output
Format" page, nerfstudio's dataset format) and sharing no code with ``unisplat.export``."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np


def quaternion_wxyz_to_matrix(q) -> np.ndarray:
    """Rotation matrix of a unit quaternion (w, x, y, z), Hamilton convention (COLMAP's qvec2rotmat form)."""
    w, x, y, z = (float(c) for c in q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def _data_lines(path: Path) -> list[str]:
    return [line for line in path.read_text().splitlines() if not line.startswith("#")]


def read_colmap_text(directory: Path) -> dict:
    """{"cameras": {id: (model, w, h, params)}, "images": {name: (qvec, tvec, camera_id, points2d)},
    "points": {id: (xyz, rgb, error, track)}} of a COLMAP text model."""
    cameras = {}
    for line in _data_lines(directory / "cameras.txt"):
        if not line.strip():
            continue
        tok = line.split()
        cameras[int(tok[0])] = (tok[1], int(tok[2]), int(tok[3]), [float(t) for t in tok[4:]])
    images = {}
    lines = _data_lines(directory / "images.txt")
    assert len(lines) % 2 == 0, "images.txt must have two lines per image"
    for head, points in zip(lines[0::2], lines[1::2]):
        tok = head.split()
        qvec = np.array([float(t) for t in tok[1:5]])
        tvec = np.array([float(t) for t in tok[5:8]])
        images[tok[9]] = (qvec, tvec, int(tok[8]), points.split())
    points3d = {}
    for line in _data_lines(directory / "points3D.txt"):
        tok = line.split()
        xyz = np.array([float(t) for t in tok[1:4]])
        rgb = np.array([int(t) for t in tok[4:7]])
        points3d[int(tok[0])] = (xyz, rgb, float(tok[7]), tok[8:])
    return {"cameras": cameras, "images": images, "points": points3d}


def colmap_camera(model: dict, name: str) -> tuple[np.ndarray, np.ndarray, tuple[int, int]]:
    """(world-to-camera 4×4, K 3×3, (h, w)) of image ``name`` from a model read by :func:`read_colmap_text`."""
    qvec, tvec, cam_id, _ = model["images"][name]
    kind, w, h, params = model["cameras"][cam_id]
    assert kind == "PINHOLE", kind
    fx, fy, cx, cy = params
    T = np.eye(4)
    assert math.isclose(float(np.linalg.norm(qvec)), 1.0, rel_tol=1e-9)
    T[:3, :3] = quaternion_wxyz_to_matrix(qvec)
    T[:3, 3] = tvec
    K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    return T, K, (h, w)


def nerfstudio_cameras(path: Path) -> dict[str, tuple[np.ndarray, np.ndarray, tuple[int, int]]]:
    """{file_path: (world-to-camera OpenCV 4×4, K, (h, w))} of a ``transforms.json`` (OpenGL camera-to-world)."""
    meta = json.loads(path.read_text())
    out = {}
    for frame in meta["frames"]:
        c2w_gl = np.array(frame["transform_matrix"], dtype=np.float64)
        c2w_cv = c2w_gl.copy()
        c2w_cv[:3, 1:3] *= -1.0  # OpenGL (y up, z back) camera axes -> OpenCV (y down, z forward)
        fx, fy = frame.get("fl_x", meta.get("fl_x")), frame.get("fl_y", meta.get("fl_y"))
        cx, cy = frame.get("cx", meta.get("cx")), frame.get("cy", meta.get("cy"))
        K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
        out[frame["file_path"]] = (np.linalg.inv(c2w_cv), K, (int(frame["h"]), int(frame["w"])))
    return out
