"""The run loop. It drives the hooks and writes the results folder; it never imports rerun.

Per frame: read → the camera motion, blind to every mask (:mod:`semslam.motion`) →
``semslam_segment`` → ``semslam_detect_dynamic`` (every detector) →
``semslam_fuse_masks`` → the mask guard (:mod:`semslam.guard`: the fused mask checked
against that motion) → ``semslam_estimate_pose`` (one backend) → ``semslam_update_map``
→ ``semslam_frame_done``. At the end:
``semslam_run_end`` → ``semslam_final_trajectory`` → ``semslam_write_outputs``
→ ``metrics.json``. The results folder is written even when a run is
interrupted or a stage fails, so nothing already computed is lost.
"""

from __future__ import annotations

import json
import logging
import time
from collections import deque
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from typing import Any, Callable

import numpy as np

from semslam.config import RunConfig
from semslam.context import FrameContext, RunContext
from semslam.errors import FrameError, PluginError, SemslamError, SourceError
from semslam.eval import MaskCounts, trajectory_errors
from semslam.geometry import start_pose
from semslam.guard import COUNTERS, MaskGuard, motion_options
from semslam.io import atomic_path, atomic_write_json, atomic_write_text, safe_join
from semslam.journal import JOURNAL, Journal, JournalState, frame_record, read_journal, skip_record
from semslam.logitems import FrameLog
from semslam.motion import MotionTracker
from semslam.outputs import claim_results_folder, disk_full_error, is_disk_full, reserve_bytes
from semslam.refine import snap_to_depth
from semslam.registry import Registry, get_plugin_manager
from semslam.types import Frame, FrameResult, PoseEstimate
from semslam.validate import Invalid, at_frame, check_mask, guard_stages, plugin_error

log = logging.getLogger(__name__)

#: where the guard's per-frame masks are logged (on the camera image, beside the detectors' masks)
GUARD_MASKS = "world/camera/image/guard"
#: where the edge snap (:mod:`semslam.refine`) logs the pixels it added to and took out of the checked mask
REFINE_MASKS = "world/camera/image/refine"

STAGES = ("read", "motion", "segment", "detect", "fuse", "guard", "refine", "odometry", "mapping", "observers")


def default_out_dir(root: Path = Path("recordings")) -> Path:
    stamp = datetime.now().strftime("%Y%m%d-%H%M%S")
    out = root / f"run-{stamp}"
    n = 1
    while out.exists():
        n += 1
        out = root / f"run-{stamp}-{n}"
    return out


def open_source(spec: str, registry: Registry, config: RunConfig):
    """Instantiate the first registered source whose ``can_open`` accepts ``spec``."""
    names = registry.names("source")
    for name in names:
        cls = registry.get("source", name).cls
        try:
            ok = cls.can_open(spec)
        except Exception:  # noqa: BLE001 - a probing source must not break the others
            ok = False
        if ok:
            return cls(spec, config)
    if not Path(spec).exists() and spec != "synthetic":
        raise SourceError(f"{spec}: no such file or folder (sources: a TUM folder, a ROS bag, or 'synthetic')")
    raise SourceError(f"{spec}: no installed source can read it; installed sources: {', '.join(names)}")


@dataclass
class _Front:
    """A frame through the stages up to its checked mask, waiting for the rest (the odometry)."""

    frame: Frame
    ctx: FrameContext
    timings: dict[str, float]
    proposed: np.ndarray  # the fused mask before the guard
    decision: Any = None  # the guard's GuardDecision (None without a guard)


@dataclass
class RunSummary:
    out_dir: Path
    metrics: dict[str, Any]
    files: list[Path] = field(default_factory=list)
    interrupted: bool = False
    error: BaseException | None = None
    finished_before: bool = False  # a resume found the run finished already and changed nothing


