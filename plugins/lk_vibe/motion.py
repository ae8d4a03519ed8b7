"""Global (camera-induced) image motion between adjacent frames from sparse pyramidal LK.

Steps (step 1 of the seed paper's Algorithm 1):

1. Shi-Tomasi corners spread over a grid (the strongest minimum-eigenvalue response of
   each cell) in the previous frame;
2. pyramidal Lucas-Kanade tracking into the current frame, kept only when tracking back
   lands within ``fb_max_px`` of the start (forward-backward check);
3. a robust homography (RANSAC / USAC / LMedS) fitted to the tracks - on the far half of
   them when depth is known, where parallax is small and movers are rare;
4. tracks far from that motion are moving - unless depth shows that they agree with the
   rigid camera motion (a PnP fit), in which case they are static parallax.

Helpers at the end move images and masks with a homography.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass, field

import cv2
import numpy as np

from .config import MotionConfig

log = logging.getLogger(__name__)

_METHODS = {"ransac": cv2.RANSAC, "usac": cv2.USAC_DEFAULT, "lmeds": cv2.LMEDS}


@dataclass
class GlobalMotion:
    """Motion from the previous frame to the current one (processing resolution)."""

    H: np.ndarray | None  # 3x3 homography previous -> current; None when unknown
    p0: np.ndarray = field(default_factory=lambda: np.empty((0, 2), np.float32))  # tracked points, previous frame
    p1: np.ndarray = field(default_factory=lambda: np.empty((0, 2), np.float32))  # the same points, current frame
    inlier: np.ndarray = field(default_factory=lambda: np.empty(0, bool))  # agrees with the global motion
    moving: np.ndarray = field(default_factory=lambda: np.empty(0, bool))  # disagrees, and is not parallax
    residual: np.ndarray = field(default_factory=lambda: np.empty(0, np.float32))  # px from the global motion
    median_flow: float = 0.0  # median displacement of the inlier tracks (px)
    corners: int = 0  # corners detected in the previous frame
    rigid: tuple[np.ndarray, np.ndarray] | None = None  # (R, t): previous -> current camera, when depth allowed a PnP fit
    fit: Callable[[], np.ndarray | None] | None = field(default=None, repr=False, compare=False)  # fits H (and residual) on first use, see homography()

    @property
    def ok(self) -> bool:
        """The motion is known: a homography, or tracks to fit one to on first use."""
        return self.H is not None or self.fit is not None

    def homography(self) -> np.ndarray | None:
        """``H``, fitted now (with ``residual``) where the motion was built with a ``fit``; None
        when the fit fails. ``lk_vibe_rgbd`` grows its masks in depth and uses the homography
        only for ViBe+ (its first frames) and the recording, so most frames skip the fit."""
        if self.fit is not None:
            fit, self.fit = self.fit, None
            self.H = fit()
            if self.H is not None:
                self.residual = np.linalg.norm(apply_homography(self.H, self.p0) - self.p1, axis=1).astype(np.float32)
        return self.H

    @property
    def inlier_ratio(self) -> float:
        return float(self.inlier.mean()) if self.inlier.size else 0.0


def apply_homography(H: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Map ``(k, 2)`` points through ``H``."""
    if len(pts) == 0:
        return pts.astype(np.float32)
    return cv2.perspectiveTransform(pts.reshape(-1, 1, 2).astype(np.float64), H).reshape(-1, 2).astype(np.float32)


def max_corner_displacement(H: np.ndarray, width: int, height: int) -> float:
    """How far ``H`` moves the image corners at most (px): 0 for the identity."""
    c = np.array([[0, 0], [width - 1, 0], [0, height - 1], [width - 1, height - 1]], np.float32)
    return float(np.abs(apply_homography(H, c) - c).max())


