"""Robot episodes into robot-step shard sets.

Reads LeRobot datasets (v3.0 and v2.1, with pyarrow and OpenCV alone), ACT / DexVLA HDF5
episodes (the ``hdf5`` extra) and video files or frame folders described by a JSON sidecar
(``ovla_data.capture.robot.video``). Every kept step becomes a ``RobotStep`` row with the
chosen cameras' encoded frames, the instruction's target object and the annotated camera::

    from ovla_data.capture.robot import capture_robot

    summary = capture_robot("data/lerobot/pick_place", "data/robot-steps", every=5)

Importing this package loads no OpenCV, pyarrow or h5py; the readers load them when used.
"""

from .common import (
    EpisodeError,
    NoEpisodesError,
    RobotCaptureSummary,
    RobotDatasetError,
    RobotSource,
    RobotTask,
    UnknownCameraError,
    UnsupportedDatasetError,
    capture_robot,
    capture_task,
    open_dataset,
    resolve_cameras,
)
from .video import VideoError

__all__ = [
    "EpisodeError",
    "NoEpisodesError",
    "RobotCaptureSummary",
    "RobotDatasetError",
    "RobotSource",
    "RobotTask",
    "UnknownCameraError",
    "UnsupportedDatasetError",
    "VideoError",
    "capture_robot",
    "capture_task",
    "open_dataset",
    "resolve_cameras",
]
