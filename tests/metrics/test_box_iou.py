"""box3d_iou: exact oriented-box IoU against closed forms, Monte-Carlo volumes and its invariants."""

import math

import pytest
import torch
from scipy.spatial.transform import Rotation

from unisplat.geometry.boxes import points_in_boxes, transform_boxes
from unisplat.metrics import box3d_iou


@pytest.fixture(autouse=True, scope="module")
def one_torch_thread():
    """Many small tensor ops: on the shared 2-core machine a second intra-op thread only contends (10x slower)."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def _boxes(n: int, seed: int, spread: float = 0.6, euler: bool = True) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    centre = torch.randn(n, 3, generator=g, dtype=torch.float64) * spread
    size = torch.rand(n, 3, generator=g, dtype=torch.float64) * 1.5 + 0.2
    angles = (torch.rand(n, 3, generator=g, dtype=torch.float64) * 2 - 1) * math.pi
    return torch.cat([centre, size, angles if euler else torch.zeros_like(angles)], dim=1)


def _aligned_iou(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Closed form for axis-aligned boxes: product of the 1-D overlaps over the union."""
    lo = torch.maximum(a[:, None, :3] - a[:, None, 3:6] / 2, b[None, :, :3] - b[None, :, 3:6] / 2)
    hi = torch.minimum(a[:, None, :3] + a[:, None, 3:6] / 2, b[None, :, :3] + b[None, :, 3:6] / 2)
    inter = (hi - lo).clamp_min(0).prod(-1)
    return inter / (a[:, None, 3:6].prod(-1) + b[None, :, 3:6].prod(-1) - inter)


def test_axis_aligned_boxes_match_the_closed_form():
    a, b = _boxes(40, 0, euler=False), _boxes(30, 1, euler=False)
    expected = _aligned_iou(a, b)
    assert (expected > 0.05).sum() > 100  # plenty of real overlaps, not just zeros
    torch.testing.assert_close(box3d_iou(a, b), expected, atol=1e-10, rtol=0)


def test_quarter_turns_are_axis_aligned_boxes_with_swapped_sizes():
    a, b = _boxes(20, 2, euler=False), _boxes(20, 3, euler=False)
    turned = b.clone()
    turned[:, 3], turned[:, 4], turned[:, 6] = b[:, 4], b[:, 3], math.pi / 2  # yaw 90°: x and y extents swap
    torch.testing.assert_close(box3d_iou(a, turned), _aligned_iou(a, b), atol=1e-10, rtol=0)
    rolled = b.clone()
    rolled[:, 4], rolled[:, 5], rolled[:, 7] = b[:, 5], b[:, 4], math.pi / 2  # 90° about x: y and z swap
    torch.testing.assert_close(box3d_iou(a, rolled), _aligned_iou(a, b), atol=1e-10, rtol=0)
    same = b.clone()
    same[:, 3], same[:, 4], same[:, 6] = b[:, 4], b[:, 3], -math.pi / 2
    torch.testing.assert_close(box3d_iou(b, same).diagonal(), torch.ones(20, dtype=torch.float64), atol=1e-10, rtol=0)


def test_oriented_boxes_match_monte_carlo_volumes():
    a, b = _boxes(5, 4, spread=0.3), _boxes(5, 5, spread=0.3)
    g = torch.Generator().manual_seed(6)
    n, half = 400_000, 2.0
    pts = (torch.rand(n, 3, generator=g, dtype=torch.float64) * 2 - 1) * half
    hit = points_in_boxes(pts, a)[:, :, None] & points_in_boxes(pts, b)[:, None, :]
    frac = hit.double().mean(0)
    inter = frac * (2 * half) ** 3
    sigma = torch.sqrt(frac * (1 - frac) / n) * (2 * half) ** 3  # standard error of the volume estimate
    va, vb = a[:, 3:6].prod(-1)[:, None], b[:, 3:6].prod(-1)[None, :]
    exact = box3d_iou(a, b)
    exact_inter = exact * (va + vb) / (1 + exact)  # invert IoU = I / (va + vb − I)
    assert (exact > 0.1).sum() >= 5
    assert ((exact_inter - inter).abs() <= 4.5 * sigma + 1e-3).all(), (exact_inter - inter).abs().max()


