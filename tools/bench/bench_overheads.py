"""A/B of the non-arithmetic overheads removed for issue 22 item 1, on a real training step, in one process.

    OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 .venv/bin/python tools/bench/bench_overheads.py --repeats 9

The task and one batch come from the config (as ``bench_train_step.py`` builds them). A step here is forward
(fixed mask seed) + objective + backward, gradients cleared; no optimiser step, so every arm sees the same
weights and does the same arithmetic (``--part render`` / ``objective`` time only the step's rasterize calls
on their captured inputs, or only the objective on fixed model outputs). Each change listed in ``CHANGES`` can be switched back to the code it
replaced (kept below as the baseline). Arms, timed interleaved (the order rotates every repeat):

- ``new``: the code as it is;
- ``old``: every change switched back (the code before these changes);
- ``new, old <change>``: only that change switched back — its cost is this arm minus ``new``.

Every arm's loss and gradient norm are printed beside its time: they must agree to float rounding. The
minimum over repeats is printed too (under load it is the steadier of the two), and each arm's peak memory
over one more run (the rise of the process' resident set, as ``bench_train_step.py`` measures it). A last line times the
renderer's NaN/Inf input test (``RasterSettings.check_finite``) on the rasterize inputs of one step.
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


def _old_compare(self, source, target, fn):
    return fn(self.at_source(source), self.sample(target))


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
    return _patched((reprojection, "sample", _old_sample), (reprojection, "at_source", _old_at_source),
                    (reprojection, "compare", _old_compare))  # fmt: skip


def _old_recompute():
    composite = importlib.import_module("unisplat.render.composite")
    settings = composite.ChunkSettings
    default = settings.for_device

    def recompute(device):
        return dataclasses.replace(default(device), keep=0)

    return _patched((settings, "for_device", staticmethod(recompute)))


def _old_views():
    composite = importlib.import_module("unisplat.render.composite")
    new_backward = composite._Composite._backward

    def rebuilding_backward(ctx, g_image, g_alpha):  # the old backward built each chunk's view again
        ctx.views = [composite._ChunkView(view.chunk, ctx.binning, ctx.lists) for view in ctx.views]
        return new_backward(ctx, g_image, g_alpha)

    return _patched((composite._Composite, "_backward", staticmethod(rebuilding_backward)))


def _old_geometry():
    composite = importlib.import_module("unisplat.render.composite")
    new_backward = composite._Composite._backward

    def geometry_backward(ctx, g_image, g_alpha):  # the old backward computed the geometry terms always
        ctx.needs_input_grad = (True, True, True, *ctx.needs_input_grad[3:])
        return new_backward(ctx, g_image, g_alpha)

    return _patched((composite._Composite, "_backward", staticmethod(geometry_backward)))


# name -> (what changed, context manager factory that switches back to the baseline)
CHANGES = {
    "cosine": ("L_recalib_sem / L_sem: 1 − cos as three channel sums, not F.cosine_similarity", _old_cosine),
    "gather": ("L_recalib: the source maps broadcast over the view pairs (Reprojection.compare) instead of a copy "
               "per pair, and the target maps gathered by index_select instead of [:, idx]", _old_gather),
    "recompute": ("renderer backward: reuses the forward's α and transmittance (ChunkSettings.keep) instead of "
                  "recomputing them", _old_recompute),
    "views": ("renderer backward: reuses the forward's per-chunk list positions instead of building them again",
              _old_views),
    "colour_only": ("renderer backward: only ∂L/∂colours when the geometry needs no gradient (the importance "
                    "render J)", _old_geometry),
}


def _arms(names: list[str]) -> dict[str, list[str]]:
    arms = {"new": [], "old": list(names)}
    if len(names) > 1:
        arms.update({f"new, old {n}": [n] for n in names})
    return arms


def _grad_norm(tensors) -> float:
    return float(torch.linalg.vector_norm(torch.stack([t.norm() for t in tensors if t is not None])))


def _step_work(task, batch):
    """forward + objective + backward of the task; returns (loss, gradient norm)."""
    params = [p for p in task.parameters() if p.requires_grad]

    def work() -> tuple[float, float]:
        output = task(batch, mask_seed=0)
        loss, _ = task.objective(output, batch)
        loss.backward()
        norm = _grad_norm([p.grad for p in params])
        for p in params:
            p.grad = None
        return float(loss.detach()), norm

    return work


def _render_work(task, batch):
    """The rasterize calls of one forward on their captured inputs (as leaves where the step's needed a
    gradient), forward + backward against fixed random output weights; returns (Σ weighted outputs,
    gradient norm)."""
    render = importlib.import_module("unisplat.render.render")
    calls, rasterize = [], render.rasterize

    def capture(*args, **kwargs):
        calls.append(([a.detach().clone().requires_grad_(a.requires_grad) if torch.is_tensor(a) else a for a in args],
                      kwargs))  # fmt: skip
        return rasterize(*args, **kwargs)

    with _patched((render, "rasterize", capture)):
        task(batch, mask_seed=0)
    g = torch.Generator().manual_seed(0)
    weights = []
    for args, kwargs in calls:
        with torch.no_grad():
            out, alpha, _ = rasterize(*args, **kwargs)
        weights.append((torch.randn(out.shape, generator=g), torch.randn(alpha.shape, generator=g)))

    def work() -> tuple[float, float]:
        total, grads = 0.0, []
        for (args, kwargs), (w_out, w_alpha) in zip(calls, weights):
            out, alpha, _ = rasterize(*args, **kwargs)
            value = (out * w_out).sum() + (alpha * w_alpha).sum()
            grads += torch.autograd.grad(value, [a for a in args if torch.is_tensor(a) and a.requires_grad])
            total += float(value.detach())
        return total, _grad_norm(grads)

    return work


def _objective_work(task, batch):
    """The objective on one forward's output (its tensors made leaves), forward + backward."""
    with torch.no_grad():
        output = task(batch, mask_seed=0)
    fields = {}
    for field in dataclasses.fields(output):
        value = getattr(output, field.name)
        if torch.is_tensor(value) and value.is_floating_point():
            value = value.detach().clone().requires_grad_()
        fields[field.name] = value
    output = type(output)(**fields)
    leaves = [v for v in fields.values() if torch.is_tensor(v) and v.requires_grad]

    def work() -> tuple[float, float]:
        loss, _ = task.objective(output, batch)
        return float(loss.detach()), _grad_norm(torch.autograd.grad(loss, leaves, allow_unused=True))

    return work


