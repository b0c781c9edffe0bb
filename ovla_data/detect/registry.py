"""Detector backends by name, imported only when asked for (``import ovla_data`` stays light)."""

from __future__ import annotations

import importlib
from typing import Any

from ovla_data.detect.base import Detector, DetectorError

BACKENDS: dict[str, str] = {
    "transformers": "ovla_data.detect.hf:TransformersDetector",
    "dinox": "ovla_data.detect.dinox:DinoXDetector",
    "border": "ovla_data.detect.border:BorderDetector",
    "exemplar": "ovla_data.detect.exemplar:ExemplarDetector",
    "sim-gt": "ovla_data.detect.simgt:SimTruthDetector",
    "fixed": "ovla_data.detect.fixed:FixedDetector",
}
"""Name -> ``module:class``; each class takes keyword options and builds a ``Detector``."""


def list_detectors() -> list[str]:
    return sorted(BACKENDS)


def detector_class(name: str) -> type[Detector]:
    try:
        target = BACKENDS[name]
    except KeyError:
        raise DetectorError(
            f"unknown detector {name!r}; choose one of {', '.join(list_detectors())} or auto"
        ) from None
    module, _, attr = target.partition(":")
    return getattr(importlib.import_module(module), attr)


def make_detector(name: str, **options: Any) -> Detector:
    """Build the backend called ``name`` with its options (e.g. ``model=``, ``threshold=``)."""
    return detector_class(name)(**options)
