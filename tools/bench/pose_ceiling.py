"""How far the relative pose can go from what the tiny configuration gives its camera heads (issue 23): read-outs of
the cross-view flow descriptor and a geometric solver on its matches, next to the identity pose and a checkpoint's
C_final. Every row is the rotation error of view 1 relative to view 0 (degrees, mean and median) on the split's
evaluation index.

    OMP_NUM_THREADS=2 .venv/bin/python tools/bench/pose_ceiling.py \
        --checkpoint runs/pretrain_tiny/version_0/checkpoints/last.ckpt
    .venv/bin/python tools/bench/pose_ceiling.py --epochs 1 --scenes 8        # no checkpoint: the model-free rows

=============================  ==========================================================================
row                            relative rotation from
=============================  ==========================================================================
identity                       nothing: the zero rotation (the trivial baseline of ``unisplat verdict``)
C_final                        the checkpoint's final camera head (``--checkpoint``)
flow read-out, ridge           a linear map from the descriptor ViewFlowTokens feeds the camera heads (per
                               patch: displacement to the soft match in view 0 and its probability) to
                               the axis-angle rotation, fitted by ridge regression on ``--epochs`` passes
                               over the train split's random context pairs (the training sampler); λ is
                               picked on a held-out fifth of those pairs, never on the scored split
matches + true depth           the descriptor's matches lifted to 3-D with the true depth of both views,
                               then a RANSAC Procrustes (Umeyama similarity, 3-point samples)
matches + model depth          the same matches lifted with the checkpoint's rendered depth (G_app's
                               expected depth at C_final's intrinsics)
=============================  ==========================================================================

The read-out row bounds what a camera head can take from the flow tokens with the data of a short run (the network
is not linear, but it sees the same numbers and fewer pairs); the true-depth row shows how much of the pose the
matches hold when the depth is right, the model-depth row what they hold with the depth the model predicts.
Writes ``pose_ceiling.json`` and ``pose_ceiling.md`` under ``--out`` (atomically).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import kornia
import lightning as L
import torch
import torch.nn.functional as F
from jaxtyping import Bool, Float
from torch import Tensor

from unisplat.data.datamodule import MultiViewDataModule
from unisplat.files import write_text_atomic
from unisplat.geometry.camera import unproject_pixels
from unisplat.geometry.rotation import so3_exp
from unisplat.metrics.pose import pose_errors, relative_pose
from unisplat.models.heads.view_flow import patch_centres, view_flow
from unisplat.tasks.baselines import eval_datamodule

ROOT = Path(__file__).resolve().parents[2]
RIDGE_LAMBDAS = (1.0, 10.0, 100.0, 1000.0, 10000.0)
FLOW_TEMPERATURE = 0.02  # ViewFlowTokens' default, as configs/pretrain/tiny.yaml uses it


def descriptor(images: Float[Tensor, "b 2 3 h w"], temperature: float = FLOW_TEMPERATURE) -> Float[Tensor, "b d"]:
    """View 1's flow descriptor, the numbers ViewFlowTokens projects: per patch (dx, dy, match probability)."""
    displacement, confidence = view_flow(images, temperature)
    return torch.cat([displacement[:, 1], confidence[:, 1, :, None]], dim=-1).flatten(1)


def relative_rotation(viewmats: Float[Tensor, "b 2 4 4"]) -> Float[Tensor, "b 3 3"]:
    """R of T₀→₁ = w2c₁ · w2c₀⁻¹."""
    return relative_pose(viewmats.double())[:, :3, :3]


def rotation_errors(R_pred: Float[Tensor, "n 3 3"], R_gt: Float[Tensor, "n 3 3"]) -> Float[Tensor, "n"]:
    """Geodesic rotation errors in degrees (the verdict's metric)."""
    t = R_pred.new_zeros(R_pred.shape[0], 3)
    return pose_errors(R_pred.double(), t.double(), R_gt.double(), t.double())[0]


def _design(x: Float[Tensor, "n d"], mu: Tensor, sd: Tensor) -> Float[Tensor, "n d1"]:
    """Standardised features plus an intercept column."""
    return torch.cat([(x - mu) / sd, x.new_ones(x.shape[0], 1)], dim=1)


