"""The lk_vibe detector (Algorithm 1 of the seed paper) and three background-subtraction baselines.

Per frame, at ``process_scale`` of the input size:

1. LK global motion from the previous frame (:mod:`.motion`) is chained into ``A``,
   the homography from the background model's pixel grid to the current frame;
2. Algorithm 1's branch: while ``A`` moves no pixel by more than ``static_flow_px`` the
   frame is used directly; otherwise it is warped onto the model grid, so ViBe+ sees a
   stationary background (one 3-channel warp per frame instead of warping the 20-sample
   stack). Once the accumulated motion passes ``rebase_px`` the model itself is moved onto
   the current frame: by a whole-pixel shift (exact, no resampling blur) plus the leftover
   sub-pixel part kept in ``A``, or, when rotation/zoom leave more than ``rewarp_px``, by a
   full nearest-neighbour resampling. Pixels that enter the view get fresh samples;
3. ViBe+ (:mod:`.vibe`) gives the raw foreground, the segmentation and updating masks;
4. the segmentation is mapped back to the current frame; with depth, blobs that the
   rigid camera motion explains (parallax a homography cannot model) are dropped: their
   pixels, moved into a frame ``veto_gap`` back with their depth and the chained PnP
   motion, find the same colour there (movers have moved on);
5. tracks that disagree with the global motion (and, with depth, with the rigid motion)
   add the foreground around them; the mask is upsampled to the input size.

With depth and a rigid (PnP) motion, steps 4-5 are replaced by depth growing: every pixel
is moved with its depth into the frame ``veto_gap`` back; where that frame saw farther
than the point all around, the point was not there (it moved in). Those pixels and the
moving tracks are seeds; the mask is the depth-connected regions holding seeds (not the
large ones: floor, walls), dilated over the silhouette rim. Pixels whose depth that past
frame confirms (a static surface) or did not see (newly in view) are cut out of the
connectivity first, so a mover that touches a table does not take the table; the kept
regions grow back a few pixels into their uncut regions. Nothing present in the first
frame becomes a ghost, because nothing is compared with the background model.

Tracking failure (too few tracks) restarts the background model on the current frame.
"""

from __future__ import annotations

import logging
import time
from functools import partial
from typing import Any

import cv2
import numpy as np

from semslam import DynamicMask, Frame, hookimpl, resize_nearest, validate_options

from . import kernels
from .config import KNNConfig, LKViBeConfig, LKViBeRGBDConfig, MOG2Config, PlainViBeConfig
from .motion import GlobalMotion, MotionEstimator, coverage, gather_index, mask_through, max_corner_displacement, warp_into
from .vibe import ViBe, ViBePlus, ViBeResult

log = logging.getLogger(__name__)

_GREEN = (40, 220, 40)
_RED = (240, 40, 40)


def _processing_size(shape: tuple[int, int], scale: float) -> tuple[int, int]:
    h, w = shape
    return max(8, int(round(w * scale))), max(8, int(round(h * scale)))