def test_touching_boxes_have_iou_zero():
    a = torch.tensor([[0.0, 0.0, 0.0, 2.0, 2.0, 2.0, 0.3, 0.2, -0.4]], dtype=torch.float64)
    R = torch.from_numpy(Rotation.from_euler("ZXY", [0.3, 0.2, -0.4]).as_matrix())
    touching = []
    for offset in ([2.0, 0, 0], [2.0, 2.0, 0], [2.0, 2.0, 2.0], [2.0, 0.7, -0.3]):  # face, edge, corner, shifted face
        centre = R @ torch.tensor(offset, dtype=torch.float64)
        touching.append([*centre.tolist(), 2.0, 2.0, 2.0, 0.3, 0.2, -0.4])
    iou = box3d_iou(a, torch.tensor(touching, dtype=torch.float64))
    assert iou.abs().max() < 1e-9
    apart = torch.tensor([[5.0, 0, 0, 1, 1, 1, 0, 0, 0]], dtype=torch.float64)
    assert box3d_iou(a, apart).item() == 0.0


def test_nested_boxes_give_the_volume_ratio():
    outer = torch.tensor([[0.0, 0.0, 0.0, 4.0, 3.0, 2.0, 0.5, -0.2, 0.1]], dtype=torch.float64)
    inner = torch.tensor([[0.1, -0.1, 0.0, 1.0, 0.8, 0.5, 1.3, 0.4, -0.7]], dtype=torch.float64)  # rotated inside
    inner[:, :3] = (torch.from_numpy(Rotation.from_euler("ZXY", [0.5, -0.2, 0.1]).as_matrix()) @ inner[0, :3])
    expected = 0.4 / 24.0
    assert box3d_iou(outer, inner).item() == pytest.approx(expected, abs=1e-12)
    assert box3d_iou(inner, outer).item() == pytest.approx(expected, abs=1e-12)
    # a box sharing a face plane with its container (same outward normal) is still counted once
    flush = torch.tensor([[1.0, 0.0, 0.0, 2.0, 3.0, 2.0, 0.0, 0.0, 0.0]], dtype=torch.float64)
    container = torch.tensor([[0.0, 0.0, 0.0, 4.0, 3.0, 2.0, 0.0, 0.0, 0.0]], dtype=torch.float64)
    assert box3d_iou(container, flush).item() == pytest.approx(0.5, abs=1e-12)


def test_nearly_coplanar_faces_are_counted_once_whatever_their_tilt_or_offset():
    """Boxes that almost share faces (a prediction close to its ground truth, a float32 round trip): the IoU stays
    near 1 and follows the geometry, however small the tilt or offset between the face planes."""
    T = torch.eye(4, dtype=torch.float64)
    T[:3, :3] = torch.from_numpy(Rotation.from_euler("ZXY", [0.7, 0.3, -0.2]).as_matrix())
    T[:3, 3] = torch.tensor([1.0, 2.0, 0.5])
    w, l = 1.0, 0.8
    gt = torch.tensor([[0.0, 0.0, 0.0, w, l, 0.6, 0.0, 0.0, 0.0]], dtype=torch.float64)
    for theta in (1e-12, 1e-9, 1e-6, 2e-5, 1e-3):  # a yaw about the shared centre: first order in θ
        turned = gt.clone()
        turned[0, 6] = theta
        expected = 1 - (w * w + l * l) * theta / (2 * w * l)
        iou = box3d_iou(transform_boxes(gt, T), transform_boxes(turned, T)).item()
        assert iou == pytest.approx(expected, abs=1e-7 + 10 * theta**2), theta
    for delta in (1e-13, 1e-11, 1e-9, 1e-7):  # one face moved out or in along its normal by delta
        for sign in (1.0, -1.0):
            moved = gt.clone()
            moved[0, 3] += 2 * sign * delta
            moved[0, 0] += sign * delta
            expected = min(w, w + 2 * sign * delta) / max(w, w + 2 * sign * delta)
            iou = box3d_iou(transform_boxes(gt, T), transform_boxes(moved, T)).item()
            assert iou == pytest.approx(expected, abs=1e-12), (delta, sign)
    boxes = _boxes(200, 11)
    rounded = box3d_iou(boxes, boxes.float().double()).diagonal()
    assert rounded.min() > 1 - 1e-5


