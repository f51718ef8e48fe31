"""The synthetic generator: exact geometry across views, determinism, schema, textures, labels and splits."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from unisplat.data.schema import validate_sample
from unisplat.data.shards import class_counts, iter_samples, read_evaluation_index, read_index
from unisplat.data.synthetic import (
    CLASSES,
    context_overlap,
    context_views,
    ensure_synthetic,
    evaluation_entry,
    generate_scene,
    overlap_tag,
    write_synthetic_split,
)
from unisplat.data.synthetic.annotations import GRID_ORIGIN, GRID_SHAPE, VOXEL
from unisplat.data.synthetic.cameras import sample_cameras
from unisplat.data.synthetic.generate import trace
from unisplat.data.teachers.oracle import semantic_features
from unisplat.data.synthetic.raycast import Boxes, intersect_boxes
from unisplat.data.synthetic.scene import sample_layout
from unisplat.data.synthetic.textures import KINDS, albedo, material_table, sample_material
from unisplat.geometry.camera import decode_pose, project, relative_viewmats, transform_points, unproject
from unisplat.text import build_text_encoder

RES = 48
OBJECT_CLASSES = range(4, 9)


@pytest.fixture(autouse=True, scope="module")
def one_torch_thread():
    """These tests run many small tensor ops; on a shared 2-core machine extra intra-op threads only contend."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope="module")
def scenes(one_torch_thread) -> list[dict]:
    return [generate_scene(seed, views=4, res=RES) for seed in range(6)]


def _t(a: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(a)).float()


def _world_points(s: dict) -> torch.Tensor:
    """[v, h, w, 3] world points of every pixel from the stored depth."""
    return unproject(_t(s["depth"]), _t(s["K"]), _t(s["cams"]))


def _bilinear(img: torch.Tensor, uv: torch.Tensor) -> torch.Tensor:
    """Sample [h, w] at pixel coordinates [n, 2] (centres at +0.5; align_corners=False)."""
    h, w = img.shape
    grid = torch.stack([2 * uv[:, 0] / w - 1, 2 * uv[:, 1] / h - 1], -1)[None, None]
    return F.grid_sample(img[None, None], grid, mode="bilinear", align_corners=False)[0, 0, 0]


def test_geometry_is_exact_across_views(scenes):
    rel_errors, label_agree, n_pairs = [], [], 0
    for s in scenes:
        depth, K, cams, label = _t(s["depth"]), _t(s["K"]), _t(s["cams"]), torch.from_numpy(s["label"])
        world = _world_points(s)
        for i in range(4):
            for j in range(4):
                if i == j:
                    continue
                uv, z = project(world[i].reshape(-1, 3), K[j], cams[j])
                inside = (uv[:, 0] >= 1) & (uv[:, 0] <= RES - 1) & (uv[:, 1] >= 1) & (uv[:, 1] <= RES - 1) & (z > 0)
                col, row = uv[:, 0].long().clamp(0, RES - 1), uv[:, 1].long().clamp(0, RES - 1)
                nearest = depth[j][row, col]
                visible = inside & ((z - nearest).abs() < 0.02 * nearest)
                if visible.sum() < 20:
                    continue
                n_pairs += 1
                d_bil = _bilinear(depth[j], uv[visible])
                rel_errors.append(((z[visible] - d_bil).abs() / z[visible]))
                label_agree.append(label[j][row, col][visible] == label[i].reshape(-1)[visible])
    assert n_pairs >= 20
    rel = torch.cat(rel_errors)
    assert rel.numel() > 5000
    assert rel.median() < 2e-3, f"median relative depth error {rel.median():.2e}"
    assert torch.cat(label_agree).float().mean() > 0.9


def test_depth_is_camera_z_and_surfaces_are_where_labels_say(scenes):
    for s in scenes:
        world, label = _world_points(s), torch.from_numpy(s["label"]).long()
        lx, ly, lz = s["meta"]["room_size"]
        floor, ceiling, wall = world[label == 2], world[label == 3], world[label == 1]
        assert floor.shape[0] > 0 and wall.shape[0] > 0
        torch.testing.assert_close(floor[:, 2], torch.zeros(len(floor)), atol=5e-3, rtol=0)
        if len(ceiling):
            torch.testing.assert_close(ceiling[:, 2], torch.full((len(ceiling),), lz), atol=5e-3, rtol=0)
        to_wall = torch.minimum((wall[:, 0].abs() - lx / 2).abs(), (wall[:, 1].abs() - ly / 2).abs())
        assert to_wall.max() < 1e-2


