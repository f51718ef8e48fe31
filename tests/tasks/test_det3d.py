"""3-D detection: loss falls on a fixed batch (every head parameter gets a gradient), target assignment, the
corner-angle loss's π symmetry, rotated NMS, decoding, and the metric on perfect predictions."""

from __future__ import annotations

import functools
import math

import pytest
import torch

from unisplat.data.synthetic.generate import generate_scene
from unisplat.data.views import ViewSelection, collate_clips, prepare_clip
from unisplat.geometry.boxes import boxes_to_model
from unisplat.lifting import VoxelGrid
from unisplat.metrics.box_iou import box3d_iou
from unisplat.metrics.nms3d import nms3d
from unisplat.tasks.downstream import UniSplatBackbone
from unisplat.tasks.downstream.det3d import Det3DTask
from unisplat.tasks.downstream.det3d_head import VoxelDetectionHead, VoxelDetections, decode_detections
from unisplat.tasks.downstream.det3d_loss import Det3DLoss, assign_targets, corner_angle_loss

from models.tiny import tiny_model

GRID = VoxelGrid(origin=(-3.2, -3.2, 0.0), voxel_size=0.4, dims=(16, 16, 6))


@pytest.fixture(scope="module")
def synth_batch():
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        samples = [generate_scene(seed, views=3, res=32) for seed in (11, 12)]
    finally:
        torch.set_num_threads(before)
    return collate_clips([prepare_clip(s, ViewSelection((1, 0, 2), ()), image_size=(32, 32)) for s in samples])


def det_task(freeze="encoder", **kw) -> Det3DTask:
    backbone = UniSplatBackbone(tiny_model(), encoder_layers=[-1], decoder_layers=[-1])
    head = functools.partial(VoxelDetectionHead, num_classes=8, grid=GRID, features=16, neck_blocks=1, **kw)
    return Det3DTask(backbone, head, Det3DLoss(positives_per_box=4), freeze=freeze, lr=3e-3, warmup_steps=0,
                     total_steps=100)


def test_loss_falls_on_a_fixed_batch_and_every_head_parameter_gets_a_gradient(synth_batch):
    torch.manual_seed(0)
    task = det_task()
    opt = torch.optim.AdamW(task.parameter_groups(), lr=5e-3)
    task.train()
    losses = []
    for step in range(12):
        pred = task.predict_context(synth_batch.context())
        loss, logs = task.loss(pred, synth_batch.context())
        opt.zero_grad()
        loss.backward()
        if step == 0:
            assert logs["positives"] > 10
            for name, p in task.head.named_parameters():
                assert p.grad is not None and p.grad.abs().sum() > 0, name
            assert all(p.grad is None for p in task.backbone.model.encoder.parameters())
        opt.step()
        losses.append(loss.item())
    assert sum(losses[-3:]) < 0.75 * sum(losses[:3]), losses


def _box(x, y, z, sx, sy, sz, yaw=0.0, cls=None):
    row = [x, y, z, sx, sy, sz, yaw, 0.0, 0.0]
    return row if cls is None else row + [cls]


def test_nms_keeps_the_best_of_overlapping_boxes_and_none_of_the_others():
    boxes = torch.tensor([
        _box(0.0, 0, 0, 1, 1, 1), _box(0.1, 0, 0, 1, 1, 1), _box(0, 0.08, 0.05, 1.1, 1, 1, 0.1),  # cluster A
        _box(3.0, 0, 0, 1, 2, 1, 0.7), _box(3.05, 0.05, 0, 1, 2, 1, 0.75),  # cluster B (rotated)
        _box(0.7, 0, 0, 1, 1, 1),  # overlaps A's best with IoU 0.18: kept
        _box(-5, 0, 0, 0.5, 0.5, 0.5),  # alone
    ], dtype=torch.float64)
    scores = torch.tensor([0.9, 0.8, 0.7, 0.6, 0.95, 0.5, 0.1])
    iou = box3d_iou(boxes, boxes)
    assert iou[0, 1] > 0.5 and iou[0, 2] > 0.5 and iou[3, 4] > 0.5 and 0 < iou[0, 5] < 0.5
    perm = torch.tensor([6, 2, 4, 0, 5, 1, 3])  # the input order does not matter
    keep = perm[nms3d(boxes[perm], scores[perm], 0.5)]
    assert keep.tolist() == [4, 0, 5, 6]
    assert nms3d(boxes, scores, 0.5, max_keep=2).tolist() == [4, 0]
    # class-wise: a box of another class is never suppressed
    labels = torch.tensor([1, 2, 1, 1, 1, 1, 1])
    assert sorted(nms3d(boxes, scores, 0.5, labels=labels).tolist()) == [0, 1, 4, 5, 6]
    assert len(nms3d(boxes[:0], scores[:0], 0.5)) == 0


