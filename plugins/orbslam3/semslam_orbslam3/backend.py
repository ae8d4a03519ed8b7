"""The ``orbslam3`` odometry backend: ORB-SLAM3 (RGB-D) through pyorbslam3, static pixels only."""

from __future__ import annotations

import ctypes
import logging
import os
import sys
import time
import weakref
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import Field

from semslam import ComponentOptions, Intrinsics, PluginError, PoseEstimate, atomic_path, atomic_write_text, hookimpl, validate_options
from semslam_orbslam3.masking import FILLS, masked_inputs
from semslam_orbslam3.settings import rgbd_settings
from semslam_orbslam3.vocab import check_vocabulary, file_sha256, resolve_vocabulary

log = logging.getLogger(__name__)

#: camera of the first ORB-SLAM3 system of this process (ORB-SLAM3 keeps it in static state)
_PROCESS_CAMERA: tuple | None = None


class OrbSlam3Config(ComponentOptions):
    vocabulary: str | None = None  # DBoW2 text vocabulary (ORBvoc.txt or one from `semslam vocab build`); default $SEMSLAM_ORB_VOCABULARY
    settings: str | None = None  # a complete ORB-SLAM3 RGB-D settings YAML to use instead of the generated one (it must set DepthMapFactor: 1.0)
    n_features: int = Field(1000, ge=100)  # ORB features per frame
    scale_factor: float = Field(1.2, gt=1.0, le=2.0)  # ORB pyramid scale step
    n_levels: int = Field(8, ge=1, le=16)  # ORB pyramid levels
    ini_th_fast: int = Field(20, ge=1)  # FAST threshold
    min_th_fast: int = Field(7, ge=1)  # FAST threshold where a grid cell finds too few corners
    baseline_m: float = Field(0.08, gt=0)  # virtual stereo baseline of the RGB-D camera (Camera.bf = baseline x fx)
    th_depth_m: float = Field(3.2, gt=0)  # close/far point split (ThDepth = th_depth_m / baseline)
    depth_min: float = Field(0.1, ge=0)  # metres; nearer depth is dropped
    depth_max: float = Field(8.0, ge=0)  # metres; farther depth is dropped (0: keep all)
    fps: float = Field(30.0, gt=0)  # Camera.fps: paces keyframe insertion
    mask_fill: str = Field("blur", pattern="^(" + "|".join(FILLS) + ")$")  # image fill on dynamic pixels: none | mean | blur | inpaint
    mask_feather_px: int = Field(8, ge=0)  # width of the blend between the fill and the real image
    quiet: bool = True  # discard ORB-SLAM3's console output (file descriptor 1) while it starts, tracks and shuts down; semslam logs what matters
    log_map_every: int = Field(10, ge=1)  # log the accumulated map points every n frames
    map_voxel_m: float = Field(0.01, gt=0)  # grid for de-duplicating accumulated map points
    map_max_points: int = Field(200_000, ge=1000)


class _Silencer:
    """Sends file descriptor 1 (where ORB-SLAM3's C++ code prints) to /dev/null inside ``with`` blocks.

    Python's own ``sys.stdout`` is flushed first, so nothing written before the block is lost.
    """

    def __init__(self, enabled: bool) -> None:
        self.enabled = enabled
        self._libc = ctypes.CDLL(None) if enabled else None
        self._saved: int | None = None

    def __enter__(self):
        if self.enabled:
            try:
                sys.stdout.flush()
            except (AttributeError, ValueError, OSError):
                pass
            self._libc.fflush(None)
            self._saved = os.dup(1)
            devnull = os.open(os.devnull, os.O_WRONLY)
            os.dup2(devnull, 1)
            os.close(devnull)
        return self

    def __exit__(self, *exc) -> None:
        if self._saved is not None:
            self._libc.fflush(None)
            os.dup2(self._saved, 1)
            os.close(self._saved)
            self._saved = None


def _shutdown_system(slam) -> None:
    try:
        if not slam.is_shutdown():
            slam.shutdown()
    except Exception as e:  # noqa: BLE001 - called from finalisers
        log.debug("ORB-SLAM3 shutdown: %s", e)