def fit_ridge(
    x: Float[Tensor, "n d"], y: Float[Tensor, "n k"], lambdas: tuple[float, ...] = RIDGE_LAMBDAS, holdout: float = 0.2
) -> tuple[Tensor, Tensor, Tensor, float]:
    """Ridge regression y ≈ ((x − μ)/σ)·W + b: λ chosen by the squared error on the last ``holdout`` fraction of the
    rows, then refitted on all of them. Returns (μ, σ, [W; b], λ) for :func:`ridge_predict`."""
    n = x.shape[0]
    n_fit = int(round(n * (1 - holdout)))
    if n_fit < 2 or n_fit >= n:
        raise ValueError(f"fit_ridge: need at least 2 fitting and 1 held-out row, got {n} rows (holdout {holdout})")
    x, y = x.double(), y.double()

    def solve(xs: Tensor, ys: Tensor, lam: float) -> tuple[Tensor, Tensor, Tensor, float]:
        mu, sd = xs.mean(0), xs.std(0).clamp_min(1e-6)
        a = _design(xs, mu, sd)
        reg = lam * torch.eye(a.shape[1], dtype=a.dtype)
        reg[-1, -1] = 0.0  # the intercept is not shrunk
        return mu, sd, torch.linalg.solve(a.T @ a + reg, a.T @ ys), lam

    held = {lam: (ridge_predict(solve(x[:n_fit], y[:n_fit], lam), x[n_fit:]) - y[n_fit:]).square().sum(1).mean().item()
            for lam in lambdas}  # fmt: skip
    return solve(x, y, min(held, key=held.get))


def ridge_predict(model: tuple[Tensor, Tensor, Tensor, float], x: Float[Tensor, "n d"]) -> Float[Tensor, "n k"]:
    """The fitted map of :func:`fit_ridge` applied to ``x``."""
    mu, sd, w, _ = model
    return _design(x.double(), mu, sd) @ w


def umeyama(
    src: Float[Tensor, "n 3"], dst: Float[Tensor, "n 3"], weights: Float[Tensor, "n"] | None = None
) -> tuple[Float[Tensor, "3 3"], Float[Tensor, "3"], Float[Tensor, ""]]:
    """The similarity (R, t, s) minimising Σ w‖s·R·src + t − dst‖² (Umeyama 1991; R a proper rotation)."""
    w = src.new_ones(src.shape[0]) if weights is None else weights
    w = w / w.sum()
    mu_s, mu_d = (w[:, None] * src).sum(0), (w[:, None] * dst).sum(0)
    a, b = src - mu_s, dst - mu_d
    U, D, Vt = torch.linalg.svd((w[:, None] * b).T @ a)
    sign = torch.ones(3, dtype=src.dtype, device=src.device)
    sign[2] = -1.0 if torch.det(U @ Vt) < 0 else 1.0  # flip the weakest axis rather than return a reflection
    R = U @ torch.diag(sign) @ Vt
    s = (D * sign).sum() / (w * a.square().sum(1)).sum().clamp_min(1e-12)
    return R, mu_d - s * R @ mu_s, s


def ransac_procrustes(
    src: Float[Tensor, "n 3"], dst: Float[Tensor, "n 3"], iterations: int, threshold: float, generator: torch.Generator
) -> tuple[Float[Tensor, "3 3"], Float[Tensor, "3"], Float[Tensor, ""], Bool[Tensor, "n"]]:
    """RANSAC over 3-point Umeyama fits: inliers have ‖s·R·src + t − dst‖ < ``threshold``·‖dst‖; the largest inlier
    set's refit and its inlier mask. Needs n ≥ 3."""
    n = src.shape[0]
    if n < 3:
        raise ValueError(f"ransac_procrustes: need at least 3 correspondences, got {n}")
    best = torch.zeros(n, dtype=torch.bool, device=src.device)
    scale = dst.norm(dim=1).clamp_min(1e-9)
    for _ in range(iterations):
        pick = torch.randperm(n, generator=generator)[:3].to(src.device)
        R, t, s = umeyama(src[pick], dst[pick])
        inliers = (s * src @ R.T + t - dst).norm(dim=1) < threshold * scale
        if inliers.sum() > best.sum():
            best = inliers
    if best.sum() < 3:
        best = torch.ones(n, dtype=torch.bool, device=src.device)
    R, t, s = umeyama(src[best], dst[best])
    return R, t, s, best


def descriptor_matches(images: Float[Tensor, "b 2 3 h w"]) -> tuple[Float[Tensor, "b n 2"], Float[Tensor, "b n 2"]]:
    """The descriptor's matches in pixels: view 1's patch centres and their soft matches in view 0."""
    b, _, _, h, w = images.shape
    displacement, _ = view_flow(images, FLOW_TEMPERATURE)
    centres = patch_centres((h, w), images.device)  # [n, 2] normalised
    to_px = centres.new_tensor([w / 2, h / 2])
    return ((centres + displacement[:, 1] + 1) * to_px), ((centres + 1) * to_px).expand(b, -1, -1)


