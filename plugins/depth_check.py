"""depth_check: DynaSLAM's multi-view geometry check, as a detector.

DynaSLAM (Bescos et al., RA-L 2018) projects the points of up to five
overlapping keyframes into the current frame and compares the projected depth
``z_proj`` with the measured one ``z'``: a point is dynamic when ``z_proj - z' >
τ`` (something stands in front of where the static point should be; τ = 0.4 m
in the paper) and the parallax between the two viewing rays is below 30°
(larger angles make occlusions by static structure likely). The dynamic pixels
are then grown into whole regions over the depth image.

Here, per frame:

1. the poses: with ``pose_prior: motion`` (the default) the current frame's and the
   keyframes' poses are the pipeline's mask-blind camera motion
   (``ctx.run.motion_trajectory``, :mod:`semslam.motion`, estimated before any detector
   and never shaped by a mask), so a bad mask cannot give a bad pose that gives a worse
   mask. With the guard switched off there is no such motion and the check falls back to
   ``pnp``: the pose is predicted from the masked odometry's estimates
   (``ctx.run.trajectory``) by a rough relative pose from LK tracks and PnP on the previous
   frame's depth, or by the constant-velocity model of its last two poses
   (``constant_velocity``, also the fallback);
2. keyframes (depth sampled on a grid, lifted to the world with the pose of the same
   source; a frame becomes a keyframe one frame later, once its pose is known whatever
   the source) are kept, at most ``keyframes`` of them, a new one when the camera moved or
   turned enough;
3. every keyframe point is projected into the current frame (vectorised), and
   flagged when ``z_proj`` exceeds the *largest* measured depth in a small window
   around its projection by more than τ — so a static point projected next to a
   depth edge, with a slightly wrong pose, is not flagged — with parallax < 30°;
4. region growing: the depth image is cut at depth discontinuities, and the
   connected pieces that hold enough flagged pixels are kept, limited to a depth
   band around the flagged pixels and a radius around them.

The check itself is :func:`reprojection_check` and :func:`grow_regions`, pure
numpy/OpenCV, usable alone.
"""

from __future__ import annotations

import logging
from collections import deque
from dataclasses import dataclass

import cv2
import numpy as np
from pydantic import Field

from semslam import ComponentOptions, DynamicMask, Frame, Intrinsics, backproject, hookimpl, validate_options

log = logging.getLogger(__name__)

_BASE = "detectors/depth_check"


class DepthCheckConfig(ComponentOptions):
    keyframes: int = Field(5, ge=1)  # keyframes kept for the check
    keyframe_translation: float = Field(0.05, gt=0)  # new keyframe after this much motion (m) ...
    keyframe_rotation_deg: float = Field(5.0, gt=0)  # ... or this much rotation since the last one
    keyframe_max_gap: int = Field(10, ge=1)  # ... or after this many frames
    min_keyframe_age: int = Field(1, ge=0)  # skip keyframes younger than this many frames (no baseline yet)
    grid_px: int = Field(4, ge=1)  # keyframe points: one per grid_px × grid_px cell
    depth_min: float = Field(0.2, ge=0)  # metres
    depth_max: float = Field(6.0, gt=0)
    depth_threshold_m: float = Field(0.4, gt=0)  # τ: projected minus measured depth (DynaSLAM paper 0.4, code 0.6)
    max_parallax_deg: float = Field(30.0, gt=0, le=180)
    window_px: int = Field(2, ge=0)  # measured depth = max over a (2w+1)² window around the projection
    pose_prior: str = Field("motion", pattern="^(motion|pnp|constant_velocity)$")  # where the poses come from: the mask-blind motion, or predicted from the odometry's (pnp, constant_velocity)
    pnp_corners: int = Field(400, ge=20)
    pnp_min_inliers: int = Field(30, ge=6)
    pnp_reproj_px: float = Field(2.0, gt=0)
    discontinuity_m: float = Field(0.05, gt=0)  # region growing stops at depth steps larger than this ...
    discontinuity_rel: float = Field(0.03, ge=0)  # ... or this fraction of the depth
    min_seeds: int = Field(8, ge=1)  # flagged pixels a region needs to be kept
    min_seed_fraction: float = Field(0.002, ge=0, le=1)  # ... and this share of the region's pixels
    band_m: float = Field(0.5, gt=0)  # grown pixels stay within this depth of the region's flagged pixels
    grow_px: int = Field(60, ge=1)  # ... and within this distance of one
    seed_dilate_px: int = Field(3, ge=0)  # flagged pixels are first grown by this much (the grid is sparse)
    min_flag_ratio: float = Field(0.1, ge=0, le=1)  # a region is kept when this share of the keyframe points landing on it is flagged