class Pipeline:
    """One configured run: components chosen, source open, results folder ready.

    :param config: the effective run config.
    :param observers: extra plugin objects registered for this run (the recorder, progress...).
    """

    _journal_state: JournalState | None = None  # what a resumed run's journal held

    def __init__(self, config: RunConfig, observers: list[Any] | None = None, pm=None, source=None) -> None:
        self.config = config
        self.pm = pm or get_plugin_manager(config.plugins)
        self.registry = Registry(self.pm)
        self.out_dir = Path(config.out) if config.out else default_out_dir()
        self.source = source if source is not None else open_source(config.source, self.registry, config)
        self.detectors = [self.registry.create("detector", n, config.component_options(n)) for n in config.detectors]
        if not self.detectors:
            raise SemslamError("no detector selected; use --detector none to reject nothing")
        self.odometry = self.registry.create("odometry", config.odometry, config.component_options(config.odometry))
        self.writers = [self.registry.create("writer", n, config.component_options(n)) for n in config.writers]
        self.observers = list(observers or [])
        self.guard = self._make_guard()
        # the mask-blind motion for an odometry backend that starts from it (``wants_motion``) in a run without the guard
        self._motion = MotionTracker(motion_options(self.config.guard)) if self.guard is None and getattr(self.odometry, "wants_motion", False) else None
        self._segmented = any(callable(getattr(d, "semslam_segment", None)) for d in self.detectors)  # a segmenter in the run (the guard's memory rules differ)
        self._refines = config.refine.band_px > 0 and self._draws_masks()  # the edge snap (semslam.refine)

    def _draws_masks(self) -> bool:
        """Whether a detector of the run draws a mask of its own: not when every one is ``none``
        (no mask) or declares ``exact_mask`` (ground truth, not second-guessed)."""
        return not all(getattr(d, "exact_mask", False) or getattr(d, "name", None) == "none" for d in self.detectors)

    def _make_guard(self) -> MaskGuard | None:
        """The mask guard, unless it is switched off or there is nothing to check: every
        detector is ``none`` (no mask) or declares ``exact_mask`` (ground truth)."""
        if not self.config.guard.enabled or not self._draws_masks():
            return None
        opt = self.config.guard
        if opt.lookahead is None:  # the odometry backend's own choice (``guard_lookahead``; 0 when it declares none)
            opt = opt.model_copy(update={"lookahead": int(getattr(self.odometry, "guard_lookahead", 0))})
        return MaskGuard(opt)

    # -- helpers ------------------------------------------------------------------------------

    def _register(self) -> list[Any]:
        regs = []
        for kind, objs in (("detector", self.detectors), ("odometry", [self.odometry]), ("writer", self.writers), ("observer", self.observers)):
            for obj in objs:
                name = f"{kind}:{getattr(obj, 'name', type(obj).__name__)}"
                if self.pm.has_plugin(name):
                    name = f"{name}#{id(obj)}"
                self.pm.register(obj, name=name)
                regs.append(obj)
        return regs

    def _stage(self, stage: str, fn: Callable[[], Any], frame_name: str) -> Any:
        try:
            return fn()
        except PluginError as e:
            raise at_frame(e, frame_name) from e.__cause__
        except (SemslamError, KeyboardInterrupt):
            raise
        except Exception as e:
            if is_disk_full(e):
                raise
            raise PluginError(f"stage {stage!r} failed at frame {frame_name}: {type(e).__name__}: {e}") from e

    # -- the run ------------------------------------------------------------------------------

    def _frames(self, start: int, n: int):
        """Read frames ``start..n-1`` on a background thread (decoding overlaps processing),
        each handed to ``semslam_frame_read`` there as it is read.

        Yields ``(index, frame_or_FrameError, read_ms)``.
        """
        import queue
        import threading

        depth = max(0, self.config.source_options.prefetch)

        def read(i: int) -> tuple[int, Frame | FrameError, float]:
            t = time.perf_counter()
            try:
                f = self.source.frame(i)
            except FrameError as e:
                return i, e, (time.perf_counter() - t) * 1e3
            ms = (time.perf_counter() - t) * 1e3
            try:
                self.pm.hook.semslam_frame_read(frame=f)
            except Exception as e:  # noqa: BLE001 - work done ahead for a frame must not lose it
                log.warning("frame %d: a plugin's semslam_frame_read failed: %s", i, e)
            return i, f, ms

        if depth == 0:
            for i in range(start, n):
                yield read(i)
            return
        q: queue.Queue = queue.Queue(maxsize=depth)
        stop = threading.Event()

        def reader() -> None:
            for i in range(start, n):
                if stop.is_set():
                    return
                try:
                    item = read(i)
                except BaseException as e:  # noqa: BLE001 - handed to the main thread
                    q.put(("error", e))
                    return
                while not stop.is_set():
                    try:
                        q.put(item, timeout=0.1)
                        break
                    except queue.Full:
                        continue
            q.put(None)

        th = threading.Thread(target=reader, name="semslam-reader", daemon=True)
        th.start()
        try:
            while True:
                item = q.get()
                if item is None:
                    return
                if item[0] == "error":
                    raise item[1]
                yield item
        finally:
            stop.set()

    def _resume_state(self, run: RunContext) -> int:
        """Restore what an earlier run in the same folder computed, from its journal
        (``per_frame.jsonl``; :mod:`semslam.journal`) alone; return the next frame index."""
        out = run.out_dir
        frames_p = out / JOURNAL
        if not (frames_p.is_file() or (out / "config.yaml").is_file()):
            raise SemslamError(f"{out}: nothing to resume (no {JOURNAL} nor config.yaml from an earlier run)")
        state = read_journal(frames_p)
        self._journal_state = state
        for rec in state.frames:
            P = np.asarray(rec["pose"], dtype=float)
            run.trajectory.append(PoseEstimate(float(rec["timestamp"]), P, "resumed", bool(rec.get("ok", True))))
            run.frame_names.append(str(rec["name"]))
            run.frame_metrics.append(rec.get("metrics") or {})
            if rec.get("gt_pose") is not None:
                run.gt_trajectory.append((float(rec["timestamp"]), np.asarray(rec["gt_pose"], dtype=float)))
        run.frames_skipped = state.skipped
        run.state["resumed_from"] = len(run.trajectory)
        run.state["journaled_through"] = state.next_index - 1  # the recording's rows after it are made again
        run.initial_pose = run.trajectory[-1].pose if run.trajectory else None
        return state.next_index

    def _finished_summary(self, run: RunContext, n: int) -> RunSummary | None:
        """The summary of a run that is finished already (every frame journaled, and its
        ``metrics.json`` and ``trajectory.tum`` written from all of them), else None."""
        state: JournalState = self._journal_state
        out = run.out_dir
        if state.next_index < n or not state.clean or not (out / "trajectory.tum").is_file() or (state.frames and not (out / "trajectory.tum").stat().st_size):
            return None
        try:
            metrics = json.loads((out / "metrics.json").read_text())
        except (OSError, ValueError):
            return None
        if not isinstance(metrics, dict) or metrics.get("interrupted") or "error" in metrics or metrics.get("frames") != len(state.frames) or metrics.get("frames_skipped") != state.skipped:
            return None
        log.warning("%s: the run is finished (%d frames, %d skipped); nothing to resume", out, len(state.frames), state.skipped)
        files = [out / f for f in ("trajectory.tum", "groundtruth.tum", JOURNAL, "metrics.json") if (out / f).is_file()]
        return RunSummary(out, metrics, files, finished_before=True)

    def _close_source(self) -> None:
        close = getattr(self.source, "close", None)
        if callable(close):
            close()

    def _durable_through(self, i: int) -> int:
        """The last frame, up to ``i``, that every observer writing its rows in batches holds on
        disk (``durable_through()``: None when it keeps nothing back, -1 before its first)."""
        through = i
        for obs in self.observers:
            fn = getattr(obs, "durable_through", None)
            if callable(fn):
                v = fn()
                if v is not None:
                    through = min(through, int(v))
        return through

    def run(self, progress: Callable[[int, int], None] | None = None, resume: bool = False) -> RunSummary:
        """Run every frame and write the results folder; see :mod:`semslam.outputs` for its guards."""
        folder = claim_results_folder(self.out_dir, self.config, reserve_bytes(len(self.source)))  # refuses a bad or busy OUT; locks it
        self.observers.append(folder)
        try:
            return self._run(progress, resume)
        except OSError as e:
            if is_disk_full(e):
                raise disk_full_error(self.out_dir, e) from e
            raise
        finally:
            self.observers.remove(folder)
            folder.release()

    def _run(self, progress: Callable[[int, int], None] | None, resume: bool) -> RunSummary:
        cfg = self.config
        out = self.out_dir
        out.mkdir(parents=True, exist_ok=True)
        hook = self.pm.hook
        run = RunContext(
            config=cfg,
            out_dir=out,
            intrinsics=self.source.intrinsics,
            source_description=self.source.description,
            pm=self.pm,
            source=self.source,
            components={"detector": self.detectors, "odometry": [self.odometry], "writer": self.writers},
        )
        self.run_ctx = run
        k = run.intrinsics
        log.info("intrinsics (%s): fx %g fy %g cx %g cy %g, %dx%d, depth scale %g per metre", k.source, k.fx, k.fy, k.cx, k.cy, k.width, k.height, k.depth_scale)
        start = self._resume_state(run) if resume else 0
        n = len(self.source)
        if resume:
            finished = self._finished_summary(run, n)
            if finished is not None:
                self._close_source()
                return finished
        atomic_write_text(out / "config.yaml", cfg.to_yaml())
        registered = self._register()
        stage_ms = {s: 0.0 for s in STAGES}
        if resume:
            for rec in self._journal_state.frames:
                for s, v in (rec.get("timings_ms") or {}).items():
                    stage_ms[s] = stage_ms.get(s, 0.0) + float(v)
        masks_dir = safe_join(out, "masks") if cfg.save_masks else None
        if masks_dir:
            masks_dir.mkdir(exist_ok=True)
        error: BaseException | None = None
        t_loop = time.perf_counter()
        done = 0
        journal = Journal(out / JOURNAL, self._journal_state if resume else None)
        stop = _DeferredInterrupt()
        blas = None
        open3d_threads = None
        pending: deque[tuple[int, _Front | FrameError]] = deque()  # frames waiting for the guard's look-ahead
        finishing = False  # a waiting frame's later stages (odometry, map, outputs) are running
        try:
            blas = _limit_blas_threads(cfg.blas_threads)
            open3d_threads = _limit_open3d_threads(cfg.deterministic)
            stop.install()
            hook.semslam_run_start(run=run)
            guard_stages(self.pm)  # every implementation's errors and values are checked (semslam.validate)
            warm = start - 1 if resume and 0 < start < n else None

            def skip(i: int, err: FrameError) -> None:
                """A bad frame (its read, or a deferred part a stage read): stop the run
                naming it, or skip it with a warning and count it (``on_bad_frame``)."""
                if cfg.source_options.on_bad_frame == "error":
                    raise err
                if i != warm and journal.add(skip_record(i, err)):
                    run.frames_skipped += 1
                    journal.commit(self._durable_through(i))
                log.warning("skipping frame %d: %s", i, err)

            # guard.lookahead: each of the first frames' odometry waits for that many later frames' checks
            ahead = self.guard.opt.lookahead if self.guard is not None else 0

            def waiting(i: int) -> int:
                """How many frames may still wait once frame ``i`` is checked."""
                return ahead if i < start + cfg.guard.lookahead_frames else 0

            def finish(i: int, item: _Front | FrameError, later: list[_Front] | None) -> None:
                nonlocal done
                if isinstance(item, FrameError):
                    skip(i, item)
                    return
                frame, ctx, timings = item.frame, item.ctx, item.timings
                try:
                    fused, pose = self._back(item, later=later)
                except FrameError as e:  # a stage read a deferred part of the frame (its labels) that is bad
                    skip(i, e)
                    return
                if masks_dir is not None:
                    _write_mask(safe_join(masks_dir, f"{frame.stamp_name}.png"), fused)
                result = FrameResult(frame, ctx.masks, fused, ctx.instances, pose, timings, ctx.metrics)
                t = time.perf_counter()
                self._stage("observers", lambda: hook.semslam_frame_done(result=result, ctx=ctx), frame.stamp_name)
                timings["observers"] = (time.perf_counter() - t) * 1e3
                for s, v in timings.items():
                    stage_ms[s] = stage_ms.get(s, 0.0) + v
                run.frame_metrics.append(dict(ctx.metrics))
                journal.add(frame_record(frame, pose, ctx.metrics, timings))
                journal.commit(self._durable_through(i))  # once the recording holds the frame too
                done += 1
                if progress:
                    progress(i + 1, n)

            def release(keep: int) -> None:
                """Finish the waiting frames until ``keep`` are left, each with the later ones it waited for."""
                nonlocal finishing
                while len(pending) > keep:
                    j, item = pending.popleft()
                    finishing = True
                    finish(j, item, [f for _, f in pending if isinstance(f, _Front)])
                    finishing = False

            for i, frame, read_ms in self._frames(warm if warm is not None else start, n):
                stop.check()
                if isinstance(frame, FrameError):
                    if pending:
                        pending.append((i, frame))
                        release(waiting(i))
                    else:
                        skip(i, frame)
                    continue
                muted = ("detectors/", GUARD_MASKS, REFINE_MASKS) if i % cfg.recording.intermediates_every else ()
                ctx = FrameContext(run, frame, FrameLog(cfg.recording.enabled and i != warm, muted))
                if i == warm:
                    # re-run the last frame of the earlier run so trackers and background models start warm
                    try:
                        self._process(frame, ctx, {}, warm_up=True)
                    except FrameError as e:  # its labels, say, turned bad since: start cold (not counted again)
                        skip(i, e)
                    continue
                timings = {"read": read_ms}
                try:
                    front = self._front(frame, ctx, timings)
                except FrameError as e:  # a stage read a deferred part of the frame (its labels) that is bad
                    front = e
                pending.append((i, front))
                release(waiting(i))
                stop.check()
            release(0)
        except KeyboardInterrupt as e:
            run.interrupted = True
            error = e
            if pending:
                try:  # the frames waiting for their look-ahead are finished with what is known
                    release(0)
                except Exception as e2:  # noqa: BLE001 - the interrupt is what is reported
                    log.warning("%d frames waiting for the look-ahead were not finished: %s", len(pending), e2)
            log.warning("interrupted after %d frames; writing what was computed", done)
        except BaseException as e:  # noqa: BLE001 - results are written before re-raising
            error = e
            if pending and not finishing:  # a later frame's stage failed: the frames before it are finished with what is known
                try:
                    release(0)
                except Exception as e2:  # noqa: BLE001 - the first error is what is reported
                    log.warning("%d frames waiting for the look-ahead were not finished: %s", len(pending), e2)
            elif pending:  # a waiting frame's own odometry, map or outputs failed: the ones after it stay unfinished
                log.warning("%d frames waiting for the look-ahead were not finished", len(pending))
        finally:
            stop.uninstall()
            if blas is not None:
                blas.restore_original_limits()
        wall = time.perf_counter() - t_loop
        _drop_unfinished_frame(run)
        self._close_source()
        try:
            summary = self._finish(run, done, wall, stage_ms, error, journal)  # the maps are built on the same threads
        finally:
            if open3d_threads is not None:
                open3d_threads()
        for obj in registered:
            self.pm.unregister(obj)
        if error is not None and not isinstance(error, KeyboardInterrupt):
            raise error
        return summary

    def _process(self, frame, ctx: FrameContext, timings: dict[str, float], warm_up: bool = False):
        """Run the per-frame stages; returns (fused mask, pose) and fills ``ctx`` and ``timings``."""
        front = self._front(frame, ctx, timings)
        return self._back(front, warm_up)

    def _timer(self, name: str, timings: dict[str, float]) -> Callable[[str, Callable[[], Any]], Any]:
        """``timed(stage, fn)``: run one stage of frame ``name`` (errors named, see :meth:`_stage`)
        and add its milliseconds to ``timings[stage]``."""

        def timed(stage: str, fn: Callable[[], Any]) -> Any:
            t = time.perf_counter()
            try:
                return self._stage(stage, fn, name)
            finally:
                timings[stage] = timings.get(stage, 0.0) + (time.perf_counter() - t) * 1e3

        return timed

    def _front(self, frame, ctx: FrameContext, timings: dict[str, float]) -> _Front:
        """The stages up to the checked mask: motion, segmentation, detectors, fuser, guard."""
        hook, run = self.pm.hook, ctx.run
        name = frame.stamp_name
        timed = self._timer(name, timings)
        guard = self.guard
        tracker = guard.tracker if guard is not None else self._motion
        if tracker is not None:
            ctx.motion = timed("motion", lambda: tracker.track(frame.index, frame.rgb, frame.depth, frame.intrinsics, start_pose(frame, ctx)))
            run.motion_trajectory.append(PoseEstimate(frame.timestamp, ctx.motion.pose, "motion", ctx.motion.ok))
        for insts in timed("segment", lambda: hook.semslam_segment(frame=frame, ctx=ctx)):
            ctx.instances.extend(insts or [])
        ctx.masks = [m for m in timed("detect", lambda: hook.semslam_detect_dynamic(frame=frame, ctx=ctx)) if m is not None]
        fused = timed("fuse", lambda: hook.semslam_fuse_masks(frame=frame, masks=ctx.masks, ctx=ctx))
        fused = _checked(fused, lambda v: check_mask(v, frame.shape, "fused mask"), "semslam_fuse_masks", name, "no fuser returned a mask")
        # the pixels only segmenters claim: the dense check's to test, the speck rule's to leave alone
        semantic = _segmenters_only(fused, ctx) if guard is not None else None
        decision = timed("guard", lambda: guard.check(frame, fused, ctx.motion, semantic=semantic, segmented=self._segmented)) if guard is not None else None
        return _Front(frame, ctx, timings, fused, decision)

    def _back(self, front: _Front, warm_up: bool = False, later: list[_Front] | None = None):
        """The stages after the checked mask (odometry, mapping) and the frame's scores; with
        ``later`` (``guard.lookahead``) the guard first re-decides the frame with what the
        later frames showed."""
        frame, ctx, timings, proposed = front.frame, front.ctx, front.timings, front.proposed
        hook, cfg, run = self.pm.hook, self.config, ctx.run
        name = frame.stamp_name
        timed = self._timer(name, timings)
        guard = self.guard
        fused = proposed
        if guard is not None and front.decision is not None:
            decision = front.decision
            if later:
                decision = timed("guard", lambda: guard.revise(decision, [f.decision for f in later if f.decision is not None]))
            fused = decision.mask
            _log_guard(ctx, decision)
        # the odometry and the map reject the checked mask grown by fusion.dilate_px, with or
        # without the edge snap: the snap sharpens the mask the run reports (scores, records,
        # FrameResult.fused_mask), and only adds to what is rejected
        rejected = dilate(fused, cfg.fusion.dilate_px)
        if self._refines and frame.depth is not None:
            snap = timed("refine", lambda: snap_to_depth(fused, frame.depth, cfg.refine))
            fused = snap.mask
            if snap.added is not None:
                rejected = rejected | snap.added
            _log_refine(ctx, snap)
        static = ~rejected
        ctx.pose_mask = None
        if guard is not None and front.decision is not None and front.decision.checked and guard.opt.pose_check and run.trajectory and callable(getattr(self.odometry, "trial_pose", None)):
            ctx.pose_mask = timed("pose_check", lambda: _pose_check(self.odometry, frame, static, ctx, run.trajectory[-1].pose, guard.opt))
        pose = timed("odometry", lambda: hook.semslam_estimate_pose(frame=frame, static_mask=static, ctx=ctx))
        if pose is None:
            raise PluginError(f"odometry {cfg.odometry!r} returned no pose for frame {name}")
        if warm_up:
            return fused, pose
        if guard is not None and ctx.motion is not None and ctx.motion.ok and run.trajectory:
            _pose_gap(ctx, run.trajectory[-1].pose, pose.pose)
        timed("mapping", lambda: hook.semslam_update_map(frame=frame, pose=pose, static_mask=static, ctx=ctx))
        run.trajectory.append(pose)
        run.frame_names.append(name)
        if frame.gt_pose is not None:
            run.gt_trajectory.append((frame.timestamp, frame.gt_pose))
            ctx.metrics["ape_m"] = float(np.linalg.norm(pose.pose[:3, 3] - frame.gt_pose[:3, 3]))
        if frame.gt_dynamic is not None:
            c = MaskCounts().add(fused, frame.gt_dynamic)
            for k, v in c.scores().items():
                ctx.metrics[f"mask_{k}"] = v
            for k in ("tp", "fp", "fn"):
                ctx.metrics[f"mask_px_{k}"] = getattr(c, k)
            scored = [(m.detector, m.mask) for m in ctx.masks]
            if guard is not None:
                scored.append(("fuser", proposed))  # the fused mask before the guard
            for det, mask in scored:
                cm = MaskCounts().add(mask, frame.gt_dynamic)
                ctx.metrics[f"mask_f1/{det}"] = cm.scores()["f1"]
                for k in ("tp", "fp", "fn"):
                    ctx.metrics[f"mask_px_{k}/{det}"] = getattr(cm, k)
        return fused, pose

    def _finish(self, run: RunContext, done: int, wall: float, stage_ms: dict[str, float], error: BaseException | None, journal: Journal | None = None) -> RunSummary:
        """Write the results of the frames done. The journal's last records are committed once
        the observers wrote their outputs (the recording closed) and before ``metrics.json``: a
        run killed in between is finished by a resume from its journal."""
        try:
            return self._write_results(run, done, wall, stage_ms, error, journal)
        finally:
            if journal is not None:
                journal.close()

    def _write_results(self, run: RunContext, done: int, wall: float, stage_ms: dict[str, float], error: BaseException | None, journal: Journal | None) -> RunSummary:
        hook, out, cfg = self.pm.hook, run.out_dir, run.config
        files: list[Path] = []
        finish_errors = []
        try:
            hook.semslam_run_end(run=run)
        except Exception as e:  # noqa: BLE001
            finish_errors.append(f"run_end: {e}")
        try:
            for final in hook.semslam_final_trajectory(run=run):
                if final:
                    run.trajectory = list(final)
        except Exception as e:  # noqa: BLE001
            finish_errors.append(f"final_trajectory: {e}")
        from semslam.trajectory import write_trajectory

        if run.trajectory:
            write_trajectory(out / "trajectory.tum", [p.timestamp for p in run.trajectory], [p.pose for p in run.trajectory], run.frame_names[: len(run.trajectory)])
            files.append(out / "trajectory.tum")
        if run.gt_trajectory:
            gs, gp = zip(*run.gt_trajectory)
            write_trajectory(out / "groundtruth.tum", gs, gp)
            files.append(out / "groundtruth.tum")
        total = len(run.frame_metrics)
        metrics: dict[str, Any] = {
            "frames": total,
            "frames_skipped": run.frames_skipped,
            "fps": done / wall if wall > 0 and done else 0.0,
            "wall_s": wall,
            "interrupted": run.interrupted,
            "resumed_from": run.state.get("resumed_from"),
            "source": run.source_description,
            "intrinsics": _intrinsics_record(run.intrinsics),
            "detectors": cfg.detectors,
            "odometry": cfg.odometry,
            "stage_ms_per_frame": {k: v / max(total, 1) for k, v in stage_ms.items()},  # every journaled frame's
            "tracking_failures": sum(1 for p in run.trajectory if not p.ok),
        }
        if len(run.gt_trajectory) >= 2 and len(run.trajectory) >= 2:
            gs, gp = zip(*run.gt_trajectory)
            try:
                metrics.update(trajectory_errors([p.timestamp for p in run.trajectory], [p.pose for p in run.trajectory], gs, gp, max_diff_s=cfg.source_options.assoc_tolerance_s))
            except SemslamError as e:
                finish_errors.append(f"evaluation: {e}")
        metrics.update(_mask_summary(run.frame_metrics))
        guard = _guard_summary(run.frame_metrics)
        if guard:
            guard["lookahead"] = self.guard.opt.lookahead if self.guard is not None else 0  # as run (the backend's choice when the config left it unset)
            metrics["guard"] = guard
        refine = [m for m in run.frame_metrics if "refine/added" in m]
        if refine:
            metrics["refine"] = {"frames": len(refine), "added": int(sum(m["refine/added"] for m in refine)), "removed": int(sum(m["refine/removed"] for m in refine))}
        try:
            for extra in hook.semslam_metrics(run=run):
                if extra:
                    metrics.update(extra)
        except Exception as e:  # noqa: BLE001
            finish_errors.append(f"metrics: {e}")
        try:
            for written in hook.semslam_write_outputs(run=run, out_dir=out):
                files.extend(written or [])
        except Exception as e:  # noqa: BLE001
            finish_errors.append(f"write_outputs: {e}")
        if error is not None and not isinstance(error, KeyboardInterrupt):
            metrics["error"] = f"{type(error).__name__}: {error}"
        if finish_errors:
            metrics["finish_errors"] = finish_errors
            for fe in finish_errors:
                log.error("while finishing the run: %s", fe)
        if journal is not None:
            journal.close()  # the last records, now that the recording holds their frames
        atomic_write_json(out / "metrics.json", metrics)
        files.append(out / "metrics.json")
        return RunSummary(out, metrics, files, run.interrupted, error)


