"""Small, pure Rerun logging functions: one ``RecordingStream`` plus tensors/arrays in, entities out.

Per-view functions log view ``i`` at ``f"{prefix}/{i}"`` (cameras, points) or ``f"{prefix}/{i}/{name}"``
(images), so images logged under a camera entity texture its frustum. Conventions (DESIGN §3): OpenCV
axes, world-to-camera ``viewmats`` (logged with ``TransformRelation.ChildFromParent``), pixel ``Ks``,
quaternions wxyz in tensors and **xyzw in Rerun**. Callers set the time (``rec.set_time``).
"""

from __future__ import annotations

import colorsys
import math
from typing import Mapping, Sequence

import numpy as np
import rerun as rr
import torch
from jaxtyping import Bool, Float
from torch import Tensor

from unisplat.geometry.camera import closed_form_inverse_se3, unproject
from unisplat.classes import CLASSES
from unisplat.viz.pca import pca_colors

# Fixed colours of the built-in (LSM-order) classes; label 0 = ignore is drawn black.
CLASS_COLORS: dict[str, tuple[int, int, int]] = {
    "wall": (158, 193, 226),
    "floor": (130, 200, 120),
    "ceiling": (214, 214, 190),
    "chair": (230, 190, 40),
    "table": (235, 120, 110),
    "sofa": (150, 90, 70),
    "bed": (250, 160, 60),
    "other": (140, 110, 200),
}
LSM_CLASSES: tuple[str, ...] = CLASSES
IGNORE_COLOR = (0, 0, 0)
MASK_COLOR = (20, 20, 20, 200)  # masked patches: dark, mostly opaque over the image

Array = Tensor | np.ndarray


def to_numpy(x: Array) -> np.ndarray:
    """A float32/int/bool numpy copy of a tensor (detached, on CPU, bf16/fp16 widened) or an array."""
    if isinstance(x, Tensor):
        x = x.detach().cpu()
        if x.is_floating_point():
            x = x.float()
        return x.numpy()
    return np.asarray(x)


