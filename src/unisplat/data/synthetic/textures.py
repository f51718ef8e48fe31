"""Procedural surface textures (stripes, checkers, wood grain, value noise) and Lambertian shading.

Textures are functions of metric surface coordinates (u, v) so they are fixed on the surface and
identical from every view — what photometric losses need. Every pattern is modulated by fine value
noise ("grain"), so no surface is flat-coloured.
"""

from __future__ import annotations

import colorsys
from dataclasses import dataclass

import numpy as np
import torch
from jaxtyping import Float, Int
from torch import Tensor

KINDS = ("stripes", "checkers", "wood", "noise")
_MASK32 = 0xFFFFFFFF

# Which kinds suit which surface, with their weights, and the (hue, saturation, value) ranges of colours.
_KIND_WEIGHTS = {
    "wall": (0.35, 0.15, 0.0, 0.5), "floor": (0.0, 0.35, 0.45, 0.2), "ceiling": (0.0, 0.0, 0.0, 1.0),
    "chair": (0.2, 0.15, 0.45, 0.2), "table": (0.1, 0.1, 0.65, 0.15), "sofa": (0.3, 0.25, 0.0, 0.45),
    "bed": (0.4, 0.3, 0.0, 0.3), "other": (0.25, 0.25, 0.3, 0.2),
}
_VALUE_RANGE = {"wall": (0.6, 0.95), "floor": (0.35, 0.8), "ceiling": (0.75, 0.95)}


@dataclass(frozen=True)
class Material:
    """A procedural texture: pattern ``kind``, two colours mixed by the pattern, scale (m), angle, seed."""

    kind: int  # index into KINDS
    colour_a: tuple[float, float, float]
    colour_b: tuple[float, float, float]
    scale: float  # pattern period / cell size in metres
    angle: float  # pattern orientation in the surface plane
    grain: float  # amplitude of the fine noise modulation
    seed: int  # noise lattice seed


def _colour(rng: np.random.Generator, surface: str) -> tuple[tuple, tuple]:
    hue, sat = rng.random(), rng.uniform(0.15, 0.75)
    if surface in ("wall", "ceiling"):
        sat *= 0.5
    val = rng.uniform(*_VALUE_RANGE.get(surface, (0.35, 0.9)))
    a = colorsys.hsv_to_rgb(hue, sat, val)
    dv = rng.uniform(0.25, 0.5) * (1 if val < 0.6 else -1)
    b = colorsys.hsv_to_rgb((hue + rng.normal(0, 0.08)) % 1.0, np.clip(sat + rng.normal(0, 0.15), 0, 1),
                            np.clip(val + dv, 0.05, 1.0))
    return a, b


def sample_material(rng: np.random.Generator, surface: str) -> Material:
    """A random material suited to ``surface`` (a class name)."""
    kind = int(rng.choice(len(KINDS), p=np.array(_KIND_WEIGHTS[surface])))
    a, b = _colour(rng, surface)
    scale = float(rng.uniform(0.25, 0.7) if kind != 2 else rng.uniform(0.12, 0.3))
    return Material(kind, a, b, scale, float(rng.uniform(0, np.pi)), float(rng.uniform(0.12, 0.3)),
                    int(rng.integers(1, 2**31 - 1)))


def material_table(materials: list[Material]) -> Float[Tensor, "m 12"]:
    """Materials as rows [kind, colour_a(3), colour_b(3), scale, angle, grain, seed, 0] for gathering."""
    rows = [[m.kind, *m.colour_a, *m.colour_b, m.scale, m.angle, m.grain, float(m.seed % 65521), 0.0]
            for m in materials]
    return torch.tensor(rows, dtype=torch.float32)


def _hash01(ix: Int[Tensor, "n"], iy: Int[Tensor, "n"], seed: Int[Tensor, "n"]) -> Float[Tensor, "n"]:
    """Integer lattice hash to [0, 1) (32-bit multiply–xorshift; exact and platform independent)."""
    h = (ix * 374761393 + iy * 668265263 + seed * 1442695041) & _MASK32
    h = ((h ^ (h >> 13)) * 1274126177) & _MASK32
    h = h ^ (h >> 16)
    return (h & 0xFFFFFF).float() / float(1 << 24)


