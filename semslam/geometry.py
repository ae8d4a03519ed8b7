"""Pinhole geometry: lifting depth to 3D, transforming and projecting points."""

from __future__ import annotations

import numpy as np

from semslam.types import Intrinsics


def backproject(
    depth: np.ndarray,
    intr: Intrinsics,
    mask: np.ndarray | None = None,
    stride: int = 1,
    depth_min: float = 0.05,
    depth_max: float = np.inf,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Lift valid pixels to camera-frame points: x = (u - cx) z / fx, y = (v - cy) z / fy.

    :return: points (N, 3) float64, and the pixel rows ``v`` and columns ``u`` they came from.
    """
    d = depth[::stride, ::stride]
    valid = np.isfinite(d) & (d > depth_min) & (d < depth_max)
    if mask is not None:
        valid &= mask[::stride, ::stride]
    vs, us = np.nonzero(valid)
    z = d[vs, us].astype(np.float64)
    vs = vs * stride
    us = us * stride
    x = (us - intr.cx) * z / intr.fx
    y = (vs - intr.cy) * z / intr.fy
    return np.stack([x, y, z], axis=1), vs, us


def transform(T: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Apply a 4x4 transform to (N, 3) points."""
    return pts @ T[:3, :3].T + T[:3, 3]


def project(pts_cam: np.ndarray, intr: Intrinsics) -> tuple[np.ndarray, np.ndarray]:
    """Project camera-frame points; returns pixel coordinates (N, 2) and depths (N,)."""
    z = pts_cam[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = intr.fx * pts_cam[:, 0] / z + intr.cx
        v = intr.fy * pts_cam[:, 1] / z + intr.cy
    return np.stack([u, v], axis=1), z


def label_image(shape: tuple[int, int], instances) -> np.ndarray:
    """Per-pixel class ids from a list of Instances (later, higher-scoring instances win ties)."""
    out = np.zeros(shape, np.uint16)
    for inst in sorted(instances, key=lambda i: i.score):
        out[inst.mask] = inst.class_id
    return out


def start_pose(frame, ctx) -> np.ndarray:
    """Where an odometry backend starts: the run's initial pose (resume), else the frame's
    ground-truth pose (so estimates share the ground truth's frame), else identity."""
    if ctx.run.initial_pose is not None:
        return np.array(ctx.run.initial_pose, float)
    if frame.gt_pose is not None:
        return frame.gt_pose.copy()
    return np.eye(4)


def kdtree(points: np.ndarray):
    """A scipy cKDTree of (N, 3) points (scipy imported on first use: it is slow to import)."""
    from scipy.spatial import cKDTree

    return cKDTree(np.asarray(points, np.float64), balanced_tree=False, compact_nodes=False)


def assign(cost: np.ndarray) -> list[tuple[int, int]]:
    """Minimum-cost one-to-one assignment over the finite entries of ``cost`` (Hungarian)."""
    from scipy.optimize import linear_sum_assignment

    rows, cols = linear_sum_assignment(np.where(np.isfinite(cost), cost, 1e6))
    return [(int(r), int(c)) for r, c in zip(rows, cols) if np.isfinite(cost[r, c])]


def partial_motion(T: np.ndarray, a: float) -> np.ndarray:
    """The rigid motion ``a`` of the way from the identity to ``T`` (4x4): its rotation angle
    about the same axis and its translation, each scaled by ``a``. The odometry backends move
    their pose this part of the way from the mask-blind motion to their own result."""
    from scipy.spatial.transform import Rotation

    out = np.eye(4)
    out[:3, :3] = Rotation.from_rotvec(a * Rotation.from_matrix(T[:3, :3]).as_rotvec()).as_matrix()
    out[:3, 3] = a * T[:3, 3]
    return out


def motion_gain(gain: float, tracked_width: float, reference_width: float = 320.0) -> float:
    """A backend's gain towards its own pose (``gain`` as chosen where the mask-blind motion
    tracks ``reference_width`` pixels across, i.e. a 640 px frame at the motion's half scale)
    for tracks ``tracked_width`` pixels across. A track's error is a fraction of a pixel, so the
    motion's error grows as its pixels do: the odds ``gain / (1 - gain)``, the motion's variance
    over the backend's, scale with ``(reference_width / tracked_width) ** 2``. 1 stays 1."""
    if gain >= 1.0 or tracked_width <= 0:
        return 1.0
    odds = gain / (1.0 - gain) * (reference_width / tracked_width) ** 2
    return odds / (1.0 + odds)


def pose_toward(start: np.ndarray, end: np.ndarray, a: float) -> np.ndarray:
    """The pose ``a`` of the way from ``start`` to ``end`` (4x4): ``start`` moved by
    :func:`partial_motion` of the motion between them; ``end`` itself for ``a >= 1``."""
    return end if a >= 1.0 else start @ partial_motion(np.linalg.inv(start) @ end, a)


def tracked_prior(ctx, frame, gain: float, enabled: bool = True) -> tuple[np.ndarray | None, float]:
    """Where an odometry backend starts from the frame's mask-blind motion (``ctx.motion``, its
    ``motion_prior`` option ``enabled``): that step ``T_prev_cur`` and the backend's gain towards
    its own pose for these tracks (:func:`motion_gain` of ``gain`` at the tracks' width);
    ``(None, 1.0)`` where it is off or the motion is unknown."""
    motion = getattr(ctx, "motion", None) if enabled else None
    if motion is None or not motion.ok:
        return None, 1.0
    return motion.T_prev_cur, motion_gain(gain, motion.scale * frame.depth.shape[1])


def resize_nearest(image: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """``image`` at ``size`` (width, height) by nearest neighbour: the pixels that
    ``cv2.resize(..., interpolation=cv2.INTER_NEAREST)`` picks, ``image`` itself at its own
    size. Where ``size`` divides the image by the same power of two both ways, OpenCV picks
    pixel ``floor(k x) = k x``: every k-th row and column, returned as a strided view (no copy,
    no resampling; the depth pyramids of the motion, the detectors and the guard). A boolean
    mask (which OpenCV does not take) is resized as its bytes, up or down: every value stays a
    copy of a 0 or a 1. Upsampling a 2-D image by a power of two repeats each pixel (OpenCV's
    choice there), into a new array."""
    import cv2

    w, h = size
    H, W = image.shape[:2]
    if (W, H) == (w, h):
        return image
    k = W // w if w > 0 else 0
    if k > 1 and k & (k - 1) == 0 and W == k * w and H == k * h:
        return image[::k, ::k]
    k = w // W if W > 0 else 0
    if image.ndim == 2 and k > 1 and k & (k - 1) == 0 and w == k * W and h == k * H:
        # upsampling by a power of two: OpenCV picks pixel floor(x / k) (exact in binary), that is
        # each pixel repeated k times along the row and each row k times, which numpy does at a
        # quarter of cv2.resize's cost for the masks the guard and the detectors upsample
        rows = np.repeat(image, k, axis=1)
        return np.broadcast_to(rows[:, None, :], (H, k, w)).reshape(h, w)
    if image.dtype == bool:
        return cv2.resize(np.ascontiguousarray(image).view(np.uint8), (w, h), interpolation=cv2.INTER_NEAREST).view(bool)
    return cv2.resize(image, (w, h), interpolation=cv2.INTER_NEAREST)
