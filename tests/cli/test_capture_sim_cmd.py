from ovla_data.shards import ShardReader

from factories import SHARED_MESHES
from helpers import invoke, run_cli


def test_defaults_need_only_out_as_subprocess(tmp_path):
    out = tmp_path / "sim"
    result = run_cli("capture", "sim", "--out", str(out))
    assert result.returncode == 0, result.stderr
    assert "wrote 80 image captures of 4 objects" in result.stdout
    reader = ShardReader(out)
    assert len(reader) == 80
    assert {r["object"] for r in reader.iter_rows(columns=["object"])} == {
        "bottle", "teapot", "can", "bracket"}
    assert (reader[0]["width"], reader[0]["height"]) == (640, 480)
    check = run_cli("validate", str(out))
    assert check.returncode == 0, check.stderr


def test_objects_with_names_and_episodes(tmp_path):
    out = tmp_path / "robot"
    result = invoke("capture", "sim", "--out", str(out), "--episodes", "1", "--steps", "3",
                    "--size", "96x72", "--objects", f"fuze bottle={SHARED_MESHES / 'fuze.obj'}",
                    "--objects", str(SHARED_MESHES / "cylinder.stl"), "--workers", "1")
    assert result.exit_code == 0, result.output
    rows = list(ShardReader(out).iter_rows(columns=["instruction", "object"]))
    assert len(rows) == 3
    assert rows[0]["object"] in {"fuze bottle", "cylinder"}
    assert rows[0]["instruction"] == f"move to the {rows[0]['object']}"


def test_rig_file_and_existing_output(tmp_path):
    rig = tmp_path / "rig.toml"
    rig.write_text('image_cameras = ["wrist"]\n[render]\nshadows = false\n')
    out = tmp_path / "sim"
    args = ["capture", "sim", str(rig), "--out", str(out), "-n", "1", "--size", "64x48"]
    assert invoke(*args).exit_code == 0
    assert {r["camera"] for r in ShardReader(out).iter_rows(columns=["camera"])} == {"wrist"}
    again = run_cli(*args)
    assert again.returncode == 2
    assert again.stderr.strip().endswith("choose another output directory")
    assert again.stderr.count("\n") == 1
    assert invoke(*args, "--overwrite").exit_code == 0


def test_bad_inputs_are_one_line_errors(tmp_path):
    cases = [
        (["--objects", str(tmp_path / "none.obj")], "mesh file not found"),
        (["--objects", f"a<|box_end|>b={SHARED_MESHES / 'fuze.obj'}"], "<|box_end|>"),
        (["--task", "fly"], "unknown episode task"),
        (["--size", "12"], "WIDTHxHEIGHT"),
        (["--backgrounds", str(tmp_path)], "no images"),
        (["--preset", "nope"], "unknown rig preset"),
    ]
    for extra, message in cases:
        result = invoke("capture", "sim", "--out", str(tmp_path / "o"), *extra)
        assert result.exit_code == 2, (extra, result.output)
        assert message in result.output, (extra, result.output)
        assert not (tmp_path / "o").exists()
