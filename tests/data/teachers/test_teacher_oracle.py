"""The ``oracle`` teacher and the teacher-field bookkeeping: the synthetic generator's fields, exactly."""

from __future__ import annotations

import hashlib

import numpy as np
import pytest
import torch

from unisplat.data.schema import SampleError
from unisplat.data.synthetic.generate import generate_scene
from unisplat.data.teachers import TEACHERS, OracleTeacher, Provenance
from unisplat.data.teachers.base import merge_teacher_fields, parse_provenance

# sha256 over pose_enc, points, conf, sem bytes as the generator wrote them before it called the oracle
# teacher (commit 2878d39), with its provenance strings.
GOLDEN = [
    (((3,), 3, (16, 24)), "1ced472d51bc043948aa2b1c74f75d48f1e8ac2a630ffb9f34f3c680d8e0a095"),
    (((0, 1, 7), 2, 32), "d247b5198134696c89a120d593d9dcdcd15757df1203300814dc72727cdbb673"),
]


@pytest.mark.parametrize("args, digest", GOLDEN)
def test_the_generator_through_the_oracle_writes_the_same_teacher_fields_as_before(args, digest):
    teacher = generate_scene(args[0], views=args[1], res=args[2])["teacher"]
    h = hashlib.sha256()
    for name in ("pose_enc", "points", "conf", "sem"):
        h.update(np.ascontiguousarray(teacher[name]).tobytes())
    assert h.hexdigest() == digest
    assert teacher["names"] == "oracle+builtin"
    assert teacher["versions"] == "unisplat-synthetic-1+builtin-sha256-boxmuller-v1-d64"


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