def fine_matches(
    images: Float[Tensor, "b 2 3 h w"], side: int = 12, stride: int = 2, blur: int = 3
) -> tuple[Float[Tensor, "b n 2"], Float[Tensor, "b n 2"]]:
    """Finer matches than the descriptor's, for comparison: ``side``-pixel patches every ``stride`` pixels of the
    ``blur``-pixel box-filtered views, zero-mean / unit-norm, each view-1 patch matched to its most similar view-0
    patch (argmax of the cosine similarity). Returns (view-0 pixels, view-1 pixels)."""
    b, _, _, h, w = images.shape
    x = F.avg_pool2d(images.reshape(b * 2, 3, h, w).float(), blur, stride=1, padding=blur // 2, count_include_pad=False)
    patches = F.unfold(x, side, stride=stride).transpose(1, 2)
    patches = F.normalize(patches - patches.mean(-1, keepdim=True), dim=-1, eps=1e-6)
    patches = patches.reshape(b, 2, -1, patches.shape[-1])
    best = torch.einsum("bnd,bmd->bnm", patches[:, 1], patches[:, 0]).argmax(dim=-1)  # [b, n] view-0 patch index
    rows, cols = (h - side) // stride + 1, (w - side) // stride + 1
    ys, xs = torch.meshgrid(torch.arange(rows) * stride + side / 2, torch.arange(cols) * stride + side / 2,
                            indexing="ij")  # fmt: skip
    centres = torch.stack([xs, ys], dim=-1).reshape(-1, 2).to(images)
    return centres[best], centres.expand(b, -1, -1)


def lifted_matches(
    px0: Float[Tensor, "b n 2"],
    px1: Float[Tensor, "b n 2"],
    depth: Float[Tensor, "b 2 h w"],
    Ks: Float[Tensor, "b 2 3 3"],
) -> tuple[Float[Tensor, "b n 3"], Float[Tensor, "b n 3"]]:
    """Matched pixels (view 0, view 1) as 3-D pairs, each unprojected in its own camera frame at the depth sampled
    there (bilinear; pixel centres at +0.5)."""
    h, w = depth.shape[-2:]

    def lift(view: int, px: Tensor) -> Tensor:
        grid = (px.double() / px.new_tensor([w / 2, h / 2]).double() - 1)[:, None]  # normalised, align_corners=False
        z = F.grid_sample(depth[:, view, None].double(), grid, align_corners=False)[:, 0, 0]
        return unproject_pixels(px.double(), z, Ks[:, view].double(), None)

    return lift(0, px0), lift(1, px1)


def procrustes_rotations(
    matches: tuple[Tensor, Tensor], depth: Tensor, Ks: Tensor, iterations: int, threshold: float,
    generator: torch.Generator,
) -> Float[Tensor, "b 3 3"]:
    """R of T₀→₁ from :func:`lifted_matches` and :func:`ransac_procrustes` (view-1 points ≈ s·R·view-0 points + t)."""
    p0, p1 = lifted_matches(*matches, depth, Ks)
    return torch.stack([ransac_procrustes(p0[i], p1[i], iterations, threshold, generator)[0] for i in range(len(p0))])


def train_pairs(data_root: Path, epochs: int, batch: int, image_size: list[int] | None) -> tuple[Tensor, Tensor]:
    """Descriptors and axis-angle relative rotations of ``epochs`` passes over the train split's random context
    pairs (the pretraining sampler)."""
    dm = MultiViewDataModule(root=str(data_root), batch_size=batch, n_context=2, n_target=1,
                             image_size=tuple(image_size) if image_size else None)  # fmt: skip
    dm.setup("fit")
    xs, ys = [], []
    for _ in range(epochs):
        for full in dm.train_dataloader():
            ctx = full.context()
            xs.append(descriptor(ctx.images))
            R = relative_rotation(ctx.cameras.viewmats).float()
            ys.append(kornia.geometry.conversions.rotation_matrix_to_axis_angle(R))
    if not xs:
        raise ValueError(f"pose_ceiling: the train split of {data_root} served no batch")
    return torch.cat(xs), torch.cat(ys)


def ceilings(
    data_root: Path, split: str, scenes: int | None, epochs: int, batch: int, iterations: int, threshold: float,
    checkpoint: str | None = None, out: Path | None = None, seed: int = 0,
) -> dict:
    """Every row's rotation errors (mean, median over the scored pairs) on ``split``'s evaluation index."""
    L.seed_everything(seed, verbose=False)
    generator = torch.Generator().manual_seed(seed)
    model = None
    if checkpoint is not None:
        from unisplat.models.unisplat import load_unisplat

        model = load_unisplat(checkpoint).eval()
    image_size = list(model.image_size) if model is not None else None
    x_train, y_train = train_pairs(data_root, epochs, batch, image_size)
    ridge = fit_ridge(x_train, y_train)
    dm = eval_datamodule(data_root, split, image_size, batch, scenes, out)
    dm.setup("test")
    rows: dict[str, list[Tensor]] = {}

    def add(name: str, R_pred: Tensor, R_gt: Tensor) -> None:
        rows.setdefault(name, []).append(rotation_errors(R_pred, R_gt))

    for full in dm.test_dataloader():
        ctx = full.context()
        if ctx.images.shape[1] != 2 or ctx.depth is None:
            raise ValueError(f"pose_ceiling: the {split} split of {data_root} must give 2 context views with depth")
        R_gt = relative_rotation(ctx.cameras.viewmats)
        add("identity", torch.eye(3, dtype=R_gt.dtype).expand_as(R_gt), R_gt)
        add("flow read-out, ridge", so3_exp(ridge_predict(ridge, descriptor(ctx.images))), R_gt)
        matches = {"descriptor": descriptor_matches(ctx.images), "fine": fine_matches(ctx.images)}
        for kind, found in matches.items():
            R = procrustes_rotations(found, ctx.depth, ctx.cameras.Ks, iterations, threshold, generator)
            add(f"{kind} matches + true depth", R, R_gt)
        if model is not None:
            with torch.no_grad():
                output = model(ctx.images)
            add("C_final", relative_rotation(output.cameras_final.viewmats), R_gt)
            for kind, found in matches.items():
                R = procrustes_rotations(found, output.render_depth[:, :, 0], output.cameras_final.Ks, iterations,
                                         threshold, generator)  # fmt: skip
                add(f"{kind} matches + model depth", R, R_gt)
    summary = {}
    for name, values in rows.items():
        errors = torch.cat(values)
        summary[name] = {"mean": float(errors.mean()), "median": float(errors.median()), "pairs": int(errors.numel())}
    return {
        "split": split, "checkpoint": checkpoint, "train_pairs": int(x_train.shape[0]), "epochs": epochs,
        "ridge_lambda": ridge[3], "ransac": {"iterations": iterations, "threshold": threshold}, "seed": seed,
        "rotation_error_deg": summary,
    }  # fmt: skip


def format_markdown(result: dict) -> str:
    rows = result["rotation_error_deg"]
    identity = rows["identity"]
    lines = [
        f"## Relative-rotation ceilings ({result['split']} split, {identity['pairs']} pairs; read-out fitted on "
        f"{result['train_pairs']} train pairs, λ = {result['ridge_lambda']:g})",
        "",
        "| row | mean (°) | median (°) | mean / identity's | median / identity's |",
        "|---|---|---|---|---|",
    ]
    for name, r in rows.items():
        ratios = [r[k] / max(identity[k], 1e-9) for k in ("mean", "median")]
        lines.append(f"| {name} | {r['mean']:.1f} | {r['median']:.1f} | {ratios[0]:.2f} | {ratios[1]:.2f} |")
    lines += ["", f"checkpoint: {result['checkpoint']}; RANSAC {result['ransac']['iterations']} iterations, inlier "
              f"threshold {result['ransac']['threshold']} × the point's distance"]  # fmt: skip
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--checkpoint", default=None, help="a PretrainTask checkpoint: adds C_final and the model-depth rows")
    p.add_argument("--data-root", type=Path, default=ROOT / "data" / "synth", help="the synthetic set (shards + index)")
    p.add_argument("--split", default="val", help="split whose evaluation index gives the scored pairs (default val)")
    p.add_argument("--scenes", type=int, default=None, help="the first N scenes of the index (default all)")
    p.add_argument("--epochs", type=int, default=3, help="passes over the train split for the read-out")
    p.add_argument("--batch", type=int, default=8, help="scenes per batch")
    p.add_argument("--iterations", type=int, default=300, help="RANSAC iterations per pair")
    p.add_argument("--threshold", type=float, default=0.1, help="RANSAC inlier distance, relative to the point's")
    p.add_argument("--seed", type=int, default=0, help="seeds the train sampler and RANSAC")
    p.add_argument("--out", type=Path, default=ROOT / "runs" / "pose_ceiling", help="output folder")
    args = p.parse_args(argv)
    if args.epochs < 1 or args.batch < 1 or args.iterations < 1 or not args.threshold > 0:
        p.error(f"--epochs, --batch and --iterations must be >= 1 and --threshold > 0; got {args.epochs}, "
                f"{args.batch}, {args.iterations}, {args.threshold}")  # fmt: skip
    start = time.perf_counter()
    index_out = args.out / "index" if args.scenes else None
    result = ceilings(args.data_root, args.split, args.scenes, args.epochs, args.batch, args.iterations,
                      args.threshold, args.checkpoint, index_out, args.seed)  # fmt: skip
    result["seconds"] = round(time.perf_counter() - start, 1)
    text = format_markdown(result)
    write_text_atomic(args.out / "pose_ceiling.json", json.dumps(result, indent=2) + "\n")
    write_text_atomic(args.out / "pose_ceiling.md", text)
    print(text + f"\n(in {result['seconds']} s; {args.out / 'pose_ceiling.md'})")
    return result


if __name__ == "__main__":
    main(sys.argv[1:])
