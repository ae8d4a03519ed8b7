"""Keyframe pose-graph backend: frame-to-keyframe RGB-D tracking, appearance loop closure, Open3D pose graph.

The structure of a keyframe-based visual SLAM back end (the role maplab plays
in a ROS stack), on static pixels only:

1. **Tracking.** Every frame is registered to the current keyframe with
   Open3D's tensor RGB-D odometry (multi-scale hybrid photometric/geometric,
   as in :mod:`semslam_plugins.open3d_odometry`), the dynamic pixels' depth
   zeroed so movers take no part. As there, it starts from the mask-blind
   motion of the frame's tracks (``motion_prior``) and the pose moves
   ``track_gain`` (0.5, for a 640 px frame) of the way from that motion to the
   odometry's; the odometry edges take the poses this gives. ATE in cm without /
   with (``python benchmarks/bench_backends.py --backends keyframe_graph --scenes
   7scenes,loop,synthetic,movers-none,movers-lk_vibe_rgbd,movers-oracle --people 6
   --mover-distance 0.6,1.2 --set keyframe_graph.motion_prior=P``, the loop also
   with ``--loop-size 640x480``): 7-Scenes 0.71 / 0.70, the synthetic loop 0.57 /
   0.46 (closed either way) and at 640x480 0.32 / 0.18, the default synthetic
   sequence 0.17 / 0.14, the close composite with ``none`` 2.59 / 1.28,
   ``lk_vibe_rgbd`` 0.88 / 0.76, ``oracle`` 0.79 / 0.70; tuning draws 0 / 1 with
   ``lk_vibe_rgbd`` (``benchmarks/bench_rejection.py --set tuning --draw K
   --odometry keyframe_graph``) 0.34 / 0.38 against 0.28 / 0.28.
2. **Keyframes.** A frame becomes a keyframe when it moved more than
   ``keyframe_translation`` / ``keyframe_rotation_deg`` from the keyframe, or
   its overlap with it (the share of the frame's usable pixels, static and in
   range, that the odometry matched) fell below ``keyframe_min_overlap``. It becomes a pose-graph node, linked to the
   previous keyframe (and to up to ``local_edges`` older ones) by odometry
   edges whose information matrix comes from the depth correspondences.
3. **Loop closure.** Each keyframe keeps ORB features of its static pixels.
   A new keyframe's descriptors are matched (Hamming, ratio test) against
   every keyframe older than ``loop_exclude_recent``; the best
   ``loop_candidates`` by match count are verified geometrically — RANSAC
   PnP on the matches lifted to 3D by the old keyframe's depth, then RGB-D
   odometry started from the PnP pose, accepted on inliers, fitness and
   agreement — and added as *uncertain* edges.
4. **Optimisation.** When a loop closes, the graph is optimised
   (Levenberg–Marquardt, ``global_optimization`` with line-process pruning
   of bad loop edges), keyframe poses are replaced by the optimised ones and
   tracking continues from them.

:func:`semslam_final_trajectory` re-anchors every frame to its optimised
keyframe, so ``trajectory.tum`` holds the optimised trajectory. The graph is
logged under ``world/keyframe_graph/`` (keyframes as points, odometry edges
and loop closures as line strips).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import cv2
import numpy as np
import open3d as o3d
from pydantic import Field

from semslam import ComponentOptions, PoseEstimate, hookimpl, pose_toward, tracked_prior, validate_options

log = logging.getLogger(__name__)

ROOT = "world/keyframe_graph"


class KeyframeGraphConfig(ComponentOptions):
    # tracking
    method: str = Field("hybrid", pattern="^(hybrid|point_to_plane|intensity)$")  # Open3D odometry term
    scale: float = Field(0.5, gt=0, le=1)  # resample images by this factor for tracking
    depth_min: float = Field(0.1, ge=0)  # metres; nearer depth is ignored
    depth_max: float = Field(6.0, gt=0)  # metres; farther depth is ignored (as open3d's: at 4 m a room's far walls left too little to track; benchmarks/README.md)
    iterations: tuple[int, ...] = (10, 5, 3)  # Gauss-Newton iterations per pyramid level
    min_static_fraction: float = Field(0.05, ge=0, le=1)  # below this share of static valid pixels, coast on the motion model
    min_fitness: float = Field(0.3, ge=0, le=1)  # a tracking result matching a lower share of the frame's usable pixels (static, depth in range) is a failure
    # keyframes
    motion_prior: bool = True  # track from the pipeline's mask-blind camera motion (ctx.motion) when it is known, instead of constant velocity (as open3d)
    track_gain: float = Field(0.5, gt=0, le=1)  # with that motion known, the pose moves this part of the way from it to the odometry's (640 px frames; motion_gain)
    keyframe_translation: float = Field(0.10, gt=0)  # new keyframe after this much motion from the keyframe (m)
    keyframe_rotation_deg: float = Field(8.0, gt=0)  # ... or this much rotation
    keyframe_min_overlap: float = Field(0.4, ge=0, le=1)  # ... or when its overlap with it (the share of usable pixels matched) drops below this
    local_edges: int = Field(2, ge=0)  # also link a new keyframe to this many keyframes before the previous one
    info_distance: float = Field(0.07, gt=0)  # metres; correspondence distance for the edges' information matrices
    # loop closure
    loop_closure: bool = True  # search for and add loop-closure edges
    orb_features: int = Field(800, ge=50)  # ORB features per keyframe (static pixels only)
    loop_exclude_recent: int = Field(3, ge=1)  # never close a loop with the last n keyframes ...
    loop_min_frame_gap: int = Field(30, ge=1)  # ... nor with keyframes fewer than this many frames back
    loop_candidates: int = Field(2, ge=1)  # verify at most this many best appearance matches per keyframe
    loop_min_matches: int = Field(25, ge=6)  # ratio-test ORB matches for a candidate
    loop_min_inliers: int = Field(20, ge=6)  # RANSAC PnP inliers to accept a loop
    loop_min_fitness: float = Field(0.3, ge=0, le=1)  # overlap (share of usable pixels matched) of the refined loop edge
    loop_max_disagreement_m: float = Field(0.10, gt=0)  # PnP and refined loop poses must agree within this (m)
    loop_max_correction_m: float = Field(1.0, gt=0)  # reject a loop that moves the keyframe more than this from its tracked pose
    # optimisation
    max_correspondence_distance: float = Field(0.05, gt=0)  # Open3D global optimisation's line-process distance (m)
    edge_prune_threshold: float = Field(0.25, gt=0, lt=1)  # uncertain edges with a lower line-process weight are pruned
    preference_loop_closure: float = Field(1.0, gt=0)  # weight of loop edges against odometry edges
    optimize_at_end: bool = True  # optimise once more after the last frame


@dataclass
class Keyframe:
    id: int
    frame_index: int
    timestamp: float
    pose: np.ndarray  # camera-to-world (optimised when a loop closed)
    rgbd: object  # o3d.t.geometry.RGBDImage at tracking scale
    keypoints: np.ndarray  # (N, 2) pixel coordinates (full resolution)
    descriptors: np.ndarray | None  # (N, 32) uint8
    points: np.ndarray  # (N, 3) camera-frame points of the keypoints (NaN where no depth)
    tracked_pose: np.ndarray = field(default=None)  # pose before any optimisation
    usable: float = 1.0  # share of its tracking-scale pixels with usable depth (static, in range)


class KeyframeGraph:
    """Keyframe pose graph: frame-to-keyframe Open3D RGB-D tracking, ORB appearance loop closure verified by PnP + RGB-D odometry, Open3D LM optimisation."""

    name = "keyframe_graph"
    guard_lookahead = 3  # the guard's look-ahead it runs with when the run leaves guard.lookahead unset (it gains on the tuning set; benchmarks/README.md)
    Config = KeyframeGraphConfig

    def __init__(self, options: dict) -> None:
        self.cfg = validate_options(KeyframeGraphConfig, options, self.name)
        self.wants_motion = self.cfg.motion_prior
        od = o3d.t.pipelines.odometry
        self._method = {"hybrid": od.Method.Hybrid, "point_to_plane": od.Method.PointToPlane, "intensity": od.Method.Intensity}[self.cfg.method]
        self._criteria = [od.OdometryConvergenceCriteria(int(n)) for n in self.cfg.iterations]
        self._K = None  # tracking-scale K tensor
        self._Ks = None  # tracking-scale Intrinsics
        self.keyframes: list[Keyframe] = []
        self.graph = o3d.pipelines.registration.PoseGraph()
        self.edges: list[tuple[int, int, bool]] = []  # (source, target, is_loop)
        self.loops: list[tuple[int, int]] = []
        self.frames: list[tuple[int, np.ndarray]] = []  # per frame: (keyframe id, T_kf_frame)
        self._last_pose = None
        self._velocity = np.eye(4)
        self.optimisations = 0
        self._orb = cv2.ORB_create(nfeatures=self.cfg.orb_features)
        self._matcher = cv2.BFMatcher(cv2.NORM_HAMMING)

    # -- images -------------------------------------------------------------------------------

    def _rgbd(self, frame, static_mask):
        c = self.cfg
        rgb, depth = frame.rgb, np.where(static_mask, frame.depth, 0).astype(np.float32)
        if c.scale != 1.0:
            w, h = self._Ks.width, self._Ks.height
            rgb = cv2.resize(rgb, (w, h), interpolation=cv2.INTER_AREA)
            depth = cv2.resize(depth, (w, h), interpolation=cv2.INTER_NEAREST)
        depth[(depth < c.depth_min) | (depth > c.depth_max) | ~np.isfinite(depth)] = 0
        rgbd = o3d.t.geometry.RGBDImage(
            o3d.t.geometry.Image(o3d.core.Tensor(np.ascontiguousarray(rgb, dtype=np.float32) / 255.0)),
            o3d.t.geometry.Image(o3d.core.Tensor(np.ascontiguousarray(depth))),
        )
        return rgbd, float(np.count_nonzero(depth)) / depth.size

    def _odometry(self, src, dst, guess: np.ndarray, usable: float) -> tuple[bool, np.ndarray, float]:
        """T_dst_src by RGB-D odometry from ``guess``; (ok, T, overlap).

        The overlap is Open3D's fitness (inlier correspondences over *all* pixels) divided by
        ``usable``, the share of ``src``'s pixels with usable depth (static, in range): a mask
        or a far wall beyond ``depth_max`` leaves fewer pixels to match, not a worse match.
        Thresholds on the raw fitness failed every frame of a sequence whose mover was masked
        (30 % of the pixels left: fitness 0.27 under 0.3) while the unmasked run passed at 0.31.
        """
        try:
            res = o3d.t.pipelines.odometry.rgbd_odometry_multi_scale(src, dst, self._K, o3d.core.Tensor(guess), 1.0, self.cfg.depth_max, self._criteria, self._method)
        except RuntimeError as e:  # too few correspondences
            log.debug("keyframe_graph: odometry failed: %s", e)
            return False, guess, 0.0
        T = res.transformation.numpy()
        overlap = min(1.0, float(res.fitness) / usable) if usable > 0 else 0.0
        ok = bool(np.all(np.isfinite(T)) and overlap >= self.cfg.min_fitness)
        return ok, (T if ok else guess), overlap

    def _information(self, src, dst, T_dst_src: np.ndarray) -> np.ndarray:
        try:
            info = o3d.t.pipelines.odometry.compute_odometry_information_matrix(src.depth, dst.depth, self._K, o3d.core.Tensor(T_dst_src), self.cfg.info_distance, 1.0, self.cfg.depth_max).numpy()
        except RuntimeError:
            info = np.eye(6)
        if not np.all(np.isfinite(info)) or np.trace(info) <= 0:
            info = np.eye(6)
        return info.astype(np.float64)

    def _features(self, frame, static_mask):
        c = self.cfg
        valid = static_mask & np.isfinite(frame.depth) & (frame.depth > c.depth_min) & (frame.depth < c.depth_max)
        mask = valid.astype(np.uint8) * 255
        kps, desc = self._orb.detectAndCompute(frame.gray, mask)
        if desc is None or not kps:
            return np.zeros((0, 2)), None, np.zeros((0, 3))
        uv = np.array([k.pt for k in kps], np.float64)
        ui = np.clip(np.round(uv[:, 0]).astype(int), 0, frame.depth.shape[1] - 1)
        vi = np.clip(np.round(uv[:, 1]).astype(int), 0, frame.depth.shape[0] - 1)
        z = frame.depth[vi, ui].astype(np.float64)
        k = frame.intrinsics
        pts = np.stack([(uv[:, 0] - k.cx) * z / k.fx, (uv[:, 1] - k.cy) * z / k.fy, z], axis=1)
        pts[~valid[vi, ui]] = np.nan
        return uv, desc, pts

    # -- graph --------------------------------------------------------------------------------

    def _add_keyframe(self, frame, static_mask, rgbd, usable, pose, T_prev_new, ctx) -> Keyframe:
        uv, desc, pts = self._features(frame, static_mask)
        kf = Keyframe(len(self.keyframes), frame.index, frame.timestamp, pose.copy(), rgbd, uv, desc, pts, tracked_pose=pose.copy(), usable=usable)
        reg = o3d.pipelines.registration
        self.graph.nodes.append(reg.PoseGraphNode(pose.copy()))
        if self.keyframes:
            prev = self.keyframes[-1]
            self._add_edge(kf, prev, T_prev_new, self._information(rgbd, prev.rgbd, T_prev_new), loop=False)
            for old in self.keyframes[-1 - self.cfg.local_edges : -1]:
                guess = np.linalg.inv(old.pose) @ pose
                ok, T, _ = self._odometry(rgbd, old.rgbd, guess, usable)
                if ok and np.linalg.norm(T[:3, 3] - guess[:3, 3]) < self.cfg.loop_max_disagreement_m:
                    self._add_edge(kf, old, T, self._information(rgbd, old.rgbd, T), loop=False)
        self.keyframes.append(kf)
        closed = self.cfg.loop_closure and self._close_loops(kf, ctx)
        if closed:
            self.optimize()
        self._log_graph(ctx.log)
        return kf

    def _add_edge(self, src: Keyframe, dst: Keyframe, T_dst_src: np.ndarray, info: np.ndarray, loop: bool) -> None:
        reg = o3d.pipelines.registration
        self.graph.edges.append(reg.PoseGraphEdge(src.id, dst.id, T_dst_src, info, uncertain=loop))
        self.edges.append((src.id, dst.id, loop))

    def _close_loops(self, kf: Keyframe, ctx) -> bool:
        c = self.cfg
        old = [k for k in self.keyframes[: max(0, len(self.keyframes) - 1 - c.loop_exclude_recent)] if kf.frame_index - k.frame_index >= c.loop_min_frame_gap]
        if kf.descriptors is None or len(kf.descriptors) < c.loop_min_matches or not old:
            return False
        scored = []
        for cand in old:
            if cand.descriptors is None or len(cand.descriptors) < 2:
                continue
            good = self._match(kf.descriptors, cand.descriptors)
            if len(good) >= c.loop_min_matches:
                scored.append((len(good), cand, good))
        scored.sort(key=lambda s: -s[0])
        closed = False
        for score, cand, good in scored[: c.loop_candidates]:
            res = self._verify(kf, cand, good)
            ctx.metrics["keyframe_graph_loop_candidates"] = ctx.metrics.get("keyframe_graph_loop_candidates", 0.0) + 1
            if res is None:
                continue
            T_cand_kf, info, inliers, fitness = res
            self._add_edge(kf, cand, T_cand_kf, info, loop=True)
            self.loops.append((kf.id, cand.id))
            closed = True
            log.info("keyframe_graph: loop closed, keyframe %d (frame %d) -> %d (frame %d): %d matches, %d PnP inliers, fitness %.2f",
                     kf.id, kf.frame_index, cand.id, cand.frame_index, score, inliers, fitness)  # fmt: skip
        return closed

    def _match(self, d1: np.ndarray, d2: np.ndarray) -> list:
        pairs = self._matcher.knnMatch(d1, d2, k=2)
        return [p[0] for p in pairs if len(p) == 2 and p[0].distance < 0.75 * p[1].distance and p[0].distance < 64]

    def _verify(self, kf: Keyframe, cand: Keyframe, good: list):
        """Geometric check of a loop candidate: PnP RANSAC, then RGB-D odometry from the PnP pose."""
        c = self.cfg
        qi = np.array([m.queryIdx for m in good])
        ti = np.array([m.trainIdx for m in good])
        obj = cand.points[ti]
        ok3 = np.all(np.isfinite(obj), axis=1)
        if ok3.sum() < c.loop_min_inliers:
            return None
        obj, img = obj[ok3], kf.keypoints[qi[ok3]]
        K = self._full_K
        try:
            found, rvec, tvec, inl = cv2.solvePnPRansac(obj, img, K, None, iterationsCount=200, reprojectionError=3.0, confidence=0.999, flags=cv2.SOLVEPNP_EPNP)
        except cv2.error:
            return None
        if not found or inl is None or len(inl) < c.loop_min_inliers:
            return None
        inl = inl.ravel()
        rvec, tvec = cv2.solvePnPRefineLM(obj[inl], img[inl], K, None, rvec, tvec)
        T_kf_cand = np.eye(4)
        T_kf_cand[:3, :3] = cv2.Rodrigues(rvec)[0]
        T_kf_cand[:3, 3] = tvec.ravel()
        T_pnp = np.linalg.inv(T_kf_cand)  # T_cand_kf: kf camera -> cand camera
        ok, T, fitness = self._odometry(kf.rgbd, cand.rgbd, T_pnp, kf.usable)
        if not ok or fitness < c.loop_min_fitness or np.linalg.norm(T[:3, 3] - T_pnp[:3, 3]) > c.loop_max_disagreement_m:
            return None
        # the loop must be a plausible correction of the tracked estimate
        predicted = cand.pose @ T
        if np.linalg.norm(predicted[:3, 3] - kf.pose[:3, 3]) > c.loop_max_correction_m:
            return None
        return T, self._information(kf.rgbd, cand.rgbd, T), int(len(inl)), fitness

    def optimize(self) -> None:
        """Optimise the pose graph (LM) and take the optimised keyframe poses."""
        if len(self.keyframes) < 2:
            return
        reg = o3d.pipelines.registration
        option = reg.GlobalOptimizationOption(
            max_correspondence_distance=self.cfg.max_correspondence_distance,
            edge_prune_threshold=self.cfg.edge_prune_threshold,
            preference_loop_closure=self.cfg.preference_loop_closure,
            reference_node=0,
        )
        with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
            reg.global_optimization(self.graph, reg.GlobalOptimizationLevenbergMarquardt(), reg.GlobalOptimizationConvergenceCriteria(), option)
        kept = {(e.source_node_id, e.target_node_id) for e in self.graph.edges}
        self.loops = [lp for lp in self.loops if lp in kept]
        self.edges = [e for e in self.edges if (e[0], e[1]) in kept]
        for kf, node in zip(self.keyframes, self.graph.nodes):
            kf.pose = np.asarray(node.pose).copy()
        self.optimisations += 1

    # -- hooks --------------------------------------------------------------------------------

    @hookimpl
    def semslam_estimate_pose(self, frame, static_mask, ctx):
        c = self.cfg
        k = frame.intrinsics
        if self._K is None:
            self._Ks = k.scaled(int(round(k.width * c.scale)), int(round(k.height * c.scale)))
            self._K = o3d.core.Tensor(self._Ks.K)
            self._full_K = k.K
        rgbd, valid = self._rgbd(frame, static_mask)
        if not self.keyframes:
            pose = frame.gt_pose.copy() if frame.gt_pose is not None else np.eye(4)
            kf = self._add_keyframe(frame, static_mask, rgbd, valid, pose, None, ctx)
            self.frames.append((kf.id, np.eye(4)))
            self._last_pose = pose
            return PoseEstimate(frame.timestamp, pose, self.name, True, {"keyframe": True, "keyframe_id": kf.id})
        ref = self.keyframes[-1]
        prior, gain = tracked_prior(ctx, frame, c.track_gain, c.motion_prior)
        guess = np.linalg.inv(ref.pose) @ self._last_pose @ (self._velocity if prior is None else prior)
        ok, T_ref_cur, fitness = False, guess, 0.0
        if valid >= c.min_static_fraction:
            ok, T_ref_cur, fitness = self._odometry(rgbd, ref.rgbd, guess, valid)
            if ok:  # part of the way from the tracks' motion to the odometry's (open3d's track_gain)
                T_ref_cur = pose_toward(guess, T_ref_cur, gain)
        if not ok:
            log.warning("keyframe_graph: tracking failed at frame %s (static valid %.1f%%, fitness %.2f); using the motion model", frame.stamp_name, 100 * valid, fitness)
        pose = ref.pose @ T_ref_cur
        new_kf = ok and (_motion_exceeds(T_ref_cur, c.keyframe_translation, c.keyframe_rotation_deg) or fitness < c.keyframe_min_overlap)
        info = {"keyframe": bool(new_kf), "fitness": fitness, "valid_fraction": valid}
        self._velocity = np.linalg.inv(self._last_pose) @ pose  # before any optimisation moves the poses
        if new_kf:
            n_loops = len(self.loops)
            kf = self._add_keyframe(frame, static_mask, rgbd, valid, pose, T_ref_cur, ctx)
            pose = kf.pose.copy()  # optimised, when a loop closed
            self.frames.append((kf.id, np.eye(4)))
            info.update(keyframe_id=kf.id, loop_closed=len(self.loops) > n_loops)
        else:
            self.frames.append((ref.id, T_ref_cur))
            info["keyframe_id"] = ref.id
        self._last_pose = pose
        ctx.metrics["odometry_fitness"] = fitness
        ctx.metrics["keyframe_graph_keyframes"] = float(len(self.keyframes))
        ctx.metrics["keyframe_graph_loops"] = float(len(self.loops))
        return PoseEstimate(frame.timestamp, pose, self.name, ok, info)

    @hookimpl
    def semslam_final_trajectory(self, run):
        if not self.frames or len(self.frames) != len(run.trajectory):
            return None
        if self.cfg.optimize_at_end and self.loops:
            self.optimize()
        out = []
        for (kid, T), p in zip(self.frames, run.trajectory):
            pose = self.keyframes[kid].pose @ T
            out.append(PoseEstimate(p.timestamp, pose, self.name, p.ok, dict(p.info)))
        self._log_graph(run.static_log, final=True)
        return out

    @hookimpl
    def semslam_metrics(self, run):
        if not self.keyframes:
            return None
        return {
            "keyframe_graph": {
                "keyframes": len(self.keyframes),
                "edges": len(self.edges),
                "loop_closures": len(self.loops),
                "loop_pairs_frames": [[self.keyframes[a].frame_index, self.keyframes[b].frame_index] for a, b in self.loops],
                "optimisations": self.optimisations,
            }
        }

    # -- recording ----------------------------------------------------------------------------

    def _log_graph(self, flog, final: bool = False) -> None:
        if not flog.enabled or not self.keyframes:
            return
        P = np.array([kf.pose[:3, 3] for kf in self.keyframes])
        flog.points3d(f"{ROOT}/keyframes", P, colors=[(250, 200, 40)], radii=0.02)
        R = np.array([kf.pose[:3, :3] for kf in self.keyframes])
        from scipy.spatial.transform import Rotation

        flog.boxes3d(f"{ROOT}/keyframe_boxes", P, np.tile([0.04, 0.03, 0.02], (len(P), 1)), rotations=Rotation.from_matrix(R).as_quat(), colors=[(250, 200, 40)])
        odo = [[P[a], P[b]] for a, b, loop in self.edges if not loop]
        lps = [[P[a], P[b]] for a, b in self.loops]
        if odo:
            flog.lines3d(f"{ROOT}/edges", odo, colors=[(120, 120, 250)], radii=0.003, static=final)
        if lps:
            flog.lines3d(f"{ROOT}/loop_closures", lps, colors=[(250, 60, 200)], radii=0.006, static=final)


def _motion_exceeds(T: np.ndarray, trans: float, rot_deg: float) -> bool:
    angle = np.degrees(np.arccos(np.clip((np.trace(T[:3, :3]) - 1) / 2, -1, 1)))
    return bool(np.linalg.norm(T[:3, 3]) > trans or angle > rot_deg)


@hookimpl
def semslam_register_odometry():
    return [KeyframeGraph]