class _DeferredInterrupt:
    """Ctrl-C during a run stops it between frames, not inside a stage: a first SIGINT is
    noted and raised as KeyboardInterrupt once the current frame is done (a stage cut
    inside a native library or while holding a lock could leave the recording or the
    results unwritable); a second one raises at once. Only in the main thread (signal
    handlers cannot be set elsewhere); other threads keep Python's default behaviour."""

    def __init__(self) -> None:
        self.count = 0
        self._previous = None

    def install(self) -> None:
        import signal
        import threading

        if threading.current_thread() is threading.main_thread():
            self._previous = signal.signal(signal.SIGINT, self._handle)

    def uninstall(self) -> None:
        import signal

        if self._previous is not None:
            signal.signal(signal.SIGINT, self._previous)
            self._previous = None

    def _handle(self, signum, frame) -> None:
        self.count += 1
        if self.count > 1:
            raise KeyboardInterrupt
        log.warning("interrupt: stopping after the current frame (Ctrl-C again to stop at once)")

    def check(self) -> None:
        if self.count:
            raise KeyboardInterrupt


def _limit_blas_threads(n: int):
    """Limit the BLAS libraries' threads for the run (``None`` when ``n`` is 0: left as they are).

    semslam's matrix products are tall and thin (N x 3 point clouds): a second BLAS thread does
    not speed them up, and OpenBLAS's idle threads spin between calls, taking a core from the
    frame reader and the odometry (7-Scenes, lk_vibe + kiss_icp + recording: 101 against 60 ms
    of CPU per frame; ``benchmarks/README.md``).
    """
    if n <= 0:
        return None
    from threadpoolctl import threadpool_limits

    return threadpool_limits(limits=n, user_api="blas")


