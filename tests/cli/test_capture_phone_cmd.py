"""``ovla-data capture phone`` in-process (CliRunner) and as a real subprocess."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import typer
from PIL import Image as PILImage

from ovla_data.cli.capture_phone import parse_pixels
from ovla_data.shards import MANIFEST_NAME, ShardReader

from helpers import invoke, run_cli


def write_photo(path: Path, seed: int = 0, size=(320, 240)) -> None:
    rng = np.random.default_rng(seed)
    blocks = rng.integers(40, 215, (size[1] // 8, size[0] // 8, 3), dtype=np.uint8)
    path.parent.mkdir(parents=True, exist_ok=True)
    PILImage.fromarray(np.repeat(np.repeat(blocks, 8, 0), 8, 1)).save(path, "JPEG", quality=90)


@pytest.fixture
def photos(tmp_path: Path) -> Path:
    root = tmp_path / "photos"
    for i in range(3):
        write_photo(root / "pikachu" / f"{i}.jpg", seed=i)
    write_photo(root / "brown toy cat" / "a.jpg", seed=9)
    write_photo(root / "brown toy cat" / "tiny.jpg", seed=8, size=(96, 64))
    (root / "brown toy cat" / "broken.jpg").write_bytes(b"\xff\xd8\xff\xe0\x00\x10JFIF")
    return root


def test_subprocess_run_prints_the_table_and_validates(photos, tmp_path):
    out = tmp_path / "out"
    result = run_cli("capture", "phone", str(photos), "--out", str(out), "--max-side", "200",
                     "--workers", "2")
    assert result.returncode == 0, result.stderr
    assert "5 rows written to" in result.stdout
    for text in ("pikachu", "brown toy cat", "too_small 1", "quarantined 1 inputs (1 truncated)",
                 "brown toy cat/broken.jpg: truncated: "):
        assert text in result.stdout, text
    assert {(r["width"], r["height"]) for r in ShardReader(out).iter_rows(
        columns=["width", "height"])} == {(200, 150), (96, 64)}
    check = run_cli("validate", str(out))
    assert check.returncode == 0, check.stderr


def test_drop_flagged_and_object(photos, tmp_path):
    result = invoke("capture", "phone", str(photos / "brown toy cat"), "--out",
                    str(tmp_path / "out"), "--object", "cat", "--drop-flagged", "-j", "1")
    assert result.exit_code == 0, result.output
    assert [r["original_path"] for r in ShardReader(tmp_path / "out").iter_rows()] == ["a.jpg"]


def test_strict_is_a_one_line_error_and_writes_nothing(photos, tmp_path):
    out = tmp_path / "out"
    result = run_cli("capture", "phone", str(photos), "--out", str(out), "--strict")
    assert result.returncode == 2
    last = result.stderr.strip().splitlines()[-1]
    assert last.startswith("ovla-data: error: brown toy cat/broken.jpg: truncated")
    assert "Traceback" not in result.stderr
    assert not (out / MANIFEST_NAME).exists()


def test_no_readable_image_exits_non_zero_without_a_manifest(tmp_path):
    (tmp_path / "p" / "cat").mkdir(parents=True)
    (tmp_path / "p" / "cat" / "a.jpg").write_text("text, not a photo")
    out = tmp_path / "out"
    result = invoke("capture", "phone", str(tmp_path / "p"), "--out", str(out))
    assert result.exit_code == 2
    assert "nothing written" in result.output and "not-image" in result.output
    assert not out.exists()


def test_refused_object_and_existing_set(photos, tmp_path):
    bad = invoke("capture", "phone", str(photos), "--out", str(tmp_path / "o"),
                 "--object", "cat\nnewline")
    assert bad.exit_code == 2 and "newline" in bad.output
    assert invoke("capture", "phone", str(photos), "--out", str(tmp_path / "o")).exit_code == 0
    again = invoke("capture", "phone", str(photos), "--out", str(tmp_path / "o"))
    assert again.exit_code == 2 and "--overwrite" in again.output


def test_bomb_limit_option(photos, tmp_path):
    result = invoke("capture", "phone", str(photos), "--out", str(tmp_path / "o"),
                    "--max-pixels", "0.05M", "-j", "1")
    assert result.exit_code == 0, result.output
    assert "too-many-pixels" in result.output
    assert len(ShardReader(tmp_path / "o")) == 1     # only the 96x64 photo is under 50k pixels


@pytest.mark.parametrize(("text", "pixels"), [("100M", 100_000_000), ("2.5MP", 2_500_000),
                                              ("1e8", 100_000_000), ("640", 640)])
def test_parse_pixels(text, pixels):
    assert parse_pixels(text) == pixels


@pytest.mark.parametrize("text", ["", "lots", "-5", "0"])
def test_parse_pixels_refuses(text):
    with pytest.raises(typer.BadParameter):
        parse_pixels(text)


def test_help_has_examples():
    for command in ("phone", "camera"):
        result = invoke("capture", command, "--help")
        assert result.exit_code == 0 and "Example:" in result.output