def _downscale(image: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    if (image.shape[1], image.shape[0]) == size:
        return image
    return cv2.resize(image, size, interpolation=cv2.INTER_AREA)


class LKViBeDetector:
    """LK global-motion compensation + ViBe+ background subtraction (moving-camera motion
    detector): the seed paper's Algorithm 1, on colour alone. It uses no camera pose, only
    the frame-to-frame homography of its own LK tracks."""

    name = "lk_vibe"
    Config = LKViBeConfig

    def __init__(self, options: dict[str, Any] | None = None) -> None:
        self.cfg: LKViBeConfig = validate_options(self.Config, options or {}, self.name)
        self.motion = MotionEstimator(self.cfg.motion)
        self.vibe = ViBePlus(self.cfg.vibe, seed=self.cfg.seed)
        self.reset()

    def reset(self) -> None:
        """Forget the background model and the previous frame."""
        self._prev_grey: np.ndarray | None = None
        self._prev_rgb: np.ndarray | None = None
        self._prev_corners: np.ndarray | None = None
        self._prev_depth: np.ndarray | None = None
        self._A = np.eye(3)  # model grid -> current frame
        self._history: list[tuple[np.ndarray, np.ndarray | None, np.ndarray]] = []  # (past image, past depth, past -> current camera)
        self._prev_depth_small: np.ndarray | None = None  # the previous depth at the processing resolution
        self._uncut: tuple[np.ndarray, np.ndarray, int, np.ndarray] | None = None  # the latest uncut depth labelling (z, m, n, labels), see _labelled
        self._zmins: list[tuple[np.ndarray, np.ndarray, int]] = []  # the latest depths' window minima (z, zmin, window), see _window_min
        self._left_window = self.cfg.change_window  # this frame's window for the left test (see _noise_window)
        self._size: tuple[int, int] | None = None
        self._vibe_live = True  # the ViBe+ model followed the frames up to the previous one
        self.frames = 0
        self.last: dict[str, Any] = {}  # the latest frame's intermediates, for tests and tools

    # -- the hook ---------------------------------------------------------------------------

    @hookimpl
    def semslam_detect_dynamic(self, frame: Frame, ctx: Any) -> DynamicMask:
        t0 = time.perf_counter()
        mask = self.detect(frame.rgb, frame.depth, frame.intrinsics, getattr(ctx, "motion", None))
        ms = (time.perf_counter() - t0) * 1e3
        log_ = getattr(ctx, "log", None)
        if log_ is not None and log_.wants(f"detectors/{self.name}"):
            self._log(log_, ms)
        return DynamicMask(self.name, mask)

    # -- the algorithm ----------------------------------------------------------------------

    def detect(self, rgb: np.ndarray, depth: np.ndarray | None = None, intrinsics: Any = None, motion: Any = None) -> np.ndarray:
        """The dynamic mask (``H x W`` bool) of one RGB frame; frames must come in order.

        :param motion: this frame's mask-blind :class:`semslam.motion.CameraMotion`; with
            ``shared_motion`` (``lk_vibe_rgbd``) its tracks and rigid motion replace the
            detector's own LK tracking and PnP fit. ``lk_vibe`` ignores it.
        """
        cfg = self.cfg
        if not cfg.use_depth:
            depth = None  # Algorithm 1: colour alone
        size = _processing_size(rgb.shape[:2], cfg.process_scale)
        sx = size[0] / rgb.shape[1]
        sharing = getattr(cfg, "shared_motion", False) and motion is not None
        shared = getattr(motion, "image", None) if sharing else None
        img = (
            shared if shared is not None and shared.shape[1::-1] == size and shared.shape[2:] == rgb.shape[2:] else _downscale(rgb, size)
        )  # the motion's own resize (the same pixels) where it worked at this size
        grey = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)
        dproc = self._depth_small(depth, size) if depth is not None else None  # this frame's depth at the processing size
        if self._size != size or self._prev_grey is None:
            self.reset()
            self._size = size
            self.vibe.initialise(img)
            self._remember(img, grey, depth, dproc)
            empty = np.zeros(rgb.shape[:2], bool)
            self.last = {"status": "initialised", "final": empty, "img": img}
            self.frames = 1
            return empty

        # 1. global motion previous -> current, chained into A (model -> current)
        K = intrinsics.scaled(*size).K if intrinsics is not None and depth is not None else None
        gm = self._shared(motion, sx) if K is not None else None
        self._left_window = self._noise_window(getattr(motion, "noise_scale", 1.0) if gm is not None and getattr(cfg, "left_window_noise", False) else 1.0)  # gm: the shared motion's
        if gm is None:
            if self._prev_corners is None:
                self._prev_corners = self.motion.corners(self._prev_grey)
            z0 = self._depth_at(self._prev_corners, sx) if self._prev_depth is not None else None
            gm = self.motion.estimate(self._prev_grey, grey, self._prev_corners, z0, K)
        if not gm.ok:
            return self._restart(rgb, img, grey, depth, dproc, gm)
        # RGB-D: the depth test against a past frame through the rigid (PnP) motion
        self._chain_history(gm.rigid)
        new = confirmed = left = same = None
        past = self._history[0] if self._history else None  # veto_gap frames back, or the oldest kept so far
        if past is not None and dproc is not None and past[1] is not None:
            # with the trail seeds, the same pass tests the colour the past frame shows (their static cut)
            new, confirmed, same = self._depth_change(dproc, past[1], K, past[2], *((img, past[0]) if cfg.grow_left else ()))
            if cfg.grow_left:
                left = self._left_edges(dproc, past[1], K, past[2])
        growing = cfg.depth_grow and new is not None
        need_vibe = cfg.run_vibe == "always" or not growing or cfg.grow_vibe_px > 0 or cfg.grow_support > 0

        if need_vibe and self._vibe_live and gm.homography() is None:  # the shared tracks fit no homography for ViBe+
            return self._restart(rgb, img, grey, depth, dproc, gm)

        res = seg = fg = model_img = None
        rebased, compensated, status = "", False, "depth"
        if need_vibe and not self._vibe_live:  # ViBe+ was skipped: its model starts on this frame
            self.vibe.initialise(img)
            self._A = np.eye(3)
            self._vibe_live = True
            seg = fg = np.zeros(img.shape[:2], bool)
            status = "initialised"
        elif need_vibe:
            self._A = gm.homography() @ self._A
            rebased, model_img = self._maybe_rebase(img, size)

            # 2. Algorithm 1: use the frame directly when the model grid and the frame agree
            shift = max_corner_displacement(self._A, *size)
            compensated = shift / sx >= cfg.static_flow_px
            if compensated:
                if model_img is None:
                    model_img = warp_into(img, self._A, size)
                valid = coverage(self._A, size)
            else:
                model_img, valid = img, None

            # 3. ViBe+ on the stationary view
            res = self.vibe.apply(model_img, valid)

            # 4. back to the current frame, plus the moving tracks
            if compensated:
                both = mask_through(res.segmentation.view(np.uint8) | (res.foreground.view(np.uint8) << 1), self._A)
                seg, fg = (both & 1).view(bool), (both >> 1).view(bool)
            else:
                seg, fg = res.segmentation, res.foreground
            status = "compensated" if compensated else "direct"
        else:  # depth growing alone makes the mask: ViBe+ would only be computed to be dropped
            self._vibe_live = False
        final = seg
        vetoed = 0
        if cfg.depth_veto and past is not None and depth is not None and final is not None and final.any() and (not growing or cfg.grow_vibe_px > 0):
            past_img, _, T = past
            final, vetoed = self._depth_veto(final, img, depth, K, past_img, T)
        grown = None
        if growing:
            seeds = new.copy()
            if gm.moving.any():  # tracks that disagree with the camera motion seed too
                px = np.rint(gm.p1[gm.moving]).astype(int)
                h_, w_ = seeds.shape
                okp = (px[:, 0] >= 0) & (px[:, 0] < w_) & (px[:, 1] >= 0) & (px[:, 1] < h_)
                seeds[px[okp, 1], px[okp, 0]] = True
            cut = confirmed & ~seeds if cfg.grow_cut_static else None
            grown = self._grow_in_depth(dproc, seeds, float(K[0, 0]), seg | fg if seg is not None else None, cut)
            # a surface beside the place a surface left: its region, cut where depth and colour confirm it
            # static (a mover overlaps its own past depth, not its own past look); fewer seeds than a
            # region needs grow nothing, so those frames skip the work
            few = max(2.0, cfg.grow_min_seeds * dproc.size)
            if left is not None and np.count_nonzero(left) >= few:
                same &= confirmed
                left &= ~same  # a static surface the trail runs along is no seed
                if np.count_nonzero(left) >= few:
                    grown |= self._grow_in_depth(dproc, left, float(K[0, 0]), None, same)
            if cfg.grow_vibe_px > 0:  # grow only near what ViBe+ sees changed (a mover's region reaching into furniture it touches)
                k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * cfg.grow_vibe_px + 1, 2 * cfg.grow_vibe_px + 1))
                grown &= cv2.dilate(final.view(np.uint8), k).view(bool)
            grown |= new
            if cfg.grow_dilate > 1:  # the rim a depth step leaves out of its region (and invalid depth at silhouettes)
                k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (cfg.grow_dilate, cfg.grow_dilate))
                grown = cv2.dilate(grown.view(np.uint8), k).view(bool)
            final = grown
        if grown is None and gm.moving.any() and cfg.outlier_radius_px > 0:
            near = np.zeros(seg.shape, np.uint8)
            for x, y in np.rint(gm.p1[gm.moving]).astype(int):
                cv2.circle(near, (int(x), int(y)), cfg.outlier_radius_px, 1, -1)
            support = cv2.dilate(fg.view(np.uint8), cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (5, 5)))
            final = final | (near & support).view(bool)
        out = resize_nearest(final, rgb.shape[1::-1])
        if self.frames <= cfg.warmup_frames:
            out = np.zeros_like(out)

        self.last = {
            "status": status,
            "motion": gm,
            "rebased": rebased,
            "vibe": res,
            "segmentation": seg,
            "final": final,
            "img": img,
            "prev_img": self._prev_rgb,
            "model_img": model_img,
            "scale": sx,
            "vetoed": vetoed,
            "depth_new": new,
            "left": left,
            "grown": grown,
        }
        self._remember(img, grey, depth, dproc)
        self.frames += 1
        return out

    def _restart(self, rgb: np.ndarray, img: np.ndarray, grey: np.ndarray, depth: np.ndarray | None, dproc: np.ndarray | None, gm: GlobalMotion) -> np.ndarray:
        """The global motion is unknown: the background model starts again on this frame, whose mask is empty."""
        log.info("lk_vibe: frame %d: global motion unknown (%d tracks), background model restarted", self.frames, len(gm.p0))
        self.vibe.initialise(img)
        self._A = np.eye(3)
        self._vibe_live = True
        self._remember(img, grey, depth, dproc)
        empty = np.zeros(rgb.shape[:2], bool)
        self.last = {"status": "restarted", "motion": gm, "final": empty, "img": img}
        self.frames += 1
        return empty

    def _chain_history(self, rigid: tuple[np.ndarray, np.ndarray] | None) -> None:
        """Keep the last ``veto_gap`` frames with their camera motion to the current frame."""
        if rigid is None or self._prev_rgb is None:
            self._history.clear()
            return
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = rigid  # previous camera -> current camera
        self._history = [(im, dj, T @ Tj) for im, dj, Tj in self._history]
        self._history.append((self._prev_rgb, self._prev_depth_small, T))
        del self._history[: max(0, len(self._history) - self.cfg.veto_gap)]

    def _depth_veto(self, mask: np.ndarray, img: np.ndarray, depth: np.ndarray, K: np.ndarray, past: np.ndarray, T: np.ndarray) -> tuple[np.ndarray, int]:
        """Drop foreground blobs that the rigid camera motion explains: each pixel is moved
        into a past frame (``veto_gap`` back) with its depth and the chained PnP motion, and
        is explained when that frame shows the same colour there (parallax that a
        homography misses; movers have moved on in the meantime).

        :param T: 4x4 past camera -> current camera.
        :return: the mask and how many pixels were dropped.
        """
        cfg = self.cfg
        h, w = mask.shape
        n, labels = cv2.connectedComponents(mask.view(np.uint8), connectivity=8, ltype=cv2.CV_32S)
        ys, xs = np.nonzero(mask)
        ys, xs = ys[::3], xs[::3]  # every third pixel is enough to measure a blob's explained fraction
        dh, dw = depth.shape[:2]
        z = depth[np.minimum((ys * dh) // h, dh - 1), np.minimum((xs * dw) // w, dw - 1)].astype(np.float64)
        R, t = T[:3, :3], T[:3, 3]
        fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
        X = np.stack([(xs - cx) * z / fx, (ys - cy) * z / fy, z], axis=0)
        P = R.T @ (X - t[:, None])  # the same points in the previous camera
        with np.errstate(divide="ignore", invalid="ignore"):
            u = np.rint(fx * P[0] / P[2] + cx)
            v = np.rint(fy * P[1] / P[2] + cy)
        ok = (z > 0) & np.isfinite(z) & (P[2] > 0) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
        prev = past
        diff = np.full(len(ys), 1e9)
        if ok.any():
            cur_c = img[ys[ok], xs[ok]].astype(np.int16)
            prev_c = prev[v[ok].astype(int), u[ok].astype(int)].astype(np.int16)
            diff[ok] = np.abs(cur_c - prev_c).sum(axis=1)
        lab = labels[ys, xs]
        explained = np.bincount(lab, weights=(diff < cfg.veto_diff), minlength=n)
        size = np.bincount(lab, minlength=n)
        drop = explained > cfg.veto_fraction * np.maximum(size, 1)
        drop[0] = False
        if not drop.any():
            return mask, 0
        out = mask & ~drop[labels]
        return out, int(size[drop].sum())

    def _remember(self, img: np.ndarray, grey: np.ndarray, depth: np.ndarray | None, depth_small: np.ndarray | None) -> None:
        self._prev_rgb = img
        self._prev_grey = grey
        self._prev_corners = None if getattr(self.cfg, "shared_motion", False) else self.motion.corners(grey)  # detected when needed
        self._prev_depth = depth
        self._prev_depth_small = depth_small

    def _depth_small(self, depth: np.ndarray, size: tuple[int, int]) -> np.ndarray:
        """Depth at the processing resolution (nearest), 0 where invalid."""
        d = np.asarray(resize_nearest(depth, size), np.float32)  # at an exact halving a strided view, copied once below
        out = np.empty(d.shape, np.float32)
        kernels.finite_or_zero(d, out)
        return out

    def _grow_in_depth(self, z: np.ndarray, seeds: np.ndarray, f: float = 1.0, support: np.ndarray | None = None, cut: np.ndarray | None = None) -> np.ndarray:
        """The depth-connected regions (no depth step above ``grow_abs_m + grow_rel * z``
        between 4-neighbours) holding seeds on at least ``grow_min_seeds`` of the image, except regions
        larger than ``grow_max_frac`` of the image (a floor or wall the seeds touch).

        :param cut: pixels taken out of the connectivity (surfaces the past frame confirms as
            static): a mover touching a table then no longer takes the table with it. The kept
            regions grow back by up to ``grow_restore_px`` into their uncut regions (a mover's
            parts that overlap its own past position).
        """
        cfg = self.cfg
        if cut is None or not cut.any():
            return self._regions(z, seeds, f, support)
        out = self._regions(z, seeds, f, support, cut)
        if cfg.grow_restore_px > 0 and out.any():
            r = cfg.grow_restore_px
            near = cv2.dilate(out.view(np.uint8), cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))).view(bool)
            out |= near & self._regions(z, seeds, f, support)
        return out

    def _labelled(self, z: np.ndarray, cut: np.ndarray | None) -> tuple[np.ndarray, int, np.ndarray]:
        """The continuity mask of ``z`` with the ``cut`` pixels' depth set to 0 (see
        :func:`.kernels.continuity`) and its 4-connected components ``(m, n, labels)``. The
        uncut labelling of a frame's depth serves every growing of the frame (the seeds' and
        the left trail's restore), so the latest one is kept (by identity: the frame's depth
        array is this detector's own and never changed in place)."""
        cached = self._uncut
        if cut is None and cached is not None and cached[0] is z:  # the same array: the same labelling
            return cached[1:]
        cfg = self.cfg
        zc = np.ascontiguousarray(z, np.float32)
        m = np.empty(z.shape, bool)
        kernels.continuity(zc, np.ascontiguousarray(cut) if cut is not None else np.zeros((0, 0), bool), float(cfg.grow_abs_m), float(cfg.grow_rel), m)
        n, labels = cv2.connectedComponents(m.view(np.uint8), connectivity=4, ltype=cv2.CV_32S)
        if cut is None:
            self._uncut = (z, m, n, labels)  # z is held: no other array can take its id
        return m, n, labels

    def _regions(self, z: np.ndarray, seeds: np.ndarray, f: float, support: np.ndarray | None, cut: np.ndarray | None = None) -> np.ndarray:
        """The seeded depth-connected regions of ``z`` (0 = no depth) with the ``cut`` pixels
        taken out, see :meth:`_grow_in_depth`."""
        cfg = self.cfg
        m, n, labels = self._labelled(z, cut)
        out = np.empty(z.shape, bool)
        supported = support is not None and cfg.grow_support > 0  # ViBe+ must see change on part of the region
        kept = kernels.seeded_regions(
            labels,
            n,
            np.ascontiguousarray(seeds),
            np.ascontiguousarray(support) if supported else np.zeros((0, 0), bool),
            max(2.0, cfg.grow_min_seeds * z.size),
            cfg.grow_max_frac * z.size,
            float(cfg.grow_support),
            out,
        )
        if cfg.grow_radius_m > 0 and kept:
            # no farther than grow_radius_m (3D, roughly) from the nearest seed: a region that
            # touches a table or the floor stops near the contact instead of taking all of it
            if cut is not None:
                z = np.where(cut, np.float32(0), z)
            dist, lab = cv2.distanceTransformWithLabels((~(seeds & m)).view(np.uint8), cv2.DIST_L2, 3, labelType=cv2.DIST_LABEL_PIXEL)
            sy, sx = np.nonzero(seeds & m)  # label i (1-based) is the i-th zero pixel in row-major order
            zs = np.concatenate([[0.0], z[sy, sx]]).astype(np.float32)[lab]
            lateral = dist * z / np.float32(f)
            out &= lateral * lateral + (z - zs) ** 2 <= cfg.grow_radius_m**2
        return out

    def _left_edges(self, z: np.ndarray, past_z: np.ndarray, K: np.ndarray, T: np.ndarray) -> np.ndarray:
        """Seeds where a surface left: the past frame's points moved into this frame with the
        rigid camera motion (``T``: past -> current) that this frame sees beyond all around
        (``change_window``, ``change_abs_m + change_rel * depth``) are gone; the pixels of this
        frame within ``left_px`` of where they land whose depth is theirs (within the same
        depth-growing tolerance) are the surface that left, now beside its trail. A mover sliding out of the
        view shows no leading edge, whose depth moves in; its trailing edge shows this.
        A static point hidden now by something nearer is not seen beyond; one seen past a
        depth edge under a slightly wrong pose is absorbed by the window.

        :return: the seed mask (processing size).
        """
        cfg = self.cfg
        R, t = T[:3, :3], T[:3, 3]
        cur = np.ascontiguousarray(z, np.float32)
        gone, _, _ = self._depth_change(past_z, cur, K, np.linalg.inv(T), confirm=False, window=self._left_window)  # the past frame's points "moved in" against this frame: left
        seeds = np.zeros(z.shape, bool)
        if not gone.any():
            return seeds
        v, u = np.divmod(np.flatnonzero(gone), z.shape[1])  # np.nonzero's pixels, in its order, at a tenth of its cost
        d = past_z[v, u].astype(np.float64)
        fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
        X = np.stack([(u - cx) * d / fx, (v - cy) * d / fy, d], 1) @ R.T + t
        h, w = z.shape
        ok = X[:, 2] > 1e-3
        uu = np.rint(fx * X[ok, 0] / X[ok, 2] + cx).astype(int)
        vv = np.rint(fy * X[ok, 1] / X[ok, 2] + cy).astype(int)
        zz = X[ok, 2].astype(np.float32)
        inside = (uu >= 0) & (uu < w) & (vv >= 0) & (vv < h)
        if not inside.any():
            return seeds
        uu, vv, zz = uu[inside], vv[inside], zz[inside]
        trail = np.zeros(z.shape, np.float32)
        trail[vv, uu] = zz
        # the seeds lie within left_px of the trail: the work is done on its bounding box grown by
        # left_px (the trail depths are positive and 0 around them, so the box's dilation is the
        # image's there, whatever the border; outside it nothing is near)
        r = cfg.left_px
        box = np.s_[max(int(vv.min()) - r, 0) : int(vv.max()) + r + 1, max(int(uu.min()) - r, 0) : int(uu.max()) + r + 1]
        trail, cur = trail[box], cur[box]
        near = cv2.dilate(trail, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1)))  # the depth that left, beside its trail
        seeds[box] = (near > 0) & (trail == 0) & (cur > 0) & (np.abs(cur - near) <= cfg.grow_abs_m + cfg.grow_rel * near)
        return seeds

    def _depth_change(
        self,
        z: np.ndarray,
        past_z: np.ndarray,
        K: np.ndarray,
        T: np.ndarray,
        img: np.ndarray | None = None,
        past_img: np.ndarray | None = None,
        confirm: bool = True,
        window: int | None = None,
    ) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
        """Per pixel, compare the current depth with a past frame through the rigid camera motion.

        Each pixel is moved with its depth into the past camera (``T``: past -> current) and
        its predicted depth there is compared with the depth that frame measured:

        * *moved in*: a static point can be hidden in the past only by something nearer, so
          where the past frame saw farther than the point everywhere in a small window
          (``change_window``, which absorbs depth edges under a slightly wrong pose) the point
          was not there: it moved in;
        * *confirmed*: the past frame measured the point where it is now (within
          ``static_abs_m + static_rel * depth``): a static surface, or a part of a mover that
          overlaps its own past position; also where the point falls outside the past
          frame's view (newly seen: no evidence of motion, and no seed can lie there);
        * *same colour* (with ``img`` and ``past_img``): the past frame shows the pixel's colour
          where it sees the point (L1 over RGB below ``veto_diff``), in the same pass.

        :param confirm: compute ``confirmed`` (else it is None).
        :param window: the window instead of ``change_window``.
        :return: the bool masks ``(moved_in, confirmed, same)``; ``same`` is None without images.
        """
        cfg = self.cfg
        R, t = T[:3, :3], T[:3, 3]
        past = np.ascontiguousarray(past_z, np.float32)
        zmin = self._window_min(past, window or cfg.change_window)
        colour = img is not None and past_img is not None
        unwanted, none = np.zeros((0, 0), bool), np.zeros((0, 0, 3), np.uint8)  # (0, 0): an output not computed; no colour test
        moved_in = np.empty(z.shape, bool)
        confirmed = np.empty(z.shape, bool) if confirm else unwanted
        same = np.empty(z.shape, bool) if colour else unwanted
        kernels.depth_change(
            np.ascontiguousarray(z, np.float32),
            past,
            zmin,
            np.ascontiguousarray(img) if colour else none,
            np.ascontiguousarray(past_img) if colour else none,
            np.asarray(K, np.float64),
            np.ascontiguousarray(R.T, np.float64),
            np.asarray(R.T @ t, np.float64),
            float(cfg.change_abs_m),
            float(cfg.change_rel),
            float(cfg.static_abs_m),
            float(cfg.static_rel),
            float(cfg.veto_diff),
            moved_in,
            confirmed,
            same,
        )
        return moved_in, (confirmed if confirm else None), (same if colour else None)

    def _window_min(self, z: np.ndarray, win: int) -> np.ndarray:
        """The minimum of the depth ``z`` over a ``win`` x ``win`` window, 1e4 where no depth is
        known (see :meth:`_depth_change`). A frame's is computed for the left test
        (:meth:`_left_edges`, the frame as the current one) and used again ``veto_gap`` frames
        later (the frame as the past one) where both take the same window, so those of the
        latest frames' depths are kept."""
        for zj, mj, wj in self._zmins:
            if zj is z and wj == win:  # the same array (held here: no other can take its id), the same window
                return mj
        far = np.empty(z.shape, np.float32)
        kernels.unknown_far(z, 1e4, far)  # no past depth: no minimum
        zmin = cv2.erode(far, cv2.getStructuringElement(cv2.MORPH_RECT, (win, win)), dst=far)  # in place: no fresh pages
        self._zmins.append((z, zmin, win))
        del self._zmins[: max(0, len(self._zmins) - self.cfg.veto_gap - 1)]
        return zmin

    def _noise_window(self, noise_scale: float) -> int:
        """The left test's depth window for this frame: ``change_window``, grown with the shared
        motion's noise scale (:attr:`semslam.motion.CameraMotion.noise_scale`) to the nearest odd size."""
        w = self.cfg.change_window
        if noise_scale <= 1.0:
            return w
        return max(w, int(round(w * noise_scale)) | 1)

    def _shared(self, motion: Any, sx: float) -> GlobalMotion | None:
        """The global motion from the pipeline's mask-blind motion (``shared_motion``): its
        tracks at this detector's resolution, its rigid motion, its verdict per track (off the
        camera motion: moving) and a homography fitted to the tracks on the motion on first use
        (:meth:`.GlobalMotion.homography`: most of ``lk_vibe_rgbd``'s frames need none). None when
        sharing is off or the motion is unknown for this frame (the detector tracks itself)."""
        if motion is None or not getattr(self.cfg, "shared_motion", False) or not motion.ok or len(motion.uv) < self.cfg.motion.min_tracks:
            return None
        f = sx / motion.scale
        a, b = motion.uv_prev * np.float32(f), motion.uv * np.float32(f)
        on = motion.state == 1
        if on.sum() < 4:
            return None
        ransac_px = self.cfg.motion.ransac_px

        def fit() -> np.ndarray | None:
            H, _ = cv2.findHomography(a[on], b[on], cv2.RANSAC, ransac_px, maxIters=200, confidence=0.99)
            return H if H is not None and np.all(np.isfinite(H)) else None

        T = np.linalg.inv(motion.T_prev_cur)  # previous camera -> current camera
        flow = np.linalg.norm(b - a, axis=1)
        return GlobalMotion(None, a, b, on, motion.state == -1, np.zeros(len(a), np.float32), float(np.median(flow[on])), len(a), (T[:3, :3], T[:3, 3]), fit)

    def _depth_at(self, pts: np.ndarray, sx: float) -> np.ndarray | None:
        d = self._prev_depth
        if d is None or pts is None or len(pts) == 0:
            return None
        h, w = d.shape[:2]
        xi = np.clip(np.rint(pts[:, 0] / sx).astype(int), 0, w - 1)
        yi = np.clip(np.rint(pts[:, 1] / sx).astype(int), 0, h - 1)
        z = d[yi, xi].astype(np.float32)
        z[~np.isfinite(z)] = 0
        return z

    def _maybe_rebase(self, img: np.ndarray, size: tuple[int, int]) -> tuple[str, np.ndarray | None]:
        """Move the model onto the current frame once the accumulated motion is large.

        :return: what was done ("", "shift" or "rewarp") and the frame warped onto the new
            model grid when it was computed on the way.
        """
        cfg = self.cfg
        A = self._A
        if max_corner_displacement(A, *size) <= cfg.rebase_px:
            return "", None
        w, h = size
        c = np.array([(w - 1) / 2.0, (h - 1) / 2.0, 1.0])
        m = A @ c
        s = np.rint(m[:2] / m[2] - c[:2]).astype(int)  # whole-pixel shift of the centre
        T = np.array([[1.0, 0.0, -s[0]], [0.0, 1.0, -s[1]], [0.0, 0.0, 1.0]])
        A2 = A @ T  # new model grid m' = m + s
        if max_corner_displacement(A2, *size) <= max(cfg.rewarp_px, 0.75):
            model_img = warp_into(img, A2, size)
            self.vibe.shift(int(s[0]), int(s[1]), model_img)
            self._A = A2
            return "shift", model_img
        idx, valid = gather_index(np.linalg.inv(A), size)
        self.vibe.remap(idx, valid, img)
        self._A = np.eye(3)
        return "rewarp", None

    # -- logging ----------------------------------------------------------------------------

    def _log(self, log_: Any, ms: float) -> None:
        base = f"detectors/{self.name}"
        last = self.last
        log_.scalar(f"{base}/ms", ms)
        gm: GlobalMotion | None = last.get("motion")
        if gm is not None:
            log_.scalar(f"{base}/inlier_ratio", gm.inlier_ratio)
            log_.scalar(f"{base}/median_flow_px", gm.median_flow / last.get("scale", 1.0) if gm.ok else 0.0)
            log_.scalar(f"{base}/n_tracks", float(len(gm.p0)))
            log_.scalar(f"{base}/compensated", 1.0 if last.get("status") == "compensated" else 0.0)
            log_.scalar(f"{base}/moving_tracks", float(gm.moving.sum()))
            log_.scalar(f"{base}/vetoed_px", float(last.get("vetoed", 0)))
            if len(gm.p0):
                for sel, name, colour in ((gm.inlier, "inliers", _GREEN), (~gm.inlier, "outliers", _RED)):
                    log_.points2d(f"{base}/tracks/{name}", gm.p1[sel], colors=colour, radii=1.0)
                    strips = np.stack([gm.p0[sel], gm.p1[sel]], axis=1)
                    log_.lines2d(f"{base}/tracks/{name}_flow", strips, colors=colour, radii=0.5)
        if last.get("prev_img") is not None and gm is not None and gm.ok and gm.homography() is not None:
            prev = last["prev_img"]
            h, w = prev.shape[:2]
            log_.image(f"{base}/prev_compensated", partial(cv2.warpPerspective, prev, gm.H, (w, h)))  # warped where it is encoded
        res: ViBeResult | None = last.get("vibe")
        if res is not None:
            log_.mask(f"{base}/foreground", res.foreground)
            log_.mask(f"{base}/segmentation", res.segmentation)
            log_.mask(f"{base}/updating", res.updating, label="not updated", color=(255, 200, 40))
        if last.get("depth_new") is not None:
            log_.mask(f"{base}/depth_moved_in", last["depth_new"], label="moved in", color=(255, 120, 40))
        # the final mask is the detector's result: the pipeline logs it every frame, at the
        # input size (world/camera/image/dynamic/lk_vibe)