def _limit_open3d_threads(deterministic: bool) -> Callable[[], None] | None:
    """With ``deterministic``, run Open3D on the calling thread only until the returned
    function restores its previous limit (``None`` otherwise: left as it is).

    Open3D parallelises its reductions with TBB, whose partial sums arrive in a different order
    from run to run; the odometry amplifies the last-bit differences (Open3D frame-to-frame on a
    40-frame synthetic sequence: ATE 10.1 to 12.0 mm over three runs, one and the same on one
    thread). KISS-ICP, OpenCV and torch's CPU inference already repeat exactly. The cost is
    Open3D's second core: its odometry takes 14.4 against 7.9 ms per 640 x 480 frame on 2 cores.
    """
    if not deterministic:
        return None
    import open3d as o3d

    previous = o3d.utility.get_max_threads()
    o3d.utility.set_max_threads(1)
    return lambda: o3d.utility.set_max_threads(previous)


def _drop_unfinished_frame(run: RunContext) -> None:
    """A frame interrupted between its pose and its observers is not done: keep the
    trajectory, names, ground truth and per-frame metrics of the finished frames only."""
    n = min(len(run.trajectory), len(run.frame_metrics))
    del run.trajectory[n:]
    del run.frame_names[n:]
    last = run.trajectory[-1].timestamp if run.trajectory else -np.inf
    run.gt_trajectory = [(t, P) for t, P in run.gt_trajectory if t <= last]


