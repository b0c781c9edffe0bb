import json

import pyarrow.parquet as pq
import pytest

from ovla_data.errors import IncompleteShardSetError, SchemaMismatchError, ShardSetError
from ovla_data.records import AnnotatedImage, CapturedImage, RobotStep
from ovla_data.shards import (
    MANIFEST_NAME,
    MARKERS_DIR,
    ShardReader,
    ShardWriter,
    completed_files,
    sha256_file,
    write_manifest,
)

from factories import make_annotated, make_captured, make_robot_step


def test_round_trip_rows_equal(tmp_path):
    rows = [make_annotated(i) for i in range(25)]
    with ShardWriter(tmp_path / "s", AnnotatedImage, row_group_rows=4,
                     max_rows_per_file=10) as w:
        w.write_many(rows)
    reader = ShardReader(tmp_path / "s")
    assert len(reader) == 25
    assert [AnnotatedImage.model_validate(r) for r in reader.iter_rows()] == rows
    assert list(reader.iter_records()) == rows
    assert [f.rows for f in reader.manifest.files] == [10, 10, 5]


def test_manifest_lists_files_with_checksums(tmp_path):
    with ShardWriter(tmp_path / "s", CapturedImage, max_rows_per_file=3,
                     command="ovla-data capture phone x") as w:
        w.write_many(make_captured(i) for i in range(7))
    manifest = json.loads((tmp_path / "s" / MANIFEST_NAME).read_text())
    assert manifest["num_rows"] == 7
    assert manifest["kind"] == "image"
    assert manifest["created_by"]["command"] == "ovla-data capture phone x"
    for entry in manifest["files"]:
        path = tmp_path / "s" / entry["path"]
        assert sha256_file(path) == entry["sha256"]
        assert path.stat().st_size == entry["bytes"]
        assert pq.ParquetFile(path).metadata.num_rows == entry["rows"]
    assert not list((tmp_path / "s").glob(".*.tmp"))


def test_rotation_by_bytes(tmp_path):
    with ShardWriter(tmp_path / "s", CapturedImage, row_group_rows=1,
                     max_bytes_per_file=4000) as w:
        w.write_many(make_captured(i, 64, 48) for i in range(6))
    files = ShardReader(tmp_path / "s").manifest.files
    assert len(files) > 1
    assert sum(f.rows for f in files) == 6


def test_random_access_by_global_index(tmp_path):
    rows = [make_captured(i) for i in range(23)]
    with ShardWriter(tmp_path / "s", CapturedImage, row_group_rows=3,
                     max_rows_per_file=7) as w:
        w.write_many(rows)
    reader = ShardReader(tmp_path / "s")
    for i in [0, 2, 3, 6, 7, 13, 22, -1, -23]:
        assert reader[i]["sample_id"] == rows[i].sample_id
    assert reader.row(5, columns=["object"]) == {"object": "apple"}
    with pytest.raises(IndexError):
        reader[23]
    spans = reader.row_groups()
    assert sum(s.rows for s in spans) == 23
    assert [s.start for s in spans] == sorted(s.start for s in spans)


def test_column_projection(tmp_path):
    with ShardWriter(tmp_path / "s", CapturedImage) as w:
        w.write_many(make_captured(i) for i in range(5))
    batches = list(ShardReader(tmp_path / "s").iter_batches(columns=["sample_id", "width"]))
    assert batches[0].schema.names == ["sample_id", "width"]


def test_robot_steps_round_trip(tmp_path):
    rows = [make_robot_step(e, f) for e in range(2) for f in range(4)]
    with ShardWriter(tmp_path / "r", RobotStep) as w:
        w.write_many(rows)
    reader = ShardReader(tmp_path / "r")
    assert reader.kind == "robot_step"
    assert list(reader.iter_records()) == rows


def test_empty_set_still_has_a_schema_file(tmp_path):
    ShardWriter(tmp_path / "e", CapturedImage).close()
    reader = ShardReader(tmp_path / "e")
    assert len(reader) == 0
    assert list(reader.iter_rows()) == []
    assert len(reader.manifest.files) == 1


def test_dict_rows_are_validated(tmp_path):
    w = ShardWriter(tmp_path / "s", CapturedImage)
    bad = make_captured(0).model_dump()
    bad["width"] = -3
    with pytest.raises(Exception, match="width"):
        w.write(bad)
    with pytest.raises(ShardSetError, match="stores CapturedImage rows"):
        w.write(make_annotated(0))


def test_exception_aborts_without_manifest(tmp_path):
    out = tmp_path / "s"
    with pytest.raises(RuntimeError):
        with ShardWriter(out, CapturedImage, max_rows_per_file=2, row_group_rows=1) as w:
            for i in range(5):
                w.write(make_captured(i))
            raise RuntimeError("killed")
    assert not (out / MANIFEST_NAME).exists()
    assert not list(out.glob(".*.tmp"))
    assert len(completed_files(out)) == 2
    with pytest.raises(IncompleteShardSetError, match="did not finish"):
        ShardReader(out)