def read_tum(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """A TUM trajectory file as (stamps, 4x4 poses)."""
    from semslam import pose_from_tum

    stamps, poses = [], []
    for line in path.read_text().splitlines():
        p = line.split()
        if len(p) != 8 or line.startswith("#"):
            continue
        v = [float(x) for x in p]
        stamps.append(v[0])
        poses.append(pose_from_tum(np.array(v[1:4]), np.array(v[4:8])))
    return np.array(stamps), np.array(poses).reshape(-1, 4, 4)


class OrbSlam3Odometry:
    """ORB-SLAM3 RGB-D (tracking, local mapping, loop closing) on the static pixels; final trajectory bundle-adjusted.

    Not deterministic, ``deterministic: true`` included: its local-mapping and loop-closing
    threads interleave differently on every run (one 40-frame synthetic sequence with ground-truth
    masks: ATE 0.11 m in one run, 0.45 in another); compare it with ``--repeat``.
    """

    name = "orbslam3"
    Config = OrbSlam3Config

    def __init__(self, options: dict) -> None:
        self.cfg = validate_options(OrbSlam3Config, options, self.name)
        # the vocabulary is checked before anything of ORB-SLAM3 is started
        self.vocab_path = resolve_vocabulary(self.cfg.vocabulary).resolve()
        self.vocab_info = check_vocabulary(self.vocab_path)
        if self.cfg.settings is not None and not Path(self.cfg.settings).is_file():
            raise PluginError(f"orbslam3: settings file {self.cfg.settings} does not exist")
        try:
            import pyorbslam3
        except ImportError as e:
            raise PluginError(f"orbslam3 needs the pyorbslam3 package (pip install pyorbslam3): {e}") from e
        self._pos = pyorbslam3
        self._ok_states = {pyorbslam3.TrackingState.OK, pyorbslam3.TrackingState.OK_KLT}
        self._tracking_states = self._ok_states | {pyorbslam3.TrackingState.RECENTLY_LOST}
        self.vocab_sha256 = file_sha256(self.vocab_path)
        self._slam = None
        self._finalizer = None
        self._quiet = _Silencer(self.cfg.quiet)
        self._reset_state()

    def _reset_state(self) -> None:
        self._anchor: np.ndarray | None = None  # semslam world <- ORB-SLAM3 map world (current map)
        self._map_starts: list[float] = []  # timestamps of the frames where a map (re)started
        self._prev_state = None
        self._poses: list[np.ndarray] = []
        self._n_lost = 0
        self._first_lost: str | None = None
        self._lost_now = False
        self._map_changes = 0
        self._track_ms: list[float] = []
        self._track_cpu_ms: list[float] = []
        self._leak: list[float] = []
        self._map_pts: dict[tuple[int, int, int], np.ndarray] = {}
        self._final: list[PoseEstimate] | None = None
        self._per_frame: list[PoseEstimate] = []
        self._final_source = "per-frame"
        self._files: list[Path] = []
        self._keyframes = 0
        self._out_dir: Path | None = None
        self._settings_path: Path | None = None

    # -- lifecycle ----------------------------------------------------------------------------

    def _start(self, intr: Intrinsics, out_dir: Path) -> None:
        global _PROCESS_CAMERA
        cam = (round(intr.fx, 4), round(intr.fy, 4), round(intr.cx, 4), round(intr.cy, 4), int(intr.width), int(intr.height))
        if _PROCESS_CAMERA is not None and _PROCESS_CAMERA != cam:
            raise PluginError(
                f"orbslam3: ORB-SLAM3 keeps the calibration of the first camera it saw in process-wide state (fx fy cx cy w h = {_PROCESS_CAMERA}); this source has {cam}: run it in a new process"
            )
        self._out_dir = out_dir / "orbslam3"
        self._out_dir.mkdir(parents=True, exist_ok=True)
        if self.cfg.settings:
            settings = Path(self.cfg.settings).resolve()
        else:
            c = self.cfg
            settings = self._out_dir / "settings.yaml"
            atomic_write_text(
                settings,
                rgbd_settings(
                    intr,
                    n_features=c.n_features,
                    scale_factor=c.scale_factor,
                    n_levels=c.n_levels,
                    ini_th_fast=c.ini_th_fast,
                    min_th_fast=c.min_th_fast,
                    baseline_m=c.baseline_m,
                    th_depth_m=c.th_depth_m,
                    fps=c.fps,
                ),
            )
            self._files.append(settings)
        self._settings_path = settings
        t0 = time.perf_counter()
        try:
            with self._quiet:
                self._slam = self._pos.Slam(str(self.vocab_path), str(settings), self._pos.Sensor.RGBD, use_viewer=False)
        except Exception as e:
            raise PluginError(f"orbslam3: ORB-SLAM3 failed to start with vocabulary {self.vocab_path} and settings {settings}: {e}") from e
        _PROCESS_CAMERA = cam
        self._finalizer = weakref.finalize(self, _shutdown_system, self._slam)
        log.info("orbslam3: ORB-SLAM3 started in %.1f s (vocabulary %s, k=%d L=%d)", time.perf_counter() - t0, self.vocab_path.name, self.vocab_info.k, self.vocab_info.levels)

    @hookimpl
    def semslam_run_start(self, run) -> None:
        self._reset_state()
        run.state["orbslam3"] = {
            "vocabulary": str(self.vocab_path),
            "vocabulary_sha256": self.vocab_sha256,
            "vocabulary_k": self.vocab_info.k,
            "vocabulary_levels": self.vocab_info.levels,
        }
        self._start(run.intrinsics, run.out_dir)
        run.state["orbslam3"]["settings"] = str(self._settings_path)

    @hookimpl
    def semslam_run_end(self, run) -> None:
        """Stop ORB-SLAM3 (its threads finish local mapping and loop closing) and read back its trajectory."""
        slam = self._slam
        if slam is None:
            return
        self._slam = None
        try:
            with self._quiet:
                slam.shutdown()
                traj = self._out_dir / "trajectory_orbslam3.tum"
                kfs = self._out_dir / "keyframes_orbslam3.tum"
                if self._poses:
                    with atomic_path(traj) as tmp:
                        slam.save_trajectory_tum(str(tmp))
                    with atomic_path(kfs) as tmp:
                        slam.save_keyframe_trajectory_tum(str(tmp))
        finally:
            if self._finalizer is not None:
                self._finalizer.detach()
        if not self._poses:
            return
        self._files += [traj, kfs]
        self._per_frame = list(run.trajectory)
        self._final = self._final_from_file(run, traj)
        kf_stamps, kf_poses = read_tum(kfs)
        self._keyframes = len(kf_stamps)
        if len(kf_poses) and self._anchor is not None:
            A = self._anchor if len(self._map_starts) <= 1 else None
            if A is not None:
                P = A @ kf_poses
                run.static_log.points3d("world/orbslam3/keyframes", P[:, :3, 3], colors=[(60, 140, 255)], radii=0.02)
                run.static_log.lines3d("world/orbslam3/keyframe_path", [P[:, :3, 3]], colors=[(60, 140, 255)])
        if run.interrupted:
            log.info("orbslam3: run interrupted; ORB-SLAM3 shut down cleanly after %d frames", len(self._poses))

    def _final_from_file(self, run, path: Path) -> list[PoseEstimate] | None:
        """Per-frame poses after ORB-SLAM3's local/global bundle adjustment and loop closing.

        ORB-SLAM3 saves each frame relative to its reference keyframe, with the keyframes
        as they are at shutdown; frames of the current map (the only one the file holds
        consistently) are replaced, frames it lost keep their per-frame estimate.
        """
        stamps, poses = read_tum(path)
        if not len(stamps) or self._anchor is None:
            return None
        first = self._map_starts[-1] if self._map_starts else -np.inf
        traj = list(run.trajectory)
        out, replaced = [], 0
        for est in traj:
            if est.timestamp < first - 1e-6 or est.backend != self.name:
                out.append(est)
                continue
            j = int(np.argmin(np.abs(stamps - est.timestamp)))
            if abs(stamps[j] - est.timestamp) < 5e-4:
                info = dict(est.info, refined=True)
                out.append(PoseEstimate(est.timestamp, self._anchor @ poses[j], self.name, est.ok, info))
                replaced += 1
            else:
                out.append(est)
        self._final_source = f"orbslam3 keyframe-relative, {replaced} of {len(traj)} frames"
        if len(self._map_starts) > 1:
            self._final_source += f" (last of {len(self._map_starts)} maps)"
        return out

    @hookimpl
    def semslam_final_trajectory(self, run):
        return self._final

    # -- per frame ----------------------------------------------------------------------------

    @hookimpl
    def semslam_estimate_pose(self, frame, static_mask, ctx):
        if self._slam is None:
            if self._poses:
                raise PluginError("orbslam3: the ORB-SLAM3 system was already shut down")
            self._start(frame.intrinsics, ctx.run.out_dir)
        dynamic = ~static_mask
        gray, depth = masked_inputs(frame.gray, frame.depth, dynamic, self.cfg.mask_fill, self.cfg.mask_feather_px, self.cfg.depth_min, self.cfg.depth_max)
        t0, c0 = time.perf_counter(), time.thread_time()
        with self._quiet:
            res = self._slam.track_rgbd(np.ascontiguousarray(gray), np.ascontiguousarray(depth), float(frame.timestamp))
        track_ms = (time.perf_counter() - t0) * 1e3
        self._track_ms.append(track_ms)
        self._track_cpu_ms.append((time.thread_time() - c0) * 1e3)  # the tracking thread's own CPU time
        state = res.state
        ok = state in self._ok_states
        if ok and self._prev_state not in self._tracking_states:  # a map was (re)initialised at this frame
            Twc = np.asarray(res.pose_wc, np.float64)
            if self._anchor is None:
                start = self._initial_pose(frame, ctx)
            else:
                start = self._predict()
                log.warning("orbslam3: new map started at frame %s; it is attached to the motion-model pose", frame.stamp_name)
                ctx.log.text("orbslam3/events", f"new map at frame {frame.stamp_name}", level="WARN")
            self._anchor = start @ np.linalg.inv(Twc)
            self._map_starts.append(float(frame.timestamp))
        if res.pose_valid and self._anchor is not None:
            pose = self._anchor @ np.asarray(res.pose_wc, np.float64)
        else:
            pose = self._predict() if self._poses else self._initial_pose(frame, ctx)
        if not ok and self._map_starts:
            self._n_lost += 1
            if not self._lost_now:
                self._first_lost = self._first_lost or frame.stamp_name
                log.warning(
                    "orbslam3: tracking lost at frame %s (state %s, %d map points tracked)%s",
                    frame.stamp_name,
                    state.name,
                    res.num_tracked_points,
                    "" if res.pose_valid else "; using the motion model",
                )
                ctx.log.text("orbslam3/events", f"tracking lost at frame {frame.stamp_name}: {state.name}", level="WARN")
            self._lost_now = True
        elif ok and self._lost_now:
            log.info("orbslam3: tracking recovered at frame %s", frame.stamp_name)
            ctx.log.text("orbslam3/events", f"tracking recovered at frame {frame.stamp_name}")
            self._lost_now = False
        if state != self._prev_state:
            ctx.log.text("orbslam3/state", state.name, level="INFO" if ok else "WARN")
        self._prev_state = state
        if self._slam.map_changed():
            self._map_changes += 1
            ctx.log.text("orbslam3/events", f"loop closure / global bundle adjustment at frame {frame.stamp_name}")
        self._poses.append(pose)
        self._log_frame(frame, pose, res, ctx, track_ms, ok)
        return PoseEstimate(frame.timestamp, pose, self.name, ok, {"state": state.name, "tracked_points": int(res.num_tracked_points)})

    @staticmethod
    def _initial_pose(frame, ctx) -> np.ndarray:
        """Where the first map is anchored: the pose a resumed run ended at, else ground truth, else the origin."""
        resumed = getattr(ctx.run, "initial_pose", None)
        if resumed is not None:
            return np.array(resumed, np.float64)
        return frame.gt_pose.copy() if frame.gt_pose is not None else np.eye(4)

    def _predict(self) -> np.ndarray:
        if len(self._poses) >= 2:
            return self._poses[-1] @ (np.linalg.inv(self._poses[-2]) @ self._poses[-1])
        return self._poses[-1].copy()

    def _log_frame(self, frame, pose, res, ctx, track_ms: float, ok: bool) -> None:
        n = int(res.num_tracked_points)
        ctx.metrics["orbslam3_tracked_points"] = float(n)
        ctx.metrics["orbslam3_ok"] = float(ok)
        ctx.metrics["orbslam3_track_ms"] = track_ms
        kp = np.asarray(self._slam.tracked_keypoints(), np.float32).reshape(-1, 2)
        if frame.gt_dynamic is not None and len(kp):
            h, w = frame.gt_dynamic.shape
            xi = np.clip(np.round(kp[:, 0]).astype(int), 0, w - 1)
            yi = np.clip(np.round(kp[:, 1]).astype(int), 0, h - 1)
            leak = float(frame.gt_dynamic[yi, xi].mean())
            self._leak.append(leak)
            ctx.metrics["orbslam3_keypoints_on_movers"] = leak
        log_ = ctx.log
        if not log_.enabled:
            return
        if len(kp):
            log_.points2d("world/camera/image/orbslam3/keypoints", kp, colors=[(255, 200, 0)], radii=1.5)
        log_.scalar("orbslam3/tracked_points", n)
        log_.scalar("orbslam3/track_ms", track_ms)
        if self._anchor is None:
            return
        mp = np.asarray(self._slam.tracked_map_points(), np.float64).reshape(-1, 3)
        if len(mp):
            mp = mp @ self._anchor[:3, :3].T + self._anchor[:3, 3]
            log_.points3d("world/orbslam3/tracked_map_points", mp, colors=[(255, 120, 0)], radii=0.01)
            if len(self._map_pts) < self.cfg.map_max_points:
                keys = np.floor(mp / self.cfg.map_voxel_m).astype(np.int64)
                for key, p in zip(map(tuple, keys.tolist()), mp):
                    self._map_pts.setdefault(key, p)
        if frame.index % self.cfg.log_map_every == 0 and self._map_pts:
            log_.points3d("world/orbslam3/map_points", np.array(list(self._map_pts.values())), colors=[(200, 200, 200)], radii=0.005)

    # -- results ------------------------------------------------------------------------------

    @hookimpl
    def semslam_metrics(self, run) -> dict[str, Any]:
        m: dict[str, Any] = {
            "orbslam3_vocabulary": str(self.vocab_path),
            "orbslam3_vocabulary_sha256": self.vocab_sha256,
            "orbslam3_vocabulary_k": self.vocab_info.k,
            "orbslam3_vocabulary_levels": self.vocab_info.levels,
            "orbslam3_mask_fill": self.cfg.mask_fill,
            "orbslam3_lost_frames": self._n_lost,
            "orbslam3_first_lost_frame": self._first_lost,
            "orbslam3_maps": len(self._map_starts),
            "orbslam3_map_changes": self._map_changes,
            "orbslam3_keyframes": self._keyframes,
            "orbslam3_final_trajectory": self._final_source,
        }
        if self._track_ms:
            m["orbslam3_track_ms_mean"] = float(np.mean(self._track_ms))
            m["orbslam3_track_cpu_ms_mean"] = float(np.mean(self._track_cpu_ms))
        if self._leak:
            m["orbslam3_keypoints_on_movers"] = float(np.mean(self._leak))
        if self._final is not None and len(run.gt_trajectory) >= 2 and len(self._per_frame) >= 2:
            # the same error for the poses as tracked, before ORB-SLAM3's final refinement
            from semslam import SemslamError, trajectory_errors

            gs, gp = zip(*run.gt_trajectory)
            try:
                e = trajectory_errors([p.timestamp for p in self._per_frame], [p.pose for p in self._per_frame], gs, gp, max_diff_s=run.config.source_options.assoc_tolerance_s)
                m["orbslam3_ate_rmse_per_frame_m"] = e["ate_rmse_m"]
            except SemslamError as ex:
                log.debug("orbslam3: per-frame ATE: %s", ex)
        if not self._map_starts and self._poses:
            log.warning("orbslam3: ORB-SLAM3 never initialised a map (too few keypoints with depth?)")
        return m

    @hookimpl
    def semslam_write_outputs(self, run, out_dir):
        return [p for p in self._files if p.exists()]