def _checked(value, check: Callable[[Any], Any], hook: str, frame_name: str, missing: str):
    """``check(value)`` at a hook's call site, or a PluginError naming the hook and the frame."""
    if value is None:
        raise plugin_error(None, hook, frame_name, missing)
    try:
        return check(value)
    except Invalid as e:
        raise plugin_error(None, hook, frame_name, f"returned {e}") from None


def _intrinsics_record(k) -> dict[str, Any]:
    """The intrinsics a run used, as written to ``metrics.json``."""
    return {"fx": float(k.fx), "fy": float(k.fy), "cx": float(k.cx), "cy": float(k.cy), "width": int(k.width), "height": int(k.height), "depth_scale": float(k.depth_scale), "source": str(k.source)}


def _mask_summary(frame_metrics: list[dict[str, float]]) -> dict[str, Any]:
    """Mean per-frame mask scores, pooled pixel scores, and per-detector pooled scores."""
    from semslam.eval import _scores

    rows = [m for m in frame_metrics if "mask_f1" in m]
    if not rows:
        return {}
    out: dict[str, Any] = {f"mask_{k}": float(np.mean([r[f"mask_{k}"] for r in rows])) for k in ("precision", "recall", "f1", "iou")}
    out["mask_frames"] = len(rows)
    out["mask_pixel_scores"] = _scores(*(int(sum(r[f"mask_px_{k}"] for r in rows)) for k in ("tp", "fp", "fn")))
    dets = sorted({k.split("/", 1)[1] for r in rows for k in r if k.startswith("mask_px_tp/")})
    out["mask_scores_by_detector"] = {d: _scores(*(int(sum(r.get(f"mask_px_{k}/{d}", 0) for r in rows)) for k in ("tp", "fp", "fn"))) for d in dets}
    return out


