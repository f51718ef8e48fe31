import pytest
import rerun as rr

from unisplat.viz import RecordingFile, archetypes, read_recording


def test_recording_appears_only_when_finished(tmp_path):
    path = tmp_path / "sub" / "run.rrd"
    f = RecordingFile(path, recording_id="r")
    f.stream.log("a", rr.Scalars(1.0))
    assert not path.exists() and f.part_path.exists()
    assert f.close() == path
    assert path.exists() and not f.part_path.exists()
    assert archetypes(read_recording(path)["a"]) == {"Scalars"}
    assert f.close() == path  # idempotent


def test_failed_block_leaves_nothing(tmp_path):
    path = tmp_path / "run.rrd"
    with pytest.raises(RuntimeError, match="boom"):
        with RecordingFile(path, recording_id="r") as f:
            f.stream.log("a", rr.Scalars(1.0))
            raise RuntimeError("boom")
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(FileNotFoundError, match="no recording at"):
        read_recording(path)
