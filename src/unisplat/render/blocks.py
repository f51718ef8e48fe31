"""Per-block splatting math on padded lists, laid out [T tiles, P = S×S pixels, Kb Gaussians] (K innermost).

A block holds, per list entry, the packed parameters (μx − ox, μy − oy, a, b, c, o) [T, Kb, 6] with (ox, oy)
the tile's top-left corner and (a, b, c) the conic; padding entries have o = 0, so their α is 0. Pixels are
P = row·S + column. Masks are applied with threshold/relu/sign arithmetic: boolean tensors are several times
slower on CPU.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

ALPHA_MIN = 1.0 / 255.0
ALPHA_MAX = 0.999
T_MIN = 1e-4
_HUGE = 1e38
# −σ is clamped here before exp: o·e^−30 < 1/255 for any o ≤ 1, so the clamp never changes α, and it keeps
# exp off its slow underflow path and its results off denormals (each 10–20× slower on x86 CPUs)
_NEG_SIGMA_FLOOR = -30.0


def _below(value: float, dtype: torch.dtype) -> float:
    """The largest ``dtype`` number below ``value``: ``x > _below(v)`` is ``x >= v``."""
    v = torch.tensor(value, dtype=dtype)
    return float(torch.nextafter(v, v.new_tensor(-1.0)))


def alpha(params: Tensor, tile_size: int) -> tuple[Tensor, bool]:
    """α = min(0.999, o·exp(−σ)) [T, P, Kb], 0 where σ < 0 or α < 1/255 (gsplat 1.5.3).

    σ < 0 is detected as exp(−σ) > 1. Also returns whether any entry can be clamped (only Gaussians with
    o ≥ 0.999 can, since σ ≥ 0).
    """
    t, k = params.shape[:2]
    p = params.transpose(1, 2).unsqueeze(2)  # [T, 6, 1, Kb]
    centres = (torch.arange(tile_size, device=params.device, dtype=params.dtype) + 0.5)[:, None]
    dx, dy = p[:, 0] - centres, p[:, 1] - centres  # [T, S, Kb] per pixel column / row
    neg_half_x = (p[:, 2] * dx).mul_(dx).mul_(-0.5)
    neg_half_y = (p[:, 4] * dy).mul_(dy).mul_(-0.5)
    neg_bx = (p[:, 3] * dx).neg_()
    neg_sigma = torch.add(neg_half_y.unsqueeze(2), neg_half_x.unsqueeze(1))  # [T, S(row), S(col), Kb]
    neg_sigma = neg_sigma.addcmul_(dy.unsqueeze(2), neg_bx.unsqueeze(1)).view(t, tile_size * tile_size, k)
    neg_sigma.sub_(F.relu(neg_sigma), alpha=_HUGE)  # σ < 0 → −huge, so α falls below 1/255 → 0
    neg_sigma.clamp_(min=_NEG_SIGMA_FLOOR)
    out = neg_sigma.exp_().mul_(p[:, 5])
    F.threshold_(out, _below(ALPHA_MIN, out.dtype), 0.0)
    clamps = bool((params[..., 5] >= ALPHA_MAX).any())
    if clamps:
        out.clamp_(max=ALPHA_MAX)
    return out, clamps


def transmittance(a: Tensor, t_start: Tensor) -> Tensor:
    """buf [T, P, Kb+1]: buf[..., k] = T before entry k, buf[..., 0] = t_start (sequential products)."""
    buf = torch.empty(*a.shape[:2], a.shape[2] + 1, dtype=a.dtype, device=a.device)
    buf[..., 0] = t_start
    torch.sub(1.0, a, out=buf[..., 1:])
    return buf.cumprod_(dim=-1)


def stops_in_block(buf: Tensor) -> bool:
    """Whether any pixel reaches T ≤ 1e-4 here (T only falls, so the last column tells)."""
    return bool(buf[..., -1].min() <= T_MIN)


def included(buf: Tensor) -> Tensor:
    """[T, P, Kb] 1 where entry k keeps its pixel's T above 1e-4 (so it is composited), else 0."""
    return torch.sign(F.threshold(buf[..., 1:], T_MIN, 0.0))


