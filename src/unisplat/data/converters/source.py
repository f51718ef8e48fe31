"""What a format module hands the conversion machinery: scenes of frames with cameras in the project's
convention (DESIGN §3: OpenCV axes, world-to-camera, pixel K with pixel centres at +0.5).

A format parses its files into :class:`Scene` s. Everything after that — reading and checking images,
undistortion, RGBA compositing, depth, the centred crop and resize, clips, the evaluation index, the
report and the atomic per-scene writing — is the machinery's (``machinery.py``), the same for every format.
Frames a format cannot use (a non-finite pose, a listed image that is not there) are recorded as
:class:`FrameSkip` with a reason instead of being dropped silently.
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

# Skip reasons the machinery and the formats count in convert_report.json.
MISSING_IMAGE = "missing_image"
UNREADABLE_IMAGE = "unreadable_image"
SIZE_MISMATCH = "size_mismatch"
NONFINITE_POSE = "nonfinite_pose"
NONRIGID_POSE = "nonrigid_pose"
BAD_INTRINSICS = "bad_intrinsics"
MISSING_DEPTH = "missing_depth"
UNREADABLE_DEPTH = "unreadable_depth"
MISSING_LABEL = "missing_label"
UNREADABLE_LABEL = "unreadable_label"

_RIGID_TOL = 1e-4


class FormatError(ValueError):
    """A required file or field of the source is missing or malformed; the message names it."""


def read_json(path: Path, fmt: str):
    """A source's JSON file, or a :class:`FormatError` naming the format, the file and the parse error."""
    try:
        return json.loads(Path(path).read_text())
    except (OSError, ValueError) as err:
        raise FormatError(f"{fmt}: {path}: unreadable JSON ({err})") from err


@dataclass(frozen=True)
class Distortion:
    """Lens distortion of a frame, undistorted by the machinery with OpenCV.

    Args:
        model: ``"opencv"`` (radial-tangential, ``cv2.undistort`` family; coefficients k1 k2 p1 p2 [k3]) or
            ``"fisheye"`` (equidistant, ``cv2.fisheye``; coefficients k1 k2 k3 k4).
        coeffs: the coefficients in OpenCV's order for that model.
        source: how the source named it (e.g. ``"OPENCV"``, ``"SIMPLE_RADIAL"``, ``"k1 k2 p1 p2 without camera_model"``).
    """

    model: str
    coeffs: tuple[float, ...]
    source: str

    def __post_init__(self) -> None:
        if self.model not in ("opencv", "fisheye"):
            raise ValueError(f"Distortion: model must be 'opencv' or 'fisheye', got {self.model!r}")
        if self.model == "fisheye" and len(self.coeffs) != 4:
            raise ValueError(f"Distortion: fisheye needs 4 coefficients k1 k2 k3 k4, got {len(self.coeffs)}")
        if self.model == "opencv" and len(self.coeffs) not in (4, 5):
            raise ValueError(f"Distortion: opencv needs k1 k2 p1 p2 [k3], got {len(self.coeffs)} coefficients")

    @property
    def is_identity(self) -> bool:
        """A pinhole: radial-tangential with every coefficient zero. A fisheye with k1..k4 = 0 is still the
        equidistant model (r = f·θ, not f·tan θ) and is undistorted."""
        return self.model == "opencv" and not any(self.coeffs)


@dataclass
class Frame:
    """One source frame: its image, camera and optional depth.

    Args:
        id: the source's own frame id (file name or image name), kept in the sample json.
        image: path of the image file.
        w2c: float64 [4, 4] world-to-camera, OpenCV axes, in the source's world frame.
        K: float64 [3, 3] pixel intrinsics (pixel centres at +0.5) of the image as stored on disk.
        size: (H, W) the source says the image has; None when it does not say (checked against the file).
        distortion: lens distortion to remove, or None for a pinhole image.
        depth: path of a depth image (camera-z), or None.
        depth_scale: metres per stored depth unit; None = the file type's default (see frames.read_depth).
        observed: ids of the sparse 3-D points this frame observes (COLMAP tracks), for the covisibility overlap.
        encoded: for a source that keeps its images encoded inside another file (pixelSplat chunks), a function
            returning the frame's JPEG/PNG bytes; ``image`` then only names the frame in messages.
        depth_K: pixel intrinsics of the depth image when it comes from a camera that differs from the colour
            camera only in its intrinsics (same centre and axes: ScanNet's registered depth); the depth is then
            resampled into the colour image through ``depth_K`` and ``K``. None: the depth image spans the
            colour image's field of view (resized by nearest neighbour when its size differs).
        label: path of a 2-D label image (integer ids), or None.
        label_map: raw label ids -> class ids (uint8, 0 = ignore); None: the file already holds class ids.
        label_K: like ``depth_K``, for the label image.
    """

    id: str
    image: Path
    w2c: np.ndarray
    K: np.ndarray
    size: tuple[int, int] | None = None
    distortion: Distortion | None = None
    depth: Path | None = None
    depth_scale: float | None = None
    observed: frozenset[int] | None = None
    encoded: Callable[[], bytes] | None = None
    depth_K: np.ndarray | None = None
    label: Path | None = None
    label_map: Callable[[np.ndarray], np.ndarray] | None = None
    label_K: np.ndarray | None = None


