import json

import numpy as np
import pytest

from ovla_data.boxes import box_iou
from ovla_data.recipes import RecipeError, add_object
from ovla_data.recipes.add_object import replay_spec
from ovla_data.shards import ShardReader
from ovla_data.validate import validate_shard_set

from helpers import invoke, run_cli
from mix_factories import make_mixed, spec_dict, write_images, write_robot


def _poster(rng):
    """A textured poster in saturated colours, far from the grey table everywhere."""
    import cv2

    palette = np.array([[220, 30, 30], [30, 30, 220], [30, 200, 40], [230, 200, 20]], np.uint8)
    patch = palette[rng.integers(0, 4, (9, 12))].repeat(10, 0).repeat(10, 1)
    for _ in range(14):
        centre = tuple(int(v) for v in rng.integers(5, 110, 2))
        color = tuple(int(v) for v in palette[rng.integers(0, 4)])
        cv2.circle(patch, centre, int(rng.integers(3, 9)), color, -1)
    return np.ascontiguousarray(patch)


def _photo(patch, x, y, scale, *, distractor=None):
    import cv2

    canvas = np.full((360, 480, 3), (150, 160, 170), np.uint8)
    p = cv2.resize(patch, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
    h, w = p.shape[:2]
    visible = p[:, : 480 - x]
    canvas[y:y + h, x:x + visible.shape[1]] = visible
    if distractor is not None:
        cv2.circle(canvas, distractor[:2], distractor[2], (200, 40, 200), -1)
    return canvas, [x, y, x + visible.shape[1], y + h]


def _write_photos(folder, specs):
    import cv2

    folder.mkdir(parents=True)
    patch = _poster(np.random.default_rng(0))
    boxes = {}
    for i, (x, y, scale, distractor) in enumerate(specs):
        image, box = _photo(patch, x, y, scale, distractor=distractor)
        cv2.imwrite(str(folder / f"IMG_{i:04d}.jpg"), image, [cv2.IMWRITE_JPEG_QUALITY, 95])
        boxes[f"IMG_{i:04d}.jpg"] = box
    return folder, boxes


@pytest.fixture(scope="module")
def photos(tmp_path_factory):
    """A poster on a grey table: three clean photos (the border detector gets them right),
    one with a magenta disc in the middle (border confidently boxes the disc), one with the
    disc near the poster (two near-equal candidates: ambiguous) and one cut by the image edge.
    Returns (folder, true boxes by file name)."""
    root = tmp_path_factory.mktemp("photos")
    return _write_photos(root / "poster", [
        (60, 80, 1.2, None), (150, 100, 1.0, None), (220, 60, 1.4, None),
        (40, 40, 1.2, (240, 200, 60)), (200, 30, 1.2, (240, 250, 55)),
        (400, 100, 1.2, None)])


@pytest.fixture(scope="module")
def crowded(tmp_path_factory):
    """Photos that all are ambiguous for the border detector (nothing auto-accepted), the
    poster at one place in each, so one scripted edit is right whichever photo comes first."""
    root = tmp_path_factory.mktemp("crowded")
    return _write_photos(root / "poster", [
        (200, 30, 1.2, (240 + 6 * i, 250, 55)) for i in range(4)])


@pytest.fixture(scope="module")
def base(tmp_path_factory):
    return make_mixed(tmp_path_factory.mktemp("base"))


def _rows(path):
    return {r.original_path.rsplit("/", 1)[-1]: r for r in ShardReader(path).iter_records()}


def test_yes_keeps_what_the_rules_and_exemplars_accept(photos, base, tmp_path):
    folder, truth = photos
    out = tmp_path / "new"
    report = add_object(folder, out, object_name="poster", base=base, yes=True, workers=1)
    for name in ("captures", "annotated-detector", "annotated-exemplar", "annotated",
                 "reviewed", "mixed"):
        assert validate_shard_set(out / name).ok, name
    assert report.human_seconds == 0.0 and report.compute_seconds > 0
    rows = _rows(out / "reviewed")
    assert {k: r.status for k, r in rows.items()} == {
        "IMG_0000.jpg": "auto", "IMG_0001.jpg": "auto", "IMG_0002.jpg": "auto",
        "IMG_0003.jpg": "needs_review", "IMG_0004.jpg": "auto", "IMG_0005.jpg": "needs_review"}
    assert "exemplar_disagrees" in rows["IMG_0003.jpg"].reasons
    assert rows["IMG_0004.jpg"].provenance.detector == "exemplar"
    for name, row in rows.items():
        if row.status == "auto":
            assert box_iou(row.box.xyxy(), truth[name])[0, 0] > 0.9, name
    assert report.new_pairs == 4 and report.left_for_review == 2
    mixture = ShardReader(out / "mixed").manifest.info["mixture"]
    assert mixture["counts"]["new"] == 4
    assert sum(v for k, v in mixture["counts"].items() if k.startswith("base-")) > 0
    assert json.loads((out / "add-object.json").read_text())["new_pairs"] == 4
    again = invoke("add-object", str(folder), "--object", "poster", "--base", str(base),
                   "--out", str(out), "--yes")
    assert again.exit_code == 2 and "pass --overwrite" in again.output


def test_the_first_human_box_seeds_the_exemplar_match(crowded, base, tmp_path):
    folder, truth = crowded
    decisions = tmp_path / "decisions.txt"
    decisions.write_text("edit 200 30 344 138\n" * 6)
    result = invoke("add-object", str(folder), "--object", "poster", "--base", str(base),
                    "--out", str(tmp_path / "new"), "--scripted", str(decisions),
                    "--replay", "0.25", "--workers", "1")
    assert result.exit_code == 0, result.output
    assert "s of yours in review" in result.output and "s of compute" in result.output
    rows = _rows(tmp_path / "new" / "reviewed")
    humans = [r for r in rows.values() if r.provenance and r.provenance.source == "human"]
    matched = [r for r in rows.values() if r.provenance and r.provenance.source == "model"
               and r.provenance.detector == "exemplar"]
    assert len(humans) == 1 and humans[0].status == "corrected"
    assert len(matched) == 3 and all(r.status == "auto" for r in matched)
    for name, row in rows.items():
        assert box_iou(row.box.xyxy(), truth[name])[0, 0] > 0.9, name
    weights = {s["name"]: s["weight"] for s in ShardReader(
        tmp_path / "new" / "mixed").manifest.info["mixture"]["spec"]["source"]}
    # 0.75 new : 0.25 of the base's 10 : 1 -> 33 : 10 : 1
    assert weights == {"new": 33, "base-robot": 10, "base-vl": 1}


def test_a_mixture_toml_as_base_and_as_a_subprocess(photos, tmp_path):
    folder, _ = photos
    robot = write_robot(tmp_path / "robot", [6, 5])
    vl = write_images(tmp_path / "vl", 4)
    spec = tmp_path / "mixture.toml"
    spec.write_text(f'seed = 0\n[[source]]\nname = "robot"\npath = "{robot.name}"\n'
                    f'weight = 10\nanchor = true\n[[source]]\nname = "vl"\n'
                    f'path = "{vl.name}"\nweight = 1\n')
    result = run_cli("add-object", str(folder), "--object", "poster", "--base", str(spec),
                     "--out", str(tmp_path / "new"), "--yes", "--workers", "1")
    assert result.returncode == 0, result.stderr
    assert "new image-text pairs" in result.stdout
    assert validate_shard_set(tmp_path / "new" / "mixed").ok


def test_replay_weights_are_small_integers(tmp_path):
    from ovla_data.mix.spec import spec_from_dict

    base = spec_from_dict(spec_dict(tmp_path / "r", tmp_path / "v"), where="test")
    spec = replay_spec(tmp_path / "new", base, replay=0.5, seed=0, length=None)
    assert [(s.name, s.weight, s.anchor) for s in spec.sources] == [
        ("new", 11, True), ("base-robot", 10, False), ("base-vl", 1, False)]
    alone = replay_spec(tmp_path / "new", base, replay=0.0, seed=0, length=None)
    assert [s.name for s in alone.sources] == ["new"]


@pytest.mark.parametrize("replay", ["1.0", "-0.1"])
def test_bad_replay_is_one_line(photos, base, tmp_path, replay):
    folder, _ = photos
    result = invoke("add-object", str(folder), "--object", "poster", "--base", str(base),
                    "--out", str(tmp_path / "new"), "--yes", "--replay", replay)
    assert result.exit_code == 2 and "--replay must be a share in [0, 1)" in result.output
    assert not (tmp_path / "new").exists()


def test_a_base_that_is_not_a_mixture(photos, tmp_path):
    folder, _ = photos
    images = write_images(tmp_path / "vl", 2)
    result = invoke("add-object", str(folder), "--object", "poster", "--base", str(images),
                    "--out", str(tmp_path / "new"), "--yes")
    assert result.exit_code == 2
    assert "not a mixed shard set" in result.output and len(result.output.splitlines()) == 1
    assert not (tmp_path / "new").exists()
    with pytest.raises(RecipeError, match="no such mixed shard set"):
        add_object(folder, tmp_path / "x", object_name="poster", base=tmp_path / "missing",
                   yes=True)


def test_photos_with_no_accepted_box(tmp_path, base):
    import cv2

    folder = tmp_path / "blank"
    folder.mkdir()
    for i in range(2):
        cv2.imwrite(str(folder / f"{i}.jpg"), np.full((120, 160, 3), 128, np.uint8))
    with pytest.raises(RecipeError, match="has an accepted box"):
        add_object(folder, tmp_path / "new", object_name="wall", base=base, yes=True,
                   workers=1)


@pytest.mark.parametrize(("replay", "weights"), [
    (0.333, [0.123, 0.457, 0.999]), (0.5, [10, 1]), (0.9, [3, 7]), (0.01, [1000, 1])])
def test_replay_weights_keep_the_period_short(replay, weights):
    from ovla_data.recipes.add_object import MAX_WEIGHT_TOTAL, replay_weights

    got = replay_weights(replay, weights)
    assert all(isinstance(w, int) and w >= 1 for w in got)
    assert sum(got) <= MAX_WEIGHT_TOTAL
    for w, g in zip(weights, got[1:], strict=True):  # each share within rounding of its target
        assert abs(g / sum(got) - replay * w / sum(weights)) <= 2 / MAX_WEIGHT_TOTAL


@pytest.mark.parametrize(("replay", "message"), [(0.0001, "below 0.001"),
                                                 (0.9996, "no room for the new pairs")])
def test_replay_shares_that_round_away(replay, message):
    from ovla_data.recipes.add_object import replay_weights

    with pytest.raises(RecipeError, match=message):
        replay_weights(replay, [10, 1])


def test_inputs_inside_out_and_an_interrupted_run(photos, base, tmp_path):
    import shutil

    folder, _ = photos
    out = tmp_path / "new"
    inside = out / "photos"
    shutil.copytree(folder, inside)
    with pytest.raises(RecipeError, match="lies inside --out"):
        add_object(inside, out, object_name="poster", base=base, yes=True)
    shutil.rmtree(out)
    out.mkdir()
    (out / ".add-object-running").write_text("interrupted")
    (out / "captures").mkdir()
    (out / "corrections.jsonl").write_text("")
    with pytest.raises(RecipeError, match="interrupted ovla-data add-object run"):
        add_object(folder, out, object_name="poster", base=base, yes=True)
    add_object(folder, out, object_name="poster", base=base, yes=True, overwrite=True,
               workers=1)
    assert (out / "corrections.jsonl").exists() and (out / "add-object.json").is_file()


def test_a_relative_base_path_resolves_from_the_mixed_manifest(photos, tmp_path, monkeypatch):
    from ovla_data.mix import mix

    folder, _ = photos
    monkeypatch.chdir(tmp_path)
    write_robot(tmp_path / "robot", [6])
    write_images(tmp_path / "vl", 3)
    mix(spec_dict(__import__("pathlib").Path("robot"), __import__("pathlib").Path("vl")),
        tmp_path / "mixed", workers=1)
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)
    report = add_object(folder, tmp_path / "new", object_name="poster", base=tmp_path / "mixed",
                        yes=True, workers=1)
    assert report.counts["base-robot"] > 0
