"""EWA projection: rotations, means2d / conics / depths against the reference, radii and culling rules."""

from __future__ import annotations

import kornia
import torch
from render_reference import reference_project
from render_scenes import NAMES, random_scene

from unisplat.render import rasterize
from unisplat.render.projection import project_gaussians, quat_to_rotmat


def test_rotation_matches_kornia_and_zero_is_identity():
    q = torch.randn(64, 4, generator=torch.Generator().manual_seed(0))
    want = kornia.geometry.conversions.quaternion_to_rotation_matrix(q / q.norm(dim=-1, keepdim=True))
    torch.testing.assert_close(quat_to_rotmat(q * 3.0), want, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(quat_to_rotmat(torch.zeros(2, 4)), torch.eye(3).expand(2, 3, 3))


def test_projection_matches_reference():
    scene = random_scene(cams=3, n=16, width=23, height=19, seed=2)
    scene["means"][0] = torch.tensor([0.0, 0.0, -9.0])  # behind some cameras
    proj = project_gaussians(scene["means"], scene["quats"], scene["scales"], scene["viewmats"], scene["Ks"],
                             23, 19, 0.01, 1e10, 0.3)  # fmt: skip
    for c in range(3):
        mean2d, conic, depth, visible, _ = reference_project(
            scene["means"], scene["quats"], scene["scales"], scene["viewmats"][c], scene["Ks"][c], 23, 19,
            0.01, 1e10, 0.3,
        )  # fmt: skip
        torch.testing.assert_close(proj.depths[c], depth)
        kept = proj.radii[c].gt(0).all(-1)
        assert visible[kept].all() and kept.sum() >= 8
        torch.testing.assert_close(proj.means2d[c][visible], mean2d[visible], rtol=1e-5, atol=1e-4)
        torch.testing.assert_close(proj.conics[c][visible], conic[visible], rtol=1e-4, atol=1e-6)
        a, b, cc = conic[visible].unbind(-1)
        det = a * cc - b * b
        radius = torch.ceil(3.33 * torch.sqrt(torch.stack([cc / det, a / det], -1)))
        inside = ((mean2d[visible] + radius > 0) & (mean2d[visible] - radius < torch.tensor([23.0, 19.0]))).all(-1)
        torch.testing.assert_close(proj.radii[c][visible].float(), torch.where(inside[:, None], radius, 0.0))


def test_footprints_outside_the_image_are_culled():
    scene = random_scene(n=3, seed=0)
    scene["viewmats"] = torch.eye(4)[None]
    scene["means"] = torch.tensor([[0.0, 0.0, 3.0], [30.0, 0.0, 3.0], [-2.1, 0.0, 3.0]])
    scene["scales"] = torch.full((3, 3), 0.1)
    _, _, meta = rasterize(*(scene[k] for k in NAMES), 23, 19)
    radii = meta["radii"][0]
    assert (radii[0] > 0).all() and (radii[1] == 0).all()
    x, r = meta["means2d"][0, 2, 0], radii[2, 0]
    assert x < 0 < x + r  # centre left of the image, footprint overlapping it: kept
