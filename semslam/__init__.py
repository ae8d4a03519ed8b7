"""semslam: visual SLAM in dynamic scenes, with clean 3D semantic maps, logged to Rerun.

The names exported here (``__all__``) are the public API that plugins import from:
``from semslam import DynamicMask, hookimpl, validate_options``. Submodules are
implementation; their layout may change, these names stay. ``semslam.sim`` (the
simulator) is public as a package too. See ``docs/plugins.md``.

``import semslam`` stays light: the kernel's small modules load with it; names
from heavier modules (the config models need pydantic, dataset readers OpenCV,
the simulator a renderer) and from the command-line helpers load on first use.
"""

from __future__ import annotations

import importlib
import logging
from typing import TYPE_CHECKING, Any

# -- eager: light kernel modules (numpy and the standard library) ---------------------------
from semslam.classes import BY_ID, BY_NAME, CLASSES, MOVING_CLASS_NAMES, THING_CLASSES, class_color, class_id, class_name
from semslam.context import FrameContext, RunContext
from semslam.errors import ConfigError, EvaluationError, FrameError, PluginError, SemslamError, SourceError, UnknownComponentError
from semslam.geometry import assign, backproject, kdtree, label_image, motion_gain, partial_motion, pose_toward, project, resize_nearest, start_pose, tracked_prior, transform
from semslam.hookspecs import hookimpl
from semslam.logitems import FrameLog
from semslam.source import SequenceSource
from semslam.types import DynamicMask, Frame, FrameResult, Instance, Intrinsics, PoseEstimate

if TYPE_CHECKING:
    from semslam.config import ComponentOptions, NoOptions, RunConfig, SyntheticOptions, validate_options
    from semslam.datasets.rosbag import RosbagOptions, RosbagSequence
    from semslam.datasets.sniff import db3_topics, is_realsense_recording
    from semslam.datasets.tum import TumSequence, read_list
    from semslam.eval import trajectory_errors
    from semslam.io import atomic_path, atomic_write_json, atomic_write_text
    from semslam.sim import SyntheticSequence
    from semslam.trajectory import pose_from_tum, read_trajectory

__version__ = "0.1.0"

logging.getLogger(__name__).addHandler(logging.NullHandler())

#: name -> the module it is loaded from on first use (PEP 562)
_LAZY: dict[str, str] = {
    # options models and their validation (pydantic)
    "ComponentOptions": "semslam.config",
    "NoOptions": "semslam.config",
    "RunConfig": "semslam.config",
    "SyntheticOptions": "semslam.config",
    "validate_options": "semslam.config",
    # atomic result files (tempfile, json)
    "atomic_path": "semslam.io",
    "atomic_write_json": "semslam.io",
    "atomic_write_text": "semslam.io",
    # evaluation
    "trajectory_errors": "semslam.eval",
    # TUM trajectory files
    "pose_from_tum": "semslam.trajectory",
    "read_trajectory": "semslam.trajectory",
    # dataset readers (OpenCV, rosbags)
    "TumSequence": "semslam.datasets.tum",
    "read_list": "semslam.datasets.tum",
    "RosbagOptions": "semslam.datasets.rosbag",
    "RosbagSequence": "semslam.datasets.rosbag",
    "db3_topics": "semslam.datasets.sniff",
    "is_realsense_recording": "semslam.datasets.sniff",
    # the simulator
    "SyntheticSequence": "semslam.sim",
    # for plugins that add commands (typer, rich)
    "console": "semslam.apps.cli_common",
    "out_console": "semslam.apps.cli_common",
    "setup_logging": "semslam.apps.cli_common",
    "user_errors": "semslam.apps.cli_common",
}


def __getattr__(name: str) -> Any:
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value  # later look-ups skip this function
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_LAZY))


__all__ = [
    "__version__",
    # hook implementations
    "hookimpl",
    # data types handed to and returned from hooks
    "DynamicMask",
    "Frame",
    "FrameResult",
    "Instance",
    "Intrinsics",
    "PoseEstimate",
    # contexts and logging
    "FrameContext",
    "FrameLog",
    "RunContext",
    # component options
    "ComponentOptions",
    "NoOptions",
    "RunConfig",
    "SyntheticOptions",
    "validate_options",
    # errors
    "ConfigError",
    "EvaluationError",
    "FrameError",
    "PluginError",
    "SemslamError",
    "SourceError",
    "UnknownComponentError",
    # semantic classes
    "BY_ID",
    "BY_NAME",
    "CLASSES",
    "MOVING_CLASS_NAMES",
    "THING_CLASSES",
    "class_color",
    "class_id",
    "class_name",
    # geometry
    "assign",
    "backproject",
    "kdtree",
    "label_image",
    "partial_motion",
    "pose_toward",
    "project",
    "resize_nearest",
    "start_pose",
    "motion_gain",
    "tracked_prior",
    "transform",
    # files
    "atomic_path",
    "atomic_write_json",
    "atomic_write_text",
    # sources and data sets
    "RosbagOptions",
    "RosbagSequence",
    "SequenceSource",
    "SyntheticSequence",
    "TumSequence",
    "read_list",
    "db3_topics",
    "is_realsense_recording",
    # trajectories and evaluation
    "pose_from_tum",
    "read_trajectory",
    "trajectory_errors",
    # command-line helpers
    "console",
    "out_console",
    "setup_logging",
    "user_errors",
]