@dataclass(frozen=True)
class FrameSkip:
    """A frame the source lists but that cannot be used, and why (one of the reason constants above)."""

    id: str
    reason: str
    detail: str = ""


@dataclass
class Scene:
    """A capture: its frames in sequence order, the frames already refused while parsing, and notes.

    Args:
        name: scene name (unique within a conversion; becomes part of the sample keys).
        source: the file or folder it was read from (for messages and the report).
        frames: usable frames, in sequence order.
        skipped: frames refused by the format (with reasons).
        notes: conventions applied to this scene, for the report (e.g. "applied_transform undone").
        dataset: the samples' ``meta.dataset``; empty = the format's name.
        fields: extra sample fields every clip of the scene carries (e.g. ``boxes``, ``occ``, ``refer``).
        meta: entries merged into every clip's ``meta`` json.
        counts: what the format dropped or refused, by reason, summed into the report's ``format_counts``.
        evaluation: the evaluation entry the source itself gives this scene (NoPoSplat's index), with context and
            target as positions in ``frames``: the scene is then one clip of exactly its frames, and on an
            evaluation split this entry (kept as given) replaces the measured one.
    """

    name: str
    source: str
    frames: list[Frame]
    skipped: list[FrameSkip] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    dataset: str = ""
    fields: dict = field(default_factory=dict)
    meta: dict = field(default_factory=dict)
    counts: dict[str, int] = field(default_factory=dict)
    evaluation: dict | None = None


def natural_key(text: str) -> list:
    """Sort key that orders ``frame_2`` before ``frame_10``."""
    return [int(part) if part.isdigit() else part.lower() for part in re.split(r"(\d+)", text)]


def pose_problem(matrix: np.ndarray) -> tuple[str, str] | None:
    """(reason, detail) when a 4x4 pose is non-finite or not a rigid transform, else None."""
    m = np.asarray(matrix, dtype=np.float64)
    if m.shape != (4, 4):
        return NONRIGID_POSE, f"expected a 4x4 matrix, got shape {list(m.shape)}"
    if not np.isfinite(m).all():
        return NONFINITE_POSE, "pose has NaN/inf entries"
    R = m[:3, :3]
    if not np.allclose(m[3], [0, 0, 0, 1], atol=1e-6):
        return NONRIGID_POSE, f"last row is {m[3].tolist()}, expected [0, 0, 0, 1]"
    if np.abs(R @ R.T - np.eye(3)).max() > _RIGID_TOL or abs(np.linalg.det(R) - 1.0) > _RIGID_TOL:
        return NONRIGID_POSE, f"rotation is not orthonormal with det 1 (det {np.linalg.det(R):.6g})"
    return None


def pinhole_K(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def intrinsics_problem(K: np.ndarray, size: tuple[int, int] | None) -> str | None:
    """A description of what is wrong with pixel intrinsics, or None."""
    if not np.isfinite(K).all():
        return "intrinsics have NaN/inf entries"
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        return f"focal lengths must be positive, got fx={K[0, 0]}, fy={K[1, 1]}"
    if size is not None:
        H, W = size
        if not (0 < K[0, 2] < W and 0 < K[1, 2] < H):
            return f"principal point ({K[0, 2]}, {K[1, 2]}) lies outside the {W}x{H} image"
    return None


def focal_from_fov(fov: float, pixels: int) -> float:
    """Pixel focal length of a field of view ``fov`` (radians) spanning ``pixels``."""
    return 0.5 * pixels / math.tan(0.5 * fov)


__all__ = [
    "Distortion",
    "FormatError",
    "Frame",
    "FrameSkip",
    "Scene",
    "focal_from_fov",
    "intrinsics_problem",
    "natural_key",
    "pinhole_K",
    "pose_problem",
    "read_json",
]
