"""Contexts handed to hooks: one per run, one per frame."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from semslam.logitems import FrameLog

if TYPE_CHECKING:
    import numpy as np
    import pluggy

    from semslam.config import RunConfig
    from semslam.motion import CameraMotion
    from semslam.types import DynamicMask, Frame, Instance, Intrinsics, PoseEstimate


@dataclass
class RunContext:
    """State of one run, shared by every stage.

    ``state`` is a free-form dict for components that cooperate (keys are
    namespaced by component name by convention); ``trajectory`` holds the
    poses estimated so far, in frame order.
    """

    config: RunConfig
    out_dir: Path
    intrinsics: Intrinsics
    source_description: str
    pm: pluggy.PluginManager
    source: Any = None  # the source object being read (e.g. SyntheticSource, whose .seq knows the scene)
    components: dict[str, list[Any]] = field(default_factory=dict)
    trajectory: list[PoseEstimate] = field(default_factory=list)
    motion_trajectory: list[PoseEstimate] = field(default_factory=list)  # the mask-blind motion's chained poses (semslam.motion), this frame's included once its motion stage ran
    gt_trajectory: list[tuple[float, np.ndarray]] = field(default_factory=list)
    frame_names: list[str] = field(default_factory=list)
    frame_metrics: list[dict[str, float]] = field(default_factory=list)
    frames_skipped: int = 0
    interrupted: bool = False
    initial_pose: np.ndarray | None = None  # where a backend starts (set when resuming); else the first GT pose or identity
    state: dict[str, Any] = field(default_factory=dict)
    static_log: FrameLog = field(default_factory=FrameLog)

    def component(self, kind: str, name: str) -> Any | None:
        for c in self.components.get(kind, []):
            if getattr(c, "name", None) == name:
                return c
        return None


@dataclass
class FrameContext:
    """Per-frame scratch space: what earlier stages found, and what to log."""

    run: RunContext
    frame: Frame
    log: FrameLog
    instances: list[Instance] = field(default_factory=list)
    masks: list[DynamicMask] = field(default_factory=list)
    metrics: dict[str, float] = field(default_factory=dict)
    motion: CameraMotion | None = None  # the camera motion since the previous frame, estimated before the detectors and blind to every mask (None: the guard is off)
    pose_mask: np.ndarray | None = None  # set by the pose check (guard.pose_check): the static mask whose trial pose the odometry returns (static_mask: what it maps)
