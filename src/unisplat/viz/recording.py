"""File-only Rerun recordings: written atomically (``<path>.part`` then ``os.replace``) and read back.

Rerun 0.41 writes the file's footer on ``disconnect()``; until then the ``.part`` file is readable but
incomplete, so the final name only ever holds a finished recording.
"""

from __future__ import annotations

import os
import uuid
from pathlib import Path
from typing import Any

import rerun as rr


class RecordingFile:
    """A ``RecordingStream`` saving to ``path`` (via ``<path>.part``). Use as a context manager or call ``close``.

    Args:
        path: the final ``.rrd`` file; its folder is created.
        application_id: the Rerun application id shown in the viewer.
        recording_id: a fixed id (deterministic files in tests); a random one when None.
    """

    def __init__(self, path: str | os.PathLike, application_id: str = "unisplat", recording_id: str | None = None):
        self.path = Path(path)
        self.part_path = self.path.with_name(self.path.name + ".part")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.stream = rr.RecordingStream(application_id, recording_id=recording_id or str(uuid.uuid4()))
        self.stream.save(str(self.part_path))
        self.closed = False

    def close(self, publish: bool = True) -> Path | None:
        """Flush and finish the file; move it to ``path`` when ``publish``, else delete it. Idempotent."""
        if self.closed:
            return self.path if self.path.exists() else None
        self.closed = True
        self.stream.flush(timeout_sec=30.0)
        self.stream.disconnect()
        if not publish:
            self.part_path.unlink(missing_ok=True)
            return None
        os.replace(self.part_path, self.path)
        return self.path

    def __enter__(self) -> "RecordingFile":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self.close(publish=exc_type is None)


def read_recording(path: str | os.PathLike) -> dict[str, dict[str, list[Any]]]:
    """Every entity of an ``.rrd`` file: ``{entity: {"Archetype:field": [one value per logged row]}}``.

    Entity paths are returned without the leading slash (``"world/cams/0"``); static and temporal
    rows of the same entity are merged in file order.
    """
    from rerun.chunk import RrdReader

    if not Path(path).is_file():
        raise FileNotFoundError(f"read_recording: no recording at {path}")
    entities: dict[str, dict[str, list[Any]]] = {}
    for chunk in RrdReader(str(path)).stream().to_chunks():
        columns = entities.setdefault(str(chunk.entity_path).lstrip("/"), {})
        batch = chunk.to_record_batch()
        for name in batch.schema.names:
            if ":" in name:
                columns.setdefault(name, []).extend(batch.column(name).to_pylist())
    return entities


def archetypes(entity_columns: dict[str, list[Any]]) -> set[str]:
    """The archetype names of one entity's columns (``{"Pinhole", "Transform3D"}``)."""
    return {name.split(":", 1)[0] for name in entity_columns}
