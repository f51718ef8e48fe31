"""What one reconstruction is (:class:`Reconstruction`) and the standard files it saves.

Everything lives in the model's predicted world frame — OpenCV axes, the scale of the checkpoint's training
teacher. It is the frame of C_final as the camera head predicts it: trained with view 0 at the identity, so close
to the first view's camera, but not pinned there (each view's predicted camera is in the exported files). ``Reconstruction.save(DIR)`` writes::

    gaussians.ply              the exported Gaussian set in the 3DGS layout (export/ply.py)
    points3D.ply               its centres as a coloured point cloud (nerfstudio's ply_file_path)
    semantics.npy              float32 [n, c]: each exported Gaussian's γ in the text-embedding space
    queries.json               with queries: the texts, the text encoder, and the files below
    relevance_gaussians.npy    float32 [q, n]: cosine of each Gaussian's semantics with each query
    relevance_pixels.npy       float32 [q, v, h, w]: the same per pixel of the model views (as OVSS does)
    images/NAME                the views as used (originals, EXIF orientation applied)
    sparse/0/*.txt             COLMAP text model at the original resolution, points = Gaussian centres
    transforms.json            nerfstudio cameras (OpenGL camera-to-world) at the original resolution
    depth/STEM.npy, .png       float32 [h, w] expected depth of G_app at C_final (model resolution), preview
    views.json                 per view: source, original size, crop window, model size; the mapping back
    recording.rrd              Rerun: views, cameras, depth, semantics, relevance, Gaussians
"""

from __future__ import annotations

import io
import json
import os
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from jaxtyping import Float
from PIL import Image
from torch import Tensor

from unisplat.export.colmap import write_colmap_text
from unisplat.export.nerfstudio import write_transforms_json
from unisplat.export.ply import write_gaussians_ply, write_point_cloud_ply
from unisplat.files import write_bytes_atomic, write_text_atomic
from unisplat.reconstruction.images import InputImages, InputView, read_image
from unisplat.types import Cameras, Gaussians

GAUSSIAN_SETS = ("app", "sem", "anchor", "geo")  # G_app (default), G_sem, G_anchor, G_geo


@dataclass
class Reconstruction:
    """One scene reconstructed from ``v`` views (batch of one; tensors on the CPU).

    Attributes:
        inputs: the prepared views and where each came from (crop windows map back to the originals).
        cameras: C_final ``[1, v]`` at the model resolution.
        gaussians: the exported set ``[1, n]`` (``gaussian_set`` of ``GAUSSIAN_SETS``), features "rgb"/"sem".
        gaussian_set: which set ``gaussians`` is.
        depth: expected depth of G_app at C_final ``[v, h, w]``.
        render_rgb: G_app rendered at C_final ``[v, 3, h, w]``.
        semantic_maps: S expanded to the text-embedding width at H/2 ``[v, c, h/2, w/2]``.
        gaussian_semantics: each exported Gaussian's γ through the same 1×1 expansion ``[n, c]`` (None for G_geo).
        queries: the query texts; ``relevance_*`` hold their cosine similarities (None without queries).
        relevance_gaussians: ``[q, n]`` (None for G_geo, which has no semantics).
        relevance_pixels: ``[q, v, h, w]``, the H/2 cosines bilinearly upsampled.
        text_encoder: ``name@version`` of the encoder that embedded the queries.
    """

    inputs: InputImages
    cameras: Cameras
    gaussians: Gaussians
    gaussian_set: str
    depth: Float[Tensor, "v h w"]
    render_rgb: Float[Tensor, "v 3 h w"]
    semantic_maps: Float[Tensor, "v c h2 w2"]
    gaussian_semantics: Float[Tensor, "n c"] | None = None
    queries: list[str] = field(default_factory=list)
    relevance_gaussians: Float[Tensor, "q n"] | None = None
    relevance_pixels: Float[Tensor, "q v h w"] | None = None
    text_encoder: str | None = None

    @property
    def names(self) -> list[str]:
        return self.inputs.names

    def original_cameras(self) -> tuple[np.ndarray, np.ndarray, list[tuple[int, int]]]:
        """(world-to-camera [v, 4, 4], K [v, 3, 3] of each original image, their (h, w)) in float64."""
        Ks = self.inputs.original_intrinsics(self.cameras.Ks[0].double())
        sizes = [v.original_hw for v in self.inputs.views]
        return self.cameras.viewmats[0].double().numpy(), Ks.numpy(), sizes

    def save(self, out_dir: str | os.PathLike, sh_degree: int = 3, recording: bool = True) -> dict[str, Path]:
        """Write the files listed in the module docstring into ``out_dir``; returns {what: path}."""
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        paths: dict[str, Path] = {"gaussians": write_gaussians_ply(out / "gaussians.ply", self.gaussians, sh_degree)}
        centres = self.gaussians.means[0].double().numpy()
        colours = _uint8(self.gaussians.features.get("rgb"), len(centres))
        paths["points"] = write_point_cloud_ply(out / "points3D.ply", centres, colours)
        if self.gaussian_semantics is not None:
            paths["semantics"] = _save_npy(out / "semantics.npy", self.gaussian_semantics)
        if self.queries:
            paths.update(self._save_queries(out))
        paths["images"] = self._save_images(out / "images")
        viewmats, Ks, sizes = self.original_cameras()
        names = self.names
        write_colmap_text(out / "sparse" / "0", names, viewmats, Ks, sizes, centres, colours)
        paths["colmap"] = out / "sparse" / "0"
        paths["transforms"] = write_transforms_json(
            out / "transforms.json", [f"images/{n}" for n in names], viewmats, Ks, sizes, ply_file_path="points3D.ply"
        )
        paths["depth"] = self._save_depth(out / "depth")
        paths["views"] = write_text_atomic(out / "views.json", json.dumps(self._views_json(), indent=2) + "\n")
        if recording:
            from unisplat.reconstruction.recording import write_recording

            paths["recording"] = write_recording(self, out / "recording.rrd")
        return paths

    def _save_queries(self, out: Path) -> dict[str, Path]:
        paths = {"relevance_pixels": _save_npy(out / "relevance_pixels.npy", self.relevance_pixels)}
        files = {"relevance_pixels": "relevance_pixels.npy"}
        if self.relevance_gaussians is not None:
            paths["relevance_gaussians"] = _save_npy(out / "relevance_gaussians.npy", self.relevance_gaussians)
            files["relevance_gaussians"] = "relevance_gaussians.npy"
        meta = {"queries": self.queries, "text_encoder": self.text_encoder, "files": files}
        paths["queries"] = write_text_atomic(out / "queries.json", json.dumps(meta, indent=2) + "\n")
        return paths

    def _save_images(self, folder: Path) -> Path:
        """The originals as the cameras see them: file bytes when unchanged, re-encoded when EXIF turned them."""
        folder.mkdir(parents=True, exist_ok=True)
        for view in self.inputs.views:
            write_bytes_atomic(folder / view.name, _image_bytes(view))
        return folder

    def _save_depth(self, folder: Path) -> Path:
        stems = [Path(n).stem for n in self.names]
        if len(set(stems)) != len(stems):
            stems = [n.replace(".", "_") for n in self.names]
        for stem, depth in zip(stems, self.depth):
            _save_npy(folder / f"{stem}.npy", depth)
            write_bytes_atomic(folder / f"{stem}.png", _png(depth_preview(depth.numpy())))
        return folder

    def _views_json(self) -> dict:
        h, w = self.inputs.model_hw
        views = [
            {
                "name": v.name, "source": None if v.path is None else str(v.path), "index": v.index,
                "original_hw": list(v.original_hw), "crop_box_xyxy": [float(c) for c in v.box],
                "exif_reoriented": v.reoriented,
            }
            for v in self.inputs.views
        ]  # fmt: skip
        return {
            "model_hw": [h, w],
            "images_given": self.inputs.given,
            "gaussian_set": self.gaussian_set,
            "gaussians": int(self.gaussians.means.shape[1]),
            "mapping": "original (u, v) = (x0 + u' (x1 - x0) / w, y0 + v' (y1 - y0) / h) for model pixel (u', v')",
            "world_frame": "the model's predicted frame: C_final as predicted, close to (not pinned at) view 0's camera "
                           "(OpenCV axes: x right, y down, z forward)",
            "views": views,
        }