def _segmenters_only(fused: np.ndarray, ctx: FrameContext) -> np.ndarray | None:
    """The fused mask's pixels that only segmenters claim (no motion detector's mask holds
    them): class verdicts, which the guard's dense check may test against the depth and its
    speck rule leaves alone. None in a run without a segmenter's instances."""
    seg = {i.source for i in ctx.instances if i.source}
    if not seg:
        return None
    out = fused.copy()
    for m in ctx.masks:
        if m.detector not in seg:
            out &= ~m.mask
    return out


def _log_guard(ctx: FrameContext, decision) -> None:
    """The guard's decisions for one frame: counted in ``ctx.metrics`` (``guard/<counter>``,
    summed into ``metrics.json``; the recorder logs them as ``metrics/guard/...`` scalars), and
    the released and added pixels logged as masks under :data:`GUARD_MASKS`."""
    if not decision.checked:
        return
    for k in COUNTERS:
        ctx.metrics[f"guard/{k}"] = int(decision.counts.get(k, 0))
    ctx.metrics["guard/static_share"] = float(decision.static_share)
    ctx.metrics["guard/support_loss"] = float(decision.support_loss)
    if ctx.motion is not None:
        ctx.metrics["guard/motion_ok"] = int(ctx.motion.ok)
        ctx.metrics["guard/motion_inliers"] = int(ctx.motion.inliers)
        ctx.metrics["guard/noise_scale"] = float(ctx.motion.noise_scale)
    lg = ctx.log
    if lg.wants(GUARD_MASKS):
        if decision.released is not None:
            lg.mask(f"{GUARD_MASKS}/released", decision.released, label="released", color=(40, 200, 255))
        if decision.added is not None:
            lg.mask(f"{GUARD_MASKS}/added", decision.added, label="added", color=(255, 160, 0))