class LKViBeRGBDDetector(LKViBeDetector):
    """``lk_vibe`` with the project's RGB-D extensions: the global motion fitted on the far
    tracks and checked for parallax against the rigid (PnP) camera motion, foreground blobs
    that the rigid motion explains vetoed, and the mask grown over the depth-connected
    regions around the moving evidence (depth that moved in, moving tracks), with surfaces a
    past frame confirms cut out.

    Its camera pose is never the odometry's (no feedback from its masks): in the pipeline it
    takes the mask-blind motion of :mod:`semslam.motion` (``ctx.motion``: the same tracks and
    rigid motion the mask guard checks masks against, ``shared_motion``); without one (the
    guard off, a frame whose motion is unknown) the PnP chain of :class:`MotionEstimator` on
    its own tracks and the previous frames' depth."""

    name = "lk_vibe_rgbd"
    Config = LKViBeRGBDConfig


class PlainViBeDetector:
    """Plain ViBe on the raw frames, without motion compensation (a baseline)."""

    name = "vibe"
    Config = PlainViBeConfig

    def __init__(self, options: dict[str, Any] | None = None) -> None:
        self.cfg: PlainViBeConfig = validate_options(self.Config, options or {}, self.name)
        self.vibe = ViBe(self.cfg.vibe, seed=self.cfg.seed)

    def detect(self, rgb: np.ndarray) -> np.ndarray:
        img = _downscale(rgb, _processing_size(rgb.shape[:2], self.cfg.process_scale))
        return resize_nearest(self.vibe.apply(img).segmentation, rgb.shape[1::-1])

    @hookimpl
    def semslam_detect_dynamic(self, frame: Frame, ctx: Any) -> DynamicMask:
        return DynamicMask(self.name, self.detect(frame.rgb))


