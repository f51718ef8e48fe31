import numpy as np
import pytest
import torch

from unisplat.viz import pca_colors


def test_first_component_follows_the_dominant_direction_across_views():
    g = torch.Generator().manual_seed(0)
    v, c, h, w = 2, 32, 12, 16
    signal = torch.linspace(-1, 1, v * h * w).reshape(v, 1, h, w)  # one scalar per pixel, spanning both views
    direction = torch.randn(c, generator=g)
    features = signal * direction[None, :, None, None] * 5 + 0.01 * torch.randn(v, c, h, w, generator=g)
    rgb = pca_colors(features)
    assert rgb.shape == (v, h, w, 3)
    assert rgb.min() >= 0 and rgb.max() <= 1
    corr = np.corrcoef(rgb[..., 0].flatten().numpy(), signal.flatten().numpy())[0, 1]
    assert abs(corr) > 0.99
    # the colour scale is shared: view 0 holds the low end of the signal, view 1 the high end
    assert (rgb[0, ..., 0].mean() - rgb[1, ..., 0].mean()).abs() > 0.5


def test_deterministic_and_fewer_channels():
    features = torch.randn(1, 2, 5, 5)
    a, b = pca_colors(features), pca_colors(features.clone())
    torch.testing.assert_close(a, b)
    torch.testing.assert_close(a[..., 2], torch.full((1, 5, 5), 0.5))  # only two components exist
    with pytest.raises(ValueError, match=r"expected features \[v, c, h, w\]"):
        pca_colors(torch.randn(2, 5, 5))
