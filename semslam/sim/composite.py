"""Synthetic movers composited into a real static RGB-D sequence (TUM layout with ground-truth poses).

The real frames give colour, depth, intrinsics (``camera.txt``) and camera
poses (``groundtruth.txt``, camera-to-world). A floor plane is fitted to the
real depth of a few frames (RANSAC, near the cameras' "down" direction); the
movers walk on it, 1 to 2.5 m in front of the first views, are rendered with
the real camera, and replace the real pixels only where they are nearer than
the real depth (or the real depth is missing). ``gt_dynamic`` is the visible
mover mask; outside it the real rgb and depth are kept unchanged.
"""

from __future__ import annotations

import logging
import math
from pathlib import Path

import cv2
import numpy as np

import semslam.sim.catalogue as catalogue
from semslam.config import SourceOptions, SyntheticOptions
from semslam.datasets.tum import TumSequence
from semslam.errors import SourceError
from semslam.sim.materials import Materials, TextureBank
from semslam.sim.movers import DynamicGeometry, Mover, make_path, mover_kinds, place_movers
from semslam.sim.render import Light, NoiseBank, Renderer, kinect_depth, to_uint8
from semslam.types import Frame, Intrinsics

log = logging.getLogger(__name__)


def _lift(depth: np.ndarray, K: Intrinsics, pose: np.ndarray, step: int = 1) -> np.ndarray:
    d = depth[::step, ::step]
    v, u = np.nonzero(d > 0)
    z = d[v, u].astype(np.float64)
    x = (u * step - K.cx) / K.fx * z
    y = (v * step - K.cy) / K.fy * z
    pc = np.stack([x, y, z], 1)
    return pc @ pose[:3, :3].T + pose[:3, 3]


def fit_floor(points: np.ndarray, cam_center: np.ndarray, down: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, float] | None:
    """RANSAC floor plane below the camera: (unit up normal, camera height above it), or None."""
    if len(points) < 100:
        return None
    sub = points[rng.choice(len(points), size=min(4000, len(points)), replace=False)]
    k = 400
    tri = sub[rng.integers(0, len(sub), size=(k, 3))]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    norm = np.linalg.norm(n, axis=1)
    ok = norm > 1e-9
    n, tri = n[ok] / norm[ok, None], tri[ok]
    n *= np.where(n @ down > 0, -1.0, 1.0)[:, None]  # normals point up (against "down")
    up_ok = (n @ -down) > math.cos(math.radians(55))
    h = np.einsum("ij,ij->i", n, cam_center - tri[:, 0])
    keep = up_ok & (h > 0.4) & (h < 2.5)
    if not keep.any():
        return None
    n, tri, h = n[keep], tri[keep], h[keep]
    dist = np.abs(n @ sub.T - np.einsum("kj,kj->k", n, tri[:, 0])[:, None])
    counts = (dist < 0.03).sum(1)
    good = counts >= max(0.04 * len(sub), 0.3 * counts.max())
    if not good.any():
        return None
    best = int(np.flatnonzero(good)[np.argmax(h[good])])  # the lowest large plane: the floor
    inl = sub[dist[best] < 0.03]
    c = inl.mean(0)
    _, _, vt = np.linalg.svd(inl - c, full_matrices=False)
    nn = vt[2] * (1.0 if vt[2] @ n[best] > 0 else -1.0)
    return nn, float(nn @ (cam_center - c))


