from helpers import invoke, run_cli


def test_inspect_shows_summary_and_rows(shard_set_factory):
    out = shard_set_factory(4, kind="annotated")
    result = run_cli("inspect", str(out), "--rows", "1")
    assert result.returncode == 0, result.stderr
    assert "AnnotatedImage" in result.stdout
    assert "row 0" in result.stdout and "row 1" not in result.stdout
    assert "<image " in result.stdout


def test_inspect_json(shard_set_factory):
    out = shard_set_factory(2, kind="robot")
    result = invoke("inspect", str(out), "--json")
    assert result.exit_code == 0
    assert '"kind": "robot_step"' in result.output


def test_validate_ok_and_broken(shard_set_factory):
    out = shard_set_factory(4)
    ok = run_cli("validate", str(out))
    assert ok.returncode == 0, ok.stderr
    assert ok.stdout.startswith("OK: 4 rows")
    part = sorted(out.glob("*.parquet"))[0]
    data = bytearray(part.read_bytes())
    data[100] ^= 0x01
    part.write_bytes(bytes(data))
    bad = run_cli("validate", str(out))
    assert bad.returncode == 1
    assert f"{part.name}: sha256" in bad.stderr
    assert "INVALID" in bad.stderr


def test_validate_missing_set():
    result = invoke("validate", "/nonexistent/set")
    assert result.exit_code == 1
    assert "no such shard set" in result.output