def test_same_seed_is_identical_and_different_seeds_differ(scenes):
    again = generate_scene(0, views=4, res=RES)
    first = scenes[0]
    for name in ("rgb", "cams", "K", "depth", "label", "boxes", "occ"):
        assert np.array_equal(first[name], again[name]), name
    for name, value in first["teacher"].items():
        other = again["teacher"][name]
        assert np.array_equal(value, other) if isinstance(value, np.ndarray) else value == other
    assert first["refer"] == again["refer"] and first["meta"] == again["meta"]
    assert not np.array_equal(scenes[0]["rgb"], scenes[1]["rgb"])
    assert not np.array_equal(scenes[0]["cams"], scenes[1]["cams"])


def test_schema_dtypes_and_shapes(scenes):
    s = scenes[0]
    validate_sample(s, "generated")
    assert re.fullmatch(r"[^.]+", s["__key__"])
    expect = {"rgb": (np.uint8, (4, RES, RES, 3)), "cams": (np.float32, (4, 4, 4)), "K": (np.float32, (4, 3, 3)),
              "depth": (np.float16, (4, RES, RES)), "label": (np.uint8, (4, RES, RES))}
    for name, (dtype, shape) in expect.items():
        assert s[name].dtype == dtype and s[name].shape == shape, name
    t = s["teacher"]
    assert t["pose_enc"].dtype == np.float32 and t["pose_enc"].shape == (4, 9)
    assert t["points"].dtype == np.float16 and t["points"].shape == (4, RES, RES, 3)
    assert t["conf"].dtype == np.float16 and np.all(t["conf"] == 1)
    assert t["sem"].dtype == np.float16 and t["sem"].shape == (4, 64, RES // 2, RES // 2)
    assert isinstance(t["names"], str) and isinstance(t["versions"], str) and "builtin" in t["versions"]
    assert s["boxes"].dtype == np.float32 and s["boxes"].shape[1] == 10 and len(s["boxes"]) >= 2
    assert s["occ"].dtype == np.int16 and s["occ"].shape[1] == 4
    assert set(np.unique(s["label"])) <= set(range(1, len(CLASSES) + 1))


def test_bad_arguments_raise_clear_errors():
    with pytest.raises(ValueError, match="even"):
        generate_scene(0, views=2, res=33)
    with pytest.raises(ValueError, match="overlap"):
        generate_scene(0, views=2, res=16, overlap=1.5)
    with pytest.raises(ValueError, match="dots"):
        generate_scene(0, views=2, res=16, key="a.b")
    with pytest.raises(ValueError, match="seed"):
        generate_scene(-1, views=2, res=16)


def test_teacher_fields_are_written_as_a_teacher_would(scenes):
    for s in scenes[:3]:
        cams, K = torch.from_numpy(s["cams"]).double(), torch.from_numpy(s["K"]).double()
        t = s["teacher"]
        rel = relative_viewmats(cams)
        viewmats, Ks = decode_pose(torch.from_numpy(t["pose_enc"]).double(), (RES, RES))
        torch.testing.assert_close(viewmats, rel, atol=1e-5, rtol=0)
        torch.testing.assert_close(Ks, K, atol=1e-3, rtol=1e-5)
        torch.testing.assert_close(viewmats[0], torch.eye(4, dtype=torch.float64), atol=1e-6, rtol=0)
        # points are in view 0's camera frame: view i's camera sees them at its own depth
        points = torch.from_numpy(t["points"].astype(np.float32)).double()
        cam_i = transform_points(rel, points.reshape(4, -1, 3)).reshape(4, RES, RES, 3)
        depth = torch.from_numpy(s["depth"].astype(np.float64))
        torch.testing.assert_close(cam_i[..., 2], depth, atol=5e-3, rtol=2e-3)


def test_semantic_features_are_class_name_embeddings_at_half_resolution(scenes):
    s = scenes[0]
    enc = build_text_encoder("builtin")
    names = enc.encode(list(CLASSES))
    label = torch.from_numpy(s["label"]).long()
    sem = torch.from_numpy(s["teacher"]["sem"].astype(np.float32))
    blocks = label.reshape(4, RES // 2, 2, RES // 2, 2).permute(0, 1, 3, 2, 4).reshape(4, RES // 2, RES // 2, 4)
    uniform = (blocks == blocks[..., :1]).all(-1)
    feats = sem.permute(0, 2, 3, 1)[uniform]  # [n, 64]
    expected = names[blocks[..., 0][uniform] - 1]
    torch.testing.assert_close(feats, expected, atol=2e-3, rtol=0)
    # area average on boundaries; label 0 contributes zero
    table = torch.cat([torch.zeros(1, 64), names])
    tiny = torch.tensor([[[0, 4], [4, 4]]])
    torch.testing.assert_close(semantic_features(tiny, table)[0, :, 0, 0], 0.75 * names[3])


def test_textures_are_not_flat():
    rng = np.random.default_rng(0)
    surfaces = ["wall", "floor", "ceiling", "chair", "table", "sofa", "bed", "other"]
    materials = [sample_material(rng, surf) for surf in surfaces for _ in range(8)]
    assert {m.kind for m in materials} == set(range(len(KINDS)))
    axis = torch.linspace(0, 1, 32)
    g = torch.stack(torch.meshgrid(axis, axis, indexing="ij"), -1).reshape(-1, 2)  # a 1 m patch
    table = material_table(materials)
    for m in range(len(materials)):
        colour = albedo(table, torch.full((len(g),), m), g + 3.0 * m)
        assert colour.std(0).max() > 0.03, (m, materials[m])
    n_regions = 0
    for seed in range(4):  # the albedo of every surface the cameras see varies (shading aside)
        rng = np.random.default_rng(seed)
        layout = sample_layout(rng)
        w2c, K = sample_cameras(rng, layout, 3, (RES, RES), overlap=0.5)
        _, label, material, uv = trace(layout, torch.tensor(w2c).float(), torch.tensor(K).float(), (RES, RES))
        grey = albedo(material_table(layout.materials), material.reshape(-1), uv.reshape(-1, 2)).mean(-1)
        region_ids = material.reshape(-1) * 16 + label.reshape(-1)  # one surface = a material on one class
        for r in region_ids.unique():
            region = grey[region_ids == r]
            if region.numel() >= 100:
                n_regions += 1
                assert region.std() > 0.02, (seed, int(r), float(region.std()))
    assert n_regions >= 12


def _inside_some_box(points: torch.Tensor, boxes: np.ndarray, tol: float) -> torch.Tensor:
    inside = torch.zeros(len(points), dtype=torch.bool)
    for box in torch.from_numpy(boxes).double():
        c, size, yaw = box[:3], box[3:6], box[6]
        d = points - c
        local = torch.stack([torch.cos(yaw) * d[:, 0] + torch.sin(yaw) * d[:, 1],
                             -torch.sin(yaw) * d[:, 0] + torch.cos(yaw) * d[:, 1], d[:, 2]], -1)
        inside |= (local.abs() <= size / 2 + tol).all(-1)
    return inside


def test_boxes_contain_their_objects_depth_points(scenes):
    for s in scenes:
        world, label, boxes = _world_points(s).double(), torch.from_numpy(s["label"]), s["boxes"]
        assert np.all(boxes[:, 7:9] == 0)  # gravity aligned: only the z (yaw) angle of euler ZXY is used
        for k in OBJECT_CLASSES:
            pts = world[label == k]
            if len(pts) == 0:
                continue
            own = _inside_some_box(pts, boxes[boxes[:, 9] == k], tol=0.02)
            assert own.float().mean() > 0.98, (s["__key__"], CLASSES[k - 1])


def test_occupancy_voxels_hold_the_labels_of_the_surfaces_seen(scenes):
    agree = []
    for s in scenes:
        occ = s["occ"].astype(np.int64)
        assert (occ[:, :3] >= 0).all() and (occ[:, :3] < np.array(GRID_SHAPE)).all()
        grid = np.zeros(GRID_SHAPE, np.int64)
        grid[tuple(occ[:, :3].T)] = occ[:, 3]
        world = _world_points(s).numpy().reshape(-1, 3)
        label = s["label"].reshape(-1)
        idx = np.clip(np.floor((world - GRID_ORIGIN) / VOXEL).astype(int), 0, np.array(GRID_SHAPE) - 1)
        voxel = grid[tuple(idx.T)]
        assert (voxel > 0).mean() > 0.97  # every visible surface point lies in an occupied voxel
        agree.append(voxel == label)
    assert np.concatenate(agree).mean() > 0.85


def test_referring_expressions_single_out_their_targets(scenes):
    n_relational = 0
    for s in scenes:
        boxes = s["boxes"]
        for prompt in s["refer"]:
            target = prompt["target"]
            cls = int(boxes[target, 9])
            name = CLASSES[cls - 1] if cls != 8 else "other object"
            assert prompt["text"].startswith(("the " + name, f"the largest {name}", f"the smallest {name}"))
            assert prompt["distractors"] == int((boxes[:, 9] == cls).sum()) - 1
            match = re.fullmatch(rf"the {name} (closest to|farthest from) the (.+)", prompt["text"])
            if match:
                n_relational += 1
                anchor_name = match.group(2)
                anchor_cls = 8 if anchor_name == "other object" else CLASSES.index(anchor_name) + 1
                anchor = np.flatnonzero(boxes[:, 9] == anchor_cls)
                assert len(anchor) == 1
                members = np.flatnonzero(boxes[:, 9] == cls)
                dist = np.linalg.norm(boxes[members, :3] - boxes[anchor[0], :3], axis=1)
                pick = members[np.argmin(dist) if match.group(1) == "closest to" else np.argmax(dist)]
                assert pick == target
    assert n_relational > 0


def _face_plane_reference(origins, dirs, boxes: Boxes) -> torch.Tensor:
    """Nearest hit by intersecting each box's 6 face planes and keeping points inside the face."""
    c, s = torch.cos(boxes.yaw), torch.sin(boxes.yaw)
    axes = torch.stack([torch.stack([c, s, 0 * c], -1), torch.stack([-s, c, 0 * c], -1),
                        torch.tensor([0.0, 0.0, 1.0]).expand(len(c), 3)], 1)  # [n, a, 3] box axes in world
    best = torch.full(dirs.shape[:2], float("inf"))
    for sign in (-1.0, 1.0):
        plane_pt = boxes.centres[:, None, :] + sign * boxes.half[..., None] * axes  # [n, a, 3]
        num = torch.einsum("vnak,nak->vna", plane_pt[None] - origins[:, None, None], axes)
        t = num[:, None] / torch.einsum("vpk,nak->vpna", dirs, axes)  # [v, p, n, a]
        hit = origins[:, None, None, None] + t[..., None] * dirs[:, :, None, None]
        local = torch.einsum("vpnak,nbk->vpnab", hit - boxes.centres[None, None, :, None], axes)
        ok = (local.abs() <= boxes.half[None, None, :, None] * (1 + 1e-4) + 1e-5).all(-1) & (t > 1e-6)
        best = torch.minimum(best, torch.where(ok, t, torch.full_like(t, float("inf"))).amin(dim=(-1, -2)))
    return best


def test_culled_ray_casting_matches_dense_and_a_face_plane_reference():
    g = torch.Generator().manual_seed(0)
    boxes = Boxes(torch.rand(6, 3, generator=g) * 4 - 2, torch.rand(6, 3, generator=g) * 0.4 + 0.1,
                  torch.rand(6, generator=g) * 6)
    groups = (Boxes(torch.zeros(2, 3), torch.full((2, 3), 3.0), torch.zeros(2)), torch.tensor([0, 0, 0, 1, 1, 1]))
    origins = torch.tensor([[0.0, 0.0, 5.0], [4.0, 1.0, 0.0]])
    targets = boxes.centres[torch.randint(0, 6, (2, 500), generator=g)] + torch.randn(2, 500, 3, generator=g) * 0.3
    dirs = targets - origins[:, None]
    t_dense, i_dense = intersect_boxes(origins, dirs, boxes)
    t_cull, i_cull = intersect_boxes(origins, dirs, boxes, groups)
    assert torch.equal(i_dense, i_cull) and (i_dense >= 0).sum() > 200 and (i_dense < 0).sum() > 20
    torch.testing.assert_close(t_dense, t_cull)
    torch.testing.assert_close(t_dense, _face_plane_reference(origins, dirs, boxes), atol=1e-4, rtol=1e-4)


def test_context_overlap_known_values(scenes):
    s = scenes[0]
    depth, K, cams = _t(s["depth"]), _t(s["K"]), _t(s["cams"])
    same = context_overlap(depth[[0, 0]], K[[0, 0]], cams[[0, 0]], [0, 1])
    assert same > 0.99
    flipped = cams[[0, 0]].clone()
    flipped[1, :3, :3] = torch.diag(torch.tensor([-1.0, 1.0, -1.0])) @ flipped[1, :3, :3]  # turn around
    flipped[1, :3, 3] = torch.diag(torch.tensor([-1.0, 1.0, -1.0])) @ flipped[1, :3, 3]
    assert context_overlap(depth[[0, 0]], K[[0, 0]], flipped, [0, 1]) < 0.01
    assert overlap_tag(0.2) == "small" and overlap_tag(0.4) == "medium" and overlap_tag(0.7) == "large"
    assert overlap_tag(0.01) is None and overlap_tag(0.9) is None
    assert context_views(4) == ([0, 3], [1, 2]) and context_views(5, 3) == ([0, 2, 4], [1, 3])


def test_overlap_parameter_controls_the_measured_overlap_and_tags_cover_all_three():
    entries = [evaluation_entry(generate_scene((9, 1, i), views=3, res=32)) for i in range(36)]
    tags = {e["tag"] for e in entries if e is not None}
    assert tags == {"small", "medium", "large"}
    assert sum(e is None for e in entries) <= 8

    def measured(overlap: float) -> float:
        values = [evaluation_entry(generate_scene((5, i), views=3, res=32, overlap=overlap)) for i in range(8)]
        return float(np.mean([v["overlap"] if v else (0.0 if overlap < 0.5 else 1.0) for v in values]))

    assert measured(0.9) > measured(0.1) + 0.25


def test_write_split_round_trips_and_writes_the_evaluation_index(tmp_path):
    out = write_synthetic_split(tmp_path / "val", "val", scenes=3, views=3, res=16, seed=4, samples_per_shard=2)
    index = read_index(out)
    assert index["samples"] == 3 and index["views"] == 3 and index["height"] == 16 and index["sem_dim"] == 64
    assert index["dataset"] == "synthetic" and index["text_encoder"] == "builtin" and len(index["shards"]) == 2
    # occupancy labels are class ids of CLASSES: no own occupancy list, validated against classes as before
    assert "occupancy_classes" not in index and index["classes"] == list(CLASSES)
    assert class_counts(index) == {"num_classes": len(CLASSES), "occupancy_classes": None}
    samples = list(iter_samples([str(out / n) for n in index["shards"]], **class_counts(index)))
    assert [s["__key__"] for s in samples] == [f"synth_val_{i:06d}" for i in range(3)]
    again = generate_scene((4, 1, 1), views=3, res=16, key="synth_val_000001")
    for name in ("rgb", "cams", "depth", "label", "occ"):
        assert np.array_equal(samples[1][name], again[name]), name
    entries = read_evaluation_index(out)
    assert set(entries) == {s["__key__"] for s in samples}
    for entry in entries.values():
        assert entry is None or (entry["context"] == [0, 2] and entry["target"] == [1] and entry["tag"] in
                                 ("small", "medium", "large"))
    with pytest.raises(ValueError, match="n_context"):
        write_synthetic_split(tmp_path / "test", "test", scenes=1, views=2, res=16)
    with pytest.raises(ValueError, match="split"):
        write_synthetic_split(tmp_path / "x", "holdout", scenes=1, views=3, res=16)


def test_ensure_synthetic_generates_missing_splits_once_from_disjoint_seeds(tmp_path):
    root = ensure_synthetic(tmp_path / "synth", {"train": 2, "val": 1, "test": 1}, views=3, res=16, seed=0)
    for split in ("train", "val", "test"):
        assert (root / split / "index.json").is_file()
    assert not (root / "train" / "evaluation_index.json").exists()
    stamp = (root / "train" / "index.json").stat().st_mtime_ns
    ensure_synthetic(root, {"train": 2, "val": 1, "test": 1}, views=3, res=16, seed=0)
    assert (root / "train" / "index.json").stat().st_mtime_ns == stamp
    first = {split: next(iter_samples(str(root / split / f"{split}-000000.tar"))) for split in ("train", "val", "test")}
    assert not np.array_equal(first["train"]["rgb"], first["val"]["rgb"])
    assert not np.array_equal(first["val"]["rgb"], first["test"]["rgb"])
    with pytest.raises(ValueError, match="views"):
        ensure_synthetic(root, {"train": 2}, views=4, res=16)
    (root / "val" / "evaluation_index.json").unlink()  # an evaluation split without its index is incomplete
    ensure_synthetic(root, {"val": 1}, views=3, res=16, seed=0)
    assert set(read_evaluation_index(root / "val")) == {"synth_val_000000"}
    assert json.loads((root / "val" / "index.json").read_text())["split"] == "val"
