"""The trivial baselines a trained checkpoint must clearly beat, and the rule for "clearly" — scored on a
synthetic split with the evaluation protocol task (the code path of ``unisplat test``), shared by
``tools/bench/learning_report.py`` and ``unisplat verdict`` (the end of ``make demo``).

=====================  ==================================================  =========================================
metric                 model                                               baseline
=====================  ==================================================  =========================================
context-view PSNR      G_app render at C_final                             per-image mean colour image
target-view PSNR       G_app render at the GT target pose, C_final frame   the target image's mean colour
depth AbsRel           ED of G_app and point-head z, median-aligned / not  constant depth: aligned → the image's own
                                                                           median; unaligned → the training median
C_final rotation err.  relative rotation of view 1 to view 0 (degrees)     identity relative pose
semantic accuracy      OVSS pixel accuracy through the text encoder        the training split's majority class
=====================  ==================================================  =========================================
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import lightning as L
import numpy as np
import torch
from torch import nn

from unisplat.geometry.camera import transform_points
from unisplat.data.datamodule import MultiViewDataModule
from unisplat.data.shards import (
    index_urls, iter_shard, read_evaluation_index, read_index, write_evaluation_index,
)  # fmt: skip
from unisplat.metrics import DepthMetric, SegmentationMetric, psnr, relative_pose_errors, synced_state
from unisplat.tasks.eval_protocol import EvalProtocolTask

# "clearly beats": PSNR ≥ +1 dB; AbsRel and rotation error ≤ 0.8× the baseline; accuracy ≥ +5 points
CLEAR_MARGIN = {"psnr": ("add", 1.0), "rel": ("mul", 0.8), "rot": ("mul", 0.8), "acc": ("add", 0.05)}


def checkpoint_image_size(checkpoint: str | Path) -> list[int]:
    """The (h, w) the checkpoint's UniSplat was built for: the only size it scores at (shards are resized to it)."""
    from unisplat.models.unisplat import load_unisplat

    return [int(x) for x in load_unisplat(str(checkpoint)).image_size]


def eval_datamodule(
    root: Path, split: str, image_size: list[int] | None, batch: int, scenes: int | None = None,
    out: Path | None = None,
) -> MultiViewDataModule:
    """The ``index`` sampler over ``root/split`` served as the test loader (context = evaluation_index.json's).

    ``scenes`` keeps the first N scenes (sorted keys) of the index: their entries are written to
    ``out/evaluation_index.json``, which the loader then reads.
    """
    folder = root / split
    index = folder / "evaluation_index.json"
    if scenes is not None:
        entries = {k: e for k, e in read_evaluation_index(index).items() if e is not None}
        if scenes < 1 or out is None:
            raise ValueError(f"eval_datamodule: scenes must be >= 1 with an out folder, got {scenes}, {out}")
        keep = sorted(entries)[:scenes]
        Path(out).mkdir(parents=True, exist_ok=True)
        write_evaluation_index(out, {k: entries[k] for k in keep})
        index = Path(out) / "evaluation_index.json"
    return MultiViewDataModule(
        root=str(root), test_urls=index_urls(folder), test_index=str(index),
        eval_batch_size=batch, image_size=tuple(image_size) if image_size else None, test_sampler="index",
    )  # fmt: skip