PARTS = {"step": ("forward + objective + backward", _step_work),
         "render": ("the rasterize calls of one step, forward + backward", _render_work),
         "objective": ("the objective on fixed model outputs, forward + backward", _objective_work)}  # fmt: skip


def run(config: Path, repeats: int, changes: list[str], part: str = "step") -> str:
    bench = _sibling("bench_train_step")
    task, datamodule = bench.build(config, None)
    with tempfile.TemporaryDirectory(prefix="bench_overheads_") as tmp:
        batch = bench.one_batch(datamodule, Path(tmp))
    task = task.train()
    work = PARTS[part][1](task, batch)

    def step() -> tuple[float, float, float]:
        start = time.perf_counter()
        value, grad_norm = work()
        return time.perf_counter() - start, value, grad_norm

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
    peaks = {}
    for arm in arms:  # one more run each, for its peak memory (the rise of the resident set on CPU)
        result: dict = {}
        with bench.peak_memory(torch.device("cpu"), result):
            timed(arm)
        peaks[arm] = result["peak_mb"]
    check = _finite_check_cost(task, batch, repeats)
    load_after = os.getloadavg()
    med = {arm: statistics.median(t) for arm, t in times.items()}
    lines = [
        f"## {config.stem}: batch {list(batch.images.shape)}, timed: {PARTS[part][0]}, "
        f"median of {repeats} interleaved repeats",
        f"torch threads {torch.get_num_threads()}; load average before {' '.join(f'{x:.2f}' for x in load_before)}, "
        f"after {' '.join(f'{x:.2f}' for x in load_after)}",
        "",
    ]
    lines += [f"- {name}: {CHANGES[name][0]}" for name in changes]
    best = {arm: min(t) for arm, t in times.items()}
    lines += ["", "| arm | median s | old / arm | arm − new (s) | min s | old / arm (min) | peak MB | value | grad norm |",
              "|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for arm in arms:
        loss, grad_norm = values[arm]
        lines.append(
            f"| {arm} | {med[arm]:.4f} | {med['old'] / med[arm]:.3f}× | {med[arm] - med['new']:+.4f} | "
            f"{best[arm]:.4f} | {best['old'] / best[arm]:.3f}× | {peaks[arm]:.0f} | {loss:.7g} | {grad_norm:.7g} |"
        )
    lines += ["", f"RasterSettings.check_finite (on in every config): the NaN/Inf test of the {check[2]} rasterize calls "
              f"of one step costs {1e3 * check[0]:.2f} ms = {100 * check[0] / med['new']:.2f}% of the timed part "
              f"(the shape/dtype/device checks {1e3 * check[1]:.2f} ms)"]
    return "\n".join(lines)


def _finite_check_cost(task, batch, repeats: int) -> tuple[float, float, int]:
    """Seconds per step of the renderer's input checks with and without the NaN/Inf test (its difference,
    and the rest), on the rasterize inputs of one forward; interleaved, medians."""
    render = importlib.import_module("unisplat.render.render")
    validation = importlib.import_module("unisplat.render.validation")
    calls, rasterize = [], render.rasterize

    def capture(*args, **kwargs):
        calls.append((args[:7], kwargs.get("backgrounds"), kwargs["render_mode"]))
        return rasterize(*args, **kwargs)

    with _patched((render, "rasterize", capture)), torch.no_grad():
        task(batch, mask_seed=0)
    times = {True: [], False: []}
    for r in range(max(repeats, 5) * 4):
        for finite in (True, False) if r % 2 else (False, True):
            start = time.perf_counter()
            for tensors, backgrounds, mode in calls:
                validation.check_tensors(*tensors, backgrounds, mode, finite=finite)
            times[finite].append(time.perf_counter() - start)
    on, off = statistics.median(times[True]), statistics.median(times[False])
    return on - off, off, len(calls)


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--config", type=Path, default=ROOT / "configs" / "pretrain" / "tiny.yaml")
    p.add_argument("--repeats", type=int, default=7)
    p.add_argument("--changes", nargs="+", choices=sorted(CHANGES), default=list(CHANGES))
    p.add_argument("--part", choices=sorted(PARTS), default="step",
                   help="what is timed: the whole step, or only its renders / its objective (steadier for small changes)")
    args = p.parse_args(argv)
    torch.manual_seed(0)
    print(run(args.config, args.repeats, args.changes, args.part), flush=True)


if __name__ == "__main__":
    sys.exit(main())
