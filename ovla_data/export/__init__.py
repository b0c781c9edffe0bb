"""Exports of a mixed shard set for trainers, one module per format, behind one registry.

==================  =====================================================================
``llamafactory``    ShareGPT ``messages`` + ``images`` and the ``dataset_info.json`` entry
``qwen-vl``         qwen-vl-finetune / LLaVA ``image`` + ``conversations`` (JSON or JSONL)
``dexvla-hdf5``     ACT/DexVLA HDF5 episodes with ``substep_reasonings``, VL pairs as LLaVA
``lerobot``         a LeRobot v3.0 dataset with reasoning and box as per-frame features
``coco``            COCO detection JSON
==================  =====================================================================

Format modules are imported when used (the HDF5 one needs ``h5py``).
"""

from __future__ import annotations

import importlib
from pathlib import Path
from typing import Any

from ovla_data.export.common import ExportError, ExportSummary

__all__ = ["FORMATS", "ExportError", "ExportSummary", "export", "list_formats"]

FORMATS: dict[str, tuple[str, str]] = {
    "llamafactory": ("ovla_data.export.llamafactory", "LLaMA-Factory sharegpt messages + "
                                                      "images, with dataset_info.json"),
    "qwen-vl": ("ovla_data.export.qwen_vl", "qwen-vl-finetune / LLaVA image + conversations"),
    "dexvla-hdf5": ("ovla_data.export.dexvla", "DexVLA/ACT HDF5 episodes with "
                                               "substep_reasonings; VL pairs as LLaVA JSON"),
    "lerobot": ("ovla_data.export.lerobot", "LeRobot v3.0 with reasoning and box per frame"),
    "coco": ("ovla_data.export.coco", "COCO detection JSON"),
}
"""Format name -> (module, one-line description)."""


def list_formats() -> list[str]:
    return list(FORMATS)


def export(directory: str | Path, fmt: str, out: str | Path, **options: Any) -> ExportSummary:
    """Export the mixed set at ``directory`` as ``fmt`` into the folder ``out``.

    ``options`` are the format's own (``overwrite`` for all; ``name`` for llamafactory,
    ``jsonl`` for qwen-vl, ``budget_bytes`` for the episode formats, ``progress``).
    """
    if fmt not in FORMATS:
        raise ExportError(f"unknown export format {fmt!r}; available: {', '.join(FORMATS)}")
    module = importlib.import_module(FORMATS[fmt][0])
    return module.export(directory, out, **options)
