"""Teacher agreement: how far a teacher's geometry is from a shard set's ground truth (``data teach --report``).

Per clip, the teacher's cameras (decoded from ``pose_enc``, relative to its view 0) and ground-truth cameras
give the relative pose of every view i ≥ 1 to view 0, scored with :func:`unisplat.metrics.pose.relative_pose_errors`
and summarised as AUC@5/10/20 (:class:`~unisplat.metrics.pose.PoseAUC`: the pose error is the max of the
rotation and translation-direction errors, so the teacher's scale does not matter). The teacher's depth of
view i is the camera-z of its points in its own camera i, scored against the ground-truth depth with
:class:`~unisplat.metrics.depth.DepthMetric` (rel, τ < 1.03, after per-image median scale alignment) over
the pixels with ground-truth depth and teacher confidence > 0.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch

from unisplat.data.schema import SampleError
from unisplat.data.shards import class_counts, iter_shard, read_index
from unisplat.data.teachers.base import Teacher, index_record
from unisplat.data.teachers.teach import clip_images, iter_batches
from unisplat.files import write_text_atomic
from unisplat.geometry.camera import decode_pose, transform_points
from unisplat.metrics.depth import DepthMetric
from unisplat.metrics.pose import AUC_THRESHOLDS, PoseAUC, relative_pose_errors

GROUND_TRUTH = ("cams", "depth")


class AgreementReport:
    """Accumulates the teacher-vs-ground-truth pose and depth scores of a set's clips."""

    def __init__(self) -> None:
        self.pose = PoseAUC(thresholds=AUC_THRESHOLDS)
        self.depth = DepthMetric(align="median")
        self.err_R: list[torch.Tensor] = []
        self.err_t: list[torch.Tensor] = []
        self.clips = 0
        self.views = 0

    def update(self, teacher: Mapping[str, Any], sample: Mapping[str, Any], where: str = "?") -> None:
        """Score one clip's teacher fields (``pose_enc``, ``points`` [, ``conf``]) against its ground truth."""
        key = str(sample.get("__key__", "?"))
        for field in GROUND_TRUTH:
            if field not in sample:
                raise SampleError(where, key, field, "the agreement report needs ground truth cams and depth; "
                                                     "this set has none")
        for field in ("pose_enc", "points"):
            if field not in teacher:
                raise SampleError(where, key, f"teacher.{field}", "no teacher geometry to score (teach the set "
                                                                  "first, or pass --teacher)")
        meta = sample["meta"]
        hw = (int(meta["height"]), int(meta["width"]))
        viewmats, _ = decode_pose(torch.from_numpy(np.asarray(teacher["pose_enc"])).double(), hw)  # [v, 4, 4]
        gt = torch.from_numpy(np.asarray(sample["cams"])).double()
        v = len(gt)
        if v >= 2:
            pairs = [torch.stack([m[0], m[i]]) for m in (viewmats, gt) for i in range(1, v)]
            pred, ref = torch.stack(pairs[: v - 1]), torch.stack(pairs[v - 1:])
            err_R, err_t = relative_pose_errors(pred, ref)
            self.pose.update(err_R, err_t)
            self.err_R.append(err_R)
            self.err_t.append(err_t)
        points = torch.from_numpy(np.asarray(teacher["points"]).astype(np.float64))  # [v, h, w, 3], view-0 frame
        z = transform_points(viewmats, points)[..., 2]  # camera-z in each teacher camera
        mask = torch.ones_like(z, dtype=torch.bool)
        if "conf" in teacher:
            mask = torch.from_numpy(np.asarray(teacher["conf"]).astype(np.float32) > 0)
        self.depth.update(z, torch.from_numpy(np.asarray(sample["depth"]).astype(np.float64)), mask)
        self.clips += 1
        self.views += v

    def compute(self) -> dict[str, Any]:
        """``{"clips", "views", "pairs", "pose_auc": {"5", "10", "20"}, "rotation_error_deg_median",
        "translation_error_deg_median", "depth": {"rel", "tau", "align"}}`` (AUC in [0, 1], depth in %)."""
        pose = self.pose.compute()["overall"]
        err_R = torch.cat(self.err_R) if self.err_R else torch.zeros(0, dtype=torch.float64)
        err_t = torch.cat(self.err_t) if self.err_t else torch.zeros(0, dtype=torch.float64)
        depth = self.depth.compute()
        return {
            "clips": self.clips,
            "views": self.views,
            "pairs": int(pose["count"]),
            "pose_auc": {f"{t:g}": float(a) for t, a in zip(AUC_THRESHOLDS, pose["auc"])},
            "rotation_error_deg_median": float(err_R.median()) if len(err_R) else float("nan"),
            "translation_error_deg_median": float(err_t.median()) if len(err_t) else float("nan"),
            "depth": {"rel": float(depth["rel"]), "tau": float(depth["tau"]), "align": "median"},
        }


def agreement_report(
    in_dir: str | os.PathLike, teacher: Teacher | None = None, batch: int = 1, progress: bool = True
) -> dict[str, Any]:
    """Score ``teacher`` (run in memory, nothing written) or, with None, the set's stored teacher fields."""
    from tqdm.auto import tqdm

    index = read_index(in_dir)
    class_args = class_counts(index)
    report = AgreementReport()
    if teacher is not None:
        teacher.bind(index)
    bar = tqdm(total=index["samples"], unit="clip", desc="agreement", disable=not progress)
    for name in index["shards"]:
        url = str(Path(in_dir) / name)
        for chunk in iter_batches(iter_shard(url, **class_args), batch):
            if teacher is None:
                fields = [s.get("teacher", {}) for s in chunk]
            else:
                for s in chunk:
                    teacher.check_sample(s, url)
                fields = teacher.teach_batch([clip_images(s) for s in chunk], chunk)
            for f, s in zip(fields, chunk):
                report.update(f, s, url)
            bar.update(len(chunk))
    bar.close()
    out = report.compute()
    out["teacher"] = index_record(teacher.provenance()) if teacher is not None else index.get("teachers")
    out["set"] = str(in_dir)
    return out


def format_agreement(report: Mapping[str, Any]) -> str:
    """The report as a short Markdown table."""
    auc = report["pose_auc"]
    depth = report["depth"]
    lines = [
        f"teacher agreement on {report['set']}: {report['clips']} clips, {report['pairs']} view pairs (view i to 0), "
        f"{report['views']} views; teacher {report.get('teacher')}",
        "",
        "| AUC@5 | AUC@10 | AUC@20 | rot. err. median (deg) | transl. dir. err. median (deg) | depth rel (%) | depth τ<1.03 (%) |",
        "|---|---|---|---|---|---|---|",
        f"| {auc['5']:.3f} | {auc['10']:.3f} | {auc['20']:.3f} | {report['rotation_error_deg_median']:.3f} | "
        f"{report['translation_error_deg_median']:.3f} | {depth['rel']:.2f} | {depth['tau']:.2f} |",
        "",
        "depth after per-image median scale alignment, over pixels with ground-truth depth and teacher conf > 0",
    ]
    return "\n".join(lines)


def write_report(path: str | os.PathLike, report: Mapping[str, Any]) -> None:
    """The report as JSON, atomically."""
    write_text_atomic(path, json.dumps(report, indent=1, sort_keys=True))


__all__ = ["AgreementReport", "agreement_report", "format_agreement", "write_report"]
