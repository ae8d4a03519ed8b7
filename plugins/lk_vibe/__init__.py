"""lk_vibe: moving-camera motion detection by LK global-motion compensation and ViBe+.

Registers five detectors:

* ``lk_vibe`` - the seed paper's Algorithm 1, on colour alone (:class:`LKViBeDetector`);
* ``lk_vibe_rgbd`` - the same with the project's RGB-D extensions: depth-fitted motion,
  parallax check, depth veto, depth growing, static cut (:class:`LKViBeRGBDDetector`);
* ``vibe`` - plain ViBe without motion compensation (:class:`PlainViBeDetector`);
* ``mog2``, ``knn`` - OpenCV's background subtractors (:class:`MOG2Detector`, :class:`KNNDetector`).

The building blocks are reusable on their own: :class:`ViBe`, :class:`ViBePlus`
(:mod:`.vibe`) and :class:`MotionEstimator` (:mod:`.motion`).
"""

from __future__ import annotations

from semslam import hookimpl

from .config import KNNConfig, LKViBeConfig, LKViBeRGBDConfig, MOG2Config, MotionConfig, PlainViBeConfig, ViBeConfig, ViBePlusConfig
from .detector import KNNDetector, LKViBeDetector, LKViBeRGBDDetector, MOG2Detector, PlainViBeDetector
from .motion import GlobalMotion, MotionEstimator
from .vibe import ViBe, ViBePlus, ViBeResult

__all__ = [
    "GlobalMotion",
    "KNNConfig",
    "KNNDetector",
    "LKViBeConfig",
    "LKViBeDetector",
    "LKViBeRGBDConfig",
    "LKViBeRGBDDetector",
    "MOG2Config",
    "MOG2Detector",
    "MotionConfig",
    "MotionEstimator",
    "PlainViBeConfig",
    "PlainViBeDetector",
    "ViBe",
    "ViBeConfig",
    "ViBePlus",
    "ViBePlusConfig",
    "ViBeResult",
]


@hookimpl
def semslam_register_detectors():
    return [LKViBeDetector, LKViBeRGBDDetector, PlainViBeDetector, MOG2Detector, KNNDetector]
