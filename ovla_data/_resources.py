"""Where the data files that ship inside the package live (templates, schemas).

In a checkout or an editable install they are the top-level ``templates/`` and ``schemas/``
folders; in a wheel they are the packages ``ovla_data._templates`` and ``ovla_data._schemas``.
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path


def _package_dir(package: str) -> Path:
    return Path(str(resources.files(package)))


def templates_dir() -> Path:
    """The folder holding the grounding, question and instruction templates (TOML files)."""
    return _package_dir("ovla_data._templates")


def schemas_dir() -> Path:
    """The folder holding the JSON Schemas generated from ``ovla_data.records``."""
    return _package_dir("ovla_data._schemas")
