"""Boxes and occupancy stay in the dataset frame; ``Batch.world_from_model`` relates the model frame to it."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from unisplat.data.synthetic.annotations import GRID_ORIGIN, VOXEL
from unisplat.data.synthetic.generate import generate_scene
from unisplat.data.views import ViewSelection, collate_clips, prepare_clip
from unisplat.geometry.boxes import boxes_to_model, points_in_boxes
from unisplat.geometry.camera import transform_points, unproject

OBJECT_CLASSES = range(4, 9)  # chair, table, sofa, bed, other: the classes with boxes


@pytest.fixture(scope="module")
def batch():
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        samples = [generate_scene(seed, views=4, res=48) for seed in (3, 4, 5)]
    finally:
        torch.set_num_threads(before)
    # first context view is clip view 2 (not the clip's first), and a resize that resamples every view
    clips = [prepare_clip(s, ViewSelection((2, 0), (3,)), image_size=(40, 40)) for s in samples]
    return collate_clips(clips), samples


def _model_points(batch, i: int) -> torch.Tensor:
    """[v, h, w, 3] ground-truth-depth points of sample i in the model frame (batch cameras)."""
    return unproject(batch.depth[i].double(), batch.cameras.Ks[i].double(), batch.cameras.viewmats[i].double())


def test_world_from_model_is_the_first_context_camera_pose_in_the_dataset_frame(batch):
    batch, samples = batch
    assert batch.world_from_model.shape == (3, 4, 4)
    for i, s in enumerate(samples):
        expected = np.linalg.inv(s["cams"][2].astype(np.float64))
        torch.testing.assert_close(batch.world_from_model[i].double(), torch.from_numpy(expected), atol=1e-5, rtol=0)
        torch.testing.assert_close(batch.boxes[i], torch.from_numpy(s["boxes"]))  # passed through, dataset frame
        torch.testing.assert_close(batch.occupancy[i], torch.from_numpy(s["occ"].astype(np.int64)))
    assert batch.context().world_from_model is batch.world_from_model


def test_depth_points_of_each_class_lie_in_its_boxes_after_world_from_model(batch):
    batch, _ = batch
    checked = 0
    for i in range(len(batch.keys)):
        world = transform_points(batch.world_from_model[i].double(), _model_points(batch, i).reshape(-1, 3))
        labels, boxes = batch.labels[i].reshape(-1), batch.boxes[i].double()
        for c in OBJECT_CLASSES:
            pts = world[labels == c]
            if len(pts) == 0:
                continue
            own = boxes[boxes[:, 9] == c]
            inside = points_in_boxes(pts, own, margin=VOXEL).any(dim=1)
            assert inside.all(), (batch.keys[i], c, int((~inside).sum()), len(pts))
            checked += len(pts)
            # the same points in the model frame are NOT inside the dataset-frame boxes: the frames differ
            model_pts = _model_points(batch, i).reshape(-1, 3)[labels == c]
            assert points_in_boxes(model_pts, own, margin=VOXEL).any(dim=1).float().mean() < 0.5
            # ...but they are inside the boxes carried into the model frame
            assert points_in_boxes(model_pts, boxes_to_model(own, batch.world_from_model[i]), margin=VOXEL).any(1).all()
    assert checked > 500


def test_occupied_voxels_hold_the_world_depth_points_of_their_class(batch):
    """Each object pixel's world point falls in (or one voxel from) a voxel labelled with its class."""
    batch, _ = batch
    near = torch.stack(torch.meshgrid(*[torch.arange(-1, 2)] * 3, indexing="ij"), -1).reshape(-1, 3)
    agree = []
    for i in range(len(batch.keys)):
        world = transform_points(batch.world_from_model[i].double(), _model_points(batch, i).reshape(-1, 3))
        labels = batch.labels[i].reshape(-1)
        grid = {tuple(ijk): lab for *ijk, lab in batch.occupancy[i].tolist()}
        ijk = torch.floor((world - torch.from_numpy(GRID_ORIGIN)) / VOXEL).long()
        for p, lab in zip(ijk.tolist(), labels.tolist()):
            if lab in OBJECT_CLASSES:
                agree.append(any(grid.get(tuple(q)) == lab for q in (torch.tensor(p) + near).tolist()))
    assert len(agree) > 500 and np.mean(agree) > 0.99