@dataclass
class Keyframe:
    index: int  # frame index
    pose: np.ndarray  # camera-to-world
    points_w: np.ndarray  # (N, 3) world points
    center: np.ndarray  # (3,) camera centre in the world


@dataclass
class CheckResult:
    """What :func:`reprojection_check` found in the current frame."""

    uv: np.ndarray  # (N, 2) int, projections of the flagged keyframe points
    dz: np.ndarray  # (N,) projected minus measured depth (m) of the flagged points
    tested: int  # keyframe points that fell in the image on valid depth with small parallax
    seeds: np.ndarray  # H x W bool, flagged pixels
    support: np.ndarray  # H x W int32, keyframe points that landed there and agree with the measured depth


def make_keyframe(index: int, depth: np.ndarray, pose: np.ndarray, intr: Intrinsics, cfg: DepthCheckConfig, exclude: np.ndarray | None = None) -> Keyframe:
    """Sample a keyframe's depth on a grid and lift it to the world."""
    mask = None if exclude is None else ~exclude
    pts, _, _ = backproject(depth, intr, mask=mask, stride=cfg.grid_px, depth_min=cfg.depth_min, depth_max=cfg.depth_max)
    pw = pts @ pose[:3, :3].T + pose[:3, 3]
    return Keyframe(index, pose.copy(), pw, pose[:3, 3].copy())


def reprojection_check(keyframes: list[Keyframe], depth: np.ndarray, pose: np.ndarray, intr: Intrinsics, cfg: DepthCheckConfig | None = None) -> CheckResult:
    """Project the keyframes' points into the current frame (at ``pose``) and flag those occluded by nearer surfaces."""
    cfg = cfg or DepthCheckConfig()
    h, w = depth.shape
    d = np.where(np.isfinite(depth) & (depth > cfg.depth_min) & (depth < cfg.depth_max), depth, 0).astype(np.float32)
    k = 2 * cfg.window_px + 1
    d_max = cv2.dilate(d, np.ones((k, k), np.uint8)) if cfg.window_px > 0 else d  # grey dilation = window max
    T_cw = np.linalg.inv(pose)
    c_cur = pose[:3, 3]
    seeds = np.zeros((h, w), bool)
    support = np.zeros(h * w, np.int64)
    uvs, dzs, tested = [], [], 0
    cos_max = np.cos(np.radians(cfg.max_parallax_deg))
    for kf in keyframes:
        P = kf.points_w
        if len(P) == 0:
            continue
        pc = P @ T_cw[:3, :3].T + T_cw[:3, 3]
        z = pc[:, 2]
        front = z > cfg.depth_min
        with np.errstate(divide="ignore", invalid="ignore"):
            u = np.round(intr.fx * pc[:, 0] / z + intr.cx)
            v = np.round(intr.fy * pc[:, 1] / z + intr.cy)
        inside = front & (u >= 0) & (u < w) & (v >= 0) & (v < h)
        idx = np.nonzero(inside)[0]
        if len(idx) == 0:
            continue
        ui, vi = u[idx].astype(np.int64), v[idx].astype(np.int64)
        meas = d[vi, ui]
        valid = meas > 0
        # parallax: the angle at the point between the rays to the keyframe and to the current camera
        a = kf.center - P[idx]
        b = c_cur - P[idx]
        cosang = np.sum(a * b, axis=1) / np.maximum(np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1), 1e-12)
        valid &= cosang > cos_max
        tested += int(valid.sum())
        dz = z[idx] - d_max[vi, ui]
        flag = valid & (dz > cfg.depth_threshold_m)
        agree = valid & (np.abs(z[idx] - meas) <= cfg.depth_threshold_m)
        support += np.bincount(vi[agree] * w + ui[agree], minlength=h * w)
        if flag.any():
            seeds[vi[flag], ui[flag]] = True
            uvs.append(np.stack([ui[flag], vi[flag]], axis=1))
            dzs.append(dz[flag])
    uv = np.concatenate(uvs) if uvs else np.zeros((0, 2), np.int64)
    dz = np.concatenate(dzs) if dzs else np.zeros(0)
    return CheckResult(uv, dz, tested, seeds, support.reshape(h, w).astype(np.int32))


