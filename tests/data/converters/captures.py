"""Captures with known cameras and depth, written by the tests in the exact on-disk layouts of each format.

A capture comes from the synthetic generator (exact ray-cast images and camera-z depth), rendered larger
than stored and cut off-centre, so its principal point is not the image centre and the converter's
centred crop has real work to do.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from PIL import Image

from unisplat.data.converters.source import GL_TO_CV, invert_rigid
from unisplat.data.synthetic import generate_scene


@dataclass
class Capture:
    rgb: np.ndarray  # uint8 [v, H, W, 3]
    w2c: np.ndarray  # float64 [v, 4, 4] OpenCV world-to-camera
    K: np.ndarray  # float64 [v, 3, 3], pixel centres at +0.5
    depth: np.ndarray  # float32 [v, H, W] camera z, metres

    @property
    def hw(self) -> tuple[int, int]:
        return self.rgb.shape[1:3]


def make_capture(seed: int = 0, views: int = 6, hw: tuple[int, int] = (48, 64), shift: tuple[int, int] = (6, 3),
                 overlap: float = 0.75) -> Capture:
    """A clip rendered at (H + 2 sy, W + 2 sx) and cut at (sx·2, sy·2)..: principal point off-centre by -shift."""
    (H, W), (sx, sy) = hw, shift
    sample = generate_scene(seed, views=views, res=(H + 2 * sy, W + 2 * sx), overlap=overlap)
    x0, y0 = 2 * sx, 2 * sy
    K = sample["K"].astype(np.float64).copy()
    K[:, 0, 2] -= x0
    K[:, 1, 2] -= y0
    return Capture(
        rgb=np.ascontiguousarray(sample["rgb"][:, y0 : y0 + H, x0 : x0 + W]),
        w2c=sample["cams"].astype(np.float64),
        K=K,
        depth=np.ascontiguousarray(sample["depth"][:, y0 : y0 + H, x0 : x0 + W].astype(np.float32)),
    )


def c2w_opengl(w2c: np.ndarray) -> np.ndarray:
    """The nerfstudio / instant-ngp ``transform_matrix`` of an OpenCV world-to-camera."""
    return invert_rigid(w2c) @ GL_TO_CV


def write_transforms(folder: Path, cap: Capture, *, name: str = "transforms.json", with_ext: bool = True,
                     depth: bool = True, per_frame_intrinsics: bool = False, applied_transform=None,
                     extra: dict | None = None, images: list[np.ndarray] | None = None,
                     rgba: list[np.ndarray] | None = None) -> Path:
    """``folder/images/frame_%05d.png`` (+ ``depth/frame_%05d.png`` uint16 mm) and ``folder/<name>``."""
    (folder / "images").mkdir(parents=True, exist_ok=True)
    (folder / "depth").mkdir(exist_ok=True)
    frames = []
    H, W = cap.hw
    for i in range(len(cap.rgb)):
        stem = f"frame_{i + 1:05d}"
        pixels = rgba[i] if rgba is not None else (images[i] if images is not None else cap.rgb[i])
        Image.fromarray(pixels).save(folder / "images" / f"{stem}.png")
        c2w = c2w_opengl(cap.w2c[i])
        if applied_transform is not None:
            c2w = applied_transform @ c2w
        frame = {"file_path": f"images/{stem}.png" if with_ext else f"images/{stem}",
                 "transform_matrix": c2w.tolist()}
        if depth:
            mm = np.round(cap.depth[i] * 1000.0).astype(np.uint16)
            Image.fromarray(mm).save(folder / "depth" / f"{stem}.png")
            frame["depth_file_path"] = f"depth/{stem}.png"
        if per_frame_intrinsics:
            frame.update(fl_x=cap.K[i, 0, 0], fl_y=cap.K[i, 1, 1], cx=cap.K[i, 0, 2], cy=cap.K[i, 1, 2], w=W, h=H)
        frames.append(frame)
    data = {"frames": frames[::-1]}  # reversed on purpose: the converter orders frames by file name
    if not per_frame_intrinsics:
        data.update(fl_x=cap.K[0, 0, 0], fl_y=cap.K[0, 1, 1], cx=cap.K[0, 0, 2], cy=cap.K[0, 1, 2], w=W, h=H)
    if applied_transform is not None:
        data["applied_transform"] = applied_transform[:3].tolist()
    data.update(extra or {})
    path = folder / name
    path.write_text(json.dumps(data))
    return path
