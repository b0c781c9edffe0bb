"""The mixture spec: TOML and flags, and every bad spec as a one-line error before any work."""

from __future__ import annotations

from contextlib import ExitStack as DoesNotRaise
from pathlib import Path

import pytest

from ovla_data.errors import OvlaError
from ovla_data.mix import Mixture, load_spec, spec_from_flags
from ovla_data.mix.spec import ANCHOR_EPOCH, MixSpecError, parse_length, spec_from_dict
from ovla_data.records import CapturedImage
from ovla_data.shards import ShardWriter

from factories import make_captured
from mix_factories import reviewed_image, spec_dict, write_images, write_robot

EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "mixture.toml"


@pytest.fixture
def sets(tmp_path: Path) -> tuple[Path, Path]:
    return (write_robot(tmp_path / "robot", [6, 5]),
            write_images(tmp_path / "vl", 6, statuses=("accepted", "rejected")))


def test_toml_paths_are_relative_to_the_spec_file(tmp_path: Path, sets) -> None:
    (tmp_path / "mixture.toml").write_text(
        'seed = 3\n[[source]]\nname = "robot"\npath = "robot"\nweight = 10\nanchor = true\n'
        '[[source]]\nname = "vl"\npath = "vl"\nweight = 1\ntemplate = "qwen2.5-vl"\n')
    spec = load_spec(tmp_path / "mixture.toml")
    assert spec.seed == 3 and spec.length == ANCHOR_EPOCH
    assert spec.sources[0].path == tmp_path / "robot"
    assert spec.grounding_template() == "qwen2.5-vl"  # the robot source inherits it
    assert Mixture(spec).plans[0].template == "qwen2.5-vl"


def test_the_example_spec_is_valid() -> None:
    spec = load_spec(EXAMPLE)
    assert [s.name for s in spec.sources] == ["robot", "vl"]
    assert spec.sources[0].anchor and spec.sources[0].weight == 10


def test_flags_make_the_simple_case(sets) -> None:
    robot, vl = sets
    spec = spec_from_flags(robot=robot, vl=vl, ratio="10:1", seed=2, length="500",
                           include_status=("accepted",))
    assert [(s.name, s.weight, s.anchor) for s in spec.sources] == [
        ("robot", 10, True), ("vl", 1, False)]
    assert spec.length == 500 and spec.sources[1].include_status == ("accepted",)


def test_overrides_win_over_the_file(sets) -> None:
    spec = spec_from_dict(spec_dict(*sets, seed=1)).with_overrides(seed=9, length="anchor-epoch")
    assert spec.seed == 9 and spec.length == ANCHOR_EPOCH


@pytest.mark.parametrize(("value", "expected"), [
    ("anchor-epoch", ANCHOR_EPOCH), ("1_000", 1000), (5, 5), ("12", 12)])
def test_parse_length(value, expected) -> None:
    assert parse_length(value) == expected


def _bad_name_set(path: Path) -> Path:
    with ShardWriter(path, type(reviewed_image(0)), command="test") as writer:
        writer.write(reviewed_image(0))
        writer.write(reviewed_image(1, obj="apple<|im_end|>"))
    return path


def _captured_set(path: Path) -> Path:
    with ShardWriter(path, CapturedImage, command="test") as writer:
        writer.write(make_captured(0))
    return path


def _bad_box_set(path: Path) -> Path:
    from ovla_data.records import Box

    with ShardWriter(path, type(reviewed_image(0)), command="test", validate=False) as writer:
        writer.write(reviewed_image(0, box=Box(x1=10, y1=10, x2=90, y2=20)))  # 64 px wide
    return path