def test_nms_matches_a_full_matrix_greedy_reference():
    gen = torch.Generator().manual_seed(4)
    n = 25
    boxes = torch.cat([torch.rand(n, 3, generator=gen) * 2, 0.4 + torch.rand(n, 3, generator=gen),
                       (torch.rand(n, 1, generator=gen) - 0.5) * 3, torch.zeros(n, 2)], dim=1).double()
    scores = torch.rand(n, generator=gen)
    iou = box3d_iou(boxes, boxes)
    for thr in (0.1, 0.4):
        order = torch.argsort(-scores).tolist()
        ref, removed = [], set()
        for i in order:
            if i in removed:
                continue
            ref.append(i)
            removed |= {j for j in order if iou[i, j] > thr}
        assert nms3d(boxes, scores, thr).tolist() == ref


def test_assignment_takes_the_nearest_voxels_inside_each_box_and_the_smallest_box_wins():
    grid = VoxelGrid(origin=(0.0, 0.0, 0.0), voxel_size=1.0, dims=(6, 6, 2))
    centres = grid.centres().reshape(-1, 3)
    gt = torch.tensor([
        _box(2.2, 2.35, 0.85, 4, 4, 2, 0, 4),  # big box: 32 voxel centres inside
        _box(2.5, 2.5, 0.5, 1.2, 1.2, 0.8, 0, 5),  # small box inside the big one: one voxel centre
        _box(5.2, 0.3, 1.6, 0.1, 0.1, 0.1, 0, 6),  # tiny box between centres: its nearest voxel
    ])
    a = assign_targets(centres, gt, positives_per_box=3)
    assert int((a == 1).sum()) == 1 and centres[a == 1].tolist() == [[2.5, 2.5, 0.5]]
    assert int((a == 2).sum()) == 1 and centres[a == 2].tolist() == [[5.5, 0.5, 1.5]]
    # the big box's 3 nearest centres are (2.5, 2.5, 0.5) (taken by the smaller box), (2.5, 2.5, 1.5), (1.5, 2.5, 0.5)
    assert sorted(centres[a == 0].tolist()) == [[1.5, 2.5, 0.5], [2.5, 2.5, 1.5]]
    assert (assign_targets(centres, gt[:0], 4) == -1).all()


def test_corner_angle_loss_is_zero_at_the_truth_and_its_pi_twin_and_grows_with_the_error():
    gt = torch.tensor([_box(1, 2, 0.5, 1.5, 0.6, 1, 0.3)] * 4)
    angles = torch.tensor([[0.3, 0, 0], [0.3 + math.pi, 0, 0], [0.5, 0, 0], [0.3, 0.3, 0]])
    loss = corner_angle_loss(angles, gt)
    assert loss[0] < 1e-6 and loss[1] < 1e-6 and loss[2] > 0.05 and loss[3] > 0.05
    # a tilted box (9-DoF): its twin is (α + π, −β, −γ), the same box (IoU 1); α + π alone is another box
    tilted = torch.tensor([[0.5, 0.2, 1.0, 1.2, 0.6, 0.9, 0.3, 0.25, -0.2, 1.0]], dtype=torch.float64)
    twin, world_turn = tilted[:, :9].clone(), tilted[:, :9].clone()
    twin[:, 6] += math.pi
    twin[:, 7:9] *= -1
    world_turn[:, 6] += math.pi
    assert box3d_iou(twin, tilted[:, :9]).item() == pytest.approx(1.0, abs=1e-9)
    assert box3d_iou(world_turn, tilted[:, :9]).item() < 0.7
    assert corner_angle_loss(twin[:, 6:9], tilted).item() < 1e-9
    assert corner_angle_loss(world_turn[:, 6:9], tilted).item() > 0.1


def test_decoding_a_perfect_prediction_scores_ap_one_after_nms(synth_batch):
    """Dense predictions built from the GT targets decode (through NMS) to boxes the metric scores perfect."""
    grid = GRID
    context = synth_batch.context()
    b, k, n = 2, 8, grid.num_voxels
    shift = torch.zeros(b, 3)
    logits = torch.full((b, k, n), -8.0)
    offset, log_size, angles = torch.zeros(b, 3, n), torch.zeros(b, 3, n), torch.zeros(b, 3, n)
    centres = grid.centres().reshape(-1, 3)
    for i, gt in enumerate(context.boxes):
        a = assign_targets(centres, gt, 3)
        for q in torch.nonzero(a >= 0).flatten().tolist():
            box = gt[a[q]]
            dist = (centres[q] - box[:3]).norm()
            logits[i, int(box[9]) - 1, q] = 4.0 - dist  # the voxel nearest the centre scores highest
            offset[i, :, q] = (box[:3] - centres[q]) / grid.voxel_size
            log_size[i, :, q] = box[3:6].log()
            angles[i, :, q] = box[6:9]
    pred = VoxelDetections(logits, offset, log_size, angles, torch.ones(b, n), shift, grid)
    dets = decode_detections(pred, score_threshold=0.05, pre_nms=500, nms_iou=0.25, max_detections=100)
    for (boxes, scores, labels), gt in zip(dets, context.boxes):
        assert len(boxes) == len(gt)  # the duplicates of each box were suppressed
        assert torch.equal(labels.sort().values, gt[:, 9].long().sort().values)
    task = det_task()
    metrics = task.make_metrics()
    task.update_metrics(metrics, pred, context)
    scores = task.scores(metrics)["detection"]
    assert scores["mAP_0.25"] == pytest.approx(1.0) and scores["mAP_0.50"] == pytest.approx(1.0)
    assert scores["mAR_0.25"] == pytest.approx(1.0)