class _OpenCVSubtractor:
    name = ""
    Config: type = MOG2Config

    def __init__(self, options: dict[str, Any] | None = None) -> None:
        self.cfg = validate_options(self.Config, options or {}, self.name)
        self.sub = self._create()

    def _create(self) -> Any:  # pragma: no cover - overridden
        raise NotImplementedError

    def detect(self, rgb: np.ndarray) -> np.ndarray:
        img = _downscale(rgb, _processing_size(rgb.shape[:2], self.cfg.process_scale))
        fg = self.sub.apply(img, learningRate=self.cfg.learning_rate)
        return resize_nearest(fg > 200, rgb.shape[1::-1])  # 255 = foreground, 127 = shadow

    @hookimpl
    def semslam_detect_dynamic(self, frame: Frame, ctx: Any) -> DynamicMask:
        return DynamicMask(self.name, self.detect(frame.rgb))


class MOG2Detector(_OpenCVSubtractor):
    """OpenCV MOG2 background subtraction on the raw frames (a static-camera baseline)."""

    name = "mog2"
    Config = MOG2Config

    def _create(self) -> Any:
        c = self.cfg
        return cv2.createBackgroundSubtractorMOG2(history=c.history, varThreshold=c.var_threshold, detectShadows=c.detect_shadows)


class KNNDetector(_OpenCVSubtractor):
    """OpenCV KNN background subtraction on the raw frames (a static-camera baseline)."""

    name = "knn"
    Config = KNNConfig

    def _create(self) -> Any:
        c = self.cfg
        return cv2.createBackgroundSubtractorKNN(history=c.history, dist2Threshold=c.dist2_threshold, detectShadows=c.detect_shadows)
