"""Teachers: pseudo labels computed offline into the shards (DESIGN §4.4), registered in ``TEACHERS``.

- ``oracle`` (:mod:`.oracle`): ground-truth cameras, depth and labels.
- ``vggt`` (:mod:`.vggt`): the official VGGT model from a local weights file (optional ``vggt`` package).

:mod:`.base` defines the teacher interface and how the fields of several teachers share a sample;
:mod:`.teach` rewrites a shard set with a teacher's fields (``unisplat data teach``); :mod:`.report` scores
teacher fields against the ground truth (``unisplat data teach --report``).
"""

from unisplat.data.teachers.base import GROUPS, Provenance, Teacher
from unisplat.data.teachers.oracle import OracleTeacher
from unisplat.data.teachers.vggt import VGGTTeacher
from unisplat.registry import TEACHERS


def build_teacher(name: str, **kwargs) -> Teacher:
    """The registered teacher ``name`` (``unisplat list`` shows them), built with ``kwargs``."""
    return TEACHERS.build(name, **kwargs)


__all__ = ["GROUPS", "TEACHERS", "OracleTeacher", "Provenance", "Teacher", "VGGTTeacher", "build_teacher"]
