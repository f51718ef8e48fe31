"""Conversion throughput: frames per second converted to 256² per format (``unisplat data convert``).

    .venv/bin/python tools/bench/bench_convert.py [--frames 48] [--src-res 480 640] [--res 256 256] [--workers 0 2]

A capture of ``--frames`` JPEG frames (procedural texture, cameras on an arc) is written in each format's
layout, then converted; the baseline, timed in the same run, is the work no converter can avoid: decoding each
JPEG and resizing it to the stored size with PIL. Rows: ``transforms`` pinhole, with 16-bit depth, with OPENCV
distortion (cv2 undistortion), and ``colmap`` (PINHOLE, pycolmap installed), each at every ``--workers``
value (frame-reading threads).
Prints frames/s and the ratio to the baseline, with the load average (other jobs share the machine).
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

import numpy as np
from PIL import Image

from unisplat.data.converters import ConvertOptions, convert
from unisplat.data.synthetic.cameras import look_at
from unisplat.export.nerfstudio import opencv_w2c_to_opengl_c2w


def write_capture(root: Path, frames: int, hw: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """JPEG frames + 16-bit depth PNGs under root/images, root/depth; returns (w2c [n, 4, 4], K)."""
    H, W = hw
    rng = np.random.default_rng(0)
    (root / "images").mkdir(parents=True)
    (root / "depth").mkdir()
    base = rng.random((H // 8, W // 8, 3))
    K = np.array([[0.9 * W, 0, W / 2 + 3.5], [0, 0.9 * W, H / 2 - 2.5], [0, 0, 1.0]])
    w2c = []
    for i in range(frames):
        a = np.deg2rad(40.0 * i / frames)
        w2c.append(look_at(np.array([4 * np.cos(a), 4 * np.sin(a), 1.5]), np.array([0.0, 0.0, 1.0])))
        img = Image.fromarray((np.roll(base, i, axis=1) * 255).astype(np.uint8)).resize((W, H), Image.Resampling.BILINEAR)
        img.save(root / "images" / f"frame_{i:05d}.jpg", quality=90)
        Image.fromarray(np.full((H, W), 4000 + i, np.uint16)).save(root / "depth" / f"frame_{i:05d}.png")
    return np.stack(w2c), K


def write_transforms(root: Path, w2c: np.ndarray, K: np.ndarray, hw, depth: bool, distortion: bool) -> None:
    frames = []
    for i, m in enumerate(w2c):
        frame = {"file_path": f"images/frame_{i:05d}.jpg", "transform_matrix": opencv_w2c_to_opengl_c2w(m[None])[0].tolist()}
        if depth:
            frame["depth_file_path"] = f"depth/frame_{i:05d}.png"
        frames.append(frame)
    data = {"fl_x": K[0, 0], "fl_y": K[1, 1], "cx": K[0, 2], "cy": K[1, 2], "h": hw[0], "w": hw[1], "frames": frames}
    if distortion:
        data.update(camera_model="OPENCV", k1=-0.1, k2=0.01, p1=0.001, p2=0.0)
    (root / "transforms.json").write_text(json.dumps(data))


def write_colmap(root: Path, w2c: np.ndarray, K: np.ndarray, hw) -> bool:
    """root/sparse/0 (PINHOLE, no points) written by pycolmap; False when pycolmap is not installed."""
    try:
        import pycolmap
    except ImportError:
        return False
    rec = pycolmap.Reconstruction()
    rec.add_camera_with_trivial_rig(pycolmap.Camera(camera_id=1, model="PINHOLE", width=hw[1], height=hw[0],
                                                    params=[K[0, 0], K[1, 1], K[0, 2], K[1, 2]]))  # fmt: skip
    for i, m in enumerate(w2c):
        image = pycolmap.Image(name=f"frame_{i:05d}.jpg", keypoints=np.zeros((0, 2)), camera_id=1, image_id=i + 1)
        rec.add_image_with_trivial_frame(image, pycolmap.Rigid3d(pycolmap.Rotation3d(m[:3, :3]), m[:3, 3]))
    (root / "sparse" / "0").mkdir(parents=True)
    rec.write_binary(str(root / "sparse" / "0"))
    return True


def baseline(root: Path, n: int, res: tuple[int, int]) -> float:
    start = time.perf_counter()
    for path in sorted((root / "images").iterdir())[:n]:
        with Image.open(path) as img:
            np.asarray(img.convert("RGB").resize(res[::-1], Image.Resampling.BICUBIC))
    return n / (time.perf_counter() - start)


def timed(fmt: str, src: Path, out: Path, options: ConvertOptions) -> float:
    start = time.perf_counter()
    report = convert(fmt, src, out, options, progress=False)
    seconds = time.perf_counter() - start
    return report["frames"]["in_clips"] / seconds


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--frames", type=int, default=48)
    parser.add_argument("--src-res", nargs=2, type=int, default=[480, 640])
    parser.add_argument("--res", nargs=2, type=int, default=[256, 256])
    parser.add_argument("--views", type=int, default=8)
    parser.add_argument("--workers", nargs="+", type=int, default=[0, 2])
    args = parser.parse_args()
    hw, res = tuple(args.src_res), tuple(args.res)
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        w2c, K = write_capture(tmp / "cap", args.frames, hw)
        rows = []
        base = baseline(tmp / "cap", args.frames, res)
        for name, depth, dist in (("transforms", False, False), ("transforms+depth", True, False),
                                  ("transforms+OPENCV", False, True)):  # fmt: skip
            write_transforms(tmp / "cap", w2c, K, hw, depth, dist)
            for workers in args.workers:
                opts = ConvertOptions(res=res, views=args.views, workers=workers)
                rows.append((name, workers, timed("transforms", tmp / "cap", tmp / f"out_{name}_{workers}", opts)))
        if write_colmap(tmp / "cap", w2c, K, hw):
            for workers in args.workers:
                opts = ConvertOptions(res=res, views=args.views, workers=workers)
                rows.append(("colmap", workers, timed("colmap", tmp / "cap", tmp / f"out_colmap_{workers}", opts)))
    load = os.getloadavg()
    print(f"{args.frames} JPEG frames {hw[1]}x{hw[0]} -> {res[1]}x{res[0]}, clips of {args.views}; "
          f"{os.cpu_count()} CPUs, load average {load[0]:.1f} {load[1]:.1f} {load[2]:.1f}")
    print(f"| format | workers | frames/s | ratio to baseline |\n|---|---|---|---|")
    print(f"| baseline: PIL decode + resize | 0 | {base:.1f} | 1.00 |")
    for name, workers, rate in rows:
        print(f"| {name} | {workers} | {rate:.1f} | {rate / base:.2f} |")


if __name__ == "__main__":
    main()
