import json

import pytest

from ovla_data.records import AnnotatedImage, Box
from ovla_data.shards import MANIFEST_NAME, ShardWriter
from ovla_data.validate import validate_shard_set

from factories import make_annotated


def test_sound_set_has_no_problems(shard_set_factory):
    out = shard_set_factory(12, kind="annotated", max_rows_per_file=5)
    report = validate_shard_set(out)
    assert report.ok, report.problems
    assert (report.num_rows, report.files_checked, report.rows_checked) == (12, 3, 12)
    assert report.boxes_checked == 24


def _first_file(out):
    return sorted(out.glob("*.parquet"))[0]


def test_flipped_byte_is_caught(shard_set_factory):
    out = shard_set_factory(4)
    path = _first_file(out)
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    path.write_bytes(bytes(data))
    problems = [str(p) for p in validate_shard_set(out).problems]
    assert any(path.name in p and "sha256" in p for p in problems), problems


def test_truncated_file_is_caught(shard_set_factory):
    out = shard_set_factory(4)
    path = _first_file(out)
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    problems = [str(p) for p in validate_shard_set(out).problems]
    assert any("truncated" in p for p in problems), problems
    assert any("not readable as Parquet" in p for p in problems), problems


def test_missing_and_stray_files(shard_set_factory):
    out = shard_set_factory(4, max_rows_per_file=2)
    _first_file(out).rename(out / "part-99999-00000.parquet")
    (out / ".part-00000-00009.parquet.tmp").write_bytes(b"half")
    problems = [str(p) for p in validate_shard_set(out).problems]
    assert any("listed in the manifest but missing" in p for p in problems)
    assert any("part-99999-00000.parquet: Parquet file not listed" in p for p in problems)
    assert any("leftover temporary file" in p for p in problems)


def test_row_count_mismatch(shard_set_factory):
    out = shard_set_factory(4)
    manifest = json.loads((out / MANIFEST_NAME).read_text())
    manifest["num_rows"] = 5
    (out / MANIFEST_NAME).write_text(json.dumps(manifest))
    assert any("num_rows is 5" in str(p) for p in validate_shard_set(out).problems)


@pytest.mark.parametrize(
    ("box", "reason"),
    [
        ((30.0, 10.0, 20.0, 40.0), "x1"),
        ((10.0, 10.0, 20.0, float("nan")), "finite"),
        ((10.0, 10.0, 80.0, 20.0), "outside"),
        ((5.0, 5.0, 50.0, 40.0), None),
    ],
)
def test_box_sanity_with_where(tmp_path, box, reason):
    row = make_annotated(0)
    row = row.model_copy(update={"box": Box.from_xyxy(box)})
    with ShardWriter(tmp_path / "s", AnnotatedImage) as writer:
        writer.write(row)
    problems = [str(p) for p in validate_shard_set(tmp_path / "s").problems]
    if reason is None:
        assert problems == []
    else:
        assert len(problems) == 1
        assert "part-00000-00000.parquet:0" in problems[0]
        assert row.sample_id in problems[0] and reason in problems[0]


def test_duplicate_sample_ids(tmp_path):
    row = make_annotated(0)
    with ShardWriter(tmp_path / "s", AnnotatedImage) as writer:
        writer.write_many([row, row])
    problems = [str(p) for p in validate_shard_set(tmp_path / "s").problems]
    assert any("duplicate sample_id" in p for p in problems)


def test_not_a_shard_set(tmp_path):
    report = validate_shard_set(tmp_path / "nothing")
    assert not report.ok
    assert "no such shard set" in str(report.problems[0])