def _uint8(rgb: Tensor | None, n: int) -> np.ndarray:
    if rgb is None:
        return np.full((n, 3), 128, np.uint8)
    return (rgb[0].clamp(0, 1).double().numpy() * 255.0 + 0.5).astype(np.uint8)


def _save_npy(path: Path, t: Tensor) -> Path:
    buffer = io.BytesIO()
    np.save(buffer, t.detach().cpu().float().numpy(), allow_pickle=False)
    return write_bytes_atomic(path, buffer.getvalue())


def _png(arr: np.ndarray) -> bytes:
    buffer = io.BytesIO()
    Image.fromarray(arr).save(buffer, format="PNG")
    return buffer.getvalue()


def _image_bytes(view: InputView) -> bytes:
    if view.pixels is not None:
        return _png(view.pixels)
    if not view.reoriented:
        return view.path.read_bytes()
    rgb, _ = read_image(view.path)
    buffer = io.BytesIO()
    if view.path.suffix.lower() in (".jpg", ".jpeg"):
        Image.fromarray(rgb).save(buffer, format="JPEG", quality=95)
    else:
        Image.fromarray(rgb).save(buffer, format="PNG")
    return buffer.getvalue()


def depth_preview(depth: np.ndarray) -> np.ndarray:
    """uint8 greyscale of inverse depth (near = bright), stretched between its 2nd and 98th percentiles."""
    valid = np.isfinite(depth) & (depth > 0)
    if not valid.any():
        return np.zeros(depth.shape, np.uint8)
    inv = np.where(valid, 1.0 / np.where(valid, depth, 1.0), 0.0)
    lo, hi = np.percentile(inv[valid], [2, 98])
    scaled = np.clip((inv - lo) / max(hi - lo, 1e-12), 0.0, 1.0)
    return np.where(valid, scaled * 255.0 + 0.5, 0).astype(np.uint8)


SAFE_KEY = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_\-]*(/[A-Za-z0-9][A-Za-z0-9_\-]*)*$")


def output_folder(root: str | os.PathLike, key: str) -> Path:
    """``root/key`` for a sample key made of ``/``-separated letters, digits, ``_`` and ``-`` (no ``..``,
    no absolute paths, nothing that could leave ``root``)."""
    if not SAFE_KEY.match(key):
        raise ValueError(
            f"reconstruct: sample key {key!r} cannot name an output folder: expected '/'-separated parts of "
            "letters, digits, '_' and '-', each starting with a letter or digit"
        )
    return Path(root) / key


__all__ = ["GAUSSIAN_SETS", "Reconstruction", "depth_preview", "output_folder"]