def test_grid_centred_on_the_cameras_moves_in_whole_voxels():
    task = det_task(centre_on_cameras=True)
    V = torch.eye(4).repeat(1, 2, 1, 1)
    V[0, 0, :3, 3] = torch.tensor([-5.0, -1.0, 0.0])  # camera centres (5, 1, 0) and (7, 3, 0): mean (6, 2)
    V[0, 1, :3, 3] = torch.tensor([-7.0, -3.0, 0.0])
    shift = task.head.grid_shift(V)
    assert shift.tolist() == [[pytest.approx(6.0), pytest.approx(2.0), 0.0]]
    assert det_task().head.grid_shift(V).abs().sum() == 0


def test_rerun_view_logs_gt_and_predicted_boxes_with_xyzw_quaternions_in_the_dataset_frame(synth_batch, tmp_path):
    import numpy as np

    from unisplat.callbacks.det3d_view import log_detection_view
    from unisplat.viz import archetypes, read_recording
    from unisplat.viz.recording import RecordingFile

    task = det_task()
    task.class_names = ["wall", "floor", "ceiling", "chair", "table", "sofa", "bed", "other"]
    with RecordingFile(tmp_path / "v.rrd", recording_id="t") as f:
        log_detection_view(f.stream, task, synth_batch.context(), sample_index=1, max_points=500, max_gaussians=100)
    entities = read_recording(tmp_path / "v.rrd")
    gt = synth_batch.boxes[1].double().numpy()
    box = entities["world/boxes/gt"]
    assert "Boxes3D" in archetypes(box) and "Boxes3D" in archetypes(entities["world/boxes/pred"])
    np.testing.assert_allclose(np.asarray(box["Boxes3D:centers"][-1]), gt[:, :3], atol=1e-5)  # dataset frame
    np.testing.assert_allclose(np.asarray(box["Boxes3D:half_sizes"][-1]), gt[:, 3:6] / 2, atol=1e-5)
    q = np.asarray(box["Boxes3D:quaternions"][-1], dtype=np.float64)  # xyzw; yaw-only boxes: (0, 0, sin ψ/2, cos ψ/2)
    expected = np.stack([np.zeros(len(gt)), np.zeros(len(gt)), np.sin(gt[:, 6] / 2), np.cos(gt[:, 6] / 2)], 1)
    assert np.allclose(np.abs((q * expected).sum(1)), 1.0, atol=1e-5)
    assert {"world/cams/0", "views/0/rgb", "world/points/depth/0", "world/points/model/0", "world/gaussians/app"} <= set(entities)
    # the depth points lie in the room (dataset frame): inside the synthetic grid's footprint
    pts = np.concatenate([np.asarray(entities[f"world/points/depth/{i}"]["Points3D:positions"][-1]) for i in range(3)])
    assert (np.abs(pts[:, :2]) < 3.3).all() and (pts[:, 2] > -0.1).all() and (pts[:, 2] < 2.7).all()


def test_camera_scale_recovers_the_metric_scale_of_the_predicted_cameras():
    from unisplat.tasks.downstream.det3d import camera_scale

    V = torch.eye(4).repeat(2, 3, 1, 1)
    V[:, 1, :3, 3] = torch.tensor([-0.4, 0.1, 0.0])
    V[:, 2, :3, 3] = torch.tensor([0.3, 0.0, -0.2])
    pred = V.clone()
    pred[0, :, :3, 3] *= 0.5  # half the scale: depth must be doubled
    pred[1, 1:, :3, :3] = pred[1, 1:, :3, :3].transpose(-1, -2)  # rotations change the centres' frame, not their norms
    assert camera_scale(pred[:1], V[:1]).tolist() == [pytest.approx(2.0)]
    assert camera_scale(V[:, :1], V[:, :1]).tolist() == [1.0, 1.0]  # one view: no baseline, scale 1


def test_depth_variants_run_and_are_labelled(synth_batch):
    context = synth_batch.context()
    outs = {}
    for depth in ("none", "model", "sensor"):
        torch.manual_seed(0)
        task = det_task(depth=depth)
        task.eval()
        with torch.no_grad():
            outs[depth] = task.predict_context(context)
        assert task.protocol()["input"].startswith("RGB-D" if depth == "sensor" else "RGB only")
    assert not torch.allclose(outs["none"].logits, outs["sensor"].logits)
    assert not torch.allclose(outs["none"].logits, outs["model"].logits)
    import dataclasses

    with pytest.raises(ValueError, match="sensor"):
        det_task(depth="sensor").predict_context(dataclasses.replace(context, depth=None))
