"""Brute-force reference splatting for the renderer tests: one camera, every pixel against every Gaussian.

Written independently of ``unisplat.render`` from the gsplat 1.5.3 rules, with plain autograd ops: no
tiles, no chunking, a Python loop over Gaussians in depth order, per-pixel transmittance and early stop.
"""

from __future__ import annotations

import torch
from torch import Tensor


def _rotation(q: Tensor) -> Tensor:
    """(w² − |v|²) I + 2 v vᵀ + 2 w [v]×, for unit wxyz quaternions (zero → identity)."""
    n = q.norm(dim=-1, keepdim=True)
    q = q / n.clamp_min(1e-12)
    w, v = q[..., :1], q[..., 1:]
    eye = torch.eye(3, dtype=q.dtype).expand(*q.shape[:-1], 3, 3)
    vx = torch.zeros(*q.shape[:-1], 3, 3, dtype=q.dtype)
    vx = vx + torch.tensor([[0, 0, 0], [0, 0, -1], [0, 1, 0]], dtype=q.dtype) * v[..., 0, None, None]
    vx = vx + torch.tensor([[0, 0, 1], [0, 0, 0], [-1, 0, 0]], dtype=q.dtype) * v[..., 1, None, None]
    vx = vx + torch.tensor([[0, -1, 0], [1, 0, 0], [0, 0, 0]], dtype=q.dtype) * v[..., 2, None, None]
    r = (w * w - (v * v).sum(-1, keepdim=True))[..., None] * eye + 2 * v[..., :, None] * v[..., None, :]
    r = r + 2 * w[..., None] * vx
    zero = (n[..., 0] == 0)[..., None, None]
    return torch.where(zero, eye, r)


def reference_project(means, quats, scales, viewmat, K, width, height, near, far, eps2d):
    """Per-Gaussian (mean2d [N,2], conic [N,3], depth [N], visible [N], compensation [N]) for one camera."""
    rot = _rotation(quats)
    sigma3 = rot @ torch.diag_embed(scales**2) @ rot.transpose(-1, -2)
    w, t = viewmat[:3, :3], viewmat[:3, 3]
    pc = means @ w.T + t
    cov_c = w @ sigma3 @ w.T
    x, y, z = pc.unbind(-1)
    visible = (z >= near) & (z <= far)
    z = torch.where(visible, z, torch.ones_like(z))
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    # Jacobian with x/z, y/z clamped to the image bounds plus 30 % of the half field of view
    ux = torch.clamp(x / z, -(cx / fx + 0.3 * 0.5 * width / fx), (width - cx) / fx + 0.3 * 0.5 * width / fx)
    uy = torch.clamp(y / z, -(cy / fy + 0.3 * 0.5 * height / fy), (height - cy) / fy + 0.3 * 0.5 * height / fy)
    zeros = torch.zeros_like(z)
    jac = torch.stack(
        [torch.stack([fx / z, zeros, -fx * ux / z], -1), torch.stack([zeros, fy / z, -fy * uy / z], -1)], -2
    )
    cov2 = jac @ cov_c @ jac.transpose(-1, -2)
    det0 = cov2[:, 0, 0] * cov2[:, 1, 1] - cov2[:, 0, 1] * cov2[:, 1, 0]
    cov2 = cov2 + eps2d * torch.eye(2, dtype=cov2.dtype)
    det = cov2[:, 0, 0] * cov2[:, 1, 1] - cov2[:, 0, 1] * cov2[:, 1, 0]
    visible = visible & (det > 0)
    det = torch.where(visible, det, torch.ones_like(det))
    ratio = det0 / det
    comp = torch.where(ratio > 0, torch.sqrt(torch.where(ratio > 0, ratio, torch.ones_like(ratio))), zeros)
    conic = torch.stack([cov2[:, 1, 1] / det, -cov2[:, 0, 1] / det, cov2[:, 0, 0] / det], -1)
    mean2d = torch.stack([fx * x / z + cx, fy * y / z + cy], -1)
    return mean2d, conic, pc[:, 2], visible, comp


def reference_render(
    means, quats, scales, opacities, colors, viewmat, K, width, height, *, near=0.01, far=1e10, eps2d=0.3,
    background=None, antialiased=False, mode="RGB", with_stops=False,
):
    """Render one camera: ([H, W, X], [H, W, 1]) with gsplat's render-mode conventions (+ [H, W] stop mask)."""
    mean2d, conic, depth, visible, comp = reference_project(
        means, quats, scales, viewmat, K, width, height, near, far, eps2d
    )
    opac = opacities * comp if antialiased else opacities
    if mode in ("D", "ED"):
        feats, background = depth[:, None], None
    elif mode in ("RGB+D", "RGB+ED"):
        feats = torch.cat([colors, depth[:, None]], -1)
        if background is not None:
            background = torch.cat([background, background.new_zeros(1)])
    else:
        feats = colors
    ys, xs = torch.meshgrid(torch.arange(height), torch.arange(width), indexing="ij")
    px, py = xs.reshape(-1).to(means.dtype) + 0.5, ys.reshape(-1).to(means.dtype) + 0.5
    trans = torch.ones(px.shape, dtype=means.dtype)
    out = torch.zeros(px.shape[0], feats.shape[-1], dtype=means.dtype)
    done = torch.zeros(px.shape, dtype=torch.bool)
    for i in torch.argsort(depth.detach(), stable=True).tolist():
        if not bool(visible[i]):
            continue
        dx, dy = mean2d[i, 0] - px, mean2d[i, 1] - py
        sig = 0.5 * (conic[i, 0] * dx * dx + conic[i, 2] * dy * dy) + conic[i, 1] * dx * dy
        alpha = torch.clamp(opac[i] * torch.exp(-sig), max=0.999)
        with torch.no_grad():
            skip = (sig < 0) | (alpha < 1.0 / 255.0) | done
            stop = ~skip & (trans * (1 - alpha) <= 1e-4)
            done = done | stop
            use = ~skip & ~stop
        out = out + torch.where(use, alpha * trans, torch.zeros_like(alpha))[:, None] * feats[i]
        trans = torch.where(use, trans * (1 - alpha), trans)
    if background is not None:
        out = out + trans[:, None] * background
    alpha_img = (1 - trans).reshape(height, width, 1)
    out = out.reshape(height, width, -1)
    if mode in ("ED", "RGB+ED"):
        out = torch.cat([out[..., :-1], out[..., -1:] / alpha_img.clamp(min=1e-10)], -1)
    if with_stops:
        return out, alpha_img, done.reshape(height, width)
    return out, alpha_img