class ScoringProtocol(EvalProtocolTask):
    """The evaluation protocol task (``depth_align="median"``) that also scores both depths unaligned in the
    same pass, so one forward pass per scene serves both alignments (the verdict's and the report's rows).

    Args:
        checkpoint: the pretraining checkpoint.
        **kwargs: the other :class:`~unisplat.tasks.eval_protocol.EvalProtocolTask` arguments (not
            ``depth_align``: the median-aligned run is the protocol's, the unaligned one is added).
    """

    def __init__(self, checkpoint: str, **kwargs: Any) -> None:
        if kwargs.pop("depth_align", "median") != "median":
            raise ValueError("ScoringProtocol: the protocol's depth_align is 'median' (unaligned is added)")
        super().__init__(checkpoint, depth_align="median", **kwargs)
        self.unaligned = nn.ModuleDict({"rendered": DepthMetric(align="none"), "point_head": DepthMetric(align="none")})

    def on_test_epoch_start(self) -> None:
        super().on_test_epoch_start()
        for metric in self.unaligned.values():
            metric.reset()

    def _score_source(self, ctx, output, cams, valid):
        labels = super()._score_source(ctx, output, cams, valid)
        if ctx.depth is not None:
            b, v, h, w, _ = output.points.shape
            point = transform_points(cams.viewmats, output.points.float().reshape(b, v, h * w, 3))[..., 2]
            self.unaligned["rendered"].update(output.render_depth[:, :, 0], ctx.depth, valid=valid)
            self.unaligned["point_head"].update(point.reshape(b, v, h, w), ctx.depth, valid=valid)
        return labels

    def on_test_epoch_end(self) -> None:
        super().on_test_epoch_end()
        unaligned = {name: {k: float(x) for k, x in m.compute().items()} for name, m in self.unaligned.items()}
        if self.results is not None:
            self.results["source"]["depth_unaligned"] = unaligned


def protocol(checkpoint: str, dm: MultiViewDataModule, out: Path, pnp: bool) -> dict[str, Any]:
    """One pass of :class:`ScoringProtocol` on ``dm``'s test loader: the protocol's ``results`` (depth
    median-aligned) plus ``results["source"]["depth_unaligned"]`` (its files go to ``out``)."""
    task = ScoringProtocol(checkpoint, pnp=pnp, record=False, print_results=False, results_dir=str(out))
    trainer = L.Trainer(
        accelerator="cpu", devices=1, logger=False, enable_progress_bar=False, enable_model_summary=False,
        default_root_dir=str(out),
    )  # fmt: skip
    trainer.test(task, datamodule=dm, verbose=False)
    return task.results


def training_constants(root: Path) -> dict[str, Any]:
    """The baselines' constants from the training split: median valid depth and the majority class."""
    depths, counts = [], None
    for url in index_urls(root / "train"):
        for sample in iter_shard(url):
            d = sample["depth"].astype(np.float32)
            depths.append(d[(d > 0) & np.isfinite(d)][::7])
            c = np.bincount(sample["label"].reshape(-1), minlength=256)
            counts = c if counts is None else counts + c
    counts[0] = 0  # ignore
    classes = read_index(root / "train")["classes"]
    majority = int(counts.argmax())
    return {"median_depth": float(np.median(np.concatenate(depths))), "majority_class": majority,
            "majority_name": classes[majority - 1]}  # fmt: skip


def baselines(dm: MultiViewDataModule, constants: dict[str, Any], num_classes: int) -> dict[str, Any]:
    """Mean-colour PSNR (context and target views: each image's own mean colour), constant-depth AbsRel (aligned / unaligned), identity-pose rotation error, majority
    accuracy, on the same views the protocol scores."""
    dm.setup("test")
    depth = {"median": DepthMetric(align="median"), "none": DepthMetric(align="none")}
    seg, seg_target = SegmentationMetric(num_classes), SegmentationMetric(num_classes)
    psnrs, target_psnrs, rots = [], [], []
    for batch in dm.test_dataloader():
        ctx, tgt = batch.context(), batch.target()
        valid = batch.valid if batch.valid is not None else torch.ones(ctx.images.shape[0], dtype=torch.bool)
        for images, out in ((ctx.images, psnrs), (tgt.images if tgt.num_views else None, target_psnrs)):
            if images is not None:
                mean_image = images.mean(dim=(-2, -1), keepdim=True).expand_as(images)
                out.append(psnr(mean_image, images)[valid].flatten())
        constant = torch.full_like(ctx.depth, constants["median_depth"])
        for metric in depth.values():
            metric.update(constant, ctx.depth, valid=valid)
        seg.update(torch.full_like(ctx.labels, constants["majority_class"]), ctx.labels, valid)
        if tgt.num_views and tgt.labels is not None:  # the same constant on the target views (their OVSS rows)
            seg_target.update(torch.full_like(tgt.labels, constants["majority_class"]), tgt.labels, valid)
        gt = ctx.cameras.viewmats[:, :2].double()
        err_R, _ = relative_pose_errors(torch.eye(4, dtype=gt.dtype).expand_as(gt), gt)
        rots.append(err_R[valid])
    rot = torch.cat(rots)
    seg_scores = {k: float(v) for k, v in seg.compute().items()}
    target_pixels = int(synced_state(seg_target, "confusion").sum())
    target_scores = {k: float(v) for k, v in seg_target.compute().items()} if target_pixels else None
    return {
        "psnr": float(torch.cat(psnrs).mean()),
        "target_psnr": float(torch.cat(target_psnrs).mean()) if target_psnrs else None,
        "depth_rel": {align: float(m.compute()["rel"]) for align, m in depth.items()},
        "rot_deg": {"mean": float(rot.mean()), "median": float(rot.median())},
        "ovss": seg_scores,
        "ovss_target": target_scores,
    }