def test_identity_symmetry_and_rigid_invariance():
    a, b = _boxes(30, 7), _boxes(25, 8)
    torch.testing.assert_close(box3d_iou(a, a).diagonal(), torch.ones(30, dtype=torch.float64), atol=1e-10, rtol=0)
    iou = box3d_iou(a, b)
    torch.testing.assert_close(iou, box3d_iou(b, a).T, atol=1e-10, rtol=0)
    assert (iou >= 0).all() and (iou <= 1 + 1e-12).all() and (iou > 0.05).sum() > 20
    T = torch.eye(4, dtype=torch.float64)
    T[:3, :3] = torch.from_numpy(Rotation.random(random_state=3).as_matrix())
    T[:3, 3] = torch.tensor([10.0, -4.0, 2.5])
    torch.testing.assert_close(box3d_iou(transform_boxes(a, T), transform_boxes(b, T)), iou, atol=1e-9, rtol=0)


def test_degenerate_zero_size_boxes_have_iou_zero():
    full = torch.tensor([[0.0, 0.0, 0.0, 2.0, 2.0, 2.0, 0.2, 0.0, 0.0]], dtype=torch.float64)
    flat = torch.tensor([[0.0, 0.0, 0.0, 1.0, 1.0, 0.0, 0.0, 0.0, 0.0],  # a square inside the box
                         [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],  # a point
                         [0.3, 0.0, 0.0, 0.0, 1.0, 0.5, 0.7, 0.1, 0.0]], dtype=torch.float64)
    assert box3d_iou(full, flat).abs().max() < 1e-12
    assert box3d_iou(flat, flat).abs().max() < 1e-12  # empty union: 0, also with itself
    assert torch.isfinite(box3d_iou(flat, full)).all()


def test_bad_boxes_are_refused_and_empty_sets_give_empty_matrices():
    assert box3d_iou(torch.zeros(0, 9), _boxes(3, 0)).shape == (0, 3)
    with pytest.raises(ValueError, match=r"\[N, >= 9\]"):
        box3d_iou(torch.zeros(2, 7), _boxes(3, 0))
    bad = _boxes(2, 0)
    bad[0, 3] = -1
    with pytest.raises(ValueError, match="sizes >= 0"):
        box3d_iou(bad, _boxes(3, 0))


def _halfspaces(box: torch.Tensor):
    """scipy's form A x + b <= 0 of the six faces of a box."""
    import numpy as np

    R = Rotation.from_euler("ZXY", box[6:9].numpy()).as_matrix()
    c, h = box[:3].numpy(), box[3:6].numpy() / 2
    rows = []
    for k in range(3):
        for sign in (1.0, -1.0):
            n = sign * R[:, k]
            rows.append([*n, -(n @ c + h[k])])
    return np.array(rows)


def test_oriented_boxes_match_scipys_halfspace_intersection_volumes():
    """An independent exact reference: qhull's half-space intersection, its convex hull volume."""
    import numpy as np
    from scipy.optimize import linprog
    from scipy.spatial import ConvexHull, HalfspaceIntersection

    a, b = _boxes(12, 9, spread=0.3), _boxes(12, 10, spread=0.3)
    iou = box3d_iou(a, b)
    checked = 0
    for i in range(len(a)):
        for j in range(len(b)):
            hs = np.concatenate([_halfspaces(a[i]), _halfspaces(b[j])])
            norm = np.linalg.norm(hs[:, :3], axis=1, keepdims=True)
            lp = linprog([0, 0, 0, -1], A_ub=np.hstack([hs[:, :3], norm]), b_ub=-hs[:, 3], bounds=[(None, None)] * 3 + [(0, 1)])
            if lp.status != 0 or lp.x[3] < 1e-3:  # no interior point: (nearly) disjoint
                assert iou[i, j] < 1e-3
                continue
            inter = ConvexHull(HalfspaceIntersection(hs, lp.x[:3]).intersections).volume
            va, vb = float(a[i, 3:6].prod()), float(b[j, 3:6].prod())
            assert float(iou[i, j]) == pytest.approx(inter / (va + vb - inter), abs=1e-9)
            checked += 1
    assert checked > 60
