"""Recipes: the stages composed into the two jobs users run end to end.

- ``demo``: the whole ObjectVLA recipe on the embedded default (sim rig, offline detector).
- ``add_object``: a new object from phone photos, mixed with a replay share of the base data.
- ``outputs``: their output folder's life cycle and stage reports.
"""

from ovla_data.recipes.add_object import AddObjectReport, add_object
from ovla_data.recipes.demo import DemoConfig, DemoReport, run_demo
from ovla_data.recipes.outputs import RecipeError, StageReport

__all__ = ["AddObjectReport", "DemoConfig", "DemoReport", "RecipeError", "StageReport",
           "add_object", "run_demo"]
