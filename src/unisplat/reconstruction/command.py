"""``unisplat reconstruct IMAGES_OR_DIR --checkpoint CKPT --out DIR``: photos in, standard 3-D files out."""

from __future__ import annotations

import argparse
import time
from typing import Sequence

DEFAULT_VIEWS = 8  # the paper trains on 2–8 context views


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="unisplat reconstruct",
        description="Reconstruct a scene from your own photos (no cameras needed: the model predicts them) and write "
        "gaussians.ply (3DGS layout), semantics.npy, a COLMAP text model (sparse/0), a nerfstudio transforms.json, "
        "depth/*.npy with PNG previews and recording.rrd into --out.",
    )
    p.add_argument("images", nargs="+", help="one folder (its .jpg/.jpeg/.png files, by name) or image files")
    p.add_argument("--checkpoint", required=True, help="a UniSplat checkpoint (.ckpt of `unisplat fit`)")
    p.add_argument("--out", required=True, help="output folder (created)")
    p.add_argument(
        "--views", type=int, default=DEFAULT_VIEWS,
        help=f"use at most K images, picked evenly from first to last (default {DEFAULT_VIEWS}; the paper trains on 2-8)",
    )  # fmt: skip
    p.add_argument("--device", default="cpu", help="torch device: cpu, cuda, cuda:1 ... (default cpu)")
    p.add_argument("--query", nargs="+", default=[], metavar="TEXT", help="texts scored per Gaussian and per pixel (quote multi-word texts; give --query after the images)")
    p.add_argument("--sh-degree", type=int, default=3, choices=(0, 1, 2, 3),
                   help="SH degree of the .ply (higher bands are zeros; 0 omits them; default 3 as the original loader)")  # fmt: skip
    p.add_argument("--gaussians", default="app", choices=("app", "sem", "anchor", "geo"),
                   help="which Gaussian set to export: G_app (default), G_sem, G_anchor or G_geo")  # fmt: skip
    p.add_argument("--text-encoder", default=None,
                   help="text encoder of the checkpoint's semantic teacher (default: builtin at the model's width)")  # fmt: skip
    p.add_argument("--no-recording", action="store_true", help="do not write recording.rrd")
    return p


def main(argv: Sequence[str]) -> None:
    args = build_parser().parse_args(list(argv))
    if args.views < 2:
        raise SystemExit(f"unisplat reconstruct: --views must be >= 2, got {args.views}")
    from unisplat.reconstruction.model import load_model

    source = args.images[0] if len(args.images) == 1 else args.images
    t0 = time.perf_counter()
    try:
        model = load_model(args.checkpoint, device=args.device, text_encoder=args.text_encoder)
        t1 = time.perf_counter()
        inputs = model.prepare(source, max_views=args.views)
        print(inputs.selection_summary(), flush=True)
        t2 = time.perf_counter()
        rec = model.reconstruct(inputs, queries=args.query, gaussians=args.gaussians)
        t3 = time.perf_counter()
        paths = rec.save(args.out, sh_degree=args.sh_degree, recording=not args.no_recording)
    except (FileNotFoundError, ValueError) as e:
        raise SystemExit(f"unisplat reconstruct: {e}") from None
    t4 = time.perf_counter()
    n = int(rec.gaussians.means.shape[1])
    h, w = inputs.model_hw
    lines = [
        f"model input : {len(inputs.views)} views at {h}x{w}; cameras exported at each photo's own resolution",
        f"gaussians   : {n} (G_{args.gaussians}) -> {paths['gaussians']}",
        f"cameras     : {paths['colmap']} (COLMAP text), {paths['transforms']} (nerfstudio)",
        f"depth       : {paths['depth']}/*.npy + .png",
    ]
    if "semantics" in paths:
        lines.append(f"semantics   : {paths['semantics']}")
    if rec.queries:
        lines.append(f"queries     : {paths['queries']} ({rec.text_encoder})")
    if "recording" in paths:
        lines.append(f"recording   : {paths['recording']}   (view with: rerun {paths['recording']})")
    lines.append(f"seconds     : load {t1 - t0:.2f}, preprocess {t2 - t1:.2f}, forward {t3 - t2:.2f}, export {t4 - t3:.2f}")
    print("\n".join(lines), flush=True)


__all__ = ["build_parser", "main"]
