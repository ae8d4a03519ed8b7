"""Open3D RGB-D odometry backend (Steinbrücker/Park photometric + geometric), honouring the static mask.

Dynamic pixels are removed from the source frame (and from the target, with
the mask it had when it was tracked) by zeroing their depth: Open3D's RGB-D
odometry only uses pixels with valid depth, so movers take no part.

The odometry starts from the pipeline's mask-blind camera motion (``motion_prior``: the
frame's LK tracks with depth, :mod:`semslam.motion`; the backend declares ``wants_motion``,
so the pipeline tracks it in runs without the guard too) instead of a constant-velocity
guess, and the pose moves ``track_gain`` (0.5) of the way from that motion to the
odometry's result, as ``kiss_icp``'s ``icp_gain`` does: the tracks and the keyframe
alignment each carry half of every step. Where the motion is unknown both fall back to the
constant-velocity guess and the odometry's pose. ATE in cm (``python
benchmarks/bench_backends.py --scenes 7scenes,loop,synthetic,movers-none,movers-lk_vibe_rgbd,movers-oracle
--backends open3d --people 6 --mover-distance 0.6,1.2 --set open3d.motion_prior=P --set
open3d.track_gain=G``; the tuning draws: ``python benchmarks/bench_rejection.py --set tuning
--draw K --frames 40 --detectors none,oracle,lk_vibe_rgbd --odometry open3d``, the mean of 12
sequences with ``lk_vibe_rgbd``; Open3D's sums depend on its buffers' addresses on some CPUs,
so single figures move by up to a few tenths of a millimetre from run to run):

================================  ================  ===========  =============  ===========
``motion_prior``, ``track_gain``  off (before)      on, 1        on, 0.5        on, 0.2
================================  ================  ===========  =============  ===========
7-Scenes (``none``)               0.70              0.71         0.70           0.73
synthetic loop 320x240            0.64              0.67         0.43 (0.51 *)  1.05
default synthetic (``oracle``)    0.20              0.20         0.16           0.26
close composite ``none``          0.98              0.85         0.78           0.70
close composite ``lk_vibe_rgbd``  1.46              0.86         0.80           0.79
close composite ``oracle``        0.79              0.75         0.70           0.77
tuning draws 0 / 1                0.34 / 0.38       0.34 / 0.33  0.28 / 0.28    0.27 / 0.26
================================  ================  ===========  =============  ===========

0.2, best on the tuning draws, loses on the small loop, whose tracks run at 160x120; 0.5 is
level with the odometry alone on 7-Scenes and better on every other row. The gain is for
tracks 320 pixels across (a 640 px frame) and grows for coarser ones as ``kiss_icp``'s does
(``semslam.geometry.motion_gain``): 0.8 at 160 px (* the small loop with it), 0.94 at 80. A person crossing a synthetic room (tuning seed
23, 30 frames): 1.78 cm with ``none`` from the constant-velocity guess, 0.27 from the tracks'
motion, 0.16 with the gain (``tests/test_backends.py``).
"""

from __future__ import annotations

import logging

import cv2
import numpy as np
import open3d as o3d
from pydantic import Field

from semslam import ComponentOptions, PoseEstimate, hookimpl, pose_toward, start_pose, tracked_prior, validate_options

log = logging.getLogger(__name__)


class Open3DOdometryConfig(ComponentOptions):
    mode: str = Field("frame_to_keyframe", pattern="^(frame_to_frame|frame_to_keyframe)$")  # track against the previous frame or the last keyframe
    method: str = Field("hybrid", pattern="^(hybrid|point_to_plane|intensity)$")  # Open3D odometry term: colour+depth, ICP-like, or photometric
    scale: float = Field(0.5, gt=0, le=1)  # resample images by this factor first (0.5: 640x480 -> 320x240, ~4x faster)
    depth_min: float = Field(0.1, ge=0)  # metres; nearer depth is ignored
    depth_max: float = Field(6.0, gt=0)  # metres; farther depth is ignored
    iterations: tuple[int, ...] = (10, 5, 3)  # Gauss-Newton iterations per pyramid level (Open3D's default order)
    keyframe_translation: float = Field(0.10, gt=0)  # new keyframe after this much motion (m)
    keyframe_rotation_deg: float = Field(8.0, gt=0)  # ... or this much rotation
    min_static_fraction: float = Field(0.05, ge=0, le=1)  # below this share of static valid pixels, coast on the motion model
    min_fitness: float = Field(0.05, ge=0, le=1)  # a result with fewer inlier correspondences counts as a tracking failure
    motion_prior: bool = True  # start from the pipeline's mask-blind camera motion (ctx.motion) when it is known, instead of constant velocity
    track_gain: float = Field(0.5, gt=0, le=1)  # with that motion known, the pose moves this part of the way from it to the odometry's (1: its own; 640 px frames, more for smaller: motion_gain)


