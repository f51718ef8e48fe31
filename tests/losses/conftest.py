"""Fixtures for the loss tests: ground-truth clips from the synthetic generator."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest
import torch

from unisplat.data.synthetic.generate import generate_scene
from unisplat.geometry.camera import relative_viewmats, unproject


class FixedTextEncoder:
    """A deterministic 8-d class embedding; the geometry tests never read the semantics."""

    name, version, dim = "fixed-test", "1", 8

    def encode(self, texts: list[str]) -> torch.Tensor:
        return torch.randn(len(texts), self.dim, generator=torch.Generator().manual_seed(0))


@dataclass
class GroundTruth:
    images: torch.Tensor  # [1, v, 3, h, w]
    viewmats: torch.Tensor  # [1, v, 4, 4], relative to view 0
    Ks: torch.Tensor  # [1, v, 3, 3]
    depth: torch.Tensor  # [1, v, 1, h, w]
    points: torch.Tensor  # [1, v, h, w, 3] in view 0's frame
    labels: torch.Tensor  # [1, v, h, w]


def ground_truth(seed: int, views: int = 2, res: int = 64, overlap: float = 0.7) -> GroundTruth:
    s = generate_scene(seed, views=views, res=res, overlap=overlap, sem_encoder=FixedTextEncoder())
    images = torch.from_numpy(s["rgb"]).float().permute(0, 3, 1, 2)[None] / 255.0
    viewmats = relative_viewmats(torch.from_numpy(s["cams"]))[None]
    Ks = torch.from_numpy(s["K"])[None]
    depth = torch.from_numpy(s["depth"].astype(np.float32))[None]
    labels = torch.from_numpy(s["label"].astype(np.int64))[None]
    return GroundTruth(images, viewmats, Ks, depth[:, :, None], unproject(depth, Ks, viewmats), labels)


@pytest.fixture(scope="session")
def synthetic_clips() -> list[GroundTruth]:
    """Eight 2-view 64² clips (seeds 0–7) with overlapping views."""
    return [ground_truth(seed) for seed in range(8)]