def _log_refine(ctx: FrameContext, snap) -> None:
    """The edge snap's pixels for one frame: counted in ``ctx.metrics`` (``refine/added``,
    ``refine/removed``) and logged as masks under :data:`REFINE_MASKS`."""
    ctx.metrics["refine/added"] = int(snap.added.sum()) if snap.added is not None else 0
    ctx.metrics["refine/removed"] = int(snap.removed.sum()) if snap.removed is not None else 0
    lg = ctx.log
    if snap.added is not None and lg.wants(REFINE_MASKS):
        lg.mask(f"{REFINE_MASKS}/added", snap.added, label="added", color=(120, 255, 120))
        lg.mask(f"{REFINE_MASKS}/removed", snap.removed, label="removed", color=(255, 80, 200))


def _motion_gap(prev: np.ndarray, cur: np.ndarray, T_prev_cur: np.ndarray) -> tuple[float, float]:
    """How far the step from world pose ``prev`` to ``cur`` lies from the motion ``T_prev_cur``:
    metres and degrees."""
    d = np.linalg.inv(np.linalg.inv(prev) @ cur) @ T_prev_cur
    return float(np.linalg.norm(d[:3, 3])), float(np.degrees(np.arccos(np.clip((np.trace(d[:3, :3]) - 1) / 2, -1, 1))))