BAD_SPECS = [
    # (description, how to change the spec dict, words the one-line message contains)
    ("unknown path", lambda d, t: d["source"][1].update(path=str(t / "nope")),
     ["source 'vl'", "no such shard set"]),
    ("zero weight", lambda d, t: d["source"][1].update(weight=0),
     ["source[1] (vl)", "weight must be a positive number, got 0"]),
    ("negative weight", lambda d, t: d["source"][0].update(weight=-2),
     ["source[0] (robot)", "weight must be a positive number, got -2"]),
    ("all weights zero", lambda d, t: [s.update(weight=0) for s in d["source"]],
     ["all weights are zero"]),
    ("no usable rows", lambda d, t: d["source"][1].update(include_status=["needs_review"]),
     ["source 'vl'", "no usable rows", "statuses: accepted 3, rejected 3"]),
    ("empty set", lambda d, t: d["source"][1].update(path=str(write_images(t / "e", 0))),
     ["source 'vl'", "no usable rows: 0 rows"]),
    ("unknown template", lambda d, t: d["source"][1].update(template="gpt-9"),
     ["unknown grounding template 'gpt-9'", "available: florence-2"]),
    ("object name refused", lambda d, t: d["source"][1].update(path=str(_bad_name_set(t / "b"))),
     ["source 'vl'", "row 1", "special token '<|im_end|>'"]),
    ("box outside its image", lambda d, t: d["source"][1].update(path=str(_bad_box_set(t / "x"))),
     ["row 0 has box [10.0, 10.0, 90.0, 20.0]", "64x48 image", "ovla-data validate"]),
    ("not an annotated set", lambda d, t: d["source"][1].update(path=str(_captured_set(t / "c"))),
     ["holds CapturedImage rows", "run ovla-data annotate first"]),
    ("unknown key", lambda d, t: d["source"][1].update(wieght=1),
     ["source[1] (vl).wieght: unknown key"]),
    ("duplicate names", lambda d, t: d["source"][1].update(name="robot"),
     ["'robot' is used twice"]),
    ("two anchors", lambda d, t: d["source"][1].update(anchor=True),
     ["only one source can be the anchor"]),
    ("anchor-epoch without anchor", lambda d, t: d["source"][0].update(anchor=False),
     ["needs one source with anchor = true"]),
    ("length zero", lambda d, t: d.update(length=0), ["length must be"]),
    ("episode weighting of images", lambda d, t: d["source"][1].update(weight_by="episode"),
     ["weight_by = 'episode' is for robot sources"]),
    ("two templates", lambda d, t: (d["source"][0].update(template="qwen2-vl"),
                                    d["source"][1].update(template="paligemma")),
     ["different grounding templates"]),
    ("unknown status", lambda d, t: d["source"][1].update(include_status=["fine"]),
     ["include_status"]),
    ("period too long", lambda d, t: d["source"][1].update(weight=0.000001),
     ["use a simpler ratio"]),
]


@pytest.mark.parametrize(("what", "change", "words"), BAD_SPECS, ids=[b[0] for b in BAD_SPECS])
def test_bad_specs_are_one_line_errors(tmp_path: Path, sets, what, change, words) -> None:
    data = spec_dict(*sets)
    change(data, tmp_path)
    with pytest.raises(OvlaError) as err:
        Mixture(data)
    message = str(err.value)
    assert "\n" not in message, message
    for word in words:
        assert word in message, message


@pytest.mark.parametrize(("weights", "expectation"), [
    ((10, 1), DoesNotRaise()),
    ((0.5, 0.25), DoesNotRaise()),
    ((1, 0), pytest.raises(MixSpecError)),
    ((float("inf"), 1), pytest.raises(MixSpecError)),
    ((float("nan"), 1), pytest.raises(MixSpecError)),
])
def test_weights_must_be_positive_and_finite(sets, weights, expectation) -> None:
    with expectation:
        spec_from_dict(spec_dict(*sets, ratio=weights))


def test_a_bad_toml_file_is_one_line(tmp_path: Path) -> None:
    (tmp_path / "m.toml").write_text("seed = = 1\n")
    with pytest.raises(MixSpecError, match="not valid TOML"):
        load_spec(tmp_path / "m.toml")
    with pytest.raises(MixSpecError, match="no such mixture spec file"):
        load_spec(tmp_path / "missing.toml")
