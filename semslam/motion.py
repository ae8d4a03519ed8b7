"""The camera's motion between consecutive frames, estimated without any dynamic mask.

:class:`MotionTracker` follows corners from frame to frame with pyramidal Lucas-Kanade
(forward-backward checked), lifts them with both frames' depth and fits the rigid camera
motion by RANSAC over 3-point Kabsch hypotheses. No detector's mask takes part, so the
estimate cannot be steered by a bad mask: the mask guard (:mod:`semslam.guard`) checks
every mask against it, and detectors that need a camera pose (``depth_check``) take it
from here instead of from the masked odometry.

Tracks live across frames and keep a history: their positions over the last ``baseline``
frames, how many frames in a row each one agreed with the camera motion (``static_age``)
and when it last disagreed. A track is on the camera motion when it agrees with both the
frame-to-frame motion and the motion since the oldest of those positions (a mover drifting
by a fraction of a pixel per frame is caught over five). RANSAC weighs hypotheses by that
history, so once a mover is known to move its tracks no longer vote for the camera's motion
even when it fills most of the view.

Conventions: ``T_prev_cur`` maps points of the current camera frame into the previous
camera frame (``X_prev = T_prev_cur @ X_cur``); ``pose`` is the chained camera-to-world
pose of the current frame, started at the run's start pose.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from semslam.geometry import resize_nearest
from semslam.types import Intrinsics


@dataclass
class MotionOptions:
    """How the mask-blind motion is estimated (the ``guard`` section of the run config holds these)."""

    scale: float = 0.5  # work at this fraction of the input size
    max_tracks: int = 300  # tracks kept per frame
    min_distance_px: int = 7  # new corners at least this far from each other and from live tracks (processing px)
    win_size: int = 11  # LK window (processing px)
    max_level: int = 2  # LK pyramid levels above the base (2: up to ~20 processing px per frame)
    fb_max_px: float = 1.0  # forward-backward check (processing px)
    inlier_px: float = 1.0  # reprojection tolerance of a track under the frame-to-frame camera motion (processing px) ...
    inlier_drift_m: float = 0.0  # ... plus the shift this error of the motion's translation gives a point at its depth (the tracks' verdict only; the fit uses inlier_px)
    baseline: int = 5  # tracks are also tested against the motion over up to this many frames (a slow mover's drift adds up faster than the camera's error)
    baseline_px: float = 1.5  # ... within this reprojection error (processing px) ...
    baseline_drift_m: float = 0.0  # ... plus the shift that this much drift of the chained motion per frame gives a point at its depth (near surfaces show the chain's error most)
    inlier_abs_m: float = 0.03  # ... and 3D tolerance where both frames have depth: abs + rel * depth
    inlier_rel: float = 0.03
    iterations: int = 100  # RANSAC hypotheses (scored preemptively: all on 64 tracks, the best 8 on all)
    min_inliers: int = 12  # fewer supporting tracks: the motion is unknown for this frame
    depth_min: float = 0.1
    depth_max: float = 8.0
    history_cap: int = 10  # a track's static history counts for at most this many frames in the vote
    aperture: bool = False  # a track is shown off the camera motion only by its error along what its LK window pins down (a stripe or a blurred edge weighs the error along it by the window's weaker gradient); off along a stripe alone, its verdict is unknown (0); the motion and the tracks' history are the same either way
    noise_ref_px: float = 0.0  # the verdicts' tolerances (inlier_px, baseline_px) grow with the fit's measured noise beyond this (processing px): a track off the motion only by the plain ones is shown unknown (0); the motion and the tracks' history are the same either way (0: off)
    noise_frames: int = 5  # ... the noise: the median over this many frames of each fit's median reprojection error on its inliers
    seed: int = 0


@dataclass
class CameraMotion:
    """One frame's mask-blind motion estimate and the tracks behind it (processing resolution).

    ``uv`` are the tracks' positions in the current frame and ``uv_prev`` in the previous one;
    ``state`` per track: 1 on the camera motion, -1 off it (moving), 0 unknown (no depth, or
    no motion). ``ok`` is False when the motion could not be estimated (first frame, too few
    tracks); ``T_prev_cur`` is then the constant-velocity guess.
    """

    index: int
    ok: bool
    T_prev_cur: np.ndarray
    pose: np.ndarray
    uv: np.ndarray
    uv_prev: np.ndarray
    state: np.ndarray
    static_age: np.ndarray
    moved_recently: np.ndarray
    inliers: int = 0
    scale: float = 0.5
    info: dict = field(default_factory=dict)
    ids: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))  # each track's id, kept while it lives (the guard's look-ahead follows tracks by it)
    new_uv: np.ndarray = field(default_factory=lambda: np.zeros((0, 2), np.float32))  # tracks started on this frame (followed from the next one on) ...
    new_ids: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))  # ... and their ids
    noise_scale: float = 1.0  # the factor of this frame's verdict tolerances (MotionOptions.noise_ref_px; 1: the plain ones); a detector may widen its own tolerances by it
    image: np.ndarray | None = field(default=None, repr=False)  # the frame's colour at the processing size (INTER_AREA, read-only): a detector at that size needs no resize of its own

    @property
    def tracked(self) -> int:
        return int(len(self.uv))


def kabsch(P: np.ndarray, Q: np.ndarray, w: np.ndarray | None = None) -> np.ndarray:
    """The rigid transform T (4x4) minimising sum w |P - T Q|^2 (P, Q: (N, 3))."""
    if w is None:
        w = np.ones(len(P))
    w = w / w.sum()
    cp, cq = w @ P, w @ Q
    H = ((Q - cq) * w[:, None]).T @ (P - cp)
    U, _, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(Vt.T @ U.T))
    D = np.diag([1.0, 1.0, d])
    R = Vt.T @ D @ U.T
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = cp - R @ cq
    return T


def _kabsch_batch(P: np.ndarray, Q: np.ndarray) -> np.ndarray:
    """Kabsch for a batch of minimal samples: P, Q (B, 3, 3) -> (B, 4, 4), P ~ T Q.

    Worked on with the batch as the last axis (``[point, coordinate, sample]``, ``[row, column, sample]``): numpy's
    operations on (B, 3, 3) arrays would run their inner loops 3 values at a time. Every sum is formed as
    ``mean`` and ``einsum`` form it on the (B, 3, 3) arrays (the means as ``(a + b + c) / 3``, the 3x3 products
    term by term, added left to right), so every value is the same to the bit; SVD and determinant are LAPACK's as before."""
    Ps, Qs = P.transpose(1, 2, 0), Q.transpose(1, 2, 0)  # [n, i]: coordinate i of sample point n
    cp, cq = (Ps[0] + Ps[1] + Ps[2]) / 3, (Qs[0] + Qs[1] + Qs[2]) / 3
    Pc, Qc = Ps - cp, Qs - cq
    H = Qc[0, :, None] * Pc[0, None] + Qc[1, :, None] * Pc[1, None] + Qc[2, :, None] * Pc[2, None]  # [i, j]: sum_n Qc[n, i] Pc[n, j]
    U, _, Vt = np.linalg.svd(H.transpose(2, 0, 1))
    Vs, Us = Vt.transpose(1, 2, 0), U.transpose(2, 1, 0)  # Vs[j, i] = Vt[:, j, i], Us[j, k] = U[:, k, j]
    head = Vs[0, :, None] * Us[0, None] + Vs[1, :, None] * Us[1, None]  # the first two terms of V U^T
    d = np.sign(np.linalg.det((head + Vs[2, :, None] * Us[2, None]).transpose(2, 0, 1)))
    R = head + (Vs[2] * d)[:, None] * Us[2, None]  # [i, k]: V diag(1, 1, d) U^T
    T = np.tile(np.eye(4), (len(P), 1, 1))
    T[:, :3, :3] = R.transpose(2, 0, 1)
    T[:, :3, 3] = (cp - (R[:, 0] * cq[0] + R[:, 1] * cq[1] + R[:, 2] * cq[2])).T
    return T


