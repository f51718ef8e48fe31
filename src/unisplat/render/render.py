"""``render``: Gaussians × Cameras → channels-first ``RenderOutput``, named feature channels in one pass."""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import torch
from torch import Tensor

from unisplat.render.rasterize import rasterize
from unisplat.render.settings import RasterSettings
from unisplat.types import Cameras, Gaussians, RenderOutput


def _feature_colors(gaussians: Gaussians, channels: Sequence[str]) -> tuple[Tensor, list[int]]:
    if isinstance(channels, str) or len(channels) == 0:
        raise ValueError(f"render: channels must be a non-empty sequence of feature names, got {channels!r}")
    missing = [name for name in channels if name not in gaussians.features]
    if missing:
        raise ValueError(f"render: Gaussians have no feature {missing}; available: {sorted(gaussians.features)}")
    feats = [gaussians.features[name] for name in channels]
    for name, f in zip(channels, feats):
        if f.shape[:-1] != gaussians.opacities.shape:
            raise ValueError(
                f"render: feature {name!r} must be [b, n, c] with [b, n] = {tuple(gaussians.opacities.shape)}, "
                f"got {tuple(f.shape)}"
            )
    return torch.cat(feats, dim=-1), [f.shape[-1] for f in feats]


def _backgrounds(backgrounds, channels: Sequence[str], sizes: list[int], lead: tuple[int, ...], like: Tensor):
    """[b, v, Σc] backgrounds from a tensor of that shape or a {name: broadcastable to [b, v, c]} dict."""
    if backgrounds is None:
        return None
    if isinstance(backgrounds, Mapping):
        unknown = set(backgrounds) - set(channels)
        if unknown:
            raise ValueError(f"render: backgrounds for {sorted(unknown)} which are not rendered channels {channels}")
        parts = [
            torch.broadcast_to(backgrounds[name].to(like), (*lead, size)) if name in backgrounds
            else like.new_zeros(*lead, size)
            for name, size in zip(channels, sizes)
        ]  # fmt: skip
        return torch.cat(parts, dim=-1)
    if tuple(backgrounds.shape) != (*lead, sum(sizes)):
        expected = (*lead, sum(sizes))
        raise ValueError(f"render: backgrounds must be [b, v, c] = {expected}, got {tuple(backgrounds.shape)}")
    return backgrounds


def render(
    gaussians: Gaussians,
    cameras: Cameras,
    channels: Sequence[str] = ("rgb",),
    mode: str = "RGB+ED",
    backgrounds: Tensor | Mapping[str, Tensor] | None = None,
    settings: RasterSettings | None = None,
    **options,
) -> RenderOutput:
    """Render each batch element's Gaussians into all of its cameras at ``cameras.hw``.

    Args:
        gaussians: [b, n, ...] Gaussians; ``channels`` name the entries of ``gaussians.features`` to render.
        cameras: [b, v, ...] cameras.
        channels: feature names, concatenated, composited in one pass and split back by name.
        mode: "RGB" (features only), "RGB+D" / "RGB+ED" (features + accumulated / expected depth),
            "D" / "ED" (depth only: ``channels`` are ignored and ``features`` is empty).
        backgrounds: [b, v, Σc] tensor, or {name: tensor broadcastable to [b, v, c]} (missing names: 0).
        settings: the rasterizer options (:class:`~unisplat.render.settings.RasterSettings`).
        **options: single ``RasterSettings`` fields overriding ``settings`` (as ``rasterize`` takes them).

    Returns:
        RenderOutput with features {name: [b, v, c, h, w]}, depth [b, v, 1, h, w] (None without depth)
        and alpha [b, v, 1, h, w].
    """
    lead = tuple(cameras.viewmats.shape[:-2])
    if tuple(gaussians.means.shape[:-2]) != lead[:-1]:
        raise ValueError(
            f"render: Gaussians batch {tuple(gaussians.means.shape[:-2])} does not match cameras batch {lead[:-1]}"
        )
    with_features = mode in ("RGB", "RGB+D", "RGB+ED")
    if with_features:
        colors, sizes = _feature_colors(gaussians, channels)
        bg = _backgrounds(backgrounds, channels, sizes, lead, colors)
    else:  # rasterize composites depth only; a placeholder channel satisfies its colour argument
        colors, sizes, bg, channels = gaussians.means.new_zeros(*gaussians.opacities.shape, 1), [], None, ()
    height, width = cameras.hw
    out, alpha, _ = rasterize(
        gaussians.means, gaussians.quats, gaussians.scales, gaussians.opacities, colors,
        cameras.viewmats, cameras.Ks, width, height, backgrounds=bg, render_mode=mode, settings=settings,
        **options,
    )  # fmt: skip
    out, alpha = out.movedim(-1, -3), alpha.movedim(-1, -3)  # channels first
    depth = out[..., -1:, :, :] if mode != "RGB" else None
    features = dict(zip(channels, out[..., : sum(sizes), :, :].split(sizes, dim=-3))) if with_features else {}
    return RenderOutput(features=features, depth=depth, alpha=alpha)
