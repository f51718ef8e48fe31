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

from unisplat.data.synthetic import generate_scene
from unisplat.export.nerfstudio import opencv_w2c_to_opengl_c2w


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


def smooth(cap: Capture, radius: float = 1.5) -> Capture:
    """The capture with blurred images: resampling then barely changes them, so an image comparison measures
    geometry (where each pixel is sampled), not interpolation."""
    from PIL import ImageFilter

    rgb = np.stack([np.asarray(Image.fromarray(im).filter(ImageFilter.GaussianBlur(radius))) for im in cap.rgb])
    return Capture(rgb, cap.w2c, cap.K, cap.depth)


def c2w_opengl(w2c: np.ndarray) -> np.ndarray:
    """The nerfstudio / instant-ngp ``transform_matrix`` of an OpenCV world-to-camera."""
    return opencv_w2c_to_opengl_c2w(w2c[None])[0]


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


def covisible_points(cap: Capture, per_view: int = 40, seed: int = 0) -> tuple[np.ndarray, list[list[tuple[int, np.ndarray]]]]:
    """Points unprojected from random pixels of every view, each with its true track: (xyz [n, 3], per point a
    list of (view, pixel uv)) for every view where it projects inside and agrees with that view's depth (5 %)."""
    rng = np.random.default_rng(seed)
    H, W = cap.hw
    xyz, tracks = [], []
    for i in range(len(cap.rgb)):
        u, v = rng.uniform(0, W, per_view), rng.uniform(0, H, per_view)
        z = cap.depth[i][v.astype(int), u.astype(int)]
        cam = np.linalg.inv(cap.K[i]) @ np.stack([u, v, np.ones_like(u)]) * z
        world = cap.w2c[i, :3, :3].T @ (cam - cap.w2c[i, :3, 3:4])
        for p in world.T:
            track = []
            for j in range(len(cap.rgb)):
                q = cap.K[j] @ (cap.w2c[j, :3, :3] @ p + cap.w2c[j, :3, 3])
                if q[2] <= 0:
                    continue
                uj, vj = q[0] / q[2], q[1] / q[2]
                if 0 <= uj < W and 0 <= vj < H and abs(cap.depth[j][int(vj), int(uj)] - q[2]) <= 0.05 * q[2]:
                    track.append((j, np.array([uj, vj])))
            if track:
                xyz.append(p)
                tracks.append(track)
    return np.array(xyz), tracks


def write_colmap(project: Path, cap: Capture, *, model: str = "PINHOLE", params: list[float] | None = None,
                 binary: bool = True, classic: bool = False, images: list[np.ndarray] | None = None) -> Path:
    """A COLMAP project (``project/images/frame_%05d.png``, ``project/sparse/0``) written by pycolmap."""
    import pycolmap

    H, W = cap.hw
    (project / "images").mkdir(parents=True, exist_ok=True)
    rec = pycolmap.Reconstruction()
    K = cap.K[0]
    default = {"PINHOLE": [K[0, 0], K[1, 1], K[0, 2], K[1, 2]], "SIMPLE_PINHOLE": [K[0, 0], K[0, 2], K[1, 2]]}
    camera = pycolmap.Camera(camera_id=1, model=model, width=W, height=H, params=params or default[model])
    rec.add_camera_with_trivial_rig(camera)
    xyz, tracks = covisible_points(cap)
    keypoints: list[list[np.ndarray]] = [[] for _ in range(len(cap.rgb))]
    elements = []
    for track in tracks:
        elements.append([(j, len(keypoints[j])) for j, _ in track])
        for j, uv in track:
            keypoints[j].append(uv)
    for i in range(len(cap.rgb)):
        name = f"frame_{i + 1:05d}.png"
        Image.fromarray(images[i] if images is not None else cap.rgb[i]).save(project / "images" / name)
        kp = np.array(keypoints[i]).reshape(-1, 2)
        image = pycolmap.Image(name=name, keypoints=kp, camera_id=1, image_id=i + 1)
        pose = pycolmap.Rigid3d(pycolmap.Rotation3d(cap.w2c[i, :3, :3]), cap.w2c[i, :3, 3])
        rec.add_image_with_trivial_frame(image, pose)
    for p, track_elements in zip(xyz, elements):
        track = pycolmap.Track()
        for j, k in track_elements:
            track.add_element(j + 1, k)
        rec.add_point3D(p, track, np.array([128, 128, 128], dtype=np.uint8))
    folder = project / "sparse" / "0"
    folder.mkdir(parents=True, exist_ok=True)
    (rec.write_binary if binary else rec.write_text)(str(folder))
    if classic:  # the cameras / images / points3D layout of COLMAP 3.x, without rigs and frames
        for name in ("rigs", "frames"):
            (folder / f"{name}.{'bin' if binary else 'txt'}").unlink()
    return folder