class MotionEstimator:
    """Sparse LK tracking and a robust global-motion fit."""

    def __init__(self, cfg: MotionConfig | None = None) -> None:
        self.cfg = cfg if cfg is not None else MotionConfig()
        self._criteria = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, self.cfg.lk_iterations, 0.03)

    def corners(self, grey: np.ndarray) -> np.ndarray:
        """Shi-Tomasi corners, the strongest ``per_cell`` of each grid cell: ``(k, 2)`` float32 x, y."""
        cfg = self.cfg
        f = 2 if cfg.corner_downscale and min(grey.shape) >= 64 else 1
        small = cv2.pyrDown(grey) if f == 2 else grey
        h, w = small.shape
        rows, cols = min(cfg.grid_rows, h // 4), min(cfg.grid_cols, w // 4)
        if rows < 1 or cols < 1:
            return np.empty((0, 2), np.float32)
        eig = cv2.cornerMinEigenVal(small, cfg.block_size, ksize=3)
        m = max(cfg.block_size, -(-(cfg.win_size // 2) // f))  # LK windows that leave the image give biased tracks
        eig[:m] = 0
        eig[-m:] = 0
        eig[:, :m] = 0
        eig[:, -m:] = 0
        ch, cw = h // rows, w // cols
        cells = eig[: rows * ch, : cols * cw].reshape(rows, ch, cols, cw).transpose(0, 2, 1, 3).reshape(rows * cols, ch * cw)
        k = min(cfg.per_cell, ch * cw)
        if k == 1:
            best = cells.argmax(axis=1)[:, None]
        else:
            best = np.argpartition(-cells, k - 1, axis=1)[:, :k]
        vals = np.take_along_axis(cells, best, axis=1)
        cell = np.arange(rows * cols)[:, None]
        y = (cell // cols) * ch + best // cw
        x = (cell % cols) * cw + best % cw
        keep = vals > cfg.quality * max(float(eig.max()), 1e-12)
        pts = np.stack([x[keep], y[keep]], axis=1).astype(np.float32)
        return pts * f + (0.5 * (f - 1))

    def track(self, prev: np.ndarray, cur: np.ndarray, p0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """LK tracks of ``p0`` from ``prev`` to ``cur``: which pass the forward-backward check
        (bool per point) and where they land (``(k, 2)``, for the passing points only)."""
        if len(p0) == 0:
            return np.zeros(0, bool), p0
        cfg = self.cfg
        win = (cfg.win_size, cfg.win_size)
        q0 = p0.reshape(-1, 1, 2)
        p1, st1, _ = cv2.calcOpticalFlowPyrLK(prev, cur, q0, None, winSize=win, maxLevel=cfg.max_level, criteria=self._criteria)
        back, st2, _ = cv2.calcOpticalFlowPyrLK(cur, prev, p1, None, winSize=win, maxLevel=cfg.max_level, criteria=self._criteria)
        fb = np.linalg.norm((back - q0).reshape(-1, 2), axis=1)
        h, w = cur.shape
        p1f = p1.reshape(-1, 2)
        inside = (p1f[:, 0] >= 0) & (p1f[:, 0] <= w - 1) & (p1f[:, 1] >= 0) & (p1f[:, 1] <= h - 1)
        good = (st1.ravel() == 1) & (st2.ravel() == 1) & (fb < cfg.fb_max_px) & inside
        return good, p1f[good].astype(np.float32)

    def estimate(
        self,
        prev: np.ndarray,
        cur: np.ndarray,
        p0: np.ndarray | None = None,
        depth0: np.ndarray | None = None,
        K: np.ndarray | None = None,
    ) -> GlobalMotion:
        """Global motion from grey ``prev`` to grey ``cur``.

        :param p0: corners of ``prev`` (detected here when omitted).
        :param depth0: depth in metres of each ``p0`` point (0 = unknown), for the
            depth-aware fit and the parallax check.
        :param K: 3x3 intrinsics at this resolution (parallax check).
        """
        cfg = self.cfg
        if p0 is None:
            p0 = self.corners(prev)
        n_corners = len(p0)
        z0 = None if depth0 is None else np.asarray(depth0, np.float32)
        if len(p0) == 0:
            return GlobalMotion(None, corners=0)
        good, b = self.track(prev, cur, p0)
        a = p0[good]
        if z0 is not None:
            z0 = z0[good]
        if len(a) < cfg.min_tracks:
            log.debug("lk: %d good tracks of %d corners, motion unknown", len(a), n_corners)
            return GlobalMotion(None, a, b, np.zeros(len(a), bool), np.zeros(len(a), bool), np.zeros(len(a), np.float32), 0.0, n_corners)
        fit = np.ones(len(a), bool)
        if cfg.depth_fit and z0 is not None:
            valid = np.isfinite(z0) & (z0 > 0)
            if valid.sum() >= cfg.min_tracks:
                far = valid & (z0 >= np.median(z0[valid]))
                if far.sum() >= cfg.min_tracks:
                    fit = far | ~valid
        H, _ = cv2.findHomography(a[fit], b[fit], _METHODS[cfg.method], cfg.ransac_px, maxIters=500, confidence=0.995)
        if H is None or not np.all(np.isfinite(H)):
            return GlobalMotion(None, a, b, np.zeros(len(a), bool), np.zeros(len(a), bool), np.zeros(len(a), np.float32), 0.0, n_corners)
        residual = np.linalg.norm(apply_homography(H, a) - b, axis=1)
        inlier = residual <= cfg.ransac_px
        moving = residual > cfg.outlier_px
        rigid = None
        if cfg.parallax_check and z0 is not None and K is not None:
            consistent, rigid = self.rigid_motion(a, b, z0, K)
            moving &= ~consistent
        flow = np.linalg.norm(b - a, axis=1)
        median_flow = float(np.median(flow[inlier])) if inlier.any() else float(np.median(flow))
        return GlobalMotion(H, a, b, inlier, moving, residual.astype(np.float32), median_flow, n_corners, rigid)

    def _rigid_consistent(self, a: np.ndarray, b: np.ndarray, z0: np.ndarray, K: np.ndarray) -> np.ndarray:
        return self.rigid_motion(a, b, z0, K)[0]

    def rigid_motion(self, a: np.ndarray, b: np.ndarray, z0: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, tuple[np.ndarray, np.ndarray] | None]:
        """Rigid camera motion from tracks with depth (PnP-RANSAC on the previous frame's 3D
        points) and which tracks it explains (reprojection within ``pnp_px``; False where
        depth is unknown). Returns ``(consistent, (R, t))`` with X_cur = R X_prev + t, or
        ``(all False, None)`` when there is too little depth."""
        valid = np.isfinite(z0) & (z0 > 0)
        out = np.zeros(len(a), bool)
        if valid.sum() < max(6, self.cfg.min_tracks // 2):
            return out, None
        fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
        z = z0[valid].astype(np.float64)
        obj = np.stack([(a[valid, 0] - cx) * z / fx, (a[valid, 1] - cy) * z / fy, z], axis=1)
        img = b[valid].astype(np.float64)
        ok, rvec, tvec, inl = cv2.solvePnPRansac(obj, img, K.astype(np.float64), None, iterationsCount=100, reprojectionError=self.cfg.pnp_px, flags=cv2.SOLVEPNP_EPNP)
        if not ok or inl is None or len(inl) < 6:
            return out, None
        proj, _ = cv2.projectPoints(obj, rvec, tvec, K.astype(np.float64), None)
        err = np.linalg.norm(proj.reshape(-1, 2) - img, axis=1)
        out[np.flatnonzero(valid)] = err <= self.cfg.pnp_px
        return out, (cv2.Rodrigues(rvec)[0], tvec.reshape(3))


# -- moving pixels with a homography -------------------------------------------------------


def warp_into(image: np.ndarray, A: np.ndarray, size: tuple[int, int], interpolation: int = cv2.INTER_LINEAR) -> np.ndarray:
    """``out(m) = image(A m)``: resample ``image`` at the points ``A`` maps each output pixel to."""
    return cv2.warpPerspective(image, A, size, flags=interpolation | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_REPLICATE)


def coverage(A: np.ndarray, size: tuple[int, int], margin: float = 1.0) -> np.ndarray:
    """Bool ``H x W``: pixels ``m`` whose ``A m`` lies inside the source image of the same size,
    at least ``margin`` px from its edge (the source quad mapped back by ``A^-1`` and filled)."""
    w, h = size
    quad = np.array([[margin, margin], [w - 1 - margin, margin], [w - 1 - margin, h - 1 - margin], [margin, h - 1 - margin]], np.float32)
    back = apply_homography(np.linalg.inv(A), quad)
    out = np.zeros((h, w), np.uint8)
    shift = 4  # sub-pixel vertices
    cv2.fillConvexPoly(out, np.rint(back * (1 << shift)).astype(np.int32), 1, lineType=cv2.LINE_8, shift=shift)
    return out.view(bool)


def mask_through(mask: np.ndarray, A: np.ndarray) -> np.ndarray:
    """``out(c) = mask(A^-1 c)`` for a bool or uint8 label mask (nearest; outside: 0)."""
    h, w = mask.shape
    out = cv2.warpPerspective(mask.view(np.uint8), A, (w, h), flags=cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    return out.view(bool) if mask.dtype == bool else out


def gather_index(A_inv: np.ndarray, size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """For each pixel c, the flat index of the pixel nearest ``A_inv c`` and whether it is inside."""
    w, h = size
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float32)
    src = cv2.perspectiveTransform(np.stack([xs, ys], axis=-1).reshape(-1, 1, 2), A_inv).reshape(h, w, 2)
    xi = np.rint(src[..., 0]).astype(np.int64)
    yi = np.rint(src[..., 1]).astype(np.int64)
    valid = (xi >= 0) & (xi < w) & (yi >= 0) & (yi < h)
    return np.clip(yi, 0, h - 1) * w + np.clip(xi, 0, w - 1), valid
