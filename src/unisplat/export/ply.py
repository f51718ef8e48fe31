"""Gaussians to and from the standard 3D Gaussian Splatting ``.ply`` (the layout of graphdeco-inria's
``save_ply``, read by SuperSplat, gsplat's and the original viewers).

One binary little-endian ``vertex`` element of float32 properties, in this order::

    x y z  nx ny nz  f_dc_0..2  f_rest_0..(3·((d+1)²−1)−1)  opacity  scale_0..2  rot_0..3

Stored values are the *pre-activation* parameters: colour as degree-0 spherical harmonics
(rgb = 0.5 + C0·f_dc, C0 = 1/(2√π)), opacity as a logit, scales as logs, rotation as a unit quaternion
w x y z. Normals are zero. The model predicts view-independent colour, so the higher SH bands
(``f_rest_*``) are zeros; the original loader asserts SH degree 3 (45 of them), which is the default,
and ``sh_degree=0`` leaves them out.
"""

from __future__ import annotations

import io
import math
import os
from pathlib import Path

import numpy as np
import torch
from plyfile import PlyData, PlyElement

from unisplat.files import write_bytes_atomic
from unisplat.types import Gaussians

SH_C0 = 0.28209479177387814  # 1 / (2 sqrt(pi)), the degree-0 SH basis value
GREY = 0.5  # the colour written for Gaussians without an "rgb" feature (G_geo): f_dc = 0
_PROB_EPS = 1e-7  # opacities are clamped to [eps, 1 - eps] before the logit (sigmoid saturates in fp32)


def ply_property_names(sh_degree: int = 3) -> list[str]:
    """The vertex properties of a 3DGS ``.ply`` of SH degree ``sh_degree``, in file order."""
    if sh_degree not in (0, 1, 2, 3):
        raise ValueError(f"3DGS ply: sh_degree must be 0, 1, 2 or 3, got {sh_degree!r}")
    rest = 3 * ((sh_degree + 1) ** 2 - 1)
    return [
        "x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2",
        *(f"f_rest_{i}" for i in range(rest)),
        "opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3",
    ]  # fmt: skip


def _single(gaussians: Gaussians) -> Gaussians:
    """The one scene of a batch of one (``[1, n, ...]``) or of unbatched ``[n, ...]`` Gaussians, as ``[n, ...]``."""
    if gaussians.means.ndim == 2:
        return gaussians
    if gaussians.means.ndim != 3 or gaussians.means.shape[0] != 1:
        raise ValueError(
            f"3DGS ply: one scene at a time, Gaussians [1, n, ...] or [n, ...]; got means {tuple(gaussians.means.shape)}"
        )
    return Gaussians(
        gaussians.means[0], gaussians.quats[0], gaussians.scales[0], gaussians.opacities[0],
        {k: f[0] for k, f in gaussians.features.items()},
    )  # fmt: skip


def gaussians_to_ply_fields(gaussians: Gaussians, sh_degree: int = 3) -> dict[str, np.ndarray]:
    """The stored (pre-activation) float32 parameters of one scene's Gaussians, by property name.

    Computed in float64 and rounded once to float32. Colour comes from ``features["rgb"]`` (grey when absent).
    """
    g = _single(gaussians)
    n = g.means.shape[0]
    f64 = lambda t: t.detach().to("cpu", torch.float64)  # noqa: E731
    means, quats, scales, opacities = f64(g.means), f64(g.quats), f64(g.scales), f64(g.opacities)
    if quats.shape != (n, 4) or scales.shape != (n, 3) or opacities.shape != (n,):
        raise ValueError(
            f"3DGS ply: expected means [n, 3], quats [n, 4], scales [n, 3], opacities [n]; got {tuple(means.shape)}, "
            f"{tuple(quats.shape)}, {tuple(scales.shape)}, {tuple(opacities.shape)}"
        )
    rgb = f64(g.features["rgb"]) if "rgb" in g.features else torch.full((n, 3), GREY, dtype=torch.float64)
    if rgb.shape != (n, 3):
        raise ValueError(f"3DGS ply: features['rgb'] must be [n, 3], got {tuple(rgb.shape)}")
    for name, t in (("means", means), ("quats", quats), ("scales", scales), ("opacities", opacities), ("rgb", rgb)):
        if not torch.isfinite(t).all():
            raise ValueError(f"3DGS ply: {name} holds NaN or Inf; refusing to write a file viewers would choke on")
    if (scales <= 0).any():
        raise ValueError("3DGS ply: scales must be > 0 (they are stored as logs)")
    norm = quats.norm(dim=-1, keepdim=True)
    if (norm == 0).any():
        raise ValueError("3DGS ply: a quaternion is zero; it has no rotation to store")
    p = opacities.clamp(_PROB_EPS, 1.0 - _PROB_EPS)
    columns = [means, torch.zeros(n, 3, dtype=torch.float64), (rgb - 0.5) / SH_C0]
    columns += [torch.zeros(n, 3 * ((sh_degree + 1) ** 2 - 1), dtype=torch.float64)]
    columns += [(torch.log(p) - torch.log1p(-p))[:, None], torch.log(scales), quats / norm]
    table = torch.cat(columns, dim=1).to(torch.float32).numpy()
    return {name: table[:, i] for i, name in enumerate(ply_property_names(sh_degree))}