def test_workers_share_a_directory_and_one_manifest(tmp_path):
    out = tmp_path / "s"
    for worker in range(3):
        with ShardWriter(out, CapturedImage, worker=worker, write_manifest=False,
                         prepare=worker == 0) as w:
            w.write_many(make_captured(worker * 10 + i) for i in range(4))
    manifest = write_manifest(out, CapturedImage, command="t")
    assert manifest.num_rows == 12
    assert [f.path for f in manifest.files] == [
        "part-00000-00000.parquet", "part-00001-00000.parquet", "part-00002-00000.parquet"]


@pytest.mark.parametrize("setup", ["complete", "foreign", "file"])
def test_output_directory_is_never_clobbered(tmp_path, setup):
    out = tmp_path / "s"
    if setup == "complete":
        ShardWriter(out, CapturedImage).close()
        match = "already holds a shard set"
    elif setup == "foreign":
        out.mkdir()
        (out / "notes.txt").write_text("mine")
        match = "not empty and is not a shard set"
    else:
        out.write_text("x")
        match = "not a directory"
    with pytest.raises(ShardSetError, match=match):
        ShardWriter(out, CapturedImage)


def test_overwrite_replaces_a_complete_set(tmp_path):
    out = tmp_path / "s"
    with ShardWriter(out, CapturedImage) as w:
        w.write_many(make_captured(i) for i in range(4))
    with ShardWriter(out, CapturedImage, overwrite=True) as w:
        w.write(make_captured(9))
    assert len(ShardReader(out)) == 1
    assert len(list(out.glob("*.parquet"))) == 1
    assert len(list((out / MARKERS_DIR).iterdir())) == 1


@pytest.mark.parametrize(
    ("make", "error", "match"),
    [
        (lambda p: None, ShardSetError, "no such shard set"),
        (lambda p: p.mkdir(), ShardSetError, "not a shard set"),
        (lambda p: (p.mkdir(), (p / MANIFEST_NAME).write_text("{oops")), ShardSetError,
         "not valid JSON"),
        (lambda p: (p.mkdir(), (p / MANIFEST_NAME).write_text('{"kind": "image"}')),
         ShardSetError, "row_model"),
    ],
)
def test_reader_errors_are_one_line(tmp_path, make, error, match):
    path = tmp_path / "s"
    make(path)
    with pytest.raises(error, match=match) as info:
        ShardReader(path)
    assert "\n" not in str(info.value)


def test_reader_refuses_a_schema_from_another_version(tmp_path, shard_set_factory):
    out = shard_set_factory(3, kind="captured")
    manifest = json.loads((out / MANIFEST_NAME).read_text())
    manifest["schema_fingerprint"] = "0000000000000000"
    (out / MANIFEST_NAME).write_text(json.dumps(manifest))
    with pytest.raises(SchemaMismatchError, match="rewrite it"):
        ShardReader(out)


def test_parent_lineage(tmp_path, shard_set_factory):
    parent = shard_set_factory(2, kind="captured")
    ref = ShardReader(parent).as_parent()
    with ShardWriter(tmp_path / "child", CapturedImage, parents=[ref]) as w:
        w.write(make_captured(0))
    child = ShardReader(tmp_path / "child").manifest
    assert child.parents[0].manifest_sha256 == sha256_file(parent / MANIFEST_NAME)


def test_loads_in_hf_datasets_with_decoded_images(shard_set_factory):
    datasets = pytest.importorskip("datasets", reason="the dev extra installs datasets")
    from PIL import Image as PILImage

    out = shard_set_factory(6, kind="annotated", max_rows_per_file=4)
    ds = datasets.load_dataset("parquet", data_files=str(out / "*.parquet"), split="train")
    assert len(ds) == 6
    row = ds[0]
    assert isinstance(row["image"], PILImage.Image)
    assert row["image"].size == (64, 48)
    assert row["candidates"][0]["box"]["x1"] == 16.0

    robot = shard_set_factory(3, kind="robot")
    ds = datasets.load_dataset("parquet", data_files=str(robot / "*.parquet"), split="train")
    assert all(isinstance(im, PILImage.Image) for im in ds[0]["images"])


def test_reads_in_polars_and_duckdb(shard_set_factory):
    out = shard_set_factory(5, kind="annotated")
    polars = pytest.importorskip("polars", reason="polars is in the dev extra")
    frame = polars.read_parquet(str(out / "*.parquet"))
    assert frame.height == 5
    assert frame["box"].struct.field("x2").to_list()[0] == 48.0
    duckdb = pytest.importorskip("duckdb", reason="duckdb is in the dev extra")
    count = duckdb.sql(f"select count(*) from '{out}/*.parquet'").fetchall()[0][0]
    assert count == 5
