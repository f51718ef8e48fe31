"""Benchmark the torch splat renderer against a straightforward chunked-dense compositor.

    .venv/bin/python tools/bench/bench_render.py            # full table (sizes 64/128/256, N 1k/10k/50k, D 3/65)
    .venv/bin/python tools/bench/bench_render.py --quick    # a small subset
    .venv/bin/python tools/bench/bench_render.py --device cuda --out results.md

Scene (issue 3): 60° horizontal FoV, camera z ~ U(2, 10), x/z and y/z uniform over 1.15× the frustum,
log-uniform scales in [0.01, 0.08], random quaternions, opacity ~ U(0.05, 1); D = 3 renders RGB, D = 65
renders 64 feature channels + expected depth (RGB+ED). "fwd" runs with autograd enabled; "fwd+bwd" adds
the backward of a random-cotangent loss. Peak memory is the rise of the process' resident set during the
call on CPU (glibc is told to return freed blocks) and torch's peak allocation on CUDA. The baseline shares
the projection and tile binning (16 px tiles) and composites padded per-tile lists with plain autograd and
no early stop. Timings are the best of --repeats runs, the two methods interleaved; on a shared CPU they
are noisy ("max abs diff" compares the colour channels: the baseline does not stop at T ≤ 1e-4).
"""

from __future__ import annotations

import argparse
import ctypes
import math
import os
import re
import time

import torch

from unisplat.files import write_text_atomic
from unisplat.render import rasterize
from unisplat.render.projection import project_gaussians
from unisplat.render.rasterize import composited_channels
from unisplat.render.tiles import bin_gaussians


def make_scene(n: int, size: int, d: int, device: torch.device, seed: int = 0) -> dict[str, torch.Tensor]:
    """Random Gaussians in front of one square pinhole camera, distributed as the issue states."""
    g = torch.Generator().manual_seed(seed)
    half = math.tan(math.radians(30.0))
    z = 2 + 8 * torch.rand(n, generator=g)
    xy = (torch.rand(n, 2, generator=g) * 2 - 1) * 1.15 * half * z[:, None]
    lo, hi = math.log(0.01), math.log(0.08)
    focal = 0.5 * size / half
    scene = {
        "means": torch.cat([xy, z[:, None]], dim=-1),
        "quats": torch.randn(n, 4, generator=g),
        "scales": torch.exp(lo + (hi - lo) * torch.rand(n, 3, generator=g)),
        "opacities": 0.05 + 0.95 * torch.rand(n, generator=g),
        "colors": torch.rand(n, d - 1 if d == 65 else d, generator=g),
        "viewmats": torch.eye(4)[None],
        "Ks": torch.tensor([[[focal, 0, size / 2], [0, focal, size / 2], [0, 0, 1]]]),
    }
    return {k: v.to(device) for k, v in scene.items()}