def moment_basis(tile_size: int, dtype: torch.dtype, device: torch.device) -> Tensor:
    """[6, P] pixel monomials (1, u, v, u², v², uv) of the pixel centres about the tile centre."""
    centres = torch.arange(tile_size, device=device, dtype=dtype) + 0.5 - tile_size / 2
    v, u = torch.meshgrid(centres, centres, indexing="ij")
    u, v = u.reshape(-1), v.reshape(-1)
    return torch.stack([torch.ones_like(u), u, v, u * u, v * v, u * v])


def param_grads(params: Tensor, d_sigma: Tensor, basis: Tensor, tile_size: int) -> Tensor:
    """∂L/∂(μx, μy, a, b, c, o) [T, Kb, 6] from ∂L/∂σ per pixel [T, P, Kb]; ∂L/∂o = −Σ ∂L/∂σ / o.

    σ = ½a·dx² + b·dx·dy + ½c·dy², dx = μx − px: its gradients are moments of ∂L/∂σ over the pixels,
    taken as one matmul against ``basis`` (coordinates about the tile centre keep them well conditioned).
    """
    q0, qu, qv, quu, qvv, quv = torch.matmul(basis, d_sigma).unbind(1)  # each [T, Kb]
    mx, my = params[..., 0] - tile_size / 2, params[..., 1] - tile_size / 2
    a, b, c, o = params[..., 2], params[..., 3], params[..., 4], params[..., 5]
    sx, sy = mx * q0 - qu, my * q0 - qv  # Σ ∂σ·dx, Σ ∂σ·dy
    sxx = (mx * q0 - 2 * qu) * mx + quu
    syy = (my * q0 - 2 * qv) * my + qvv
    sxy = mx * my * q0 - mx * qv - my * qu + quv
    safe_o = torch.where(o > 0, o, 1.0)
    return torch.stack([a * sx + b * sy, b * sx + c * sy, 0.5 * sxx, sxy, 0.5 * syy, -q0 / safe_o], dim=-1)


def block_backward(params, cols, g_acc, t_start, r, s_after, tile_size, basis, saved=None, geometry=True):
    """One block's backward; return (∂L/∂params [T,Kb,6], ∂L/∂cols [T,Kb,D], Σ_block w·g [T,P]).

    ``saved``: the forward's (α, clamps, transmittance buffer) of this block, or None to recompute them.
    ``geometry=False``: only ∂L/∂cols is wanted (None, ∂L/∂cols, None), e.g. when only the colours carry a
    gradient; the weights w are all it needs.

    With g_i = ∂L/∂out · c_i and S_i = Σ_{j>i} w_j g_j (this block and later ones, ``s_after``):
    ∂L/∂α_i = T_i g_i − (S_i + r)/(1 − α_i), r = ∂L/∂T_final · T_final; ∂L/∂σ = −∂L/∂α · α where α
    is neither clamped at 0.999 nor skipped, and 0 after the pixel's stop.
    """
    if saved is None:
        a, clamps = alpha(params, tile_size)
        buf = transmittance(a, t_start)
    else:
        a, clamps, buf = saved  # read only here: a second backward (retain_graph) finds them unchanged
    t_excl = buf[..., :-1]
    weights = a * t_excl
    stops = stops_in_block(buf)
    keep = included(buf) if stops else None
    if keep is not None:
        weights.mul_(keep)
    g_cols = torch.bmm(weights.transpose(1, 2), g_acc)
    if not geometry:
        return None, g_cols, None
    # −α where α has a gradient (clamped entries pass none to σ or o)
    neg_a_grad = torch.threshold(-a, -ALPHA_MAX, 0.0) if clamps else a.neg()
    if keep is not None:
        neg_a_grad.mul_(keep)
    g = torch.bmm(g_acc, cols.transpose(1, 2))  # [T, P, Kb]: ∂L/∂out · c_i
    suffix = torch.cumsum(weights.mul_(g), dim=-1)  # inclusive prefix sums of w·g
    block_total = suffix[..., -1].clone()
    neg_s = suffix.sub_((block_total + s_after + r).unsqueeze(-1))  # −(S_i + r)
    d_alpha = g.mul_(t_excl).addcdiv_(neg_s, torch.sub(1.0, a))
    return param_grads(params, d_alpha.mul_(neg_a_grad), basis, tile_size), g_cols, block_total
