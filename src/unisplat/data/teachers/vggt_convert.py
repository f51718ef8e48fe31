"""VGGT's input preprocessing and the conversion of its outputs to shard teacher fields, as pure functions.

Preprocessing follows ``load_and_preprocess_images`` of the official VGGT repository (``vggt/utils/load_fn.py``):

- ``crop`` (VGGT's default): width 518 px, height ``round(H · 518 / W / 14) · 14`` (Python's round, half to
  even), bicubic resize (PIL, on the 8-bit image); a height above 518 is centre-cropped to 518 rows
  starting at ``(h' − 518) // 2``.
- ``pad``: the longer side 518 px, the other ``round(· / 14) · 14``; then padded with white (1.0) to
  518 × 518, ``pad // 2`` before.

Because 518 and every resized side are multiples of 14, crops and pads are even and the principal point of
VGGT's image (its centre, VGGT predicts no other) maps exactly to the shard image's centre.

Outputs (``VGGT.forward``): ``pose_enc [B, S, 9]`` — ``[T(3), quaternion xyzw (w ≥ 0), fov_h, fov_w]`` of
world-to-camera poses with the FoVs measured on VGGT's input image (``vggt/utils/pose_enc.py``; the same
encoding as :func:`unisplat.geometry.camera.encode_pose`), ``depth [B, S, H, W, 1]`` and ``depth_conf
[B, S, H, W]`` (≥ 1) at the input size. The conversion decodes the cameras at VGGT's size, maps the
intrinsics back to the shard pixel grid (the resize is anisotropic by the 14-px rounding), re-expresses the
poses relative to view 0, resamples depth bilinearly and confidence by nearest (the VGGT pixel under each
shard pixel's centre) at the shard's pixel centres, and unprojects the depth with those cameras into view
0's frame (the VGGT paper finds depth + cameras more accurate than its point head). Pixel centres sit at
+0.5 (DESIGN §3); VGGT's own ``unproject_depth_map_to_point_map`` reads them at integers, a half-pixel
difference at 518 px. Shard pixels VGGT does not see (cropped rows) get depth 0 and confidence 0; points
beyond float16's range are clamped and get confidence 0; confidences are clamped to float16's range.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from jaxtyping import Float
from PIL import Image
from torch import Tensor

from unisplat.geometry.camera import decode_pose, encode_pose, pixel_grid, relative_viewmats, unproject

VGGT_SIZE = 518
VGGT_PATCH = 14
PREPROCESS_MODES = ("crop", "pad")
FLOAT16_MAX = float(np.finfo(np.float16).max)


@dataclass(frozen=True)
class VGGTFrame:
    """Where a shard image of ``shard_hw`` lands in VGGT's input of ``input_hw``.

    A shard pixel coordinate (x, y) sits at (x · sx + ox, y · sy + oy) in VGGT's input, with (sx, sy) =
    ``resized_hw / shard_hw`` and ``offset`` = (ox, oy): the padding before the image (> 0) or minus the
    rows cropped off (< 0).
    """

    shard_hw: tuple[int, int]
    resized_hw: tuple[int, int]
    input_hw: tuple[int, int]
    offset: tuple[int, int]
    mode: str

    @property
    def scale(self) -> tuple[float, float]:
        """(sx, sy)."""
        return self.resized_hw[1] / self.shard_hw[1], self.resized_hw[0] / self.shard_hw[0]


def _multiple_of_patch(size: float, what: str, hw: tuple[int, int]) -> int:
    out = round(size / VGGT_PATCH) * VGGT_PATCH
    if out < VGGT_PATCH:
        raise ValueError(f"vggt preprocessing: a {hw[0]}x{hw[1]} image leaves its {what} at {out} px after "
                         f"resizing (aspect ratio too extreme for VGGT's {VGGT_SIZE}-px input)")
    return out


def vggt_frame(shard_hw: tuple[int, int], mode: str = "crop") -> VGGTFrame:
    """VGGT's preprocessing geometry for images of ``shard_hw`` (see the module docstring)."""
    if mode not in PREPROCESS_MODES:
        raise ValueError(f"vggt preprocessing: mode must be one of {PREPROCESS_MODES}, got {mode!r}")
    h, w = int(shard_hw[0]), int(shard_hw[1])
    if h < 1 or w < 1:
        raise ValueError(f"vggt preprocessing: image size must be positive, got {shard_hw}")
    if mode == "crop":
        new_w, new_h = VGGT_SIZE, _multiple_of_patch(h * (VGGT_SIZE / w), "height", (h, w))
        top = (new_h - VGGT_SIZE) // 2 if new_h > VGGT_SIZE else 0
        return VGGTFrame((h, w), (new_h, new_w), (min(new_h, VGGT_SIZE), new_w), (0, -top), mode)
    if w >= h:
        new_w, new_h = VGGT_SIZE, _multiple_of_patch(h * (VGGT_SIZE / w), "height", (h, w))
    else:
        new_h, new_w = VGGT_SIZE, _multiple_of_patch(w * (VGGT_SIZE / h), "width", (h, w))
    return VGGTFrame((h, w), (new_h, new_w), (VGGT_SIZE, VGGT_SIZE), ((VGGT_SIZE - new_w) // 2,
                                                                       (VGGT_SIZE - new_h) // 2), mode)


def preprocess_images(images: Float[Tensor, "v 3 h w"], frame: VGGTFrame) -> Float[Tensor, "v 3 hv wv"]:
    """Shard images in [0, 1] (8-bit values) to VGGT's input: PIL bicubic resize, then crop or white pad."""
    if images.ndim != 4 or images.shape[1] != 3 or tuple(images.shape[-2:]) != frame.shard_hw:
        raise ValueError(f"vggt preprocessing: expected images [V, 3, {frame.shard_hw[0]}, {frame.shard_hw[1]}], "
                         f"got {list(images.shape)}")
    (new_h, new_w), (in_h, in_w), (ox, oy) = frame.resized_hw, frame.input_hw, frame.offset
    rgb8 = (images.detach().float().cpu().clamp(0, 1) * 255).round().to(torch.uint8).permute(0, 2, 3, 1).numpy()
    out = torch.ones(len(rgb8), 3, in_h, in_w)
    for i, img in enumerate(rgb8):
        resized = Image.fromarray(img, mode="RGB").resize((new_w, new_h), Image.Resampling.BICUBIC)
        view = torch.from_numpy(np.asarray(resized).copy()).permute(2, 0, 1).float() / 255.0  # [3, new_h, new_w]
        rows = slice(-oy, -oy + in_h) if oy < 0 else slice(0, new_h)
        out[i, :, max(oy, 0): max(oy, 0) + min(new_h, in_h), ox: ox + new_w] = view[:, rows]
    return out


def shard_intrinsics(K_vggt: Float[Tensor, "... 3 3"], frame: VGGTFrame) -> Float[Tensor, "... 3 3"]:
    """Intrinsics on VGGT's input mapped back to the shard pixel grid (undo offset, then scale)."""
    sx, sy = frame.scale
    ox, oy = frame.offset
    K = K_vggt.clone()
    K[..., 0, 0], K[..., 0, 2] = K_vggt[..., 0, 0] / sx, (K_vggt[..., 0, 2] - ox) / sx
    K[..., 1, 1], K[..., 1, 2] = K_vggt[..., 1, 1] / sy, (K_vggt[..., 1, 2] - oy) / sy
    return K


def _sample_positions(frame: VGGTFrame, device, dtype) -> tuple[Tensor, Tensor]:
    """The shard pixel centres in VGGT's input pixels [h, w, 2] and whether each falls inside it [h, w]."""
    sx, sy = frame.scale
    ox, oy = frame.offset
    uv = pixel_grid(*frame.shard_hw, device=device, dtype=dtype)
    xy = torch.stack([uv[..., 0] * sx + ox, uv[..., 1] * sy + oy], dim=-1)
    in_h, in_w = frame.input_hw
    inside = (xy[..., 0] >= 0) & (xy[..., 0] < in_w) & (xy[..., 1] >= 0) & (xy[..., 1] < in_h)
    return xy, inside


def resample_depth_conf(
    depth: Float[Tensor, "n hv wv"], conf: Float[Tensor, "n hv wv"], frame: VGGTFrame
) -> tuple[Float[Tensor, "n h w"], Float[Tensor, "n h w"]]:
    """Depth bilinearly and confidence by nearest at the shard pixel centres; 0 where VGGT sees nothing."""
    xy, inside = _sample_positions(frame, depth.device, torch.float64)
    in_h, in_w = frame.input_hw
    grid = torch.stack([2 * xy[..., 0] / in_w - 1, 2 * xy[..., 1] / in_h - 1], dim=-1)  # align_corners=False
    grid = grid.to(depth.dtype).expand(len(depth), *grid.shape)
    d = F.grid_sample(depth[:, None], grid, mode="bilinear", padding_mode="border", align_corners=False)[:, 0]
    col = xy[..., 0].floor().long().clamp(0, in_w - 1)
    row = xy[..., 1].floor().long().clamp(0, in_h - 1)
    c = conf[:, row, col]  # the VGGT pixel under each shard pixel centre
    zero = torch.zeros((), dtype=depth.dtype, device=depth.device)
    return torch.where(inside, d, zero), torch.where(inside, c, zero)


def vggt_to_shard_fields(
    pose_enc: Float[Tensor, "b s 9"],
    depth: Float[Tensor, "b s hv wv 1"],
    depth_conf: Float[Tensor, "b s hv wv"],
    frame: VGGTFrame,
) -> list[dict[str, np.ndarray]]:
    """VGGT's outputs for B clips of S views -> one geometry teacher dict per clip (schema dtypes).

    Returns ``[{"pose_enc" float32 [S, 9], "points" float16 [S, H, W, 3], "conf" float16 [S, H, W]}]`` at the
    shard's resolution, relative to each clip's view 0 in VGGT's scale.
    """
    in_h, in_w = frame.input_hw
    b, s = pose_enc.shape[:2]
    if pose_enc.shape != (b, s, 9) or depth.shape != (b, s, in_h, in_w, 1) or depth_conf.shape != (b, s, in_h, in_w):
        raise ValueError(
            f"vggt outputs: expected pose_enc [B, S, 9], depth [B, S, {in_h}, {in_w}, 1] and depth_conf "
            f"[B, S, {in_h}, {in_w}] (input {frame.input_hw}), got {list(pose_enc.shape)}, {list(depth.shape)}, "
            f"{list(depth_conf.shape)}"
        )
    for name, value in (("pose_enc", pose_enc), ("depth", depth), ("depth_conf", depth_conf)):
        if not torch.isfinite(value).all():
            raise ValueError(f"vggt outputs: {name} holds NaN or inf")
    viewmats, K_vggt = decode_pose(pose_enc.double().cpu(), frame.input_hw)  # [b, s, 4, 4], [b, s, 3, 3]
    rel = relative_viewmats(viewmats)  # view 0 becomes the identity
    Ks = shard_intrinsics(K_vggt, frame)
    enc = encode_pose(rel, Ks, frame.shard_hw)
    d, c = resample_depth_conf(depth[..., 0].reshape(b * s, in_h, in_w).double().cpu(),
                               depth_conf.reshape(b * s, in_h, in_w).double().cpu(), frame)
    h, w = frame.shard_hw
    points = unproject(d.reshape(b, s, h, w), Ks, rel)  # [b, s, h, w, 3] in view 0's camera frame
    c = c.reshape(b, s, h, w)
    overflow = points.abs().amax(dim=-1) > FLOAT16_MAX  # beyond float16 storage: kept clamped, not trusted
    points = points.clamp(-FLOAT16_MAX, FLOAT16_MAX)
    c = torch.where(overflow, 0.0, c.clamp(max=FLOAT16_MAX))
    return [
        {"pose_enc": enc[i].numpy().astype(np.float32), "points": points[i].numpy().astype(np.float16),
         "conf": c[i].numpy().astype(np.float16)}
        for i in range(b)
    ]


__all__ = ["PREPROCESS_MODES", "VGGT_PATCH", "VGGT_SIZE", "VGGTFrame", "preprocess_images", "resample_depth_conf",
           "shard_intrinsics", "vggt_frame", "vggt_to_shard_fields"]
