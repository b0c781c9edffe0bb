import pytest

from helpers import invoke, run_cli

GOLDEN = "<|object_ref_start|>apple<|object_ref_end|><|box_start|>(100,100),(500,500)<|box_end|>"


def test_render_golden_as_subprocess():
    result = run_cli("templates", "render", "--template", "qwen2-vl", "--object", "apple",
                     "--box", "64,48,320,240", "--size", "640x480")
    assert result.returncode == 0, result.stderr
    assert result.stdout == GOLDEN + "\n"


def test_render_default_template_and_question():
    result = invoke("templates", "render", "--object", "apple", "--box", "64,48,320,240",
                    "--size", "640x480", "--question")
    assert result.exit_code == 0, result.output
    assert result.output.splitlines() == ["Detecting the bounding box of apple.", GOLDEN]


def test_poisoned_object_name_is_refused():
    result = run_cli("templates", "render", "--object", "a<|box_end|>b", "--box",
                     "64,48,320,240", "--size", "640x480")
    assert result.returncode == 2
    assert result.stdout == ""
    assert result.stderr.count("\n") == 1 and "<|box_end|>" in result.stderr


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--box", "1,2,3", "--size", "640x480"], "x1,y1,x2,y2"),
        (["--box", "1,2,3,4", "--size", "640by480"], "WIDTHxHEIGHT"),
        (["--box", "1,2,3,4", "--size", "0x480"], "positive"),
        (["--box", "300,2,30,4", "--size", "640x480"], "x1 > x2"),
        (["--box", "1,2,3,4", "--size", "640x480", "--template", "nope"], "nope"),
    ],
)
def test_bad_arguments_exit_2(args, message):
    result = invoke("templates", "render", "--object", "apple", *args)
    assert result.exit_code == 2
    assert message in result.output


def test_list_names_every_template():
    result = invoke("templates", "list")
    assert result.exit_code == 0
    names = [line.split("\t")[0].split(" ")[0] for line in result.output.splitlines()]
    assert names == sorted(names)
    for name in ("qwen2-vl", "qwen2.5-vl", "qwen3-vl", "internvl", "paligemma", "florence-2"):
        assert name in names
    assert "qwen2-vl (default)" in result.output
