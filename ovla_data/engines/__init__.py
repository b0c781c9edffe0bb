"""How a stage's work is scheduled. A stage is a list of picklable tasks and one function
``task -> rows``; engines run them and write each task's rows into its own shard files, so the
output is the same (same rows, same ids, same order) whatever runs it and however many workers.
"""

from ovla_data.engines.base import Stage, StageResult
from ovla_data.engines.local import run_local

__all__ = ["Stage", "StageResult", "run_local"]
