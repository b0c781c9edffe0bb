import json
import subprocess
import sys
import warnings

import pyarrow as pa
import pytest
from pydantic import ValidationError

from ovla_data._resources import schemas_dir
from ovla_data.records import (
    ROW_MODELS,
    AnnotatedRobotStep,
    Box,
    CapturedImage,
    Provenance,
    ShardSetManifest,
    arrow_schema,
    json_schemas,
    make_sample_id,
    render_schema_file,
    schema_fingerprint,
)

from factories import make_annotated, make_robot_step

REGENERATE = "python -m ovla_data.records --write-schemas"


@pytest.mark.parametrize("filename", sorted(json_schemas()))
def test_schema_files_match_models(filename):
    path = schemas_dir() / filename
    assert path.is_file(), f"{path} is missing: run `{REGENERATE}`"
    expected = render_schema_file(json_schemas()[filename])
    assert path.read_text(encoding="utf-8") == expected, (
        f"{path} is out of date with ovla_data/records.py: run `{REGENERATE}`"
    )


def test_no_stray_schema_files():
    on_disk = {p.name for p in schemas_dir().glob("*.json")}
    assert on_disk == set(json_schemas()), f"stale schema files: run `{REGENERATE}`"


def test_write_schemas_command(tmp_path):
    out = subprocess.run([sys.executable, "-m", "ovla_data.records", "--write-schemas",
                          str(tmp_path)], capture_output=True, text=True, check=True)
    assert "CapturedImage.json" in out.stdout
    assert json.loads((tmp_path / "ShardSetManifest.json").read_text())["title"] == \
        "ShardSetManifest"


@pytest.mark.parametrize("name", sorted(ROW_MODELS))
def test_arrow_schema_is_explicit_and_hf_tagged(name):
    schema = arrow_schema(ROW_MODELS[name])
    assert schema.names == list(ROW_MODELS[name].model_fields)
    features = json.loads(schema.metadata[b"huggingface"])["info"]["features"]
    assert set(features) == set(schema.names)


def test_image_columns_are_hf_images():
    captured = arrow_schema(CapturedImage)
    assert captured.field("image").type == pa.struct(
        [pa.field("bytes", pa.binary()), pa.field("path", pa.string())])
    features = json.loads(arrow_schema(AnnotatedRobotStep).metadata[b"huggingface"])
    assert features["info"]["features"]["images"] == {"feature": {"_type": "Image"},
                                                      "_type": "Sequence"}


def test_fingerprint_ignores_metadata_but_not_types():
    schema = arrow_schema(CapturedImage)
    assert schema_fingerprint(schema) == schema_fingerprint(schema.remove_metadata())
    changed = schema.set(schema.get_field_index("width"), pa.field("width", pa.int32()))
    assert schema_fingerprint(changed) != schema_fingerprint(schema)


def test_rows_round_trip_through_arrow():
    rows = [make_annotated(0), make_annotated(1)]
    table = pa.Table.from_pylist([r.model_dump() for r in rows],
                                 schema=arrow_schema(type(rows[0])))
    back = [type(rows[0]).model_validate(r) for r in table.to_pylist()]
    assert back == rows


def test_sample_id_is_stable_and_content_derived():
    assert make_sample_id("a", b"x") == make_sample_id("a", b"x")
    assert make_sample_id("a", b"x") != make_sample_id("a", b"y")
    assert make_sample_id("ab", "c") != make_sample_id("a", "bc")
    assert len(make_sample_id("a")) == 20


@pytest.mark.parametrize(
    ("fields", "ok"),
    [
        ({"source": "sim"}, True),
        ({"source": "model", "detector": "border", "score": 0.7}, True),
        ({"source": "model"}, False),
        ({"source": "human", "reviewer": "ana", "decided_at": "2026-01-01T00:00:00+00:00"}, True),
        ({"source": "human", "reviewer": "ana"}, False),
        ({"source": "oracle"}, False),
    ],
)
def test_provenance_requires_its_fields(fields, ok):
    if ok:
        Provenance(**fields)
    else:
        with pytest.raises(ValidationError):
            Provenance(**fields)


def test_robot_step_lists_must_align():
    step = make_robot_step(0, 0)
    data = step.model_dump()
    data["widths"] = [32]
    with pytest.raises(ValidationError, match="must align"):
        type(step).model_validate(data)
    data = step.model_dump()
    data["annotated_camera"] = "wrist"
    with pytest.raises(ValidationError, match="not one of"):
        type(step).model_validate(data)


def test_unknown_row_fields_are_refused():
    data = make_annotated(0).model_dump()
    data["bbox"] = [1, 2, 3, 4]
    with pytest.raises(ValidationError, match="bbox"):
        type(make_annotated(0)).model_validate(data)


def _manifest(**overrides):
    data = {
        "kind": "image", "row_model": "CapturedImage", "schema_fingerprint": "x",
        "num_rows": 0, "files": [],
        "created_by": {"version": "0.1.0", "command": "t", "created_at": "now"},
    }
    data.update(overrides)
    return data


def test_manifest_ignores_unknown_keys_with_a_warning():
    with pytest.warns(UserWarning, match="future_key"):
        manifest = ShardSetManifest.model_validate(_manifest(future_key=1))
    assert manifest.num_rows == 0


def test_manifest_refuses_another_major_version():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with pytest.raises(ValidationError, match="install the ovla-data version"):
            ShardSetManifest.model_validate(_manifest(codebase_version="2.0"))


def test_box_from_xyxy():
    assert Box.from_xyxy([1, 2, 3, 4]).xyxy() == (1.0, 2.0, 3.0, 4.0)
