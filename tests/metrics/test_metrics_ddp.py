"""Metric state synchronises across 2 CPU DDP processes (gloo) to the single-process result."""

import datetime
import socket
import time
from pathlib import Path

import pytest
import torch
import torch.distributed as dist
import torch.multiprocessing as mp

from metrics.embodiedscan_cases import evaluate_share

from unisplat.metrics import DepthMetric, NVSMetrics, PoseAUC, SegmentationMetric

# rank 0 scores samples 0..2; rank 1 scores sample 3 plus a padded repeat of it flagged invalid
SHARDS = {0: ([0, 1, 2], [True, True, True]), 1: ([3, 3], [True, False])}
ALL = ([0, 1, 2, 3], [True, True, True, True])
TAGS = ["small", "large", "small", "medium"]


def _data() -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(0)
    gt_rgb = torch.rand(4, 2, 3, 16, 16, generator=g)
    depth = 0.5 + torch.rand(4, 2, 12, 12, generator=g)
    return {
        "rgb": (gt_rgb + 0.1 * torch.randn(gt_rgb.shape, generator=g)).clamp(0, 1),
        "gt_rgb": gt_rgb,
        "labels": torch.randint(0, 9, (4, 2, 12, 12), generator=g),
        "pred_labels": torch.randint(1, 9, (4, 2, 12, 12), generator=g),
        "depth": depth * (1 + 0.05 * torch.randn(depth.shape, generator=g)),
        "gt_depth": depth,
        "err_R": 20 * torch.rand(4, generator=g),
        "err_t": 20 * torch.rand(4, generator=g),
    }


def _task_scores(d: dict[str, torch.Tensor], ids: list[int], valid: torch.Tensor) -> dict[str, object]:
    """The downstream tasks' ``scores`` (their results files, counts included; they use no ``self``). OVSS's
    target views exist in sample 3 only, so rank 0 never updates that metric."""
    from torch import nn

    from unisplat.tasks.downstream.depth import DepthTask
    from unisplat.tasks.downstream.ovss import OVSSTask
    from unisplat.tasks.downstream.segmentation import SegmentationTask

    depth = nn.ModuleDict({"median": DepthMetric(align="median"), "none": DepthMetric(align="none")})
    seg = nn.ModuleDict({"segmentation": SegmentationMetric()})
    ovss = nn.ModuleDict({"source": SegmentationMetric(), "target": SegmentationMetric()})
    for metric in depth.values():
        metric.update(d["depth"], d["gt_depth"], valid=valid)
    seg["segmentation"].update(d["pred_labels"], d["labels"], valid=valid)
    ovss["source"].update(d["pred_labels"], d["labels"], valid=valid)
    has_target = torch.tensor(ids) == 3
    if has_target.any():
        ovss["target"].update(d["pred_labels"][has_target], d["labels"][has_target], valid=valid[has_target])
    return {"depth": DepthTask.scores(None, depth), "segmentation": SegmentationTask.scores(None, seg),
            "ovss": OVSSTask.scores(None, ovss)}


def _evaluate(ids: list[int], valid: list[bool], pose_samples: bool, rank: int | None = None) -> dict[str, object]:
    d = {k: v[ids] for k, v in _data().items()}
    valid_t = torch.tensor(valid)
    metrics = {"nvs": NVSMetrics(use_lpips=False), "seg": SegmentationMetric(), "depth": DepthMetric(),
               "pose": PoseAUC(), "pose_empty": PoseAUC(), "pose_idle": PoseAUC()}
    metrics["nvs"].update(d["rgb"], d["gt_rgb"], valid=valid_t)
    metrics["seg"].update(d["pred_labels"], d["labels"], valid=valid_t)
    metrics["depth"].update(d["depth"], d["gt_depth"], valid=valid_t)
    tags = [TAGS[i] for i in ids]
    metrics["pose"].update(d["err_R"], d["err_t"], tags=tags, valid=valid_t)
    # pose_empty: a rank whose samples are all padding; pose_idle: a rank that never calls update
    metrics["pose_empty"].update(d["err_R"], d["err_t"], tags=tags, valid=valid_t & pose_samples)
    if pose_samples:
        metrics["pose_idle"].update(d["err_R"], d["err_t"], tags=tags, valid=valid_t)
    out = {name: metric.compute() for name, metric in metrics.items()}
    out["tasks"] = _task_scores(d, ids, valid_t)
    out["embodiedscan"] = evaluate_share(rank)  # detection AP/AR, occupancy IoU, grounding accuracy
    return out


def _worker(rank: int, world_size: int, port: int, out_dir: str) -> None:
    torch.set_num_threads(1)
    dist.init_process_group(
        "gloo", init_method=f"tcp://127.0.0.1:{port}", rank=rank, world_size=world_size,
        timeout=datetime.timedelta(seconds=30),
    )
    try:
        ids, valid = SHARDS[rank]
        torch.save(_evaluate(ids, valid, pose_samples=rank == 0, rank=rank), Path(out_dir) / f"rank{rank}.pt")
    finally:
        dist.destroy_process_group()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _assert_close(a: object, b: object, path: str = "") -> None:
    if isinstance(a, dict):
        assert a.keys() == b.keys(), path
        for key in a:
            _assert_close(a[key], b[key], f"{path}.{key}")
    elif isinstance(a, list):
        assert a == pytest.approx(b, nan_ok=True), path
    elif isinstance(a, torch.Tensor):
        assert torch.allclose(a.double(), torch.as_tensor(b).double(), equal_nan=True), path
    elif isinstance(a, float):
        assert a == pytest.approx(b, nan_ok=True, rel=1e-12, abs=1e-12), path
    else:
        assert a == b, path


def test_metric_state_syncs_across_two_gloo_processes(tmp_path):
    context = mp.spawn(_worker, args=(2, _free_port(), str(tmp_path)), nprocs=2, join=False)
    # A hang guard, not a timing test: two spawned ranks import torch + torchmetrics, which took > 90 s on a
    # loaded 2-core machine (load 12-15) while passing in ~20 s on a quiet one.
    deadline = time.monotonic() + 600
    while not context.join(timeout=1):
        if time.monotonic() > deadline:
            for process in context.processes:
                process.terminate()
            pytest.fail("DDP metric workers did not finish within 600 s")
    ranks = [torch.load(tmp_path / f"rank{r}.pt", weights_only=False) for r in range(2)]
    single = _evaluate(*ALL, pose_samples=True)
    single["pose_empty"] = single["pose_idle"] = _evaluate([0, 1, 2], [True] * 3, pose_samples=True)["pose"]
    for result in ranks:
        _assert_close(result, single)
    assert single["pose"]["overall"]["count"] == 4 and single["pose_idle"]["overall"]["count"] == 3
    assert single["pose"]["medium"]["count"] == 1  # rank 1's only sample
    tasks = single["tasks"]
    labelled = (_data()["labels"] != 0).flatten(1).sum(1)  # label 0 is ignored
    assert tasks["depth"]["num_images"] == 8 and tasks["ovss"]["target"]["ovss"]["pixels"] == labelled[3]
    assert tasks["segmentation"]["num_pixels"] == tasks["ovss"]["source"]["ovss"]["pixels"] == labelled.sum()
    es = single["embodiedscan"]
    assert es["det_task"]["num_gt_boxes"] > 0 and es["occ_task"]["num_occupied_voxels"] > 0
    assert es["det_idle"] == es["det"] and es["det"]["mAP_0.25"] > 0 and es["ground"]["overall"]["count"] == 3
