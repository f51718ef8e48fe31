"""Camera head: every iteration returned, a plausible first camera, gradients, and refinement that learns."""

import math

import torch

from unisplat.geometry.camera import decode_pose, encode_pose
from unisplat.models.heads.camera import CameraHead, initial_pose_encoding
from unisplat.registry import HEADS


def test_every_iteration_is_returned_and_the_first_estimate_is_identity_at_60_degrees():
    torch.manual_seed(0)
    head = HEADS.build("camera", dim=32, trunk_depth=1, num_heads=4, iterations=3)
    preds = head(torch.randn(2, 3, 32))
    assert len(preds) == 3 and all(p.shape == (2, 3, 9) and p.dtype == torch.float32 for p in preds)
    start = initial_pose_encoding(60.0)
    assert torch.allclose(preds[0], start.expand(2, 3, 9), atol=0.05)
    assert not torch.equal(preds[0], preds[1])
    viewmats, Ks = decode_pose(preds[-1], (64, 64))
    assert torch.isfinite(viewmats).all() and torch.isfinite(Ks).all()
    f = 32 / math.tan(math.radians(30))
    assert torch.allclose(Ks[..., 0, 0], torch.full((2, 3), f), rtol=0.1)
    eye = torch.eye(3).expand(2, 3, 3, 3)
    assert torch.allclose(viewmats[..., :3, :3], eye, atol=0.1)


def test_every_parameter_gets_a_gradient():
    head = CameraHead(32, trunk_depth=2, num_heads=4, iterations=2)
    preds = head(torch.randn(1, 2, 32))
    sum(p.square().sum() for p in preds).backward()
    missing = [n for n, p in head.named_parameters() if p.grad is None or not p.grad.abs().sum() > 0]
    assert not missing


def test_head_learns_a_target_pose():
    torch.manual_seed(0)
    head = CameraHead(32, trunk_depth=1, num_heads=4, iterations=2)
    tokens = torch.randn(1, 2, 32)
    R = torch.tensor([[math.cos(0.2), 0.0, math.sin(0.2)], [0.0, 1.0, 0.0], [-math.sin(0.2), 0.0, math.cos(0.2)]])
    viewmats = torch.eye(4).repeat(1, 2, 1, 1)
    viewmats[0, 1, :3, :3] = R
    viewmats[0, 1, :3, 3] = torch.tensor([0.3, 0.0, 0.1])
    K = torch.tensor([[50.0, 0, 32], [0, 50.0, 32], [0, 0, 1]]).expand(1, 2, 3, 3)
    target = encode_pose(viewmats, K, (64, 64))
    opt = torch.optim.Adam(head.parameters(), lr=1e-3)
    losses = []
    for _ in range(60):
        loss = (head(tokens)[-1] - target).abs().mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert losses[-1] < 0.2 * losses[0]