def lift(uv: np.ndarray, depth: np.ndarray, K: Intrinsics, dmin: float, dmax: float) -> tuple[np.ndarray, np.ndarray]:
    """3D points (N, 3) of pixel positions ``uv`` on ``depth`` (nearest pixel) and whether each is valid."""
    h, w = depth.shape
    # np.minimum/np.maximum clip the integer indices exactly as np.clip does, without its Python-level overhead (lift runs on every frame's tracks)
    ui = np.minimum(np.maximum(np.rint(uv[:, 0]).astype(int), 0), w - 1)
    vi = np.minimum(np.maximum(np.rint(uv[:, 1]).astype(int), 0), h - 1)
    z = depth[vi, ui].astype(np.float64)
    ok = np.isfinite(z) & (z > dmin) & (z < dmax)
    z = np.where(ok, z, 1.0)
    X = np.empty((len(z), 3))
    X[:, 0] = (uv[:, 0] - K.cx) * z / K.fx
    X[:, 1] = (uv[:, 1] - K.cy) * z / K.fy
    X[:, 2] = z
    return X, ok


def _depth_tolerance(px: float, K: Intrinsics, drift_m: float, z: np.ndarray) -> float | np.ndarray:
    """A reprojection tolerance of ``px`` pixels plus the shift that ``drift_m`` of error in the
    camera's translation gives a point at depth ``z`` (``px`` alone when ``drift_m`` is 0)."""
    return px + K.fx * drift_m / np.maximum(z, 1e-3) if drift_m > 0 else px