def baseline_rasterize(scene, size: int, render_mode: str, tiles_per_chunk: int = 16):
    """Chunked-dense compositor: 16 px tiles, padded per-tile lists, plain autograd, no early stop."""
    proj = project_gaussians(scene["means"], scene["quats"], scene["scales"], scene["viewmats"], scene["Ks"],
                             size, size, 0.01, 1e10, 0.3)  # fmt: skip
    colors, _ = composited_channels(scene["colors"], proj.depths, None, render_mode)
    n = scene["means"].shape[0]
    binning = bin_gaussians(proj.means2d, proj.radii, proj.depths, size, size, 16)
    means2d, conics, opac = proj.means2d.reshape(n, 2), proj.conics.reshape(n, 3), scene["opacities"]
    colors = colors.reshape(n, -1)
    local = torch.arange(16, device=colors.device, dtype=colors.dtype) + 0.5
    py, px = torch.meshgrid(local, local, indexing="ij")
    px, py = px.reshape(-1), py.reshape(-1)
    acc_tiles, t_tiles = [], []
    for start in range(0, binning.num_tiles, tiles_per_chunk):
        tiles = torch.arange(start, min(start + tiles_per_chunk, binning.num_tiles), device=colors.device)
        counts = binning.tile_counts[tiles]
        k = max(int(counts.max()), 1)
        valid = torch.arange(k, device=colors.device) < counts[:, None]
        pos = binning.tile_offsets[tiles, None] + torch.arange(k, device=colors.device)
        ids = binning.flat_ids[torch.where(valid, pos, 0)]
        ox = ((tiles % binning.tiles_w) * 16).to(colors.dtype)[:, None, None]
        oy = ((tiles // binning.tiles_w) * 16).to(colors.dtype)[:, None, None]
        dx = means2d[ids, 0][:, None, :] - (px[None, :, None] + ox)  # [T, P, K]
        dy = means2d[ids, 1][:, None, :] - (py[None, :, None] + oy)
        a, b, c = conics[ids].unbind(-1)
        sigma = 0.5 * (a[:, None] * dx * dx + c[:, None] * dy * dy) + b[:, None] * dx * dy
        alpha = torch.clamp(opac[ids][:, None] * torch.exp(-sigma), max=0.999)
        alpha = torch.where(valid[:, None] & (sigma >= 0) & (alpha >= 1 / 255), alpha, 0.0)
        trans = torch.cumprod(torch.cat([torch.ones_like(alpha[..., :1]), 1 - alpha], dim=-1), dim=-1)
        acc_tiles.append(torch.bmm(alpha * trans[..., :-1], colors[ids]))
        t_tiles.append(trans[..., -1])
    acc = torch.cat(acc_tiles).view(binning.tiles_h, binning.tiles_w, 16, 16, -1).permute(0, 2, 1, 3, 4)
    acc = acc.reshape(binning.tiles_h * 16, binning.tiles_w * 16, -1)[:size, :size]
    t_final = torch.cat(t_tiles).view(binning.tiles_h, binning.tiles_w, 16, 16).permute(0, 2, 1, 3)
    alphas = 1 - t_final.reshape(binning.tiles_h * 16, binning.tiles_w * 16, 1)[:size, :size]
    if render_mode == "RGB+ED":
        acc = torch.cat([acc[..., :-1], acc[..., -1:] / alphas.clamp(min=1e-10)], dim=-1)
    return acc, alphas


_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3


def _glibc_tracks_memory(tracking: bool) -> None:
    """Tracking: blocks ≥ 64 KiB are mmapped and unmapped on free, so the resident set follows live tensors.
    Otherwise: large thresholds, so freed blocks are reused without page faults (glibc's steady state)."""
    libc = ctypes.CDLL("libc.so.6")
    libc.mallopt(_M_MMAP_THRESHOLD, 1 << 16 if tracking else 1 << 25)
    libc.mallopt(_M_TRIM_THRESHOLD, 1 << 17 if tracking else 1 << 27)
    if tracking:
        libc.malloc_trim(0)  # hand back what the untracked runs left in the heap


class PeakMemory:
    """Peak memory (MB) of a block: CUDA allocator peak, or the rise of the process' peak RSS on CPU."""

    def __init__(self, device: torch.device) -> None:
        self.device = device

    @staticmethod
    def _status_mb(key: str) -> float:
        with open("/proc/self/status") as f:
            return int(re.search(rf"{key}:\s+(\d+) kB", f.read()).group(1)) / 1024

    def __enter__(self) -> "PeakMemory":
        if self.device.type == "cuda":
            torch.cuda.synchronize()
            torch.cuda.reset_peak_memory_stats()
            self.start = torch.cuda.memory_allocated() / 2**20
        else:
            _glibc_tracks_memory(True)
            with open("/proc/self/clear_refs", "w") as f:
                f.write("5")  # reset the peak resident set size
            self.start = self._status_mb("VmRSS")
        return self

    def __exit__(self, *exc) -> None:
        if self.device.type == "cuda":
            torch.cuda.synchronize()
            self.peak = torch.cuda.max_memory_allocated() / 2**20 - self.start
        else:
            self.peak = self._status_mb("VmHWM") - self.start
            _glibc_tracks_memory(False)


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize()


def _call(fn, scene, device, cotangent: torch.Tensor | None) -> None:
    """One forward with autograd enabled, and the backward of Σ out·cotangent + Σ alpha if given one."""
    inputs = {k: v.detach().requires_grad_(k != "Ks") for k, v in scene.items()}
    out, alpha = fn(inputs)
    if cotangent is not None:
        ((out * cotangent).sum() + alpha.sum()).backward()
    _sync(device)


def measure(methods: dict, scene, device, repeats: int, cotangent: torch.Tensor) -> dict[str, float]:
    """Best-of-``repeats`` milliseconds (after a warm-up) of fwd and fwd+bwd, the methods interleaved so
    they share the machine's load, then the peak memory (MB) of one more call each."""
    _glibc_tracks_memory(False)
    times: dict[str, list[float]] = {}
    for i in range(repeats + 1):
        for name, fn in methods.items():
            for backward in (False, True):
                _sync(device)
                start = time.perf_counter()
                _call(fn, scene, device, cotangent if backward else None)
                if i > 0:
                    times.setdefault(f"{name}_{'bwd' if backward else 'fwd'}", []).append(
                        (time.perf_counter() - start) * 1e3
                    )
    row = {key: min(values) for key, values in times.items()}
    for name, fn in methods.items():
        for backward in (False, True):
            with PeakMemory(device) as mem:
                _call(fn, scene, device, cotangent if backward else None)
            row[f"{name}_{'bwd' if backward else 'fwd'}_mem"] = mem.peak
    return row


def run_case(size: int, n: int, d: int, device: torch.device, repeats: int) -> dict:
    scene = make_scene(n, size, d, device)
    mode = "RGB+ED" if d == 65 else "RGB"
    names = ("means", "quats", "scales", "opacities", "colors", "viewmats", "Ks")
    methods = {
        "ours": lambda s: tuple(x[0] for x in rasterize(*(s[k] for k in names), size, size, render_mode=mode)[:2]),
        "baseline": lambda s: baseline_rasterize(s, size, mode),
    }
    with torch.no_grad():
        outputs = {name: fn(scene) for name, fn in methods.items()}
    g = torch.Generator(device=device).manual_seed(0)
    cotangent = torch.randn(outputs["ours"][0].shape, generator=g, device=device)
    row = {"size": size, "n": n, "d": d} | measure(methods, scene, device, repeats, cotangent)
    channels = d - 1 if d == 65 else d
    row["max_diff"] = float((outputs["ours"][0][..., :channels] - outputs["baseline"][0][..., :channels]).abs().max())
    return row


def format_table(rows: list[dict], device: str, threads: int) -> str:
    lines = [
        f"Device: {device}, torch threads: {threads}. Times in ms (best of the runs), memory = peak MB of the call.",
        "",
        "| size | N | D | ours fwd | ours fwd+bwd | ours peak MB | baseline fwd | baseline fwd+bwd | baseline peak MB"
        " | speed-up fwd+bwd | memory ratio | max abs diff |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['size']}² | {r['n'] // 1000}k | {r['d']} | {r['ours_fwd']:.0f} | {r['ours_bwd']:.0f} "
            f"| {r['ours_bwd_mem']:.0f} | {r['baseline_fwd']:.0f} | {r['baseline_bwd']:.0f} "
            f"| {r['baseline_bwd_mem']:.0f} "
            f"| {r['baseline_bwd'] / r['ours_bwd']:.1f}× | {r['baseline_bwd_mem'] / max(r['ours_bwd_mem'], 1):.1f}× "
            f"| {r['max_diff']:.1e} |"
        )
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="a small subset: 64² and 128², N 1k and 10k")
    parser.add_argument("--device", default="cpu", help="cpu or cuda")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's)")
    parser.add_argument("--repeats", type=int, default=3, help="timed runs per case (after one warm-up)")
    parser.add_argument("--out", default=None, help="also write the Markdown table to this file")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    sizes, counts = ((64, 128), (1000, 10000)) if args.quick else ((64, 128, 256), (1000, 10000, 50000))
    rows = []
    for size in sizes:
        for n in counts:
            for d in (3, 65):
                rows.append(run_case(size, n, d, device, 1 if args.quick else args.repeats))
                print(f"done {size}² N={n} D={d}", flush=True)
    name = torch.cuda.get_device_name(device) if device.type == "cuda" else f"CPU ({os.cpu_count()} cores)"
    table = format_table(rows, name, torch.get_num_threads())
    print(table)
    if args.out:
        write_text_atomic(args.out, table + "\n")


if __name__ == "__main__":
    main()