def depth_edges(depth: np.ndarray, abs_m: float, rel: float) -> np.ndarray:
    """Pixels on a depth discontinuity (a step to a 4-neighbour above ``max(abs_m, rel·z)``) or without depth."""
    d = depth.astype(np.float32)
    valid = d > 0
    edge = ~valid
    thr = np.maximum(abs_m, rel * d)
    dx = np.abs(np.diff(d, axis=1))
    sx = (dx > np.minimum(thr[:, 1:], thr[:, :-1])) | ~(valid[:, 1:] & valid[:, :-1])
    dy = np.abs(np.diff(d, axis=0))
    sy = (dy > np.minimum(thr[1:], thr[:-1])) | ~(valid[1:] & valid[:-1])
    edge[:, 1:] |= sx
    edge[:, :-1] |= sx
    edge[1:] |= sy
    edge[:-1] |= sy
    return edge


def grow_regions(seeds: np.ndarray, depth: np.ndarray, cfg: DepthCheckConfig | None = None, support: np.ndarray | None = None) -> tuple[np.ndarray, int]:
    """Grow flagged pixels into whole depth regions (flood fill that stops at depth discontinuities).

    A region is kept when it holds at least ``min_seeds`` flagged pixels and, given
    ``support`` (keyframe points that landed on it and agree with its depth), when
    the flagged share of all points landing on it reaches ``min_flag_ratio``: a
    static foreground object occludes a thin strip of keyframe points along its
    edge (or a slightly wrong pose shifts them onto it), but most points landing
    on it agree; on a moving object most do not.

    :return: the dynamic mask and the number of regions kept.
    """
    cfg = cfg or DepthCheckConfig()
    h, w = depth.shape
    empty = np.zeros((h, w), bool), 0
    d = np.where(np.isfinite(depth) & (depth > cfg.depth_min) & (depth < cfg.depth_max), depth, 0).astype(np.float32)
    raw = seeds & (d > 0)
    if not raw.any():
        return empty
    grown = raw
    if cfg.seed_dilate_px > 0:
        kk = 2 * cfg.seed_dilate_px + 1
        grown = cv2.dilate(raw.astype(np.uint8), cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (kk, kk))).astype(bool) & (d > 0)
    passable = ~depth_edges(d, cfg.discontinuity_m, cfg.discontinuity_rel)
    n, labels = cv2.connectedComponents(passable.astype(np.uint8), connectivity=4)
    lab_s = labels[grown]
    counts = np.bincount(lab_s, minlength=n)
    cand = counts >= cfg.min_seeds
    cand[0] = False  # the discontinuities themselves
    if not cand.any():
        return empty
    # grow: within a candidate piece, near a flagged pixel and within a depth band of the flagged pixels
    d_s = d[grown]
    med = np.zeros(n, np.float32)
    for lab in np.nonzero(cand)[0]:
        med[lab] = np.median(d_s[lab_s == lab])
    dist = cv2.distanceTransform((~grown).astype(np.uint8), cv2.DIST_L2, 3)
    region = cand[labels] & (np.abs(d - med[labels]) < cfg.band_m) & (dist <= cfg.grow_px)
    region |= grown & cand[labels]
    # decide on the grown part only (a person's piece may run on into the floor)
    rl = np.where(region, labels, 0).ravel()
    sizes = np.bincount(rl, minlength=n)
    keep = cand & (counts >= cfg.min_seed_fraction * sizes)
    if support is not None:
        flagged = np.bincount(labels[raw & region], minlength=n)
        agreeing = np.bincount(rl, weights=support.ravel(), minlength=n)
        with np.errstate(divide="ignore", invalid="ignore"):
            ratio = np.nan_to_num(flagged / (flagged + agreeing))
        keep &= ratio >= cfg.min_flag_ratio
    keep[0] = False
    if not keep.any():
        return empty
    mask = region & keep[labels]
    # the discontinuity pixels around a kept region belong to it (the fill stopped on them)
    mask = cv2.morphologyEx(mask.astype(np.uint8), cv2.MORPH_CLOSE, np.ones((5, 5), np.uint8)).astype(bool)
    return mask, int(keep.sum())


