"""Backend-neutral log items.

Stages never import rerun. They describe what they want shown through
:class:`FrameLog` (``ctx.log``), and :mod:`semslam.recording`, the one module
that owns rerun, turns each item into the matching archetype. This keeps
plugins testable without a recording and lets a run switch recording off at
no cost.

Entity paths are absolute rerun paths. By convention a detector logs its mask
under ``world/camera/image/dynamic/<detector>`` (done by the pipeline) and its
own intermediates under ``detectors/<detector>/...``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np


@dataclass
class LogItem:
    kind: str  # image | depth | mask | segmentation | points2d | lines2d | points3d | boxes3d | boxes2d | lines3d | scalar | text
    path: str
    data: dict[str, Any] = field(default_factory=dict)
    static: bool = False


class FrameLog:
    """Collects the items one frame wants logged; cheap when recording is off."""

    def __init__(self, enabled: bool = True, muted: tuple[str, ...] = ()) -> None:
        self.enabled = enabled
        self.muted = muted  # entity-path prefixes dropped for this frame (e.g. intermediates on off-frames)
        self.items: list[LogItem] = []

    def wants(self, path: str) -> bool:
        """Whether items under ``path`` are kept this frame: check it before computing what only
        a log item needs (a warped image, say)."""
        return self.enabled and not (self.muted and path.startswith(self.muted))

    def _add(self, kind: str, path: str, static: bool = False, **data: Any) -> None:
        if self.wants(path):
            self.items.append(LogItem(kind, path, data, static))

    def image(self, path: str, rgb: np.ndarray | Callable[[], np.ndarray], jpeg_quality: int | None = 80) -> None:
        """An RGB (H x W x 3 uint8) or grey (H x W uint8) image; JPEG-compressed unless quality is None.

        ``rgb`` may also be a function of no arguments that makes the image (a warp, say): the
        recorder calls it where it encodes the JPEG, off the run's thread, so it must only read
        arrays that nothing changes afterwards.
        """
        self._add("image", path, image=rgb, jpeg_quality=jpeg_quality)

    def depth(self, path: str, depth_m: np.ndarray) -> None:
        self._add("depth", path, depth=depth_m)

    def mask(self, path: str, mask: np.ndarray, label: str = "dynamic", color=(255, 40, 40)) -> None:
        """A boolean mask shown as a two-class segmentation image."""
        self._add("mask", path, mask=mask, label=label, color=color)

    def segmentation(self, path: str, ids: np.ndarray, classes: dict[int, tuple[str, tuple[int, int, int]]]) -> None:
        self._add("segmentation", path, ids=ids, classes=classes)

    def points2d(self, path: str, xy: np.ndarray, colors=None, radii=None, labels=None) -> None:
        self._add("points2d", path, xy=xy, colors=colors, radii=radii, labels=labels)

    def lines2d(self, path: str, strips, colors=None, radii=None) -> None:
        self._add("lines2d", path, strips=strips, colors=colors, radii=radii)

    def boxes2d(self, path: str, x0y0x1y1: np.ndarray, labels=None, colors=None) -> None:
        self._add("boxes2d", path, boxes=x0y0x1y1, labels=labels, colors=colors)

    def points3d(self, path: str, xyz: np.ndarray, colors=None, radii=None, class_ids=None) -> None:
        self._add("points3d", path, xyz=xyz, colors=colors, radii=radii, class_ids=class_ids)

    def lines3d(self, path: str, strips, colors=None, radii=None, static: bool = False) -> None:
        self._add("lines3d", path, static=static, strips=strips, colors=colors, radii=radii)

    def boxes3d(self, path: str, centers, half_sizes, rotations=None, labels=None, colors=None) -> None:
        self._add("boxes3d", path, centers=centers, half_sizes=half_sizes, rotations=rotations, labels=labels, colors=colors)

    def transform(self, path: str, pose: np.ndarray) -> None:
        """A 4x4 parent-from-child transform."""
        self._add("transform", path, pose=pose)

    def scalar(self, path: str, value: float) -> None:
        self._add("scalar", path, value=float(value))

    def text(self, path: str, text: str, level: str = "INFO") -> None:
        self._add("text", path, text=text, level=level)
