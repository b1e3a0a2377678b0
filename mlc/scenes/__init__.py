"""The on-disk scene format (MVL layout): reading, validating and writing; torch datasets."""

from mlc.scenes.files import FrameGeometry, InvalidInput, read_label
from mlc.scenes.mvl import DataDirError, Frame, Rejection, Room, SceneSplit, load_split, write_frame, write_scene_list

__all__ = [
    "DataDirError",
    "Frame",
    "FrameGeometry",
    "InvalidInput",
    "Rejection",
    "Room",
    "SceneSplit",
    "load_split",
    "read_label",
    "write_frame",
    "write_scene_list",
]
