"""A tiny EmbodiedScan release fabricated in its exact layout: info pkl, posed images, occupancy, grounding json."""

from __future__ import annotations

import json
import pickle
from pathlib import Path

import numpy as np
from PIL import Image

from unisplat.data.converters.embodiedscan_classes import DETECTION_CLASSES, OCCUPANCY_CLASSES

HW = (12, 16)
# raw category ids of the fixture's metainfo (as the release numbers them: not the class-list order)
CATEGORIES = {"chair": 31, "table": 7, "floor": 2, "wall": 5, "not a listed class": 300, "bed": 44}
DEPTH_M = 2.5


def _rotation(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def cam2global(i: int) -> np.ndarray:
    """Camera-to-world (OpenCV axes) of image i: looking along +y of the world, yawed a little, 1.5 m up."""
    look = np.array([[1.0, 0, 0], [0, 0, 1], [0, -1, 0]])  # camera x -> world x, y (down) -> -z, z -> +y
    T = np.eye(4)
    T[:3, :3] = _rotation(0.1 * i) @ look
    T[:3, 3] = [0.2 * i, -1.0, 1.5]
    return T


AXIS_ALIGN = np.eye(4)
AXIS_ALIGN[:3, :3] = _rotation(0.3)
AXIS_ALIGN[:3, 3] = [0.5, -0.25, 0.0]
CAM2IMG = np.array([[14.0, 0, 7.5, 0], [0, 14.0, 5.5, 0], [0, 0, 1, 0], [0, 0, 0, 1]])


def write_release(root: Path, n_images: int = 6) -> dict:
    """Write the release under ``root``; return what the converter must recover."""
    scans = []
    for dataset, scan, shift in (("scannet", "scene0000_00", 1000), ("matterport3d", "bldg/region0", 4000)):
        sample_idx = f"{dataset}/{scan}"
        folder = root / dataset / "posed_images" / scan.replace("/", "_")
        folder.mkdir(parents=True)
        images = []
        for i in range(n_images):
            rgb = np.full((*HW, 3), 40 * i, np.uint8)
            Image.fromarray(rgb).save(folder / f"{i:05d}.jpg")
            Image.fromarray(np.full(HW, int(DEPTH_M * shift), np.uint16)).save(folder / f"{i:05d}.png")
            images.append({
                "img_path": f"{dataset}/posed_images/{scan.replace('/', '_')}/{i:05d}.jpg",
                "depth_path": f"{dataset}/posed_images/{scan.replace('/', '_')}/{i:05d}.png",
                "cam2global": cam2global(i), "visible_instance_ids": np.array([0, 1] if i % 2 else [1]),
            })  # fmt: skip
        instances = [
            {"bbox_3d": [1.0, 2.0, 0.5, 0.6, 0.6, 1.0, 0.3, 0.0, 0.0], "bbox_label_3d": 31, "bbox_id": 0},
            {"bbox_3d": [0.0, 3.0, 0.4, 1.2, 0.8, 0.8, -1.0, 0.1, 0.0], "bbox_label_3d": 7, "bbox_id": 1},
            {"bbox_3d": [2.0, 2.0, 0.4, 0.5, 0.5, 0.5, 0.0, 0.0, 0.0], "bbox_label_3d": 300, "bbox_id": 2},
            {"bbox_3d": [-1.0, 2.0, 0.4, 2.0, 1.5, 0.6, 1.57, 0.0, 0.0], "bbox_label_3d": 44, "bbox_id": 3},
        ]
        scans.append({
            "sample_idx": sample_idx, "axis_align_matrix": AXIS_ALIGN, "cam2img": CAM2IMG, "depth_cam2img": CAM2IMG,
            "images": images, "instances": instances,
        })  # fmt: skip
    info = {"metainfo": {"categories": CATEGORIES, "DATASET": "EmbodiedScan"}, "data_list": scans}
    with open(root / "embodiedscan_infos_val.pkl", "wb") as f:
        pickle.dump(info, f, protocol=4)
    # occupancy of the ScanNet scan: a floor voxel, a chair voxel, an unmapped category, a voxel never visible
    occ = np.array([[0, 0, 0, 2], [5, 6, 3, 31], [7, 7, 7, 300], [39, 39, 15, 5]], dtype=np.int64)
    occ_dir = root / "scannet" / "scans" / "scene0000_00" / "occupancy"
    occ_dir.mkdir(parents=True)
    np.save(occ_dir / "occupancy.npy", occ)
    masks = []
    for i in range(n_images):
        mask = np.zeros((40, 40, 16), bool)
        mask[: 10 + i, :10, :8] = True  # grows with i; never reaches voxel (39, 39, 15)
        masks.append({"visible_occupancy": mask})
    with open(occ_dir / "visible_occupancy.pkl", "wb") as f:
        pickle.dump(masks, f, protocol=4)
    vg = [
        {"scan_id": "scannet/scene0000_00", "text": "the chair left of the table", "target_id": 0,
         "distractor_ids": [], "anchors": ["table"], "anchor_ids": [1], "tokens_positive": [[4, 9]]},
        {"scan_id": "scannet/scene0000_00", "text": "the table and the bed", "target_id": [1, 3],
         "distractor_ids": [5, 6, 7, 8], "anchors": [], "anchor_ids": [], "tokens_positive": [[4, 9], [18, 21]]},
        {"scan_id": "scannet/scene0000_00", "text": "the lost lamp", "target_id": 42, "distractor_ids": []},
        {"scan_id": "3rscan/not-in-the-pkl", "text": "the sofa", "target_id": 0, "distractor_ids": []},
    ]  # fmt: skip
    (root / "embodiedscan_val_vg.json").write_text(json.dumps(vg))
    return {
        "boxes_class": [DETECTION_CLASSES.index("chair") + 1, DETECTION_CLASSES.index("table") + 1,
                        DETECTION_CLASSES.index("bed") + 1],
        "occ_labels": {(0, 0, 0): OCCUPANCY_CLASSES.index("floor") + 1, (5, 6, 3): OCCUPANCY_CLASSES.index("chair") + 1,
                       (7, 7, 7): 255, (39, 39, 15): OCCUPANCY_CLASSES.index("wall") + 1},
    }  # fmt: skip


class _RunsCode:
    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        import os

        return (os.system, (f"touch {self.marker}",))


def write_unsafe_pkl(path: Path, marker: Path) -> None:
    """An info pkl carrying an object whose unpickling would call os.system (creating ``marker``)."""
    with open(path, "wb") as f:
        pickle.dump({"metainfo": {"categories": {}}, "data_list": [_RunsCode(marker)]}, f)
