"""A reconstruction as a Rerun recording: views as camera images, predicted cameras as frusta, rendered depth,
semantic PCA, query relevance and the exported Gaussians as ellipsoids (model resolution, model frame)."""

from __future__ import annotations

import re
from pathlib import Path
from typing import TYPE_CHECKING

from unisplat.viz.recording import RecordingFile
from unisplat.viz.rerun_log import (
    log_cameras,
    log_depth,
    log_gaussians,
    log_pca_features,
    log_scalar_map,
    log_views,
    to_numpy,
)

if TYPE_CHECKING:
    from unisplat.reconstruction.result import Reconstruction

CAMERAS = "world/cameras"


def _slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9_]+", "_", text.strip()).strip("_") or "query"


def write_recording(rec: "Reconstruction", path: str | Path, max_gaussians: int = 20_000) -> Path:
    """Write ``rec`` to a Rerun ``.rrd`` at ``path`` (atomically); returns the path."""
    with RecordingFile(path) as recording:
        stream = recording.stream
        cams = rec.cameras
        log_cameras(stream, CAMERAS, cams.viewmats[0], cams.Ks[0], cams.hw)
        log_views(stream, CAMERAS, rec.inputs.images, name="rgb")
        log_views(stream, CAMERAS, rec.render_rgb.clamp(0, 1), name="render")
        log_depth(stream, CAMERAS, rec.depth)
        log_pca_features(stream, CAMERAS, rec.semantic_maps.float(), image_hw=cams.hw)  # H/2 maps, full frusta
        if rec.relevance_pixels is not None:
            for text, maps in zip(rec.queries, rec.relevance_pixels):
                log_scalar_map(stream, CAMERAS, maps.clamp(min=0), name=f"relevance_{_slug(text)}")
        g = rec.gaussians
        rgb = g.features.get("rgb")
        log_gaussians(
            stream, f"world/gaussians_{rec.gaussian_set}", g.means[0], g.quats[0], g.scales[0],
            colors=None if rgb is None else to_numpy(rgb[0]), opacities=g.opacities[0], max_count=max_gaussians,
        )  # fmt: skip
    return Path(path)


__all__ = ["write_recording"]