def project(Y: np.ndarray, K: Intrinsics, z_min: float = 1e-3) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pixel positions ``u, v`` of camera-frame points ``Y`` (``(..., 3)``) and whether each lies
    in front of the camera (``z > z_min``; the others are projected as if at ``z_min``)."""
    z = Y[..., 2]
    front = z > z_min
    zs = np.where(front, z, z_min)
    return K.fx * Y[..., 0] / zs + K.cx, K.fy * Y[..., 1] / zs + K.cy, front


def seen_through(depth: np.ndarray, K: Intrinsics, T_old_cur: np.ndarray, old_depth: np.ndarray, abs_m: float, rel: float, z_min: float = 1e-3) -> tuple[np.ndarray, np.ndarray]:
    """Each pixel's depth of this frame moved into an earlier one (``T_old_cur``: this camera's
    points into that camera's frame) and looked up in its depth ``old_depth`` (same size and
    intrinsics ``K``; nearest pixel). Returns ``known``: that frame saw the place (a reading not
    nearer than ``z - abs_m - rel * z``, which would hide it), and ``moved``: it saw through it (a
    reading beyond ``z + abs_m + rel * z``: what stands there now was elsewhere then)."""
    h, w = depth.shape
    v, u = np.mgrid[0:h, 0:w]
    X, has = lift(np.stack([u.ravel(), v.ravel()], 1).astype(np.float64), depth, K, 0.0, np.inf)
    Y = X @ T_old_cur[:3, :3].T + T_old_cur[:3, 3]
    uo, vo, front = project(Y, K, z_min)
    uo, vo = np.rint(uo), np.rint(vo)
    ok = has & front & (uo >= 0) & (vo >= 0) & (uo < w) & (vo < h)
    d = np.zeros(len(X), np.float64)
    d[ok] = old_depth[vo[ok].astype(int), uo[ok].astype(int)]
    z = Y[:, 2]
    tol = abs_m + rel * z
    ok &= (d > 0) & (d > z - tol)
    return ok.reshape(h, w), (ok & (d > z + tol)).reshape(h, w)


def _small_depth(depth: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """``depth`` at ``size`` (nearest pixel, a float32 copy; ``depth`` itself at its own size)."""
    if (depth.shape[1], depth.shape[0]) == size:
        return depth
    return np.ascontiguousarray(resize_nearest(depth, size), dtype=np.float32)


def _lk_status(st: np.ndarray, pts: np.ndarray, win: int, size: tuple[int, int]) -> np.ndarray:
    """Which tracks ``calcOpticalFlowPyrLK`` with its default flags reports found, from a call with
    ``OPTFLOW_LK_GET_MIN_EIGENVALS`` (status ``st``, final positions ``pts`` (N, 2), window ``win``, image
    ``size``). The flag changes only the error output: the tracks are the same, but the default error (the
    window's mean difference at the final position, costly) also drops each track whose window's top-left
    corner, ``floor(pts - (win - 1) / 2)`` in float32, lies left of / above ``-win`` or at / past the image's
    width / height there. The same test drops them here."""
    c = np.floor(pts - np.float32((win - 1) * 0.5))
    return (st.ravel() == 1) & (c[:, 0] >= -win) & (c[:, 0] < size[0]) & (c[:, 1] >= -win) & (c[:, 1] < size[1])


def aperture_weights(grey: np.ndarray, uv: np.ndarray, win: int) -> np.ndarray:
    """Per track the quadratic form ``(a, b, c)`` that measures its error ``(du, dv)`` as
    ``a du^2 + 2 b du dv + c dv^2``: LK's normal matrix over the track's ``win`` x ``win``
    window (the sums of the image gradients' products) divided by its larger eigenvalue.

    A corner (two strong gradient directions) measures the plain squared distance; a point on a
    stripe or a blurred edge, whose position along the stripe its window does not pin down (the
    aperture problem: LK's error there is unbounded), measures that component only in the ratio of
    the two eigenvalues. A track sliding along a stripe is then not taken for a mover, a mover
    that crosses its stripes still is. Zero texture gives the plain distance.
    """
    h, w = grey.shape
    r = win // 2
    offs = np.arange(-r - 1, r + 2)  # the window and the one pixel around it the gradients need
    ys = np.clip(np.rint(uv[:, 1]).astype(np.intp)[:, None] + offs, 0, h - 1)
    xs = np.clip(np.rint(uv[:, 0]).astype(np.intp)[:, None] + offs, 0, w - 1)
    P = grey[ys[:, :, None], xs[:, None, :]].astype(np.float32)  # (N, win + 2, win + 2)
    dx = P[:, :, 2:] - P[:, :, :-2]  # 3 x 3 Sobel in each window, one axis at a time
    gx = dx[:, :-2] + 2 * dx[:, 1:-1] + dx[:, 2:]
    dy = P[:, 2:, :] - P[:, :-2, :]
    gy = dy[:, :, :-2] + 2 * dy[:, :, 1:-1] + dy[:, :, 2:]
    out = np.stack([(gx * gx).sum((1, 2)), (gx * gy).sum((1, 2)), (gy * gy).sum((1, 2))], 1)
    a, b, c = out[:, 0], out[:, 1], out[:, 2]
    half = 0.5 * (a + c)
    lmax = half + np.sqrt(np.maximum(half * half - (a * c - b * b), 0.0))
    flat = lmax <= 1e-6
    out /= np.where(flat, 1.0, lmax)[:, None]
    out[flat] = (1.0, 0.0, 1.0)
    return out


def _error2(du: np.ndarray, dv: np.ndarray, aperture: np.ndarray | None) -> np.ndarray:
    """A track's squared image error: plain, or by its error form (:func:`aperture_weights`)."""
    if aperture is None:
        return du**2 + dv**2
    a, b, c = aperture[:, 0], aperture[:, 1], aperture[:, 2]
    return a * du * du + 2 * b * du * dv + c * dv * dv


def _median(a: np.ndarray) -> float:
    """``np.median`` of a non-empty 1-D float array, bit for bit, without its generic machinery: the middle
    element of the sorted values or the mean (sum, then halved) of the middle two; nan where any value is nan."""
    s = np.sort(a)  # nans sort last
    n = len(s)
    if np.isnan(s[-1]):
        return np.nan
    return s[n // 2] if n % 2 else (s[n // 2 - 1] + s[n // 2]) / 2


class MotionTracker:
    """Frame-to-frame camera motion from persistent LK tracks and depth, blind to every mask."""

    def __init__(self, options: MotionOptions | None = None) -> None:
        self.opt = options or MotionOptions()
        self._rng = np.random.default_rng(self.opt.seed)
        self._next_id = 0  # track ids are never reused, not even after a reset
        self.reset()

    def reset(self, pose: np.ndarray | None = None) -> None:
        self._grey = None
        self._depth = None
        self._uv = np.zeros((0, 2), np.float32)
        self._age = np.zeros(0, np.int32)  # frames in a row on the camera motion
        self._moved = np.zeros(0, np.int32)  # frames since the track was last off the camera motion (large: never)
        self._hist = np.zeros((0, max(1, self.opt.baseline), 2), np.float32)  # [:, k]: the track k + 1 frames back (nan: not tracked then)
        self._ids = np.zeros(0, np.int64)
        self._past: list[tuple[np.ndarray | None, np.ndarray]] = []  # [k]: (depth, pose) k + 1 frames back
        self._noise: list[float] = []  # the latest fits' median reprojection errors on their inliers, newest first (noise_ref_px)
        self._velocity = np.eye(4)
        self.pose = None if pose is None else np.array(pose, float)
        self.size = None
        self.K = None

    # -- the estimate ---------------------------------------------------------------------------

    def track(self, index: int, rgb: np.ndarray, depth: np.ndarray | None, intrinsics: Intrinsics, start_pose: np.ndarray) -> CameraMotion:
        """Follow the tracks into this frame and estimate the camera motion since the previous one."""
        o = self.opt
        h, w = rgb.shape[:2]
        size = (max(8, int(round(w * o.scale))), max(8, int(round(h * o.scale))))
        if self.size != size or self.K is None:
            if self.size is not None:  # the frame size changed: the tracks start again, the pose goes on
                pose = self.pose
                self.reset(pose)
            self.size = size
            self.K = intrinsics.scaled(*size)
        small = cv2.resize(rgb, size, interpolation=cv2.INTER_AREA)
        small.flags.writeable = False
        grey = cv2.cvtColor(small, cv2.COLOR_RGB2GRAY)
        dsmall = _small_depth(depth, size) if depth is not None else None
        if self.pose is None:
            self.pose = np.array(start_pose, float)
        n0 = len(self._uv)
        uv_prev = self._uv
        info: dict = {}
        T = self._velocity.copy()
        ok = False
        state = np.zeros(0, np.int8)
        if self._grey is not None and n0:
            # the error output is the cheap minimum eigenvalue (unused): the tracks are the same, and _lk_status gives the status the default error would
            lk = {"winSize": (o.win_size, o.win_size), "maxLevel": o.max_level, "flags": cv2.OPTFLOW_LK_GET_MIN_EIGENVALS}
            p1, st, _ = cv2.calcOpticalFlowPyrLK(self._grey, grey, uv_prev.reshape(-1, 1, 2), None, **lk)
            p0r, st2, _ = cv2.calcOpticalFlowPyrLK(grey, self._grey, p1, None, **lk)
            p1, p0r = p1.reshape(-1, 2), p0r.reshape(-1, 2)
            fb = np.linalg.norm(p0r - uv_prev, axis=1)
            keep = _lk_status(st, p1, o.win_size, size) & _lk_status(st2, p0r, o.win_size, size) & (fb < o.fb_max_px)
            keep &= (p1[:, 0] >= 0) & (p1[:, 1] >= 0) & (p1[:, 0] <= size[0] - 1) & (p1[:, 1] <= size[1] - 1)
            uv_prev, uv, age, moved, hist, ids = uv_prev[keep], p1[keep], self._age[keep], self._moved[keep], self._hist[keep], self._ids[keep]
            state = np.zeros(len(uv), np.int8)
            if dsmall is not None and self._depth is not None and len(uv) >= o.min_inliers:
                T, state, ok, info = self._fit(uv_prev, uv, self._depth, dsmall, age, moved, grey if o.aperture else None)
            along = info.pop("along", np.zeros(len(uv), bool))
            noisy = info.pop("noisy", None)  # off the frame-to-frame motion by the plain tolerance only
            if ok and o.baseline > 1:
                far = self._baseline_outliers(uv, hist, dsmall, self.pose @ T)
                c = np.flatnonzero(far & (state == 1)) if o.aperture else ()
                if len(c):  # the aperture form, for the tracks the plain test takes off the motion
                    along[c[~self._baseline_outliers(uv[c], hist[c], dsmall, self.pose @ T, aperture_weights(grey, uv[c], o.win_size))]] = True
                if noisy is not None:  # the noise's tolerance over the baseline too: off by the plain one only is noise there
                    c = np.flatnonzero(far | noisy)
                    far_noisy = np.zeros(len(uv), bool)
                    far_noisy[c] = self._baseline_outliers(uv[c], hist[c], dsmall, self.pose @ T, None, info["noise_scale"])
                    noisy = (noisy | (far & (state == 1))) & ~far_noisy
                info["baseline_outliers"] = int((far & (state == 1)).sum())
                state[far & (state == 1)] = -1
            age = np.where(state == 1, age + 1, np.where(state == -1, 0, age))
            moved = np.where(state == -1, 0, moved + 1)
            # the tracks' history (their votes in the next fits) keeps the plain verdict, so the motion
            # is the same with the aperture form or the noise's tolerances or without; the verdict shown
            # is unknown for a track off the motion only along its stripe, or only by the plain tolerances
            if along.any():
                info["along_stripe"] = int(along.sum())
                state = np.where(along, np.int8(0), state)
            if noisy is not None:
                noisy &= state == -1
                info["noise_unknown"] = int(noisy.sum())
                state = np.where(noisy, np.int8(0), state)
        else:
            uv = np.zeros((0, 2), np.float32)
            uv_prev = uv
            age = np.zeros(0, np.int32)
            moved = np.zeros(0, np.int32)
            hist = np.zeros((0, max(1, o.baseline), 2), np.float32)
            ids = np.zeros(0, np.int64)
        if ok:
            self._velocity = T
        else:
            T = self._velocity.copy()  # the constant-velocity guess
        if self._grey is not None:
            self._past = [(self._depth, self.pose.copy()), *self._past][: max(1, o.baseline)]
            hist = np.concatenate([uv_prev.reshape(-1, 1, 2).astype(np.float32), hist[:, :-1]], axis=1) if len(uv) else hist
        self.pose = self.pose @ T  # world <- prev <- cur
        motion = CameraMotion(
            index, ok, T, self.pose.copy(), uv.astype(np.float32), uv_prev.astype(np.float32), state, age.astype(np.int32), moved.astype(np.int32), int((state == 1).sum()), o.scale, info, ids
        )
        motion.noise_scale = info.get("noise_scale", 1.0)  # set by a fit that found the motion, with the noisy tracks
        # top up the tracks for the next frame, away from the live ones
        self._uv, self._age, self._moved, self._hist, self._ids = self._top_up(grey, uv.astype(np.float32), age.astype(np.int32), moved.astype(np.int32), hist, ids)
        motion.new_uv, motion.new_ids = self._uv[len(uv) :].copy(), self._ids[len(uv) :].copy()
        motion.image = small
        self._grey, self._depth = grey, dsmall
        return motion

    def _fit(self, uv0, uv1, d0, d1, age, moved, grey=None):
        """The frame-to-frame motion and the tracks' verdicts; with ``grey`` (this image) ``info["along"]``
        marks the tracks off the motion along their stripe alone (:func:`aperture_weights`)."""
        o, K = self.opt, self.K
        X0, ok0 = lift(uv0, d0, K, o.depth_min, o.depth_max)
        X1, ok1 = lift(uv1, d1, K, o.depth_min, o.depth_max)
        both = ok0 & ok1
        idx = np.flatnonzero(both)
        state = np.zeros(len(uv0), np.int8)
        if len(idx) < o.min_inliers:
            return self._velocity.copy(), state, False, {"reason": "few tracks with depth", "with_depth": int(len(idx))}
        # a track's vote: its static history counts, a recent move discounts it
        wts = (1.0 + np.minimum(age, o.history_cap) * 0.5) * np.where(moved < 30, 0.25, 1.0)
        B = o.iterations
        samples = idx[self._rng.integers(0, len(idx), (2 * B, 3))]
        distinct = (samples[:, 0] != samples[:, 1]) & (samples[:, 0] != samples[:, 2]) & (samples[:, 1] != samples[:, 2])
        samples = samples[distinct][:B]
        Ts = _kabsch_batch(X0[samples], X1[samples])
        Ts = np.concatenate([Ts, self._velocity[None]], axis=0)  # the motion model is a hypothesis too
        # preemptive scoring: every hypothesis on a subset of the tracks, the best few on all of them
        sub = np.sort(self._rng.choice(len(uv0), min(len(uv0), 64), replace=False))
        inl_sub = self._inliers_batch(Ts, X0[sub], X1[sub], ok0[sub], ok1[sub], uv1[sub])
        top = np.argsort(-(inl_sub * wts[sub][None, :]).sum(1), kind="stable")[:8]
        inl = self._inliers_batch(Ts[top], X0, X1, ok0, ok1, uv1)
        score = (inl * wts[None, :]).sum(1)
        best = int(np.argmax(score))
        mask = inl[best]
        T = Ts[top[best]]
        settled = moved >= 30  # not off the camera motion in the last 30 frames
        for _ in range(2):  # refine on the inliers with depth in both frames (the settled ones where there are enough)
            m = mask & both
            if (m & settled).sum() >= o.min_inliers:
                m &= settled
            if m.sum() < 3:
                break
            T = kabsch(X0[m], X1[m], wts[m])
            mask = self._inliers_batch(T[None], X0, X1, ok0, ok1, uv1)[0]
        # the 3D fit weighs depth noise as much as image error: finish on the reprojection error
        # of the previous frame's points in this image (tracks are precise to a fraction of a pixel)
        m = mask & ok0
        if (m & settled).sum() >= o.min_inliers:
            m &= settled
        if m.sum() >= 6:
            T1 = self._refine_pnp(T, X0[m], uv1[m])
            # once more on the tracks this fit explains best (the residuals of a slow mover's tracks stand out now)
            e = self._reprojection_error(T1, X0, uv1)
            tight = m & (e < _median(e[m]) * 2.0 + 0.05)
            if tight.sum() >= 6:
                T1 = self._refine_pnp(T1, X0[tight], uv1[tight])
            T = T1
            mask = self._inliers_batch(T[None], X0, X1, ok0, ok1, uv1)[0]
        if o.inlier_drift_m > 0:  # the tracks' verdict allows for the fit's own error, larger on near points
            mask = self._inliers_batch(T[None], X0, X1, ok0, ok1, uv1, o.inlier_drift_m)[0]
        n_in = int((mask & both).sum())
        if n_in < o.min_inliers:
            return self._velocity.copy(), state, False, {"reason": "no consensus", "inliers": n_in}
        noise_scale = self._noise_scale(T, X0, uv1, mask & ok0) if o.noise_ref_px > 0 else 1.0
        tested = ok0  # a track with past depth is judged by reprojection (and 3D where the current depth is known)
        state[tested & mask] = 1
        state[tested & ~mask] = -1
        info = {"with_depth": int(len(idx)), "inliers": int(mask.sum())}
        if noise_scale > 1.0:  # off by the plain tolerance, on by the noise's
            info["noise_scale"] = noise_scale
            info["noisy"] = tested & ~mask & self._inliers_batch(T[None], X0, X1, ok0, ok1, uv1, o.inlier_drift_m, None, noise_scale)[0]
        c = np.flatnonzero(tested & ~mask) if grey is not None else ()
        if len(c):  # off along a stripe alone: on the motion by what its texture pins down
            along = np.zeros(len(uv0), bool)
            along[c[self._inliers_batch(T[None], X0[c], X1[c], ok0[c], ok1[c], uv1[c], o.inlier_drift_m, aperture_weights(grey, uv1[c], o.win_size))[0]]] = True
            info["along"] = along
        return T, state, True, info

    def _noise_scale(self, T: np.ndarray, X0: np.ndarray, uv1: np.ndarray, inliers: np.ndarray) -> float:
        """The factor of the verdicts' tolerances for this frame (``noise_ref_px``): the median
        reprojection error of the fit's inliers, its median over the last ``noise_frames`` fits,
        over ``noise_ref_px``, and never below 1. The error grows with the camera's speed on a
        sensor whose colour and depth do not quite agree (7-Scenes at 0.6° a frame: about twice
        its error at 0.3°), not on one whose do (the synthetic rooms): tolerances chosen at one
        speed would take the whole clutter of a room off the motion at another."""
        if inliers.sum() >= 6:
            self._noise = [_median(self._reprojection_error(T, X0[inliers], uv1[inliers])), *self._noise][: max(1, self.opt.noise_frames)]
        if not self._noise:
            return 1.0
        return max(1.0, float(np.median(self._noise)) / self.opt.noise_ref_px)

    def _reprojection_error(self, T: np.ndarray, X0: np.ndarray, uv1: np.ndarray) -> np.ndarray:
        """Each previous point's distance (processing px) from its track under T_prev_cur ``T``."""
        Tinv = np.linalg.inv(T)
        u, v, _ = project(X0 @ Tinv[:3, :3].T + Tinv[:3, 3], self.K)
        return np.hypot(u - uv1[:, 0], v - uv1[:, 1])

    def _refine_pnp(self, T: np.ndarray, X0: np.ndarray, uv1: np.ndarray) -> np.ndarray:
        """T_prev_cur refined by Levenberg-Marquardt on the reprojection error of ``X0`` (previous
        camera) at ``uv1`` (this image), started at ``T``; ``T`` itself when the refinement fails."""
        Tcp = np.linalg.inv(T)  # current <- previous, what solvePnP estimates
        rvec, _ = cv2.Rodrigues(Tcp[:3, :3])
        tvec = Tcp[:3, 3].reshape(3, 1).copy()
        try:
            rvec, tvec = cv2.solvePnPRefineLM(X0.astype(np.float64), uv1.astype(np.float64), self.K.K, None, rvec, tvec)
        except cv2.error:
            return T
        out = np.eye(4)
        out[:3, :3] = cv2.Rodrigues(rvec)[0]
        out[:3, 3] = tvec.ravel()
        if not np.all(np.isfinite(out)):
            return T
        return np.linalg.inv(out)

    def _inliers_batch(self, Ts, X0, X1, ok0, ok1, uv1, drift: float = 0.0, aperture: np.ndarray | None = None, scale: float = 1.0):
        """(B, N) bool: tracks consistent with each hypothesis T_prev_cur (``drift``: the
        tolerance grows by the shift that this error of the motion's translation gives a point
        at its depth; ``aperture``: the tracks' error forms, :func:`aperture_weights`, else the
        plain distance; ``scale``: the reprojection tolerance times this)."""
        o, K = self.opt, self.K
        # previous points in the current camera: R^T (X0 - t), as one batched product. X0 - t (float64, rounded to float32) is written
        # coordinate-major, from coordinate-major copies, through a transposed view: broadcasting over a trailing axis of 3 would run
        # numpy's inner loops 3 values at a time (the same values either way)
        D = np.empty((len(Ts), len(X0), 3), np.float32)
        np.subtract(np.ascontiguousarray(X0.T)[:, None, :], np.ascontiguousarray(Ts[:, :3, 3].T)[:, :, None], out=D.transpose(2, 0, 1))
        Xp = np.matmul(D, Ts[:, :3, :3].astype(np.float32))
        u, v, front = project(Xp, K)
        e2 = _error2(u - uv1[:, 0], v - uv1[:, 1], aperture)
        tol_px = _depth_tolerance(o.inlier_px * scale, K, drift, Xp[..., 2])
        good = (e2 < tol_px**2) & front & ok0
        # the squared 3D distance, summed x + y + z in this order (as numpy's sum over the trailing axis of 3 adds them)
        X1f = X1.astype(np.float32)
        dx, dy, dz = Xp[..., 0] - X1f[:, 0], Xp[..., 1] - X1f[:, 1], Xp[..., 2] - X1f[:, 2]
        d3 = dx * dx + dy * dy + dz * dz
        tol = o.inlier_abs_m + o.inlier_rel * X1[:, 2]
        good &= ~ok1 | (d3 < tol * tol)
        return good

    def _top_up(self, grey, uv, age, moved, hist, ids):
        o = self.opt
        need = o.max_tracks - len(uv)
        if need < max(1, o.max_tracks // 5) and len(uv) >= o.min_inliers:  # top up once a fifth is lost (corner detection is most of a frame's cost)
            return uv, age, moved, hist, ids
        block = np.full(grey.shape, 255, np.uint8)
        if len(uv):
            h, w = grey.shape
            block[np.clip(np.rint(uv[:, 1]).astype(int), 0, h - 1), np.clip(np.rint(uv[:, 0]).astype(int), 0, w - 1)] = 0
            r = o.min_distance_px
            block = cv2.erode(block, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1)))
        pts = cv2.goodFeaturesToTrack(grey, maxCorners=need, qualityLevel=0.01, minDistance=o.min_distance_px, mask=block, blockSize=5)
        if pts is None:
            return uv, age, moved, hist, ids
        pts = pts.reshape(-1, 2).astype(np.float32)
        new_ids = np.arange(self._next_id, self._next_id + len(pts), dtype=np.int64)
        self._next_id += len(pts)
        return (
            np.concatenate([uv, pts]),
            np.concatenate([age, np.zeros(len(pts), np.int32)]),
            np.concatenate([moved, np.full(len(pts), 1000, np.int32)]),
            np.concatenate([hist, np.full((len(pts), hist.shape[1], 2), np.nan, np.float32)]),
            np.concatenate([ids, new_ids]),
        )

    def _baseline_outliers(self, uv, hist, depth, pose, aperture=None, scale=1.0):
        """Tracks that the camera motion since their oldest kept position (up to ``baseline``
        frames back, with that frame's depth) does not explain (``aperture``: their error forms,
        :func:`aperture_weights`; ``scale``: the reprojection tolerance times this)."""
        o, K = self.opt, self.K
        out = np.zeros(len(uv), bool)
        if not len(uv) or not self._past:
            return out
        have = np.isfinite(hist[:, :, 0])
        have[:, len(self._past) :] = False
        oldest = np.where(have.any(1), have.shape[1] - 1 - np.argmax(have[:, ::-1], axis=1), -1)
        pose_inv = None  # the current camera <- world, computed once (on first use)
        for k in range(1, len(self._past)):  # k = 0 is the previous frame: the frame-to-frame test covers it
            sel = np.flatnonzero(oldest == k)
            d_k, pose_k = self._past[k]
            if not len(sel) or d_k is None:
                continue
            X, ok = lift(hist[sel, k], d_k, K, o.depth_min, o.depth_max)
            if pose_inv is None:
                pose_inv = np.linalg.inv(pose)
            T = pose_inv @ pose_k  # current camera <- camera k + 1 frames back
            Y = X @ T[:3, :3].T + T[:3, 3]
            u, v, front = project(Y, K)
            good = ok & front
            e2 = _error2(u - uv[sel, 0], v - uv[sel, 1], None if aperture is None else aperture[sel])
            tol = _depth_tolerance(o.baseline_px * scale, K, o.baseline_drift_m * (k + 1), Y[:, 2])
            out[sel[good & (e2 > tol**2)]] = True
        return out
