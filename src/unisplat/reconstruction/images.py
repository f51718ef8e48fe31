"""A person's photos as model input: JPEG/PNG files of any size and mode, EXIF orientation applied, ``K`` of
them picked evenly, each centre-cropped to the model's aspect ratio and resized to its resolution — with the
crop window kept, so every model pixel (and the predicted camera) maps back to the original image.

The window is the largest one of the model's aspect ratio centred on the image centre (the pose encoding
assumes a centred principal point, DESIGN §3); it may have sub-pixel corners and is resampled in one
bicubic, antialiased step (:func:`unisplat.data.views.resize_image`). Model pixel coordinates
``(u', v')`` map to original ones as ``u = x0 + u'·(x1 − x0)/w``, ``v = y0 + v'·(y1 − y0)/h``.
Transparent images are composited over white; 16-bit greyscale is scaled to 8 bits.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence, Union

import numpy as np
import torch
from jaxtyping import Float
from PIL import Image, ImageOps, UnidentifiedImageError
from torch import Tensor

from unisplat.data.views import Box, resize_image
from unisplat.geometry.camera import crop_intrinsics, scale_intrinsics

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png")
EXIF_ORIENTATION = 0x0112
ImageSource = Union[str, os.PathLike, Sequence[Union[str, os.PathLike]]]


@dataclass(frozen=True)
class InputView:
    """Where one model view came from.

    ``name`` is the output file name (the source's base name), ``index`` its position among the images
    given, ``original_hw`` the source size after EXIF orientation, ``box`` the crop window (x0, y0, x1, y1)
    in original pixels and ``reoriented`` whether EXIF orientation changed the pixels. ``pixels`` holds the
    original uint8 image when it did not come from a file (shard views), else None.
    """

    name: str
    index: int
    original_hw: tuple[int, int]
    box: Box
    path: Path | None = None
    reoriented: bool = False
    pixels: np.ndarray | None = None


@dataclass
class InputImages:
    """The prepared views ``[v, 3, h, w]`` in [0, 1] and where each came from (``given`` images were offered)."""

    images: Float[Tensor, "v 3 h w"]
    views: list[InputView]
    given: int

    @property
    def model_hw(self) -> tuple[int, int]:
        return int(self.images.shape[-2]), int(self.images.shape[-1])

    @property
    def names(self) -> list[str]:
        return [v.name for v in self.views]

    def original_intrinsics(self, Ks: Float[Tensor, "v 3 3"]) -> Float[Tensor, "v 3 3"]:
        """Intrinsics at the model resolution mapped to each original image (inverse of crop + resize)."""
        return torch.stack([original_intrinsics(Ks[i], v.box, self.model_hw) for i, v in enumerate(self.views)])

    def to_original_pixels(self, uv: Float[Tensor, "v n 2"]) -> Float[Tensor, "v n 2"]:
        """Model pixel coordinates (x, y) of each view to the original image's."""
        h, w = self.model_hw
        out = []
        for i, view in enumerate(self.views):
            x0, y0, x1, y1 = view.box
            out.append(torch.stack([x0 + uv[i, :, 0] * (x1 - x0) / w, y0 + uv[i, :, 1] * (y1 - y0) / h], -1))
        return torch.stack(out)

    def selection_summary(self) -> str:
        """Which images are used, e.g. ``using 3 of 10 images: a.jpg, e.jpg, j.jpg``."""
        return f"using {len(self.views)} of {self.given} images: {', '.join(self.names)}"


def original_intrinsics(K: Float[Tensor, "3 3"], box: Box, model_hw: tuple[int, int]) -> Float[Tensor, "3 3"]:
    """The inverse of :func:`unisplat.data.views.window_intrinsics`: model-resolution ``K`` to the original image."""
    x0, y0, x1, y1 = box
    h, w = model_hw
    return crop_intrinsics(scale_intrinsics(K, (x1 - x0) / w, (y1 - y0) / h), -x0, -y0)


def centre_crop_box(hw: tuple[int, int], out_hw: tuple[int, int]) -> Box:
    """The largest window of ``out_hw``'s aspect ratio centred on an ``hw`` image."""
    (H, W), (h, w) = hw, out_hw
    half_w = min(W / 2.0, (w / h) * H / 2.0)
    half_h = half_w * h / w
    return (W / 2.0 - half_w, H / 2.0 - half_h, W / 2.0 + half_w, H / 2.0 + half_h)


def list_images(source: ImageSource) -> list[Path]:
    """Image files from a folder (JPEG/PNG by suffix, sorted by name) or from a file / list of files (as given)."""
    if isinstance(source, (str, os.PathLike)):
        path = Path(source)
        if path.is_dir():
            files = sorted(p for p in path.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES)
            if not files:
                raise FileNotFoundError(f"reconstruct: {path} holds no image files ({', '.join(IMAGE_SUFFIXES)})")
            return files
        sources = [path]
    else:
        sources = [Path(p) for p in source]
    for path in sources:
        if path.is_dir():
            raise ValueError(f"reconstruct: {path} is a folder; pass either one folder or image files")
        if not path.is_file():
            raise FileNotFoundError(f"reconstruct: no image file at {path}")
    return sources


def select_evenly(n: int, k: int | None) -> list[int]:
    """``k`` indices of ``n`` spread evenly from first to last (all ``n`` when ``k`` is None or ≥ n)."""
    if k is None or k >= n:
        return list(range(n))
    if k < 1:
        raise ValueError(f"reconstruct: the number of views must be >= 1, got {k}")
    if k == 1:
        return [0]
    return sorted({int(round(i * (n - 1) / (k - 1))) for i in range(k)})


def _to_rgb(img: Image.Image) -> np.ndarray:
    """uint8 [H, W, 3] of any PIL mode: alpha over white, 16/32-bit greyscale scaled to 8 bits."""
    if img.mode in ("I;16", "I;16L", "I;16B", "I;16N", "I"):
        grey = np.asarray(img, dtype=np.float64)
        grey = np.clip(np.round(grey / 257.0), 0, 255).astype(np.uint8)
        return np.repeat(grey[..., None], 3, axis=-1)
    if img.mode == "F":
        grey = np.clip(np.round(np.asarray(img, dtype=np.float64) * 255.0), 0, 255).astype(np.uint8)
        return np.repeat(grey[..., None], 3, axis=-1)
    if img.mode in ("RGBA", "LA", "PA") or (img.mode == "P" and "transparency" in img.info):
        rgba = img.convert("RGBA")
        white = Image.new("RGBA", rgba.size, (255, 255, 255, 255))
        return np.asarray(Image.alpha_composite(white, rgba).convert("RGB"))
    return np.asarray(img.convert("RGB"))


def read_image(path: str | os.PathLike) -> tuple[np.ndarray, bool]:
    """One image file as uint8 ``[H, W, 3]`` after EXIF orientation, and whether the orientation changed it."""
    try:
        with Image.open(path) as img:
            img.load()
            orientation = img.getexif().get(EXIF_ORIENTATION, 1)
            oriented = ImageOps.exif_transpose(img)
            rgb = _to_rgb(oriented)
    except (UnidentifiedImageError, Image.DecompressionBombError, OSError, ValueError, SyntaxError) as e:
        raise ValueError(f"reconstruct: cannot read image {path}: {e}") from e
    if rgb.ndim != 3 or rgb.shape[-1] != 3 or min(rgb.shape[:2]) < 1:
        raise ValueError(f"reconstruct: image {path} decoded to shape {rgb.shape}, expected [H, W, 3]")
    return np.ascontiguousarray(rgb), orientation not in (None, 1)


def prepare_view(rgb: np.ndarray, model_hw: tuple[int, int]) -> tuple[np.ndarray, Box]:
    """Centre-crop ``rgb`` [H, W, 3] to the model's aspect ratio and resize it: (uint8 [h, w, 3], crop box)."""
    box = centre_crop_box(rgb.shape[:2], model_hw)
    return resize_image(rgb, box, model_hw), box


def _as_tensor(views: list[np.ndarray]) -> Float[Tensor, "v 3 h w"]:
    return torch.from_numpy(np.stack(views)).permute(0, 3, 1, 2).float() / 255.0


def load_images(
    source: ImageSource, model_hw: tuple[int, int], max_views: int | None = None, min_views: int = 2
) -> InputImages:
    """Read, orient, pick and prepare the images of ``source`` for a model at ``model_hw``.

    Args:
        source: a folder (its JPEG/PNG files sorted by name), one image file or a list of them (in order).
        model_hw: the model's (h, w).
        max_views: pick this many evenly when given more (first and last always kept); None uses all.
        min_views: fewer usable images than this is an error naming the source.
    """
    files = list_images(source)
    if len(files) < min_views:
        found = ", ".join(str(f) for f in files)
        raise ValueError(
            f"reconstruct: {len(files)} image(s) given ({found}) but at least {min_views} are needed: the model "
            "reconstructs from several views of the scene"
        )
    names = [f.name for f in files]
    duplicates = sorted({n for n in names if names.count(n) > 1})
    if duplicates:
        raise ValueError(f"reconstruct: several images share the file name(s) {duplicates}; names must be unique")
    chosen = select_evenly(len(files), max_views)
    prepared, views = [], []
    for i in chosen:
        rgb, reoriented = read_image(files[i])
        image, box = prepare_view(rgb, model_hw)
        prepared.append(image)
        views.append(InputView(files[i].name, i, (rgb.shape[0], rgb.shape[1]), box, files[i], reoriented))
    return InputImages(_as_tensor(prepared), views, len(files))


def images_from_arrays(
    arrays: Sequence[np.ndarray], names: Sequence[str], model_hw: tuple[int, int]
) -> InputImages:
    """Views already in memory (uint8 ``[H, W, 3]``, e.g. a shard's) prepared as :func:`load_images` does."""
    if len(arrays) != len(names):
        raise ValueError(f"reconstruct: {len(arrays)} images but {len(names)} names")
    prepared, views = [], []
    for i, (rgb, name) in enumerate(zip(arrays, names)):
        rgb = np.ascontiguousarray(rgb)
        if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[-1] != 3:
            raise ValueError(f"reconstruct: view {name!r} must be uint8 [H, W, 3], got {rgb.dtype} {rgb.shape}")
        image, box = prepare_view(rgb, model_hw)
        prepared.append(image)
        views.append(InputView(name, i, (rgb.shape[0], rgb.shape[1]), box, None, False, rgb))
    return InputImages(_as_tensor(prepared), views, len(arrays))


__all__ = [
    "IMAGE_SUFFIXES",
    "InputView",
    "InputImages",
    "centre_crop_box",
    "images_from_arrays",
    "list_images",
    "load_images",
    "original_intrinsics",
    "prepare_view",
    "read_image",
    "select_evenly",
]