class CompositeScene:
    """Movers composited into the real frames of a static TUM-layout folder."""

    def __init__(self, options: SyntheticOptions) -> None:
        self.options = opts = options
        folder = Path(opts.background)
        if not folder.is_dir():
            raise SourceError(f"{folder}: not a folder; expected a static TUM-layout folder (rgb.txt, depth.txt, groundtruth.txt)")
        self.folder = folder
        self.real = TumSequence(folder, SourceOptions(frames=opts.frames, stride=opts.background_stride, prefetch=0))
        if self.real.gt_stamps is None:
            raise SourceError(f"{folder}: missing groundtruth.txt; compositing needs the real camera poses (camera-to-world)")
        keep = [i for i, (r, _) in enumerate(self.real._pairs) if self.real.pose_at(r.stamp) is not None]
        if not keep:
            raise SourceError(f"{folder}: no rgb frame has a ground-truth pose within {self.real.options.assoc_tolerance_s} s; expected matching timestamps in rgb.txt, depth.txt and groundtruth.txt")
        self._index = keep
        self.poses = np.stack([self.real.pose_at(self.real._pairs[i][0].stamp) for i in keep])
        self.timestamps = np.array([self.real._pairs[i][0].stamp for i in keep])
        self.names = [self.real._pairs[i][0].name for i in keep]
        self.intrinsics = self.real.intrinsics
        first = self._real_frame(0).rgb
        K = self.intrinsics
        rng = np.random.default_rng([opts.seed, 0xC0117])
        self.materials = Materials()
        self.textures = TextureBank(rng)
        self._noise = NoiseBank(rng, K.height, K.width)
        self.ground = self._fit_ground(rng)
        self.photo_sources: list[tuple[int, int, int, int, int]] = []  # camouflage crops: (frame, y0, y1, x0, x1)
        self.movers = self._make_movers(rng) if opts.movers is None else self._catalogue_movers(rng)
        self.materials.freeze()
        up = self.ground[:3, 2]
        side = self.ground[:3, 1]
        key = -up + 0.5 * side + 0.3 * self.ground[:3, 0]
        fill = -0.3 * up - 0.8 * side
        self.lights = [Light("dir", key / np.linalg.norm(key), 0.55), Light("dir", fill / np.linalg.norm(fill), 0.2)]
        mean = float(first.mean()) / 255.0
        self.exposure = float(np.clip(mean / 0.42, 0.6, 1.5))
        self._renderer = Renderer(K, self.materials, self.textures, self.lights, 0.4)
        n_people = sum(m.kind == "person" for m in self.movers)
        n_dogs = len(self.movers) - n_people
        who = f"{n_people} synthetic {'person' if n_people == 1 else 'people'} and {n_dogs} dog{'' if n_dogs == 1 else 's'}"
        if opts.movers is not None:
            who = f"synthetic movers ({catalogue.describe(self.movers) or 'none'})"
        every = f", every {opts.background_stride} frames" if opts.background_stride > 1 else ""
        self.description = f"real static sequence {folder.name} ({len(self)} frames{every}, {K.width}x{K.height}) with {who} composited, seed {opts.seed}"

    def __len__(self) -> int:
        return len(self._index)

    # -- reading -------------------------------------------------------------------------------

    def _real_frame(self, i: int) -> Frame:
        return self.real.frame(self._index[i])

    def _read_depth(self, i: int) -> np.ndarray:
        return self._real_frame(i).depth

    # -- scene set-up --------------------------------------------------------------------------

    def _fit_ground(self, rng: np.random.Generator) -> np.ndarray:
        """World <- ground frame: origin on the floor below the first camera, x its forward, z up."""
        K = self.intrinsics
        n = len(self)
        P0 = self.poses[0]
        c0 = P0[:3, 3]
        down = self.poses[:, :3, 1].mean(0)
        down /= np.linalg.norm(down)
        idx = sorted(set(np.linspace(0, n - 1, min(n, 6)).astype(int)))
        pts = np.concatenate([_lift(self._read_depth(i), K, self.poses[i], step=4) for i in idx])
        fit = fit_floor(pts, c0, P0[:3, 1], rng)
        if fit is None:
            up, h = -down, 1.4
            log.info("%s: no floor plane found in the depth; assuming the floor 1.4 m below the first camera", self.folder)
        else:
            up, h = fit
        f = P0[:3, 2] - (P0[:3, 2] @ up) * up
        if np.linalg.norm(f) < 1e-6:  # looking straight down: use the camera's up
            f = -P0[:3, 1] - (-P0[:3, 1] @ up) * up
        e1 = f / np.linalg.norm(f)
        e2 = np.cross(up, e1)
        G = np.eye(4)
        G[:3, 0], G[:3, 1], G[:3, 2] = e1, e2, up
        G[:3, 3] = c0 - h * up
        self.camera_height = h
        self._free = self._free_space(pts, G)
        return G

    def _free_space(self, pts: np.ndarray, G: np.ndarray, cell: float = 0.1) -> tuple[np.ndarray, np.ndarray, float]:
        """Ground cells under seen obstacles (real points 0.15-2 m above the floor), grown by 0.2 m."""
        Ginv = np.linalg.inv(G)
        pg = pts @ Ginv[:3, :3].T + Ginv[:3, 3]
        o = (pg[:, 2] > 0.15) & (pg[:, 2] < 2.0)
        pg = pg[o]
        if len(pg) == 0:
            return np.zeros((1, 1), bool), np.zeros(2), cell
        lo = pg[:, :2].min(0) - 0.5
        shape = tuple(np.ceil((pg[:, :2].max(0) + 0.5 - lo) / cell).astype(int) + 1)
        ij = np.floor((pg[:, :2] - lo) / cell).astype(int)
        obst = np.zeros(shape, np.uint8)
        obst[ij[:, 0], ij[:, 1]] = 1
        obst = cv2.dilate(obst, np.ones((5, 5), np.uint8))
        return obst > 0, lo, cell

    def _blocked(self, pts2: np.ndarray) -> float:
        """Fraction of ground-plane points on seen obstacles (unseen floor counts as free)."""
        obst, lo, cell = self._free
        ij = np.floor((pts2 - lo) / cell).astype(int)
        inside = (ij >= 0).all(1) & (ij[:, 0] < obst.shape[0]) & (ij[:, 1] < obst.shape[1])
        hit = np.zeros(len(pts2), bool)
        hit[inside] = obst[ij[inside, 0], ij[inside, 1]]
        return float(hit.mean())

    def _camera_track(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
        """Where movers may walk: the frames' times from the first, the indices of up to 60 of
        them to check paths at, the camera's track on the floor (ground-frame xy, every frame),
        and the distance at which the first view's optical axis meets the floor."""
        Ginv = np.linalg.inv(self.ground)
        cam_g = (self.poses[:, :3, 3] @ Ginv[:3, :3].T + Ginv[:3, 3])[:, :2]
        times = self.timestamps - self.timestamps[0]
        check = np.linspace(0, len(times) - 1, min(60, len(times))).astype(int)
        fwd = self.poses[0][:3, 2]
        sin_pitch = float(-(fwd @ self.ground[:3, 2]))
        d_axis = self.camera_height / math.tan(math.asin(sin_pitch)) if sin_pitch > 0.2 else 2.5
        return times, check, cam_g, d_axis

    def _make_movers(self, rng: np.random.Generator) -> list[Mover]:
        opts = self.options
        kinds = mover_kinds(rng, opts.people)
        times, check, cam_g, d_axis = self._camera_track()
        # walk where the first view looks: around the distance at which its optical axis meets the floor
        dmin, dmax = float(np.clip(0.8 * d_axis, 1.2, 2.0)), float(np.clip(1.3 * d_axis, 2.0, 3.0))
        if opts.mover_distance is not None:
            dmin, dmax = sorted(float(d) for d in opts.mover_distance)

        def new_mover(k: int, kind: str) -> Mover:
            m = Mover(kind, k + 1, rng, self.materials)
            m.ground = self.ground
            return m

        def propose(kind: str, attempt: int):
            size = 1.0 - 0.6 * attempt / 80  # cramped real rooms: try shorter paths later
            return make_path(rng, np.zeros(2), rng.uniform(-0.6, 0.6), dmin, dmax, kind, size)

        return place_movers(
            kinds,
            new_mover,
            propose,
            lambda path: 20.0 * self._blocked(path.sample(64)),  # through obstacles the real frames show
            times[check],
            cam_g[check],
            camera_clearance=1.1,
            attempts=80,
        )

    def _catalogue_movers(self, rng: np.random.Generator) -> list:
        """The movers named by ``SyntheticOptions.movers`` (:mod:`semslam.sim.catalogue`), on the fitted floor."""
        opts = self.options
        K = self.intrinsics
        times, check, cam_g, d_axis = self._camera_track()
        dmin, dmax = float(np.clip(0.8 * d_axis, 0.7, 2.0)), float(np.clip(1.3 * d_axis, 1.3, 3.0))  # nearer than the default movers where the view looks down
        if opts.mover_distance is not None:
            dmin, dmax = sorted(float(d) for d in opts.mover_distance)
        ctx = catalogue.SceneContext(
            materials=self.materials,
            home=np.zeros(2),
            yaw0=0.0,
            dmin=dmin,
            dmax=dmax,
            cam_height=self.camera_height,
            hfov=2 * math.atan(K.width / 2 / K.fx),
            vfov=2 * math.atan(K.height / 2 / K.fy),
            duration=float(times[-1]) if len(times) else 0.0,
            t_check=times[check],
            cam_xy=cam_g[check],
            penalty=lambda pts: 20.0 * self._blocked(pts),  # through obstacles the real frames show
            clearance=0.7,
            ground=self.ground,
            visible=self._visibility(),
        )
        movers = catalogue.build_movers(list(opts.movers), ctx, rng)
        for k, m in enumerate(movers):
            catalogue.set_instance(m, k + 1)
        if ctx.photos:  # camouflage: crops of the background's own frames
            idx = sorted(set(np.linspace(0, len(self) - 1, min(len(self), 4)).astype(int)))
            self.photo_sources = [(idx[k], *w) for k, *w in catalogue.fill_photos(ctx, [self._real_frame(i).rgb for i in idx])]
        return movers

    def _visibility(self, views: int = 8, step: int = 4):
        """A function of a mover: the share of ``views`` frames in which it is in view, not behind the real depth."""
        idx = sorted(set(np.linspace(0, len(self) - 1, min(len(self), views)).astype(int)))
        times = [float(self.timestamps[i] - self.timestamps[0]) for i in idx]
        depths = [self._read_depth(i)[::step, ::step] for i in idx]
        return catalogue.in_view(self.intrinsics, self.ground, times, self.poses[idx], depths, step)

    # -- frames --------------------------------------------------------------------------------

    def _window(self, dyn: DynamicGeometry, pose: np.ndarray) -> tuple[int, int, int, int] | None:
        """The image window that the movers can cover (None if they are out of view)."""
        K = self.intrinsics
        if len(dyn.v) == 0:
            return None
        Rt = pose[:3, :3].T
        pc = (dyn.v - pose[:3, 3]) @ Rt.T
        z = pc[:, 2]
        if z.max() <= 0.05:
            return None
        if z.min() <= 0.05:
            return (0, 0, K.width, K.height)
        u = K.fx * pc[:, 0] / z + K.cx
        v = K.fy * pc[:, 1] / z + K.cy
        x0, x1 = int(max(0, math.floor(u.min()) - 1)), int(min(K.width, math.ceil(u.max()) + 2))
        y0, y1 = int(max(0, math.floor(v.min()) - 1)), int(min(K.height, math.ceil(v.max()) + 2))
        if x1 <= x0 or y1 <= y0:
            return None
        return (x0, y0, x1, y1)

    def frame(self, i: int) -> Frame:
        K = self.intrinsics
        real_frame = self._real_frame(i)
        rgb, real = real_frame.rgb, real_frame.depth
        pose = self.poses[i]
        t = float(self.timestamps[i] - self.timestamps[0])
        dyn = DynamicGeometry(self.movers, t)
        box = self._window(dyn, pose)
        labels = np.zeros((K.height, K.width), np.uint16)
        inst = np.zeros((K.height, K.width), np.int32)
        vis = np.zeros((K.height, K.width), bool)
        depth = real.copy()
        if box is not None:
            r = self._renderer.render(pose, None, dyn, box)
            vis = r.hit & r.dynamic & ((real <= 0) | (r.depth < real))
            if vis.any():
                rng = np.random.default_rng([self.options.seed, 0xF4A3E, i])
                around = np.where(vis, r.depth, np.where(real > 0, real, np.inf))
                kd = kinect_depth(around, np.where(vis, r.cos, 1.0), self._noise, rng)
                depth[vis] = kd[vis]
                mover_rgb = to_uint8(r.rgb * np.float32(self.exposure), self._noise, rng)
                rgb[vis] = mover_rgb[vis]
                labels[vis] = r.labels[vis]
                inst[vis] = r.instances[vis]
        return Frame(
            index=i,
            timestamp=float(self.timestamps[i]),
            rgb=rgb,
            depth=depth,
            intrinsics=K,
            gt_pose=pose.copy(),
            gt_dynamic=vis,
            gt_labels=labels,
            gt_instances=inst,
            rgb_name=self.names[i],
        )

    def sample_static_surface(self, n: int, rng: np.random.Generator, return_labels: bool = False):
        """Points on the real static surfaces: valid real depth of up to 10 frames, lifted with the GT poses."""
        K = self.intrinsics
        idx = sorted(set(np.linspace(0, len(self) - 1, min(10, len(self))).astype(int)))
        pts = np.concatenate([_lift(self._read_depth(i), K, self.poses[i], step=2) for i in idx])
        if len(pts) == 0:
            raise SourceError(f"{self.folder}: no valid depth to sample static surfaces from")
        pts = pts[rng.choice(len(pts), size=n, replace=len(pts) < n)]
        if return_labels:
            return pts, np.zeros(n, np.uint16), np.zeros(n, np.int32)
        return pts
