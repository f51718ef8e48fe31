"""A/B of the non-arithmetic overheads removed for issue 22 item 1, on a real training step, in one process.

    OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 .venv/bin/python tools/bench/bench_overheads.py --repeats 9

The task and one batch come from the config (as ``bench_train_step.py`` builds them). A step here is forward
(fixed mask seed) + objective + backward, gradients cleared; no optimiser step, so every arm sees the same
weights and does the same arithmetic. Each change listed in ``CHANGES`` can be switched back to the code it
replaced (kept below as the baseline). Arms, timed interleaved (the order rotates every repeat):

- ``new``: the code as it is;
- ``old``: every change switched back (the code before these changes);
- ``new, old <change>``: only that change switched back — its cost is this arm minus ``new``.

Every arm's loss and gradient norm are printed beside its time: they must agree to float rounding.
On the shared 2-core CPU the timings depend on what else runs: the load average is printed before and after.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import importlib
import importlib.util
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import torch
import torch.nn.functional as F

ROOT = Path(__file__).resolve().parents[2]


def _sibling(name: str):
    """A sibling bench script as a module (the scripts are not a package)."""
    spec = importlib.util.spec_from_file_location(name, Path(__file__).resolve().parent / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


# ---- the baseline: the code each change replaced ---------------------------------------------------------


def _old_cosine_distance(a, b):
    return 1.0 - F.cosine_similarity(a, b, dim=-3, eps=1e-8)


def _old_sample(self, maps):
    b, p, h, w, _ = self.grid.shape
    dst_maps = maps[:, self.dst].flatten(0, 1)
    grid = self.grid.flatten(0, 1).to(dst_maps.dtype)
    out = F.grid_sample(dst_maps, grid, mode="bilinear", padding_mode="border", align_corners=False)
    return out.reshape(b, p, -1, h, w)


def _old_at_source(self, maps):
    return maps[:, self.src]


@contextlib.contextmanager
def _patched(*replacements):
    """Set (object, attribute, value) for the block, then restore."""
    saved = [(obj, name, getattr(obj, name)) for obj, name, _ in replacements]
    try:
        for obj, name, value in replacements:
            setattr(obj, name, value)
        yield
    finally:
        for obj, name, value in saved:
            setattr(obj, name, value)


def _old_cosine():
    semantic = importlib.import_module("unisplat.losses.semantic")
    recalibration = importlib.import_module("unisplat.losses.recalibration")
    return _patched((semantic, "cosine_distance", _old_cosine_distance),
                    (recalibration, "cosine_distance", _old_cosine_distance))  # fmt: skip


def _old_gather():
    reprojection = importlib.import_module("unisplat.losses.recalibration").Reprojection
    return _patched((reprojection, "sample", _old_sample), (reprojection, "at_source", _old_at_source))


def _old_recompute():
    composite = importlib.import_module("unisplat.render.composite")
    settings = composite.ChunkSettings
    default = settings.for_device

    def recompute(device):
        return dataclasses.replace(default(device), keep=0)

    return _patched((settings, "for_device", staticmethod(recompute)))


# name -> (what changed, context manager factory that switches back to the baseline)
CHANGES = {
    "cosine": ("L_recalib_sem / L_sem: 1 − cos as three channel sums, not F.cosine_similarity", _old_cosine),
    "gather": ("Reprojection.sample / at_source: index_select instead of [:, idx]", _old_gather),
    "recompute": ("renderer backward: reuses the forward's α and transmittance (ChunkSettings.keep) instead of "
                  "recomputing them", _old_recompute),
}


def _arms(names: list[str]) -> dict[str, list[str]]:
    arms = {"new": [], "old": list(names)}
    if len(names) > 1:
        arms.update({f"new, old {n}": [n] for n in names})
    return arms


def run(config: Path, repeats: int, changes: list[str]) -> str:
    bench = _sibling("bench_train_step")
    task, datamodule = bench.build(config, None)
    with tempfile.TemporaryDirectory(prefix="bench_overheads_") as tmp:
        batch = bench.one_batch(datamodule, Path(tmp))
    task = task.train()
    params = [p for p in task.parameters() if p.requires_grad]

    def step() -> tuple[float, float, float]:
        start = time.perf_counter()
        output = task(batch, mask_seed=0)
        loss, _ = task.objective(output, batch)
        loss.backward()
        elapsed = time.perf_counter() - start
        grad_norm = float(torch.linalg.vector_norm(torch.stack([p.grad.norm() for p in params if p.grad is not None])))
        for p in params:
            p.grad = None
        return elapsed, float(loss.detach()), grad_norm

    arms = _arms(changes)

    def timed(arm: str) -> tuple[float, float, float]:
        with contextlib.ExitStack() as stack:
            for name in arms[arm]:
                stack.enter_context(CHANGES[name][1]())
            return step()

    load_before = os.getloadavg()
    for arm in arms:  # warm-up
        timed(arm)
    times: dict[str, list[float]] = {arm: [] for arm in arms}
    values: dict[str, tuple[float, float]] = {}
    order = list(arms)
    for r in range(repeats):
        for arm in order[r % len(order):] + order[: r % len(order)]:
            elapsed, loss, grad_norm = timed(arm)
            times[arm].append(elapsed)
            values[arm] = (loss, grad_norm)
    load_after = os.getloadavg()
    med = {arm: statistics.median(t) for arm, t in times.items()}
    lines = [
        f"## {config.stem}: batch {list(batch.images.shape)}, step = forward + objective + backward, "
        f"median of {repeats} interleaved repeats",
        f"torch threads {torch.get_num_threads()}; load average before {' '.join(f'{x:.2f}' for x in load_before)}, "
        f"after {' '.join(f'{x:.2f}' for x in load_after)}",
        "",
    ]
    lines += [f"- {name}: {CHANGES[name][0]}" for name in changes]
    lines += ["", "| arm | median s | old / arm | arm − new (s) | loss | grad norm |", "|---|---|---|---|---|---|"]
    for arm in arms:
        loss, grad_norm = values[arm]
        lines.append(
            f"| {arm} | {med[arm]:.4f} | {med['old'] / med[arm]:.3f}× | {med[arm] - med['new']:+.4f} | "
            f"{loss:.7g} | {grad_norm:.7g} |"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--config", type=Path, default=ROOT / "configs" / "pretrain" / "tiny.yaml")
    p.add_argument("--repeats", type=int, default=7)
    p.add_argument("--changes", nargs="+", choices=sorted(CHANGES), default=list(CHANGES))
    args = p.parse_args(argv)
    torch.manual_seed(0)
    print(run(args.config, args.repeats, args.changes), flush=True)


if __name__ == "__main__":
    sys.exit(main())
