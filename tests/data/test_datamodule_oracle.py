"""Through the DataModule on the synthetic set, the oracle teacher agrees with the re-expressed ground truth."""

from __future__ import annotations

import pytest
import torch

from unisplat.data.datamodule import MultiViewDataModule
from unisplat.geometry.camera import decode_pose, project, transform_points, unproject

RES = 32


@pytest.fixture(scope="module")
def synth_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("synth")
    dm = MultiViewDataModule(root=str(root), synthetic={"scenes_per_split": {"train": 6}, "views": 4, "res": RES})
    dm.prepare_data()
    assert (root / "train" / "index.json").is_file()
    return root


def _batches(root, image_size, n=2):
    dm = MultiViewDataModule(root=str(root), batch_size=3, n_context=2, n_target=2, image_size=image_size,
                             batches_per_epoch=n, seed=4)  # fmt: skip
    return list(dm.train_dataloader())


@pytest.mark.parametrize("image_size", [(24, 32), (16, 16), (16, 24)], ids=["crop", "resize", "crop+resize"])
def test_decoded_teacher_pose_equals_the_ground_truth_cameras(synth_root, image_size):
    batches = _batches(synth_root, image_size)
    assert any(b.view_ids[:, 0].ne(0).any() for b in batches)  # some clips start at a view other than 0
    for batch in batches:
        viewmats, Ks = decode_pose(batch.teacher.pose_enc.double(), batch.hw)
        torch.testing.assert_close(viewmats, batch.cameras.viewmats.double(), atol=1e-5, rtol=0)
        torch.testing.assert_close(Ks, batch.cameras.Ks.double(), atol=1e-5 * Ks.abs().max().item(), rtol=0)
        centre = torch.tensor([image_size[1] / 2, image_size[0] / 2])
        assert batch.cameras.Ks[..., :2, 2].eq(centre).all()  # principal point centred


def test_after_crops_teacher_points_equal_unprojected_depth(synth_root):
    for batch in _batches(synth_root, (24, 32)):
        depth, cams = batch.depth.double(), batch.cameras
        points = unproject(depth, cams.Ks.double(), cams.viewmats.double())  # first-context frame
        valid = depth > 0
        scale = points.abs().amax(dim=(-2, -3, -4), keepdim=True)  # float16 rounding is relative to |p|
        err = ((batch.teacher.points.double() - points).abs() / scale)[valid]
        assert valid.float().mean() > 0.9 and err.max() < 2e-3


def test_after_resizes_teacher_points_keep_depth_and_project_inside_their_pixel(synth_root):
    for batch in _batches(synth_root, (16, 16)):
        cams = batch.cameras
        points = batch.teacher.points.double()
        cam_points = transform_points(cams.viewmats.double(), points)
        valid = batch.depth > 0
        torch.testing.assert_close(cam_points[..., 2][valid], batch.depth.double()[valid], atol=1e-3, rtol=2e-3)
        uv, _ = project(points, cams.Ks.double(), cams.viewmats.double())
        h, w = batch.hw
        grid = torch.stack(torch.meshgrid(torch.arange(h), torch.arange(w), indexing="ij")[::-1], -1).double()
        inside = ((uv - grid >= -1e-3) & (uv - grid < 1 + 1e-3)).all(-1)
        assert inside[valid].all()