def _pose_check(odometry, frame, static: np.ndarray, ctx: FrameContext, prev: np.ndarray, opt) -> np.ndarray | None:
    """The pose check (``guard.pose_check``): None (the odometry's pose comes from the checked
    mask), or the mask without any claim, when the pose the checked mask gives lies clearly
    farther from the mask-blind camera motion than the pose without it does (``ctx.pose_mask``).

    The backend tries both (``trial_pose``: the world pose it would return for a static mask,
    its state unchanged). Each pose is measured against the mask-blind motion twice, as the
    shift it gives a point ``pose_check_lever_m`` ahead (translation + lever x rotation): its
    step from the last pose against the tracks' step, and its place against the tracks' chained
    pose. The unmasked pose is taken when its step gap is smaller by more than
    ``pose_check_margin_m`` and its place gap is smaller too: the mask removed evidence that
    agreed with the camera and steered the pose. The place test keeps the corrections a
    backend's map asks for once a mask improves (a step away from the tracks' step, back
    towards where the tracks put the camera). A claim that starves the backend, so that it has
    no pose, counts as infinitely far. The backend still maps with the checked mask, and so do
    the map writers. Logged: ``guard/pose_check_masked_m`` and ``..._unmasked_m`` (the step
    gaps; -1: no pose), ``guard/pose_check_masked_drift_m`` and ``..._unmasked_drift_m`` (the
    place gaps) and ``guard/pose_unmasked`` (1 where the unmasked pose was taken; summed in
    ``metrics.json``)."""
    motion = ctx.motion
    if motion is None or not motion.ok or static.all():
        return None
    blind = np.ones(static.shape, bool)
    step, where = [], []  # each pose's gap to the mask-blind step from the last pose, and to the mask-blind pose
    for mask in (static, blind):
        pose = odometry.trial_pose(frame, mask, ctx)
        if pose is None:  # no pose from this mask (too few points)
            step.append(np.inf)
            where.append(np.inf)
            continue
        for out, (a, b, T) in ((step, (prev, pose, motion.T_prev_cur)), (where, (pose, motion.pose, np.eye(4)))):
            m, deg = _motion_gap(a, b, T)
            out.append(m + opt.pose_check_lever_m * np.radians(deg))
    if not np.isfinite(step[1]):
        return None
    unmasked = step[1] + opt.pose_check_margin_m < step[0] and where[1] < where[0]
    ctx.metrics["guard/pose_check_masked_m"] = float(step[0]) if np.isfinite(step[0]) else -1.0
    ctx.metrics["guard/pose_check_unmasked_m"] = float(step[1])
    ctx.metrics["guard/pose_check_masked_drift_m"] = float(where[0]) if np.isfinite(where[0]) else -1.0
    ctx.metrics["guard/pose_check_unmasked_drift_m"] = float(where[1])
    ctx.metrics["guard/pose_unmasked"] = int(unmasked)
    return blind if unmasked else None


def _pose_gap(ctx: FrameContext, prev: np.ndarray, cur: np.ndarray) -> None:
    """How far the odometry's frame-to-frame motion (with the checked mask) lies from the
    mask-blind one: ``guard/pose_gap_m`` and ``guard/pose_gap_deg`` (a large gap on a frame
    says one of them is wrong: the odometry locked onto a mover, or the tracks did)."""
    ctx.metrics["guard/pose_gap_m"], ctx.metrics["guard/pose_gap_deg"] = _motion_gap(prev, cur, ctx.motion.T_prev_cur)


def _guard_summary(frame_metrics: list[dict[str, float]]) -> dict[str, Any]:
    """The guard's counters summed over the run, and its mean static share and support loss."""
    rows = [m for m in frame_metrics if "guard/filled" in m]
    if not rows:
        return {}
    out: dict[str, Any] = {k: int(sum(r.get(f"guard/{k}", 0) for r in rows)) for k in COUNTERS}
    out["frames_checked"] = len(rows)
    out["frames_floor"] = sum(1 for r in rows if r.get("guard/floor_released", 0))
    out["frames_support"] = sum(1 for r in rows if r.get("guard/support_released", 0))
    out["motion_lost"] = sum(1 for r in rows if not r.get("guard/motion_ok", 1))
    out["static_share_mean"] = float(np.mean([r["guard/static_share"] for r in rows]))
    out["support_loss_mean"] = float(np.mean([r["guard/support_loss"] for r in rows]))
    checks = [r["guard/pose_unmasked"] for r in rows if "guard/pose_unmasked" in r]
    if checks:
        out["pose_checked"] = len(checks)
        out["pose_unmasked"] = int(sum(checks))
    gaps = [r["guard/pose_gap_m"] for r in rows if "guard/pose_gap_m" in r]
    if gaps:
        out["pose_gap_m_median"] = float(np.median(gaps))
        out["pose_gap_m_max"] = float(np.max(gaps))
    return out


def dilate(mask: np.ndarray, radius: int) -> np.ndarray:
    """Grow a boolean mask by ``radius`` pixels (elliptic structuring element)."""
    import cv2

    if radius <= 0 or not mask.any():
        return mask
    k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1, 2 * radius + 1))
    return cv2.dilate(mask.astype(np.uint8), k) > 0


def _write_mask(path: Path, mask: np.ndarray) -> None:
    import cv2

    with atomic_path(path) as tmp:
        if not cv2.imwrite(str(tmp), mask.astype(np.uint8) * 255):
            raise OSError(f"{path}: cannot write mask PNG")