def _rot_angle_deg(R: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1))))


class DepthCheckDetector:
    """DynaSLAM's multi-view geometry check: keyframe points occluded by nearer surfaces, grown in depth."""

    name = "depth_check"
    Config = DepthCheckConfig

    def __init__(self, options: dict | None = None) -> None:
        self.cfg: DepthCheckConfig = validate_options(DepthCheckConfig, options or {}, self.name)
        self.keyframes: deque[Keyframe] = deque(maxlen=self.cfg.keyframes)
        self._pending: tuple[float, int, np.ndarray, np.ndarray, np.ndarray] | None = None  # stamp, index, depth, gray, mask
        self._prev: tuple[float, np.ndarray, np.ndarray] | None = None  # stamp, depth, gray of the previous frame
        self._since_kf = 0

    # -- pose prediction ----------------------------------------------------------------------

    def _uses_motion(self, run) -> bool:
        return self.cfg.pose_prior == "motion" and bool(getattr(run, "motion_trajectory", None))

    def _pose_of(self, run, stamp: float) -> np.ndarray | None:
        traj = run.motion_trajectory if self._uses_motion(run) else run.trajectory
        for p in reversed(traj[-3:]):
            if abs(p.timestamp - stamp) < 1e-9:
                return p.pose
        return None

    def predict_pose(self, frame: Frame, run) -> tuple[np.ndarray | None, str]:
        if self._uses_motion(run):
            cur = run.motion_trajectory[-1]
            if abs(cur.timestamp - frame.timestamp) < 1e-9:
                return cur.pose, "motion"
        traj = run.trajectory
        if not traj:
            return None, "none"
        last = traj[-1].pose
        cv = last @ (np.linalg.inv(traj[-2].pose) @ last) if len(traj) >= 2 else last
        if self.cfg.pose_prior != "constant_velocity" and self._prev is not None and abs(self._prev[0] - traj[-1].timestamp) < 1e-9:
            T = self._pnp(self._prev[1], self._prev[2], frame.gray, frame.intrinsics)
            if T is not None:
                return last @ T, "pnp"
        return cv, "constant_velocity"

    def _pnp(self, prev_depth, prev_gray, gray, intr: Intrinsics) -> np.ndarray | None:
        """Rough T_prev_cur from LK tracks of the previous frame's corners and PnP on its depth."""
        pts = cv2.goodFeaturesToTrack(prev_gray, self.cfg.pnp_corners, 0.01, 8)
        if pts is None or len(pts) < self.cfg.pnp_min_inliers:
            return None
        nxt, st, _ = cv2.calcOpticalFlowPyrLK(prev_gray, gray, pts.astype(np.float32), None, winSize=(21, 21), maxLevel=3)
        p0, p1 = pts.reshape(-1, 2), nxt.reshape(-1, 2)
        ok = st.ravel().astype(bool)
        u, v = np.round(p0[:, 0]).astype(int), np.round(p0[:, 1]).astype(int)
        h, w = prev_depth.shape
        ok &= (u >= 0) & (u < w) & (v >= 0) & (v < h)
        z = np.zeros(len(p0), np.float32)
        z[ok] = prev_depth[v[ok], u[ok]]
        ok &= np.isfinite(z) & (z > self.cfg.depth_min) & (z < self.cfg.depth_max)
        if ok.sum() < self.cfg.pnp_min_inliers:
            return None
        X = np.stack([(p0[ok, 0] - intr.cx) * z[ok] / intr.fx, (p0[ok, 1] - intr.cy) * z[ok] / intr.fy, z[ok]], axis=1).astype(np.float64)
        good, rvec, tvec, inl = cv2.solvePnPRansac(X, p1[ok].astype(np.float64), intr.K, None, reprojectionError=self.cfg.pnp_reproj_px, iterationsCount=100, flags=cv2.SOLVEPNP_ITERATIVE)
        if not good or inl is None or len(inl) < self.cfg.pnp_min_inliers:
            return None
        R, _ = cv2.Rodrigues(rvec)
        T_cur_prev = np.eye(4)
        T_cur_prev[:3, :3] = R
        T_cur_prev[:3, 3] = tvec.ravel()
        return np.linalg.inv(T_cur_prev)

    # -- keyframes ----------------------------------------------------------------------------

    def _promote_pending(self, run) -> None:
        """The previous frame's pose is known now: make it a keyframe if the camera moved enough."""
        if self._pending is None:
            return
        stamp, index, depth, _, mask = self._pending
        self._pending = None
        pose = self._pose_of(run, stamp)
        if pose is None:
            return
        self._since_kf += 1
        if self.keyframes:
            last = self.keyframes[-1].pose
            rel = np.linalg.inv(last) @ pose
            moved = np.linalg.norm(rel[:3, 3]) > self.cfg.keyframe_translation or _rot_angle_deg(rel[:3, :3]) > self.cfg.keyframe_rotation_deg
            if not moved and self._since_kf < self.cfg.keyframe_max_gap:
                return
        self.keyframes.append(make_keyframe(index, depth, pose, run.intrinsics, self.cfg, exclude=mask))
        self._since_kf = 0

    # -- the hook -----------------------------------------------------------------------------

    def detect(self, frame: Frame, run) -> tuple[np.ndarray, CheckResult | None, dict]:
        self._promote_pending(run)
        pose, how = self.predict_pose(frame, run)
        mask = np.zeros(frame.shape, bool)
        info = {"pose_prior": how, "keyframes": 0, "regions": 0}
        res = None
        kfs = [k for k in self.keyframes if frame.index - k.index >= self.cfg.min_keyframe_age]
        if pose is not None and kfs:
            res = reprojection_check(kfs, frame.depth, pose, frame.intrinsics, self.cfg)
            mask, info["regions"] = grow_regions(res.seeds, frame.depth, self.cfg, res.support)
            info["keyframes"] = len(kfs)
        self._pending = (frame.timestamp, frame.index, frame.depth, frame.gray, mask)
        self._prev = (frame.timestamp, frame.depth, frame.gray)
        return mask, res, info

    @hookimpl
    def semslam_detect_dynamic(self, frame: Frame, ctx) -> DynamicMask:
        mask, res, info = self.detect(frame, ctx.run)
        if res is not None and ctx.log.wants(_BASE):
            L = ctx.log
            if len(res.uv):
                L.points2d(f"{_BASE}/flagged", res.uv.astype(np.float32), colors=[(240, 40, 40)], radii=1.5)
                L.scalar(f"{_BASE}/dz_m/median", float(np.median(res.dz)))
            L.scalar(f"{_BASE}/flagged", len(res.uv))
            L.scalar(f"{_BASE}/tested", res.tested)
            L.scalar(f"{_BASE}/regions", info["regions"])
            L.text(
                f"{_BASE}/decisions",
                f"pose from {info['pose_prior']}; {info['keyframes']} keyframe(s), {res.tested} points tested, {len(res.uv)} flagged, {info['regions']} region(s) kept",
                level="DEBUG",
            )
        return DynamicMask(self.name, mask)


@hookimpl
def semslam_register_detectors():
    return [DepthCheckDetector]
