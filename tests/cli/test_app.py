import subprocess
import sys

from ovla_data import __version__

from helpers import invoke, run_cli


def test_version():
    result = invoke("--version")
    assert result.exit_code == 0
    assert result.output.strip() == f"ovla-data {__version__}"


def test_help_lists_commands_with_an_example():
    result = run_cli("--help")
    assert result.returncode == 0
    for command in ("templates", "inspect", "validate"):
        assert command in result.stdout
    assert "Example:" in result.stdout


def _command_paths(group, prefix=()):
    for name, command in group.commands.items():
        if hasattr(command, "commands"):
            yield from _command_paths(command, (*prefix, name))
        else:
            yield (*prefix, name)


def test_every_command_has_help_with_an_example():
    import typer

    from ovla_data.cli.app import app

    paths = list(_command_paths(typer.main.get_command(app)))
    assert {("demo",), ("add-object",), ("preview",), ("stats",), ("capture", "sim"),
            ("annotate",), ("review",), ("mix",), ("export",)} <= set(paths)
    for args in paths:
        result = invoke(*args, "--help")
        assert result.exit_code == 0, result.output
        assert "Example:" in result.output, args


def test_known_error_is_one_line_exit_2(tmp_path):
    result = run_cli("inspect", str(tmp_path / "missing"))
    assert result.returncode == 2
    assert result.stderr.count("\n") == 1
    assert result.stderr.startswith("ovla-data: error: ")
    assert "Traceback" not in result.stderr


def test_debug_shows_the_traceback(tmp_path):
    result = run_cli("--debug", "inspect", str(tmp_path / "missing"))
    assert result.returncode != 0
    assert "Traceback" in result.stderr


def test_import_stays_light():
    code = ("import sys, ovla_data, ovla_data.records, ovla_data.shards, ovla_data.templates, "
            "ovla_data.boxes, ovla_data.validate\n"
            "heavy = {'torch', 'transformers', 'rerun', 'trimesh', 'cv2', 'typer'}\n"
            "print(sorted(heavy & set(sys.modules)))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True)
    assert out.stdout.strip() == "[]"
