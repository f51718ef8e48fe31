"""The ``oracle`` teacher and the teacher-field bookkeeping: the synthetic generator's fields, exactly."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from unisplat.data.schema import SampleError
from unisplat.data.synthetic.generate import generate_scene
from unisplat.data.teachers import TEACHERS, OracleTeacher, Provenance
from unisplat.data.teachers.base import merge_teacher_fields, parse_provenance

# Fingerprints of pose_enc, points, conf and sem (sum, sum of |x|, sum of ±x with fixed random signs, over the
# flattened field in float64) as the generator wrote them before it called the oracle teacher: commit 2878d39's
# generator gives these numbers, as the current one does. Bit-exact hashes of the fields differ between CPUs (numpy's
# and torch's SIMD paths round the last bits differently, and a float16 field then flips a unit here and there; the
# 16×24 scene's hash did on an AVX-512 AMD EPYC, session 12), so each fingerprint must match to 1e-3 of the field's
# sum of |x|: a pixel or two on an object's edge may change, a systematic change (offset, scale, reordering) cannot.
GOLDEN = [
    (((3,), 3, (16, 24)), {
        "pose_enc": (7.40974579, 13.4176083, 4.36724688), "points": (2611.46243, 4910.64752, 3.21360302),
        "conf": (1152.0, 1152.0, 44.0), "sem": (-158.259429, 1770.91265, -22.1886729)}),
    (((0, 1, 7), 2, 32), {
        "pose_enc": (5.62848128, 6.57555598, 3.77121898), "points": (4958.41426, 7673.17449, 50.1283741),
        "conf": (2048.0, 2048.0, -24.0), "sem": (-186.753962, 3267.65302, -18.1464291)}),
]  # fmt: skip


def fingerprint(field: np.ndarray) -> np.ndarray:
    x = np.asarray(field, np.float64).ravel()
    signs = np.where(np.random.default_rng(0).random(x.size) < 0.5, -1.0, 1.0)  # any reordering shows here
    return np.array([x.sum(), np.abs(x).sum(), (x * signs).sum()])


@pytest.mark.parametrize("args, golden", GOLDEN)
def test_the_generator_through_the_oracle_writes_the_same_teacher_fields_as_before(args, golden):
    teacher = generate_scene(args[0], views=args[1], res=args[2])["teacher"]
    for name, expected in golden.items():
        expected = np.array(expected)
        np.testing.assert_allclose(fingerprint(teacher[name]), expected, rtol=0, atol=1e-3 * expected[1], err_msg=name)
    assert teacher["names"] == "oracle+builtin"
    assert teacher["versions"] == "unisplat-synthetic-1+builtin-sha256-boxmuller-v1-d64"


def test_the_fingerprint_tells_a_one_percent_change_and_an_offset_apart_from_a_flipped_pixel():
    teacher = generate_scene((3,), views=3, res=(16, 24))["teacher"]
    points = teacher["points"].astype(np.float64)
    tol = 1e-3 * fingerprint(points)[1]
    flipped = points.copy()
    flipped[0, 5, 7] += 1.0  # one pixel now hits the wall behind an object edge, 1 m further
    assert np.abs(fingerprint(flipped) - fingerprint(points)).max() <= tol
    for changed in (points * 1.01, points + np.array([0.02, 0.0, 0.0]), points[:, :, ::-1]):
        assert np.abs(fingerprint(changed) - fingerprint(points)).max() > tol


def test_the_oracle_from_a_decoded_sample_equals_the_generators_fields():
    sample = generate_scene((5,), views=3, res=(16, 24))
    gt = {"cams": sample["cams"], "K": sample["K"], "depth": sample["depth"], "label": sample["label"]}
    fields = TEACHERS.build("oracle")(torch.zeros(3, 3, 16, 24), gt)
    assert sorted(fields) == ["conf", "points", "pose_enc", "sem"]
    for name, value in fields.items():
        assert value.dtype == sample["teacher"][name].dtype
        np.testing.assert_array_equal(value, sample["teacher"][name])


def test_the_oracle_without_a_text_encoder_writes_geometry_only_and_needs_no_labels():
    teacher = OracleTeacher(text_encoder="none", source="scannet-gt")
    assert teacher.requires == ("cams", "K", "depth") and teacher.groups == ("geometry",)
    sample = generate_scene((5,), views=2, res=16)
    fields = teacher(None, {k: sample[k] for k in ("cams", "K", "depth")})
    assert sorted(fields) == ["conf", "points", "pose_enc"]


def test_a_teacher_names_the_field_a_sample_lacks():
    sample = generate_scene((5,), views=2, res=16)
    del sample["depth"]
    with pytest.raises(SampleError, match=r"shard\.tar: sample 'synth_5': field 'depth': teacher 'oracle' needs"):
        OracleTeacher().check_sample(sample, "shard.tar")


def test_merging_replaces_the_teachers_groups_and_keeps_the_others():
    old = generate_scene((5,), views=2, res=16)["teacher"]
    new = {"pose_enc": np.zeros((2, 9), np.float32), "points": np.zeros((2, 16, 16, 3), np.float16),
           "conf": np.full((2, 16, 16), 2, np.float16)}
    merged = merge_teacher_fields(old, new, {"geometry": Provenance("vggt", "vggt-0.0.1-abc")})
    assert merged["names"] == "vggt+builtin"
    assert merged["versions"] == "vggt-0.0.1-abc+builtin-sha256-boxmuller-v1-d64"
    assert merged["sem"] is old["sem"] and merged["conf"] is new["conf"]
    assert parse_provenance(merged) == {"geometry": Provenance("vggt", "vggt-0.0.1-abc"),
                                        "semantics": Provenance("builtin", "builtin-sha256-boxmuller-v1-d64")}
    with pytest.raises(ValueError, match=r"expected fields \['conf', 'points', 'pose_enc'\]"):
        merge_teacher_fields(old, {"pose_enc": new["pose_enc"]}, {"geometry": Provenance("vggt", "v")})
    with pytest.raises(SampleError, match="teacher.names.*one '\\+'-joined name and version per field group"):
        merge_teacher_fields({**old, "names": "oracle"}, new, {"geometry": Provenance("vggt", "v")})
    with pytest.raises(ValueError, match="without '\\+'"):
        Provenance("a+b", "v")


def test_the_oracle_gives_zero_confidence_where_the_depth_is_missing():
    sample = generate_scene((5,), views=2, res=16)
    sample["depth"][1, :3] = 0
    fields = OracleTeacher(text_encoder="none")(None, sample)
    assert (fields["conf"][1, :3] == 0).all() and (fields["conf"][1, 3:] == 1).all() and (fields["conf"][0] == 1).all()