class Open3DOdometry:
    """Open3D RGB-D odometry (multi-scale hybrid photometric/geometric), frame-to-frame or frame-to-keyframe, static pixels only."""

    name = "open3d"
    guard_lookahead = 3  # the guard's look-ahead it runs with when the run leaves guard.lookahead unset (it gains on the tuning set; benchmarks/README.md)
    Config = Open3DOdometryConfig

    def __init__(self, options: dict) -> None:
        self.cfg = validate_options(Open3DOdometryConfig, options, self.name)
        self.wants_motion = self.cfg.motion_prior
        self._ref = None  # (rgbd, pose) of the tracking reference
        self._last_pose = None
        self._velocity = np.eye(4)
        self._K = None
        od = o3d.t.pipelines.odometry
        self._method = {"hybrid": od.Method.Hybrid, "point_to_plane": od.Method.PointToPlane, "intensity": od.Method.Intensity}[self.cfg.method]
        self._criteria = [od.OdometryConvergenceCriteria(int(n)) for n in self.cfg.iterations]

    def _rgbd(self, frame, static_mask):
        rgb, depth = frame.rgb, np.where(static_mask, frame.depth, 0).astype(np.float32)
        if self.cfg.scale != 1.0:
            w = int(round(frame.intrinsics.width * self.cfg.scale))
            h = int(round(frame.intrinsics.height * self.cfg.scale))
            rgb = cv2.resize(rgb, (w, h), interpolation=cv2.INTER_AREA)
            depth = cv2.resize(depth, (w, h), interpolation=cv2.INTER_NEAREST)
        depth[(depth < self.cfg.depth_min) | (depth > self.cfg.depth_max)] = 0
        rgbd = o3d.t.geometry.RGBDImage(
            o3d.t.geometry.Image(o3d.core.Tensor(np.ascontiguousarray(rgb, dtype=np.float32) / 255.0)),
            o3d.t.geometry.Image(o3d.core.Tensor(np.ascontiguousarray(depth))),
        )
        return rgbd, float(np.count_nonzero(depth)) / depth.size

    @hookimpl
    def semslam_estimate_pose(self, frame, static_mask, ctx):
        k = frame.intrinsics
        if self._K is None:
            ks = k.scaled(int(round(k.width * self.cfg.scale)), int(round(k.height * self.cfg.scale)))
            self._K = o3d.core.Tensor(ks.K)
        rgbd, valid = self._rgbd(frame, static_mask)
        if self._ref is None:
            pose = start_pose(frame, ctx)
            self._ref = (rgbd, pose)
            self._last_pose = pose
            return PoseEstimate(frame.timestamp, pose, self.name, True, {"keyframe": True, "valid_fraction": valid})
        ref_rgbd, ref_pose = self._ref
        prior, gain = tracked_prior(ctx, frame, self.cfg.track_gain, self.cfg.motion_prior)
        guess = np.linalg.inv(ref_pose) @ self._last_pose @ (self._velocity if prior is None else prior)  # T_ref_cur predicted
        ok, T_ref_cur, fitness = False, guess, 0.0
        if valid >= self.cfg.min_static_fraction:
            try:
                res = o3d.t.pipelines.odometry.rgbd_odometry_multi_scale(rgbd, ref_rgbd, self._K, o3d.core.Tensor(guess), 1.0, self.cfg.depth_max, self._criteria, self._method)
                fitness = float(res.fitness)
                T = res.transformation.numpy()
                ok = bool(np.all(np.isfinite(T)) and fitness >= self.cfg.min_fitness)
                if ok:
                    T_ref_cur = pose_toward(guess, T, gain)
            except RuntimeError as e:  # open3d raises when too few correspondences remain
                log.debug("open3d odometry failed at %s: %s", frame.stamp_name, e)
        if not ok:
            log.warning("open3d odometry: tracking failed at frame %s (static valid %.1f%%, fitness %.2f); using the motion model", frame.stamp_name, 100 * valid, fitness)
        pose = ref_pose @ T_ref_cur
        self._velocity = np.linalg.inv(self._last_pose) @ pose
        self._last_pose = pose
        keyframe = self.cfg.mode == "frame_to_frame" or _motion_exceeds(T_ref_cur, self.cfg.keyframe_translation, self.cfg.keyframe_rotation_deg)
        if keyframe and ok:
            self._ref = (rgbd, pose)
        ctx.metrics["odometry_fitness"] = fitness
        return PoseEstimate(frame.timestamp, pose, self.name, ok, {"keyframe": bool(keyframe and ok), "valid_fraction": valid, "fitness": fitness})


def _motion_exceeds(T: np.ndarray, trans: float, rot_deg: float) -> bool:
    angle = np.degrees(np.arccos(np.clip((np.trace(T[:3, :3]) - 1) / 2, -1, 1)))
    return bool(np.linalg.norm(T[:3, 3]) > trans or angle > rot_deg)


@hookimpl
def semslam_register_odometry():
    return [Open3DOdometry]
