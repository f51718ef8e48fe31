"""ImVoxelNet-style lifting: multi-view 2-D feature maps back-projected into a 3-D voxel volume.

Every voxel centre X of a :class:`~unisplat.lifting.grid.VoxelGrid` (the dataset's gravity-aligned frame) is
projected into every view with the cameras the benchmark provides (DESIGN §3: world-to-camera ``viewmats``,
pixel ``Ks`` at ``image_hw``, pixel centres at +0.5), ``(u, v, z) = π(K · V · X)``. The view *sees* the voxel
when z > ``near`` and (u, v) lies in the image. The view's feature map (any resolution covering the whole
image, e.g. the patch-token grid) is sampled bilinearly at (u, v) and the volume is the mean over the views
that see the voxel (Rukhovich et al., ImVoxelNet, 2022, eq. 1–2):

    F(X) = Σ_v w_v(X) · f_v(u_v, v_v) / max(N(X), 1),   N(X) = Σ_v [view v sees X]

RGB-only (the default, ``depth=None``): w_v = [view v sees X], so a feature spreads along its whole ray.
Depth-weighted (``depth`` given — the model's own depth maps, or sensor depth for the labelled RGB-D
variant): w_v = [sees] · [d_v > 0] · exp(−½ ((z − d_v) / σ)²) with d_v the depth map sampled (nearest) at
(u, v) and σ = ``depth_sigma`` (default one voxel); the feature then concentrates near the surface the depth
shows, and pixels without depth (d = 0) contribute nothing. N(X) counts the views that see X either way.

Memory: the work is chunked over voxels and views (``view_chunk`` views at a time, voxel chunks of at most
``chunk_elements`` sampled values), so 50 views of a 40 × 40 × 16 grid fit; the sampled values of a chunk
are summed over its views straight away. In the RGB-only path invisible samples are sent off the map
(zero padding) rather than multiplied by a mask, so autograd keeps only the sampling grids per chunk.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from jaxtyping import Bool, Float
from torch import Tensor

from unisplat.geometry.camera import closed_form_inverse_se3
from unisplat.lifting.grid import VoxelGrid
from unisplat.types import Batch

_OFF_MAP = -4.0  # normalised sampling coordinate far outside [-1, 1]: zero padding gives 0 there


@dataclass
class LiftedVolume:
    """Features lifted into a voxel grid: ``volume [b c X Y Z]`` (mean over the views that see each voxel,
    depth-weighted when depth was given) and ``count [b 1 X Y Z]`` (how many views see each voxel)."""

    volume: Float[Tensor, "b c X Y Z"]
    count: Float[Tensor, "b 1 X Y Z"]

    @property
    def valid(self) -> Bool[Tensor, "b 1 X Y Z"]:
        """Voxels seen by at least one view."""
        return self.count > 0


def world_viewmats(
    viewmats_model: Float[Tensor, "b v 4 4"], world_from_model: Float[Tensor, "b 4 4"]
) -> Float[Tensor, "b v 4 4"]:
    """World-to-camera extrinsics in the dataset frame from the batch's model-frame ones: V_w = V_m · W⁻¹."""
    return viewmats_model @ closed_form_inverse_se3(world_from_model.to(viewmats_model.dtype))[:, None]


def _check(features: Tensor, viewmats: Tensor, Ks: Tensor, depth: Tensor | None) -> None:
    if features.ndim != 5:
        raise ValueError(f"lift_features: features must be [b, v, c, h, w], got {tuple(features.shape)}")
    b, v = features.shape[:2]
    if viewmats.shape != (b, v, 4, 4) or Ks.shape != (b, v, 3, 3):
        raise ValueError(
            f"lift_features: viewmats must be [{b}, {v}, 4, 4] and Ks [{b}, {v}, 3, 3] (one camera per feature map), "
            f"got {tuple(viewmats.shape)} and {tuple(Ks.shape)}"
        )
    if depth is not None and (depth.ndim != 4 or depth.shape[:2] != (b, v)):
        raise ValueError(f"lift_features: depth must be [{b}, {v}, h, w], got {tuple(depth.shape)}")