def value_noise(uv: Float[Tensor, "n 2"], seed: Int[Tensor, "n"]) -> Float[Tensor, "n"]:
    """Smooth 2-D value noise in [0, 1] with unit lattice spacing (smoothstep-interpolated lattice hashes)."""
    base = torch.floor(uv)
    f = uv - base
    f = f * f * (3.0 - 2.0 * f)
    i = base.long()
    ix, iy = i[:, 0], i[:, 1]
    n00, n10 = _hash01(ix, iy, seed), _hash01(ix + 1, iy, seed)
    n01, n11 = _hash01(ix, iy + 1, seed), _hash01(ix + 1, iy + 1, seed)
    fx, fy = f[:, 0], f[:, 1]
    return torch.lerp(torch.lerp(n00, n10, fx), torch.lerp(n01, n11, fx), fy)


def fbm(uv: Float[Tensor, "n 2"], seed: Int[Tensor, "n"], octaves: int = 3) -> Float[Tensor, "n"]:
    """Fractal value noise: octaves of doubling frequency and halving amplitude, normalised to [0, 1]."""
    total, amp, norm = torch.zeros_like(uv[:, 0]), 1.0, 0.0
    for o in range(octaves):
        total = total + amp * value_noise(uv * (2.0**o), seed + 7919 * o)
        norm += amp
        amp *= 0.5
    return total / norm


def _pattern(kind: int, uv: Float[Tensor, "n 2"], scale, seed) -> Float[Tensor, "n"]:
    """Mixing weight in [0, 1] of one pattern kind at surface coordinates ``uv`` (already rotated)."""
    s = uv / scale[:, None]
    if kind == 0:  # stripes, softened with a little noise so edges wobble
        return 0.5 + 0.5 * torch.sin(2 * np.pi * (s[:, 0] + 0.15 * value_noise(s * 2.0, seed)))
    if kind == 1:  # checkers
        return (torch.floor(s[:, 0]) + torch.floor(s[:, 1])).remainder(2.0)
    if kind == 2:  # wood grain: warped rings elongated along u
        warp = fbm(s * torch.tensor([0.15, 1.0]), seed, octaves=2)
        rings = torch.sin(2 * np.pi * (s[:, 1] + 1.5 * warp))
        return (0.5 + 0.5 * rings) ** 1.5
    return fbm(s * 1.5, seed, octaves=3)


def albedo(
    table: Float[Tensor, "m 12"], material: Int[Tensor, "n"], uv: Float[Tensor, "n 2"]
) -> Float[Tensor, "n 3"]:
    """Surface colour of each sample: its material's pattern mixes colour_a and colour_b, times grain."""
    rows = table[material]  # [n, 12]
    c, s = torch.cos(rows[:, 8]), torch.sin(rows[:, 8])
    uv_rot = torch.stack([c * uv[:, 0] + s * uv[:, 1], -s * uv[:, 0] + c * uv[:, 1]], dim=-1)
    seed = rows[:, 10].long()
    weight = torch.zeros_like(uv[:, 0])
    kinds = rows[:, 0].long()
    for k in range(len(KINDS)):
        sel = (kinds == k).nonzero(as_tuple=True)[0]
        if sel.numel():
            weight[sel] = _pattern(k, uv_rot[sel], rows[sel, 7], seed[sel])
    colour = torch.lerp(rows[:, 1:4], rows[:, 4:7], weight[:, None])
    grain = value_noise(uv * 12.0, seed + 104729) - 0.5  # ~8 cm features
    return (colour * (1.0 + rows[:, 9:10] * grain[:, None])).clamp(0.0, 1.0)


def lambertian(
    albedo_rgb: Float[Tensor, "n 3"],
    points: Float[Tensor, "n 3"],
    normals: Float[Tensor, "n 3"],
    light: Float[Tensor, "3"],
    light_rgb: Float[Tensor, "3"],
    ambient: float,
) -> Float[Tensor, "n 3"]:
    """rgb = albedo · (ambient + light · max(0, n·l) / (1 + 0.15 d²)) for a point light at distance d."""
    to_light = light - points
    d2 = (to_light * to_light).sum(-1, keepdim=True)
    cos = ((normals * to_light).sum(-1, keepdim=True) / d2.sqrt().clamp_min(1e-6)).clamp_min(0.0)
    shade = ambient + light_rgb * cos / (1.0 + 0.15 * d2)
    return (albedo_rgb * shade).clamp(0.0, 1.0)