def images_to_uint8(images: Float[Array, "v 3 h w"] | np.ndarray) -> np.ndarray:
    """Views as uint8 ``[v, h, w, 3]`` from float ``[v, 3, h, w]`` in [0, 1] (a Batch) or uint8 ``[v, h, w, 3]``."""
    arr = to_numpy(images)
    if arr.ndim == 4 and arr.dtype == np.uint8 and arr.shape[-1] == 3:
        return arr
    if arr.ndim == 4 and np.issubdtype(arr.dtype, np.floating) and arr.shape[1] == 3:
        return (np.clip(np.nan_to_num(arr), 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8).transpose(0, 2, 3, 1)
    raise ValueError(
        f"images: expected float [v, 3, h, w] in [0, 1] or uint8 [v, h, w, 3], got {arr.dtype} {arr.shape}"
    )


def class_colors(classes: Sequence[str] = LSM_CLASSES) -> np.ndarray:
    """uint8 ``[len(classes) + 1, 3]``: row 0 = ignore, row k = ``classes[k - 1]`` (fixed colour, else a hue)."""
    colors = [IGNORE_COLOR]
    for k, name in enumerate(classes):
        if name in CLASS_COLORS:
            colors.append(CLASS_COLORS[name])
        else:
            r, g, b = colorsys.hsv_to_rgb((k * 0.618034) % 1.0, 0.65, 0.9)
            colors.append((int(r * 255), int(g * 255), int(b * 255)))
    return np.asarray(colors, dtype=np.uint8)


def class_annotation_context(classes: Sequence[str] = LSM_CLASSES) -> rr.AnnotationContext:
    """Class id → name and colour (0 = "ignore") for segmentation images and boxes."""
    colors = class_colors(classes)
    infos = [rr.AnnotationInfo(id=0, label="ignore", color=tuple(int(c) for c in colors[0]))]
    infos += [
        rr.AnnotationInfo(id=k + 1, label=name, color=tuple(int(c) for c in colors[k + 1]))
        for k, name in enumerate(classes)
    ]
    return rr.AnnotationContext(infos)


def log_views(rec: rr.RecordingStream, prefix: str, images: Array, name: str = "rgb") -> None:
    """Each view as an ``Image`` at ``prefix/i/name`` (float ``[v, 3, h, w]`` or uint8 ``[v, h, w, 3]``)."""
    for i, image in enumerate(images_to_uint8(images)):
        rec.log(f"{prefix}/{i}/{name}", rr.Image(image))


def log_depth(rec: rr.RecordingStream, prefix: str, depth: Float[Array, "v h w"], name: str = "depth") -> None:
    """Metric depth maps (``[v, h, w]`` or ``[v, 1, h, w]``, 0 = invalid) as ``DepthImage`` at ``prefix/i/name``."""
    for i, d in enumerate(_maps(depth, "depth")):
        rec.log(f"{prefix}/{i}/{name}", rr.DepthImage(np.nan_to_num(d), meter=1.0))


def log_scalar_map(rec: rr.RecordingStream, prefix: str, maps: Float[Array, "v h w"], name: str) -> None:
    """Non-negative per-pixel maps (e.g. the importance map J) as greyscale images scaled by their joint max."""
    arr = np.nan_to_num(_maps(maps, name)).clip(min=0.0)
    peak = float(arr.max()) if arr.size else 0.0
    grey = (arr / peak * 255.0 + 0.5).astype(np.uint8) if peak > 0 else np.zeros(arr.shape, np.uint8)
    for i, g in enumerate(grey):
        rec.log(f"{prefix}/{i}/{name}", rr.Image(g, color_model="L"))


def log_labels(
    rec: rr.RecordingStream,
    prefix: str,
    labels: Array,
    name: str = "label",
    classes: Sequence[str] = LSM_CLASSES,
) -> None:
    """Class-id maps ``[v, h, w]`` (0 = ignore) as ``SegmentationImage`` with the fixed class colours."""
    arr = to_numpy(labels)
    if arr.ndim != 3:
        raise ValueError(f"labels: expected [v, h, w] class ids, got shape {arr.shape}")
    if arr.size and (arr.min() < 0 or arr.max() > len(classes)):
        raise ValueError(f"labels: class ids must lie in [0, {len(classes)}], got [{arr.min()}, {arr.max()}]")
    context = class_annotation_context(classes)
    for i, label in enumerate(arr.astype(np.uint8)):
        entity = f"{prefix}/{i}/{name}"
        rec.log(entity, context, static=True)
        rec.log(entity, rr.SegmentationImage(label))


def log_mask(
    rec: rr.RecordingStream,
    prefix: str,
    mask: Bool[Array, "v p"],
    image_hw: tuple[int, int],
    name: str = "mask",
    grid_hw: tuple[int, int] | None = None,
) -> None:
    """Patch masks ``[v, p]`` (True = masked) upsampled to the image as segmentation overlays (1 = masked).

    The patch grid is ``grid_hw`` or, when None, the square-patch grid implied by ``p`` and ``image_hw``.
    """
    arr = to_numpy(mask).astype(bool)
    if arr.ndim != 2:
        raise ValueError(f"mask: expected [v, p] patch masks, got shape {arr.shape}")
    gh, gw = grid_hw or patch_grid_hw(arr.shape[1], image_hw)
    if gh * gw != arr.shape[1]:
        raise ValueError(f"mask: grid {gh}x{gw} does not hold {arr.shape[1]} patches")
    grid = torch.from_numpy(arr.reshape(-1, 1, gh, gw).astype(np.uint8))
    up = torch.nn.functional.interpolate(grid, size=tuple(image_hw), mode="nearest")[:, 0].numpy()
    context = rr.AnnotationContext(
        [
            rr.AnnotationInfo(id=0, label="visible", color=(0, 0, 0, 0)),
            rr.AnnotationInfo(id=1, label="masked", color=MASK_COLOR),
        ]
    )
    for i, m in enumerate(up):
        entity = f"{prefix}/{i}/{name}"
        rec.log(entity, context, static=True)
        rec.log(entity, rr.SegmentationImage(m))


def patch_grid_hw(num_patches: int, image_hw: tuple[int, int]) -> tuple[int, int]:
    """The (rows, cols) of square patches tiling ``image_hw`` into ``num_patches`` cells."""
    h, w = image_hw
    side = math.sqrt(h * w / max(num_patches, 1))
    gh, gw = round(h / side), round(w / side)
    if gh * gw != num_patches:
        raise ValueError(f"mask: {num_patches} patches do not tile a {h}x{w} image with square patches; pass grid_hw")
    return gh, gw


def log_pca_features(
    rec: rr.RecordingStream, prefix: str, features: Float[Array, "v c h w"], name: str = "sem_pca",
    image_hw: tuple[int, int] | None = None,
) -> None:
    """A semantic feature map ``[v, c, h, w]`` as images of its first three joint principal components.

    ``image_hw``: the size of the image space the images are logged into (a ``Pinhole``'s resolution, e.g. the
    H/2 semantic maps under full-size cameras): the colours are upsampled to it (bilinear), since Rerun places an
    image's pixels at the pinhole's pixel coordinates and a smaller image would cover only part of the frustum."""
    feats = features if isinstance(features, Tensor) else torch.from_numpy(np.asarray(features, dtype=np.float32))
    colors = pca_colors(feats).permute(0, 3, 1, 2)  # on the features' device, [v, 3, h, w] in [0, 1]
    if image_hw is not None and tuple(colors.shape[-2:]) != tuple(image_hw):
        colors = torch.nn.functional.interpolate(colors.float(), size=tuple(image_hw), mode="bilinear",
                                                 align_corners=False).clamp(0, 1)  # fmt: skip
    log_views(rec, prefix, colors, name=name)


def log_cameras(
    rec: rr.RecordingStream,
    prefix: str,
    viewmats: Float[Array, "v 4 4"],
    Ks: Float[Array, "v 3 3"],
    image_hw: tuple[int, int],
    color: tuple[int, int, int] | None = None,
    label: str | None = None,
    plane_distance: float | None = None,
) -> None:
    """Cameras as frusta at ``prefix/i``: ``Transform3D`` of the world-to-camera ``viewmats`` + RDF ``Pinhole``.

    ``color`` tints the frusta (e.g. predicted vs ground truth); ``label`` names the camera centres,
    drawn as labelled points at ``prefix/centres``.
    """
    T, K = to_numpy(viewmats).astype(np.float64), to_numpy(Ks).astype(np.float64)
    if T.ndim != 3 or T.shape[1:] != (4, 4) or K.shape != (T.shape[0], 3, 3):
        raise ValueError(f"cameras: expected viewmats [v, 4, 4] and Ks [v, 3, 3], got {T.shape} and {K.shape}")
    h, w = image_hw
    for i in range(T.shape[0]):
        entity = f"{prefix}/{i}"
        rec.log(
            entity,
            rr.Transform3D(translation=T[i, :3, 3], mat3x3=T[i, :3, :3], relation=rr.TransformRelation.ChildFromParent),
        )
        rec.log(
            entity,
            rr.Pinhole(
                image_from_camera=K[i],
                resolution=[w, h],
                camera_xyz=rr.ViewCoordinates.RDF,
                color=color,
                image_plane_distance=plane_distance,
            ),
        )
    if label is not None:
        centres = to_numpy(closed_form_inverse_se3(torch.from_numpy(T))[:, :3, 3])
        labels = [f"{label} {i}" for i in range(T.shape[0])]
        rec.log(f"{prefix}/centres", rr.Points3D(centres, labels=labels, colors=color))


def log_points(
    rec: rr.RecordingStream,
    prefix: str,
    points: Float[Array, "v h w 3"],
    images: Array | None = None,
    valid: Bool[Array, "v h w"] | None = None,
    max_points: int = 50_000,
) -> None:
    """Per-view point maps ``[v, h, w, 3]`` as ``Points3D`` at ``prefix/i``, coloured by ``images``.

    Pixels are taken on a regular stride so that all views together log at most ``max_points``.
    """
    pts = to_numpy(points)
    if pts.ndim != 4 or pts.shape[-1] != 3:
        raise ValueError(f"points: expected [v, h, w, 3], got shape {pts.shape}")
    v, h, w, _ = pts.shape
    keep = np.isfinite(pts).all(-1) if valid is None else to_numpy(valid).astype(bool) & np.isfinite(pts).all(-1)
    colors = images_to_uint8(images) if images is not None else None
    if colors is not None and colors.shape[:3] != (v, h, w):
        raise ValueError(f"points: images {colors.shape} do not match points {pts.shape}")
    stride = max(1, math.ceil(math.sqrt(v * h * w / max(max_points, 1))))
    for i in range(v):
        sel = keep[i, ::stride, ::stride]
        p = pts[i, ::stride, ::stride][sel]
        c = None if colors is None else colors[i, ::stride, ::stride][sel]
        rec.log(f"{prefix}/{i}", rr.Points3D(p, colors=c, radii=rr.Radius.ui_points(2.0)))


def log_depth_as_points(
    rec: rr.RecordingStream,
    prefix: str,
    depth: Float[Array, "v h w"],
    Ks: Float[Array, "v 3 3"],
    viewmats: Float[Array, "v 4 4"] | None,
    images: Array | None = None,
    max_points: int = 50_000,
) -> None:
    """Unproject depth (camera z, 0 = invalid) at pixel centres to world points and log them coloured by the image."""
    d = torch.from_numpy(_maps(depth, "depth").astype(np.float32))
    K = torch.from_numpy(to_numpy(Ks).astype(np.float32))
    T = None if viewmats is None else torch.from_numpy(to_numpy(viewmats).astype(np.float32))
    points = unproject(d, K, T)  # [v, h, w, 3]
    valid = (d > 0) & torch.isfinite(d)
    log_points(rec, prefix, points, images, valid, max_points)


def euler_zxy_to_quaternion_xyzw(angles: Float[Array, "m 3"]) -> np.ndarray:
    """EmbodiedScan's 9-DoF box angles (α, β, γ) about (z, x, y), R = Rz(α)·Rx(β)·Ry(γ), as xyzw quaternions."""
    from kornia.geometry.conversions import axis_angle_to_rotation_matrix, rotation_matrix_to_quaternion

    a = torch.as_tensor(to_numpy(angles), dtype=torch.float64).reshape(-1, 3)
    axes = torch.eye(3, dtype=torch.float64)[[2, 0, 1]]  # z, x, y
    R = torch.eye(3, dtype=torch.float64).expand(a.shape[0], 3, 3)
    for k in range(3):
        R = R @ axis_angle_to_rotation_matrix(axes[k] * a[:, k : k + 1])
    q_wxyz = rotation_matrix_to_quaternion(R.contiguous(), eps=1e-12)
    return wxyz_to_xyzw(q_wxyz)


def wxyz_to_xyzw(quats: Float[Array, "n 4"]) -> np.ndarray:
    """Scalar-first (gsplat, kornia) to scalar-last (Rerun) quaternions, normalised."""
    q = to_numpy(quats).astype(np.float64)
    q = q / np.clip(np.linalg.norm(q, axis=-1, keepdims=True), 1e-12, None)
    return np.concatenate([q[..., 1:], q[..., :1]], axis=-1)


def log_boxes(
    rec: rr.RecordingStream, entity: str, boxes: Float[Array, "m 10"], classes: Sequence[str] = LSM_CLASSES
) -> None:
    """9-DoF boxes ``[m, 10]`` (centre, full size, euler ZXY, class id) as class-coloured, labelled ``Boxes3D``."""
    b = to_numpy(boxes).astype(np.float64)
    if b.ndim != 2 or b.shape[1] != 10:
        raise ValueError(f"boxes: expected [m, 10] (centre 3, size 3, euler ZXY 3, class id), got shape {b.shape}")
    ids = b[:, 9].astype(np.int64)
    if ids.size and (ids.min() < 0 or ids.max() > len(classes)):
        raise ValueError(f"boxes: class ids must lie in [0, {len(classes)}], got [{ids.min()}, {ids.max()}]")
    names = ["ignore", *classes]
    rec.log(entity, class_annotation_context(classes), static=True)
    rec.log(
        entity,
        rr.Boxes3D(
            centers=b[:, :3],
            half_sizes=b[:, 3:6] / 2.0,
            quaternions=euler_zxy_to_quaternion_xyzw(b[:, 6:9]),
            colors=class_colors(classes)[ids],
            labels=[names[k] for k in ids],
            class_ids=ids,
        ),
    )


def log_gaussians(
    rec: rr.RecordingStream,
    entity: str,
    means: Float[Array, "n 3"],
    quats: Float[Array, "n 4"],
    scales: Float[Array, "n 3"],
    colors: Float[Array, "n 3"] | None = None,
    opacities: Float[Array, "n"] | None = None,
    max_count: int = 5_000,
    n_sigma: float = 1.0,
    seed: int = 0,
) -> None:
    """Gaussians as solid ``Ellipsoids3D`` (half sizes = ``n_sigma`` × scales, quats wxyz → xyzw).

    At most ``max_count`` are logged (a fixed random subset); ``colors`` in [0, 1], alpha = opacity.
    """
    mu, q, s = to_numpy(means), to_numpy(quats), to_numpy(scales)
    n = mu.shape[0]
    if mu.shape != (n, 3) or q.shape != (n, 4) or s.shape != (n, 3):
        raise ValueError(
            f"gaussians: expected means [n, 3], quats [n, 4], scales [n, 3], got {mu.shape}, {q.shape}, {s.shape}"
        )
    idx = np.arange(n)
    if n > max_count:
        idx = np.sort(torch.randperm(n, generator=torch.Generator().manual_seed(seed))[:max_count].numpy())
    rgba = np.full((idx.size, 4), 200, dtype=np.uint8)
    if colors is not None:
        rgba[:, :3] = (np.clip(np.nan_to_num(to_numpy(colors)[idx]), 0.0, 1.0) * 255 + 0.5).astype(np.uint8)
    if opacities is not None:
        rgba[:, 3] = (np.clip(np.nan_to_num(to_numpy(opacities)[idx]), 0.0, 1.0) * 255 + 0.5).astype(np.uint8)
    rec.log(
        entity,
        rr.Ellipsoids3D(
            centers=mu[idx],
            half_sizes=s[idx] * n_sigma,
            quaternions=wxyz_to_xyzw(q[idx]),
            colors=rgba,
            fill_mode=rr.components.FillMode.Solid,
        ),
    )


def log_scalars(rec: rr.RecordingStream, prefix: str, values: Mapping[str, float | Tensor]) -> None:
    """Scalar curves at ``prefix/name`` (names may contain ``/``, other odd characters become ``_``)."""
    for name, value in values.items():
        v = to_numpy(value)
        if v.size != 1:
            raise ValueError(f"scalars: {name!r} must be a single number, got shape {v.shape}")
        rec.log(f"{prefix}/{_entity_name(name)}", rr.Scalars(float(v.reshape(()))))


def _entity_name(name: str) -> str:
    return "".join(c if c.isalnum() or c in "_-/" else "_" for c in name).strip("/") or "_"


def _maps(x: Array, what: str) -> np.ndarray:
    """``[v, h, w]`` float32 from ``[v, h, w]`` or ``[v, 1, h, w]``."""
    arr = to_numpy(x)
    if arr.ndim == 4 and arr.shape[1] == 1:
        arr = arr[:, 0]
    if arr.ndim != 3:
        raise ValueError(f"{what}: expected [v, h, w] or [v, 1, h, w], got shape {arr.shape}")
    return arr.astype(np.float32)
