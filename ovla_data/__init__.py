"""ovla-data: training data for ObjectVLA-style object generalization.

The pipeline is capture -> annotate -> review -> mix; every stage reads and writes a shard set
(Parquet files plus ``manifest.json``). ``import ovla_data`` stays light: heavy dependencies
(torch, cv2, trimesh, rerun, transformers) are imported inside the functions that need them.
"""

__version__ = "0.1.0"