def model_scores(results: dict[str, Any]) -> dict[str, Any]:
    """The report's model numbers from one :func:`protocol` run (depth median-aligned and unaligned)."""
    rot = torch.tensor([s["pose"]["C_final"]["rot_deg"] for s in results["scenes"] if s["pose"].get("C_final")])
    source = results["source"]
    depth = {f"{which}/median": source["depth"][which]["rel"] for which in ("rendered", "point_head")}
    depth |= {f"{which}/none": source["depth_unaligned"][which]["rel"] for which in ("rendered", "point_head")}
    return {
        "psnr": source["nvs"]["psnr"],
        "target_psnr": results["target"]["nvs"]["psnr"],
        "depth_rel": depth,
        "rot_deg": {"mean": float(rot.mean()), "median": float(rot.median())},
        "pose_auc_C_final": results["pose"]["C_final"]["overall"]["auc"] if results["pose"].get("C_final") else None,
        "ovss": source["ovss"],
        "num_scenes": results["num_scenes"],
    }


def comparison_rows(model: dict[str, Any], base: dict[str, Any]) -> list[dict[str, Any]]:
    """One row per (metric, model, baseline) with whether the model beats the baseline clearly."""
    rows = [("context-view PSNR (dB) ↑", "psnr", model["psnr"], base["psnr"])]
    if base.get("target_psnr") is not None:
        rows.append(("target-view PSNR (dB) ↑", "psnr", model["target_psnr"], base["target_psnr"]))
    for key, label in (("rendered", "ED of G_app"), ("point_head", "point head")):
        for align, how in (("median", "median-aligned"), ("none", "unaligned")):
            rows.append((f"depth AbsRel (%) ↓, {label}, {how}", "rel", model["depth_rel"][f"{key}/{align}"],
                         base["depth_rel"][align]))  # fmt: skip
    rows.append(("C_final rotation error, mean (°) ↓", "rot", model["rot_deg"]["mean"], base["rot_deg"]["mean"]))
    rows.append(("C_final rotation error, median (°) ↓", "rot", model["rot_deg"]["median"], base["rot_deg"]["median"]))
    rows.append(("semantic pixel accuracy ↑", "acc", model["ovss"]["acc"], base["ovss"]["acc"]))
    rows.append(("semantic mIoU ↑", "acc", model["ovss"]["miou"], base["ovss"]["miou"]))
    out = []
    for label, kind, value, baseline in rows:
        how, margin = CLEAR_MARGIN[kind]
        ok = value is not None and (
            value >= baseline + margin if how == "add" else value <= baseline * margin
        )
        out.append({"metric": label, "kind": kind, "model": value, "baseline": baseline, "clearly_better": bool(ok)})
    return out