def write_gaussians_ply(path: str | os.PathLike, gaussians: Gaussians, sh_degree: int = 3) -> Path:
    """Write one scene's Gaussians as a binary 3DGS ``.ply`` (atomically); returns the path."""
    fields = gaussians_to_ply_fields(gaussians, sh_degree)
    names = ply_property_names(sh_degree)
    vertex = np.empty(len(fields["x"]), dtype=[(name, "<f4") for name in names])
    for name in names:
        vertex[name] = fields[name]
    buffer = io.BytesIO()
    PlyData([PlyElement.describe(vertex, "vertex")], text=False, byte_order="<").write(buffer)
    return write_bytes_atomic(path, buffer.getvalue())


def read_ply_fields(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """The vertex properties of a 3DGS ``.ply`` as stored, checked to hold the required ones."""
    try:
        ply = PlyData.read(str(path))
    except Exception as e:  # plyfile raises several types on a malformed file
        raise ValueError(f"3DGS ply: cannot read {path}: {e}") from e
    if "vertex" not in ply:
        raise ValueError(f"3DGS ply: {path} has no 'vertex' element")
    vertex = ply["vertex"]
    names = [p.name for p in vertex.properties]
    required = ply_property_names(0)
    missing = [n for n in required if n not in names]
    if missing:
        raise ValueError(f"3DGS ply: {path} lacks the properties {missing} of the 3DGS layout")
    return {name: np.asarray(vertex[name]) for name in names}


def ply_fields_to_gaussians(fields: dict[str, np.ndarray]) -> Gaussians:
    """Activated Gaussians ``[1, n, ...]`` (rgb = 0.5 + C0·f_dc, sigmoid, exp, normalised wxyz) from stored fields."""
    col = lambda *names: torch.from_numpy(np.stack([fields[n] for n in names], -1).astype(np.float64))  # noqa: E731
    means = col("x", "y", "z")
    quats = col("rot_0", "rot_1", "rot_2", "rot_3")
    gaussians = Gaussians(
        means=means[None].float(),
        quats=(quats / quats.norm(dim=-1, keepdim=True))[None].float(),
        scales=torch.exp(col("scale_0", "scale_1", "scale_2"))[None].float(),
        opacities=torch.sigmoid(col("opacity")[:, 0])[None].float(),
        features={"rgb": (0.5 + SH_C0 * col("f_dc_0", "f_dc_1", "f_dc_2"))[None].float()},
    )
    return gaussians


def read_gaussians_ply(path: str | os.PathLike) -> Gaussians:
    """A 3DGS ``.ply`` as activated Gaussians ``[1, n, ...]`` with ``features["rgb"]`` (degree-0 colour)."""
    return ply_fields_to_gaussians(read_ply_fields(path))


def sh_rest_count(fields: dict[str, np.ndarray]) -> int:
    """How many ``f_rest_*`` properties a file holds (45 for SH degree 3)."""
    return sum(1 for name in fields if name.startswith("f_rest_"))


def sh_degree_of(fields: dict[str, np.ndarray]) -> int:
    """The SH degree the ``f_rest_*`` count implies (3·((d+1)²−1) of them)."""
    rest = sh_rest_count(fields)
    d = round(math.sqrt(rest / 3 + 1)) - 1
    if 3 * ((d + 1) ** 2 - 1) != rest:
        raise ValueError(f"3DGS ply: {rest} f_rest properties match no SH degree")
    return d





def write_point_cloud_ply(
    path: str | os.PathLike, points: np.ndarray, colors: np.ndarray | None = None
) -> Path:
    """A plain coloured point cloud (``x y z`` float32, ``red green blue`` uint8), as nerfstudio's
    ``ply_file_path`` and most point viewers read it; grey without ``colors``. Written atomically."""
    xyz = np.asarray(points, dtype=np.float32).reshape(-1, 3)
    rgb = np.full(xyz.shape, 128, np.uint8) if colors is None else np.asarray(colors)
    if rgb.shape != xyz.shape or rgb.dtype != np.uint8:
        raise ValueError(f"point cloud ply: colors must be uint8 {xyz.shape}, got {rgb.dtype} {rgb.shape}")
    vertex = np.empty(len(xyz), dtype=[(n, "<f4") for n in "xyz"] + [(n, "u1") for n in ("red", "green", "blue")])
    for i, n in enumerate("xyz"):
        vertex[n] = xyz[:, i]
    for i, n in enumerate(("red", "green", "blue")):
        vertex[n] = rgb[:, i]
    buffer = io.BytesIO()
    PlyData([PlyElement.describe(vertex, "vertex")], text=False, byte_order="<").write(buffer)
    return write_bytes_atomic(path, buffer.getvalue())


__all__ = [
    "SH_C0",
    "ply_property_names",
    "gaussians_to_ply_fields",
    "write_gaussians_ply",
    "read_ply_fields",
    "ply_fields_to_gaussians",
    "read_gaussians_ply",
    "sh_degree_of",
    "write_point_cloud_ply",
]