def lift_features(
    features: Float[Tensor, "b v c hf wf"],
    viewmats: Float[Tensor, "b v 4 4"],
    Ks: Float[Tensor, "b v 3 3"],
    image_hw: tuple[int, int],
    grid: VoxelGrid,
    depth: Float[Tensor, "b v hd wd"] | None = None,
    depth_sigma: float | None = None,
    near: float = 1e-2,
    view_chunk: int = 8,
    chunk_elements: int = 1 << 25,
) -> LiftedVolume:
    """Back-project per-view feature maps into ``grid`` (see the module docstring for the formula).

    Args:
        features: per-view feature maps; map (hf, wf) covers the whole ``image_hw`` image.
        viewmats: world-to-camera extrinsics of each view in the grid's frame (:func:`world_viewmats` makes them
            from a batch's model-frame cameras and ``world_from_model``).
        Ks: pixel intrinsics at ``image_hw``.
        image_hw: the image size the intrinsics refer to.
        grid: the voxel grid.
        depth: optional per-view depth maps (camera z, metres, 0 = unknown) covering the image: the model's own
            (RGB-only) or the sensor's (the RGB-D variant). None = plain ImVoxelNet averaging.
        depth_sigma: σ of the depth weight in metres (default: the voxel size).
        near: voxels closer than this to a camera (camera z) are not seen by it.
        view_chunk: views projected and sampled together.
        chunk_elements: at most this many sampled values (b · views · c · voxels) in one chunk.

    Returns:
        :class:`LiftedVolume` with ``volume [b, c, X, Y, Z]`` and ``count [b, 1, X, Y, Z]``.
    """
    _check(features, viewmats, Ks, depth)
    if view_chunk < 1 or chunk_elements < 1 or near < 0:
        raise ValueError(f"lift_features: need view_chunk, chunk_elements >= 1 and near >= 0, got {view_chunk}, {chunk_elements}, {near}")
    b, v, c, hf, wf = features.shape
    h, w = image_hw
    sigma = grid.voxel_size if depth_sigma is None else float(depth_sigma)
    if sigma <= 0:
        raise ValueError(f"lift_features: depth_sigma must be > 0, got {depth_sigma}")
    dtype = features.dtype if features.is_floating_point() else torch.float32
    geo = torch.float64 if dtype == torch.float64 else torch.float32  # projection precision
    centres = grid.centres(features.device, geo).reshape(-1, 3)
    n = len(centres)
    R, t, Kf = viewmats[..., :3, :3].to(geo), viewmats[..., :3, 3].to(geo), Ks.to(geo)
    # keep bilinear samples inside the outermost texel centres (= border padding for seen voxels)
    lim_x, lim_y = 1.0 - 1.0 / wf, 1.0 - 1.0 / hf
    volume_chunks, count_chunks = [], []
    vc = min(view_chunk, v)
    m = max(1, chunk_elements // max(1, b * vc * c))
    for s in range(0, n, m):
        pts = centres[s : s + m]  # [m, 3]
        acc = features.new_zeros(b, c, len(pts), dtype=dtype)
        cnt = features.new_zeros(b, len(pts), dtype=geo)
        for v0 in range(0, v, vc):
            sl = slice(v0, min(v0 + vc, v))
            nv = sl.stop - sl.start
            cam = torch.einsum("bvij,mj->bvmi", R[:, sl], pts) + t[:, sl, None, :]  # [b, nv, m, 3]
            z = cam[..., 2]
            z_safe = torch.where(z > near, z, torch.ones_like(z))
            K = Kf[:, sl]
            u = K[..., 0, 0, None] * cam[..., 0] / z_safe + K[..., 0, 2, None]
            vv = K[..., 1, 1, None] * cam[..., 1] / z_safe + K[..., 1, 2, None]
            seen = (z > near) & (u >= 0) & (u < w) & (vv >= 0) & (vv < h)  # [b, nv, m]
            gx, gy = 2 * u / w - 1, 2 * vv / h - 1
            cnt = cnt + seen.to(geo).sum(1)
            feats = features[:, sl].reshape(b * nv, c, hf, wf)
            if depth is None:
                gx = torch.where(seen, gx.clamp(-lim_x, lim_x), torch.full_like(gx, _OFF_MAP))
                gy = torch.where(seen, gy.clamp(-lim_y, lim_y), torch.full_like(gy, _OFF_MAP))
                coords = torch.stack([gx, gy], -1).reshape(b * nv, 1, -1, 2).to(feats.dtype)
                sampled = F.grid_sample(feats, coords, mode="bilinear", padding_mode="zeros", align_corners=False)
                acc = acc + sampled.reshape(b, nv, c, -1).sum(1)
            else:
                # d_v at the voxel's own pixel, clamped to the depth map's own outermost texel centres (the feature
                # map's limits would read it up to half a patch inwards; nearest sampling keeps edge pixels exact)
                hd, wd = depth.shape[-2:]
                pixel = torch.stack([gx.clamp(-1 + 1 / wd, 1 - 1 / wd), gy.clamp(-1 + 1 / hd, 1 - 1 / hd)], -1)
                pixel = pixel.reshape(b * nv, 1, -1, 2)
                dmap = depth[:, sl].reshape(b * nv, 1, *depth.shape[-2:]).to(geo)
                d = F.grid_sample(dmap, pixel, mode="nearest", align_corners=False).reshape(b, nv, -1)
                coords = torch.stack([gx.clamp(-lim_x, lim_x), gy.clamp(-lim_y, lim_y)], -1).reshape(b * nv, 1, -1, 2)
                weight = seen & (d > 0) & torch.isfinite(d)
                weight = weight.to(geo) * torch.exp(-0.5 * ((z - d) / sigma) ** 2)
                sampled = F.grid_sample(feats, coords.to(feats.dtype), mode="bilinear", padding_mode="border", align_corners=False)
                acc = acc + torch.einsum("bvcm,bvm->bcm", sampled.reshape(b, nv, c, -1), weight.to(sampled.dtype))
        volume_chunks.append(acc / cnt.clamp_min(1.0)[:, None].to(acc.dtype))
        count_chunks.append(cnt)
    X, Y, Z = grid.dims
    volume = torch.cat(volume_chunks, dim=-1).reshape(b, c, X, Y, Z)
    count = torch.cat(count_chunks, dim=-1).reshape(b, 1, X, Y, Z)
    return LiftedVolume(volume, count)


def token_maps(tokens: Float[Tensor, "b v p c"], grid_hw: tuple[int, int]) -> Float[Tensor, "b v c gh gw"]:
    """Patch tokens (a backbone layer, row-major over the ``grid_hw`` patch grid) as per-view feature maps."""
    b, v, p, c = tokens.shape
    if p != grid_hw[0] * grid_hw[1]:
        raise ValueError(f"token_maps: {p} patch tokens do not fill a {grid_hw[0]}x{grid_hw[1]} grid")
    return tokens.reshape(b, v, *grid_hw, c).permute(0, 1, 4, 2, 3)


def lift_batch(
    features: Float[Tensor, "b v c hf wf"],
    batch: Batch,
    grid: VoxelGrid,
    depth: Float[Tensor, "b v hd wd"] | None = None,
    **kwargs,
) -> LiftedVolume:
    """:func:`lift_features` of a batch's views (all of them, in order) into ``grid`` in the dataset frame, with
    the batch's cameras moved there by ``batch.world_from_model``; ``kwargs`` go to :func:`lift_features`."""
    if batch.world_from_model is None:
        raise ValueError("lift_batch: the batch has no world_from_model (the shards' cameras place the dataset frame)")
    if features.shape[:2] != batch.images.shape[:2]:
        raise ValueError(f"lift_batch: features {tuple(features.shape)} are not one map per view of the batch's "
                         f"{batch.num_views} views")
    viewmats = world_viewmats(batch.cameras.viewmats, batch.world_from_model)
    return lift_features(features, viewmats, batch.cameras.Ks, batch.cameras.hw, grid, depth=depth, **kwargs)


__all__ = ["LiftedVolume", "lift_batch", "lift_features", "token_maps", "world_viewmats"]
