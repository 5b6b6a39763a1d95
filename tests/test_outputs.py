"""Files written atomically: an interrupted write leaves the old file whole and no temporary."""

import mjx_hj  # noqa: F401

import pytest

from mjx_hj import outputs


def test_write_text_atomic_replaces_the_whole_file(tmp_path):
    path = tmp_path / "spec.json"
    outputs.write_text_atomic(path, "old")
    outputs.write_text_atomic(path, "new")
    assert path.read_text() == "new"
    assert [p.name for p in tmp_path.iterdir()] == ["spec.json"]


def test_a_failed_write_keeps_the_old_file_and_leaves_no_temporary(tmp_path):
    path = tmp_path / "index.csv"
    path.write_text("old rows")
    with pytest.raises(RuntimeError, match="disk gone"):
        with outputs.atomic_path(path) as tmp:
            tmp.write_text("half of the new ro")
            raise RuntimeError("disk gone")
    assert path.read_text() == "old rows"
    assert [p.name for p in tmp_path.iterdir()] == ["index.csv"]
