"""The ``vggt`` teacher: the official VGGT model (paper §3.5's geometry teacher) with weights from a local file.

The model comes from the ``vggt`` package of VGGT's repository (not on the package index: an optional
import). Weights load without running code through :mod:`unisplat.safeload`: ``.safetensors`` directly,
anything else with ``torch.load(weights_only=True)`` (a plain state dict, or one under a ``"model"`` key as
VGGT's training checkpoints hold it). Clips are preprocessed as VGGT's ``load_and_preprocess_images`` does, run through the
model in batches (bf16 autocast on a GPU that supports it, else fp16; fp32 on the CPU) and converted by
:func:`~unisplat.data.teachers.vggt_convert.vggt_to_shard_fields`. The point and track heads are dropped
after loading: the points come from depth and cameras.
"""

from __future__ import annotations

import contextlib
import hashlib
import logging
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from jaxtyping import Float
from torch import Tensor

from unisplat.data.teachers.base import Provenance, Teacher
from unisplat.data.teachers.vggt_convert import PREPROCESS_MODES, preprocess_images, vggt_frame, vggt_to_shard_fields
from unisplat.registry import TEACHERS

log = logging.getLogger(__name__)

VGGT_HINT = (
    "teacher 'vggt' needs the official VGGT package, which is not on the package index: clone the "
    "facebookresearch/vggt repository and run `pip install -e .` inside it (its requirements: torch, "
    "torchvision, numpy, Pillow, huggingface_hub, einops, safetensors)"
)


def import_vggt_class() -> type:
    """``vggt.models.vggt.VGGT``, or an ImportError that says how to install it."""
    try:
        from vggt.models.vggt import VGGT
    except ImportError as err:
        raise ImportError(f"{VGGT_HINT} ({err})") from err
    return VGGT


def load_state_dict(path: str | Path) -> dict[str, Tensor]:
    """VGGT weights from ``path`` without running code (:func:`unisplat.safeload.load_state_dict`)."""
    from unisplat.safeload import load_state_dict as safe_load_state_dict

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"teacher 'vggt': weights file {path} not found (weights are never downloaded; "
                                f"pass a local file with --weights)")
    return safe_load_state_dict(path)


def file_digest(path: str | Path, chars: int = 16) -> str:
    """The first ``chars`` hex digits of the file's SHA-256 (the weights' identity in the version string)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 24), b""):
            h.update(block)
    return h.hexdigest()[:chars]


def _package_version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("vggt")
    except PackageNotFoundError:
        return "unknown"


def _resolve_device(device: str) -> torch.device:
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(device)


@TEACHERS.register("vggt")
class VGGTTeacher(Teacher):
    """VGGT cameras + depth -> ``pose_enc``, ``points`` (unprojected depth), ``conf`` (depth confidence ≥ 1).

    Args:
        weights: local VGGT weights (``.pt`` state dict or ``.safetensors``, e.g. VGGT-1B's).
        device: ``"auto"`` (CUDA when available), ``"cpu"``, ``"cuda"``, ``"cuda:1"``...
        mode: VGGT's preprocessing, ``"crop"`` (its default: 518 px wide, taller images centre-cropped) or
            ``"pad"`` (longer side 518, white padding to 518²).
        model: an already-built module with VGGT's forward signature and outputs, used instead of building
            the official one (Python API, e.g. a randomly initialised VGGT for timing); needs ``version``.
        version: version string to record instead of ``vggt-<package version>-<weights SHA-256>``.
    """

    name = "vggt"
    min_views = 1

    def __init__(
        self,
        weights: str | None = None,
        device: str = "auto",
        mode: str = "crop",
        model: torch.nn.Module | None = None,
        version: str | None = None,
    ) -> None:
        if mode not in PREPROCESS_MODES:
            raise ValueError(f"teacher 'vggt': mode must be one of {PREPROCESS_MODES}, got {mode!r}")
        self.mode = mode
        self.device = _resolve_device(device)
        if model is None:
            if weights is None:
                raise ValueError("teacher 'vggt': needs --weights PATH (a local VGGT state dict or .safetensors)")
            vggt_class = import_vggt_class()
            model = vggt_class()
            missing, unexpected = model.load_state_dict(load_state_dict(weights), strict=False)
            if missing or unexpected:
                raise ValueError(f"{weights}: not VGGT weights for this vggt package: {len(missing)} missing keys "
                                 f"{missing[:3]}, {len(unexpected)} unexpected keys {unexpected[:3]}")
            for head in ("point_head", "track_head"):  # unused: points come from depth and cameras
                if hasattr(model, head):
                    setattr(model, head, None)
            version = version or f"vggt-{_package_version()}-{file_digest(weights)}"
        elif version is None:
            raise ValueError("teacher 'vggt': an injected model needs a version string to record")
        self.version = version.replace("+", "-")
        self.model = model.to(self.device).eval()

    def provenance(self) -> dict[str, Provenance]:
        return {"geometry": Provenance(self.name, self.version)}

    def _autocast(self):
        if self.device.type != "cuda":
            return contextlib.nullcontext()
        dtype = torch.bfloat16 if torch.cuda.is_bf16_supported() else torch.float16
        return torch.autocast("cuda", dtype=dtype)

    def forward(self, images: Float[Tensor, "b s 3 hv wv"]) -> tuple[Tensor, Tensor, Tensor]:
        """VGGT's ``pose_enc``, ``depth``, ``depth_conf`` (float32, on the CPU) for preprocessed clips."""
        with torch.inference_mode(), self._autocast():
            out = self.model(images.to(self.device))
        return tuple(out[k].float().cpu() for k in ("pose_enc", "depth", "depth_conf"))

    def __call__(
        self, images: Float[Tensor, "v 3 h w"], ground_truth: Mapping[str, Any] | None = None
    ) -> dict[str, np.ndarray]:
        """Geometry teacher arrays of one clip (images in [0, 1]); the ground truth is not used."""
        return self.teach_batch([images], [ground_truth or {}])[0]

    def teach_batch(
        self, images: Sequence[Float[Tensor, "v 3 h w"]], ground_truth: Sequence[Mapping[str, Any]] = ()
    ) -> list[dict[str, np.ndarray]]:
        """One forward pass for several clips of equal view count and size."""
        shapes = {tuple(im.shape) for im in images}
        if len(shapes) != 1:
            raise ValueError(f"teacher 'vggt': a batch needs clips of one shape [V, 3, H, W], got {sorted(shapes)}")
        frame = vggt_frame(tuple(images[0].shape[-2:]), self.mode)
        batch = torch.stack([preprocess_images(im, frame) for im in images])  # [b, s, 3, hv, wv]
        pose_enc, depth, depth_conf = self.forward(batch)
        return vggt_to_shard_fields(pose_enc, depth, depth_conf, frame)


__all__ = ["VGGT_HINT", "VGGTTeacher", "file_digest", "import_vggt_class", "load_state_dict"]
