"""The wheel ships every package and data file (the CI also installs it outside the checkout)."""

import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _setuptools():
    return tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]


def test_every_library_package_is_listed():
    listed = set(_setuptools()["packages"])
    found = {
        ".".join(p.parent.relative_to(ROOT).parts)
        for p in (ROOT / "ovla_data").rglob("__init__.py")
    }
    missing = found - listed
    assert not missing, f"add {sorted(missing)} to [tool.setuptools] packages in pyproject.toml"


def test_sim_assets_and_presets_are_package_data():
    data = _setuptools()["package-data"]["ovla_data.capture.sim"]
    sim = ROOT / "ovla_data" / "capture" / "sim"
    for folder in ("assets", "presets"):
        files = [p for p in (sim / folder).iterdir() if p.is_file()]
        assert files
        for path in files:
            assert any(path.match(f"*/{pattern}") for pattern in data), path
