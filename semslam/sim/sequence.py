"""The synthetic sequence: a seeded room, movers and camera trajectory rendered frame by frame
with full ground truth, or movers composited into a real static sequence.
"""

from __future__ import annotations

import logging
import math
from typing import Iterator

import numpy as np

import semslam.sim.catalogue as catalogue
from semslam.config import SyntheticOptions
from semslam.sim.composite import CompositeScene
from semslam.sim.geometry import TriangleSet, _tf, look_rotation
from semslam.sim.materials import Materials, TextureBank
from semslam.sim.movers import DynamicGeometry, Mover, Path2D, make_path, mover_kinds, place_movers
from semslam.sim.render import Light, NoiseBank, Renderer, kinect_depth, to_uint8
from semslam.sim.scene import StaticObject, place_furniture, room_parts
from semslam.types import Frame, Intrinsics

log = logging.getLogger(__name__)

DEPTH_SCALE = 5000.0


class SyntheticSequence:
    """A seeded synthetic dynamic RGB-D sequence with ground truth (see :mod:`semslam.sim`).

    ``frame(i)`` renders frame ``i`` on demand (``__iter__`` renders them in order); the
    same seed gives byte-identical frames.

    Attributes: ``intrinsics`` (depth_scale 5000 for the synthetic room), ``description``,
    ``poses`` (N x 4 x 4 camera-to-world), ``timestamps``, ``room_size`` (Lx, Ly, Lz; None
    when compositing), ``objects`` (static :class:`StaticObject` ground truth),
    ``movers`` and ``mover_instance_ids``.
    """

    def __init__(self, options: SyntheticOptions | dict | None = None) -> None:
        if isinstance(options, dict):
            options = SyntheticOptions(**options)
        self.options = opts = options or SyntheticOptions()
        self.seed = opts.seed
        self._composite: CompositeScene | None = None
        if opts.background:
            self._composite = CompositeScene(opts)
            c = self._composite
            self.intrinsics = c.intrinsics
            self.movers = c.movers
            self.objects: list[StaticObject] = []
            self.room_size = None
            self._timestamps = c.timestamps
            self._names = c.names
            self.poses = c.poses
            self.description = c.description
            self.photo_sources = c.photo_sources
            return
        rng = np.random.default_rng([opts.seed, 0x5E75])
        W, H = opts.width, opts.height
        f = 525.0 * W / 640.0
        self.intrinsics = Intrinsics(f, f, (W - 1) / 2.0, (H - 1) / 2.0, W, H, DEPTH_SCALE, "synthetic")
        self.materials = Materials()
        self.textures = TextureBank(rng)
        n = opts.frames
        self._timestamps = np.arange(n) / opts.fps
        self._names = [f"{t:.6f}" for t in self._timestamps]
        self.room_size = np.array([rng.uniform(4.0, 8.0), rng.uniform(4.0, 8.0), rng.uniform(2.5, 3.2)])
        self._make_camera(rng)
        T = max(n - 1, 1) / opts.fps
        self._catalogue: catalogue.SceneContext | None = None
        if opts.movers is not None:
            self.movers = self._catalogue_movers(rng)
            keep_out = catalogue.keep_out(self.movers, T)
        else:
            self.movers = self._make_movers(rng)
            keep_out = [(np.stack([m.position(t) for t in np.linspace(0, T, 80)] + list(m.path.sample(48))), m.radius) for m in self.movers]
        parts = room_parts(rng, self.materials, self.room_size)
        self.objects = place_furniture(rng, self.materials, self.room_size, opts.furniture, self._cam_dense[:, :2], keep_out, parts, opts.office_chairs)
        for k, m in enumerate(self.movers):  # instance ids after the furniture's
            m.instance_id = len(self.objects) + 1 + k
            m.tris.inst[:] = m.instance_id
        self.static = TriangleSet(parts)
        self.materials.freeze()
        Lx, Ly, Lz = self.room_size
        key = np.array([rng.normal(0, 0.5), rng.normal(0, 0.5), -1.0])
        fill = np.array([rng.normal(0, 1.0), rng.normal(0, 1.0), -0.3])
        lights = [
            Light("dir", key / np.linalg.norm(key), rng.uniform(0.4, 0.6)),
            Light("dir", fill / np.linalg.norm(fill), rng.uniform(0.2, 0.35)),
            Light("dir", np.array([0.0, 0.0, 1.0]), rng.uniform(0.05, 0.12)),  # bounce light from the floor
        ]
        self.lights = lights
        self._noise = NoiseBank(rng, H, W)
        self._renderer = Renderer(self.intrinsics, self.materials, self.textures, lights, rng.uniform(0.3, 0.45))
        n_people = sum(m.kind == "person" for m in self.movers)
        n_dogs = len(self.movers) - n_people
        who = f"{n_people} people, {n_dogs} dog{'s' if n_dogs != 1 else ''}"
        self.photo_sources: list[tuple[int, int, int, int, int]] = []
        if self._catalogue is not None:
            who = f"movers: {catalogue.describe(self.movers) or 'none'}"
            if self._catalogue.photos:  # camouflage: crops of views of the room itself, without movers
                views = [to_uint8(self._renderer.render(self.poses[k], self.static, DynamicGeometry([], 0.0)).rgb, None, None) for k in sorted({0, n // 2, n - 1})]
                self.photo_sources = catalogue.fill_photos(self._catalogue, views)
        self.description = (
            f"synthetic room {Lx:.1f} x {Ly:.1f} x {Lz:.1f} m, {len(self.objects)} furniture pieces, "
            f"{who}, {n} frames at {opts.fps:g} Hz, "
            f"{W}x{H}, seed {opts.seed}{', closed loop' if opts.loop else ''}"
        )
        log.debug("%s", self.description)

    # -- camera --------------------------------------------------------------------------------

    def _make_camera(self, rng: np.random.Generator) -> None:
        opts = self.options
        Lx, Ly, Lz = self.room_size
        n = opts.frames
        T = max(n - 1, 1) / opts.fps
        center = np.array([Lx / 2, Ly / 2])
        yaw0 = rng.uniform(-np.pi, np.pi)
        fwd = np.array([math.cos(yaw0), math.sin(yaw0)])
        # distance from the room centre to the wall behind, along -fwd
        with np.errstate(divide="ignore"):
            tb = np.min(np.where(np.abs(fwd) > 1e-9, (np.where(-fwd > 0, [Lx, Ly], [0, 0]) - center) / -fwd, np.inf))
        home = center - fwd * 0.5 * tb
        self.cam_home, self.cam_yaw0 = home, yaw0
        amp_max = np.minimum(1.0, np.array([Lx, Ly]) / 2 - np.abs(home - center) - 0.8)
        amp_max = np.maximum(amp_max, 0.1)
        ts = np.arange(n) / opts.fps
        dense = np.linspace(0.0, T, 400)

        def freqs(k: int, lo: float, hi: float) -> np.ndarray:
            w = rng.uniform(lo, hi, k)
            if opts.loop:  # whole periods over the sequence: the trajectory closes
                w = np.maximum(np.round(w * T / (2 * np.pi)), 1.0) * 2 * np.pi / T
            return w

        def series(k: int, lo: float, hi: float):
            w = freqs(k, lo, hi)
            a = rng.uniform(0.5, 1.0, k)
            ph = rng.uniform(0, 2 * np.pi, k)
            return w, a, ph

        def ev(s, t):
            w, a, ph = s
            return (a[None, :] * (np.sin(w[None, :] * t[:, None] + ph) - np.sin(ph))).sum(1)

        def dev(s, t):
            w, a, ph = s
            return (a[None, :] * w * np.cos(w[None, :] * t[:, None] + ph)).sum(1)

        sx, sy, sz = series(3, 0.4, 1.2), series(3, 0.4, 1.2), series(2, 0.4, 1.2)
        v_target = rng.uniform(0.25, 0.5)

        def gains(sx, sy):
            sp = np.sqrt(dev(sx, dense) ** 2 + dev(sy, dense) ** 2)
            ex = max(np.abs(ev(sx, dense)).max(), np.abs(ev(sy, dense)).max(), 1e-9)
            return v_target / max(sp.mean(), 1e-9), float(amp_max.min()) / ex

        k_speed, k_room = gains(sx, sy)
        if k_room < k_speed:  # the room is too small for the speed at these frequencies: move faster to and fro
            fac = min(2.5, k_speed / k_room)
            for srs in (sx, sy):
                w = srs[0] * fac
                if opts.loop:
                    w = np.maximum(np.round(w * T / (2 * np.pi)), 1.0) * 2 * np.pi / T
                srs[0][:] = w
            k_speed, k_room = gains(sx, sy)
        k = min(k_speed, k_room)
        kz = 0.12 / max(np.abs(ev(sz, dense)).max(), 1e-9)
        syaw, spitch, sroll = series(3, 0.25, 0.9), series(2, 0.3, 1.0), series(2, 0.3, 1.0)
        w_target = np.radians(rng.uniform(12.0, 30.0))
        ky = w_target / max(np.abs(dev(syaw, dense)).mean(), 1e-9)
        ky = min(ky, np.radians(55.0) / max(np.abs(ev(syaw, dense)).max(), 1e-9))
        kp = np.radians(6.0) / max(np.abs(ev(spitch, dense)).max(), 1e-9)
        kr = np.radians(2.5) / max(np.abs(ev(sroll, dense)).max(), 1e-9)
        z0 = rng.uniform(1.15, 1.6)
        pitch0 = np.radians(rng.uniform(-14.0, -3.0))
        # the trajectory starts at the home pose (all series are 0 at t = 0)
        self._cam_series = (sx, sy, sz, syaw, spitch, sroll, k, kz, ky, kp, kr, z0, pitch0)
        self._cam_ev = ev
        self.poses = np.stack([self._camera_pose(t) for t in ts])
        self._cam_dense = np.stack([self._camera_pose(t)[:3, 3] for t in dense])

    def _camera_pose(self, t: float) -> np.ndarray:
        sx, sy, sz, syaw, spitch, sroll, k, kz, ky, kp, kr, z0, pitch0 = self._cam_series
        ev = self._cam_ev
        ta = np.array([t])
        x = self.cam_home[0] + k * ev(sx, ta)[0]
        y = self.cam_home[1] + k * ev(sy, ta)[0]
        z = z0 + kz * ev(sz, ta)[0]
        yaw = self.cam_yaw0 + ky * ev(syaw, ta)[0]
        pitch = pitch0 + kp * ev(spitch, ta)[0]
        roll = kr * ev(sroll, ta)[0]
        fwd = np.array([math.cos(pitch) * math.cos(yaw), math.cos(pitch) * math.sin(yaw), math.sin(pitch)])
        R = look_rotation(fwd, np.array([0.0, 0.0, 1.0]), roll)
        return _tf(R, (x, y, z))

    # -- movers --------------------------------------------------------------------------------

    def _walk_bounds(self) -> tuple[np.ndarray, np.ndarray, float, float, np.ndarray]:
        """Where movers may walk: the room's floor less a 0.45 m margin (``lo``, ``hi``), how far
        the first view looks ahead to a wall, the sequence's duration and 60 times to check paths at."""
        opts = self.options
        Lx, Ly, _ = self.room_size
        lo, hi = np.array([0.45, 0.45]), np.array([Lx - 0.45, Ly - 0.45])
        fwd = np.array([math.cos(self.cam_yaw0), math.sin(self.cam_yaw0)])
        with np.errstate(divide="ignore"):
            ahead = np.min(np.where(np.abs(fwd) > 1e-9, (np.where(fwd > 0, hi, lo) - self.cam_home) / fwd, np.inf))
        T = max(opts.frames - 1, 1) / opts.fps
        return lo, hi, ahead, T, np.linspace(0.0, T, 60)

    def _make_movers(self, rng: np.random.Generator) -> list[Mover]:
        opts = self.options
        kinds = mover_kinds(rng, opts.people)
        lo, hi, ahead, T, tcheck = self._walk_bounds()
        cam_xy = np.stack([self._camera_pose(t)[:2, 3] for t in tcheck])

        def outside_room(path: Path2D) -> float:
            pts = path.sample(64)
            return float(np.sum(np.maximum(lo - pts, 0) + np.maximum(pts - hi, 0)) * 10)

        return place_movers(
            kinds,
            lambda k, kind: Mover(kind, 0, rng, self.materials),  # instance ids are assigned after the furniture
            lambda kind, attempt: make_path(rng, self.cam_home, self.cam_yaw0, 1.4, max(1.6, min(3.8, ahead - 0.3)), kind),
            outside_room,
            tcheck,
            cam_xy,
            camera_clearance=0.9,
            attempts=40,
        )

    def _catalogue_movers(self, rng: np.random.Generator) -> list:
        """The movers named by ``SyntheticOptions.movers``, from :mod:`semslam.sim.catalogue`."""
        opts = self.options
        lo, hi, ahead, T, tcheck = self._walk_bounds()
        K = self.intrinsics
        self._catalogue = ctx = catalogue.SceneContext(
            materials=self.materials,
            home=self.cam_home,
            yaw0=self.cam_yaw0,
            dmin=1.4,
            dmax=max(1.6, min(3.8, ahead - 0.3)),
            cam_height=float(self._cam_series[11]),
            hfov=2 * math.atan(K.width / 2 / K.fx),
            vfov=2 * math.atan(K.height / 2 / K.fy),
            duration=T,
            t_check=tcheck,
            cam_xy=np.stack([self._camera_pose(t)[:2, 3] for t in tcheck]),
            penalty=lambda pts: float(np.sum(np.maximum(lo - pts, 0) + np.maximum(pts - hi, 0)) * 10),
            clearance=0.9,
        )
        views = np.linspace(0.0, T, 8)
        ctx.visible = catalogue.in_view(K, ctx.ground, list(views), np.stack([self._camera_pose(t) for t in views]))
        return catalogue.build_movers(list(opts.movers), ctx, rng)

    # -- public API ----------------------------------------------------------------------------

    @property
    def mover_instance_ids(self) -> list[int]:
        return [m.instance_id for m in self.movers]

    @property
    def timestamps(self) -> np.ndarray:
        return self._timestamps.copy()

    def __len__(self) -> int:
        return len(self._timestamps)

    def __iter__(self) -> Iterator[Frame]:
        for i in range(len(self)):
            yield self.frame(i)

    def __getitem__(self, i: int) -> Frame:
        return self.frame(i)

    def pose(self, i: int) -> np.ndarray:
        return self.poses[i].copy()

    def frame(self, i: int) -> Frame:
        n = len(self)
        if not -n <= i < n:
            raise IndexError(f"frame {i} out of range for a sequence of {n} frames")
        i = i % n
        if self._composite is not None:
            return self._composite.frame(i)
        t = float(self._timestamps[i])
        pose = self.poses[i]
        dyn = DynamicGeometry(self.movers, t)
        r = self._renderer.render(pose, self.static, dyn)
        rng = np.random.default_rng([self.seed, 0xF4A3E, i])
        depth = kinect_depth(r.depth, r.cos, self._noise, rng)
        rgb = to_uint8(r.rgb, self._noise, rng)
        return Frame(
            index=i,
            timestamp=t,
            rgb=rgb,
            depth=depth,
            intrinsics=self.intrinsics,
            gt_pose=pose.copy(),
            gt_dynamic=r.dynamic,
            gt_labels=r.labels,
            gt_instances=r.instances,
            rgb_name=self._names[i],
        )

    def static_mesh(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The true static scene: vertices (V x 3), faces (F x 3), per-face class ids and instance ids.

        Empty arrays when compositing into real frames (the real geometry is not known as a mesh).
        """
        if self._composite is not None:
            return np.zeros((0, 3)), np.zeros((0, 3), np.int32), np.zeros(0, np.uint16), np.zeros(0, np.int32)
        st = self.static
        return st.v.astype(np.float64), st.f.copy(), st.cls.copy(), st.inst.copy()

    def sample_static_surface(self, n: int, rng: np.random.Generator | int | None = None, return_labels: bool = False):
        """``n`` points (n x 3) uniformly on the true static surfaces (room and furniture).

        With ``return_labels`` also returns their class ids and instance ids.
        """
        rng = np.random.default_rng(rng)
        if self._composite is not None:
            return self._composite.sample_static_surface(n, rng, return_labels)
        tri = self.static.v[self.static.f].astype(np.float64)
        area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
        k = rng.choice(len(tri), size=n, p=area / area.sum())
        a, b = rng.random(n), rng.random(n)
        flip = a + b > 1
        a[flip], b[flip] = 1 - a[flip], 1 - b[flip]
        t = tri[k]
        pts = t[:, 0] + a[:, None] * (t[:, 1] - t[:, 0]) + b[:, None] * (t[:, 2] - t[:, 0])
        if return_labels:
            return pts, self.static.cls[k].copy(), self.static.inst[k].copy()
        return pts
