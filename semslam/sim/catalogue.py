"""The catalogue of mover kinds: people, animals and rigid objects that move in different ways.

``SyntheticOptions.movers`` names one catalogue kind per mover (``[door_swing, person_pause]``);
the same kinds work in the synthetic rooms and composited over real static frames. Without it a
scene has the default movers (``people`` walkers and, in about a third of the scenes, a dog).

Every kind draws its appearance from the seed: procedural textures and colours, sizes, shapes and
poses, so that no detector can key on one colour or one silhouette.

========================  ==========================================================================
kind                      what moves
========================  ==========================================================================
``person_walk``           a person on a random path (line, arc, loop or zig-zag), as in the default scenes
``dog``                   a dog on a random path, as in the default scenes
``box_slide``             a rigid box (on the floor or on a trolley), sliding sideways across the view
``panel_slide``           a flat panel (board, sign, screen; sometimes framed) sliding sideways
``box_pause``             a rigid box sliding to and fro (0.4 to 0.9 m/s), easing into a hold of 1 to 2.5 s at each end
``door_swing``            a door swinging about its vertical hinge, open and shut, resting in between
``carried_box``           a box at hand height, carried by a walking person or moving alone on a path
``person_across``         a person walking straight across the whole view
``person_towards``        a person walking towards the camera and away again
``person_pause``          a person who stops at each end of the path and holds still for 1 to 2.5 s
``close_large``           a large panel, box or person passing close, covering up to 70 % of the view
``camouflage``            a box, panel, drum or person wearing crops of the scene's own frames
========================  ==========================================================================

**Ground truth.** Every mover is a dynamic *object* for the whole sequence: ``gt_dynamic``,
``gt_instances`` and ``gt_labels`` mark its visible pixels in every frame, also while it holds
still (``person_pause`` at the ends of its path, ``door_swing`` open or shut). A detector that
finds only what moves between frames loses recall there; that is what these kinds measure, since
a mover that stops and goes on again corrupts the map as much as one that never stops. People
are labelled ``person``, dogs ``dog``, every rigid mover (boxes, panels, doors) ``box`` (the
class table has no door or panel); each mover is its own instance, a carried box one apart from
its carrier.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from semslam.classes import class_id
from semslam.errors import ConfigError
from semslam.sim.geometry import Mesh, Part, TriangleSet, _rot_z, _tf, box_mesh, cylinder_mesh
from semslam.sim.materials import Materials
from semslam.sim.movers import Mover, Path2D, PausingPath, make_path

log = logging.getLogger(__name__)

BOX = class_id("box")


# -- the scene a catalogue's movers go into -----------------------------------------------------


@dataclass
class SceneContext:
    """What the movers of a scene are placed against, in ground-plane coordinates (z up, floor z = 0).

    ``home`` and ``yaw0`` are the first camera's ground position and heading; movers go
    ``dmin`` to ``dmax`` ahead of it. ``cam_xy`` are the camera's ground positions at ``t_check``;
    ``penalty(points)`` is what a mover's footprint (k x 2 ground points) costs (walls, seen
    obstacles). ``hfov`` / ``vfov`` are the camera's full fields of view (rad).
    """

    materials: Materials
    home: np.ndarray
    yaw0: float
    dmin: float
    dmax: float
    cam_height: float
    hfov: float
    vfov: float
    duration: float
    t_check: np.ndarray
    cam_xy: np.ndarray
    penalty: Callable[[np.ndarray], float]
    clearance: float  # how close (m) movers may come to the camera
    ground: np.ndarray = field(default_factory=lambda: np.eye(4))
    visible: Callable[[object], float] | None = None  # the share of the time a mover is in view and not hidden (real backgrounds)
    photos: list[tuple[int, float, float, float, float, float]] = field(default_factory=list)  # (photo index, frame, x0, y0, w, h) as fractions

    def fwd(self, yaw: float = 0.0) -> np.ndarray:
        return np.array([math.cos(self.yaw0 + yaw), math.sin(self.yaw0 + yaw)])

    def photo_material(self, rng: np.random.Generator, width_m: float) -> int:
        """A photo material whose image, a crop of one of the scene's frames, :func:`fill_photos` sets later."""
        mat = self.materials.add_photo(np.zeros((1, 1, 3), np.uint8), rng, width_m)
        w, h = rng.uniform(0.2, 0.5), rng.uniform(0.2, 0.5)
        self.photos.append((self.materials.photo_of[mat], rng.random(), rng.uniform(0, 1 - w), rng.uniform(0, 1 - h), w, h))
        return mat


def fill_photos(ctx: SceneContext, frames: list[np.ndarray]) -> list[tuple[int, int, int, int, int]]:
    """Give each photo material of ``ctx`` its crop of ``frames`` (H x W x 3 uint8 RGB).

    Returns where each crop comes from: ``(frame, y0, y1, x0, x1)``, per photo material in order.
    """
    sources = []
    for idx, fk, x0, y0, w, h in ctx.photos:
        k = min(int(fk * len(frames)), len(frames) - 1)
        img = frames[k]
        H, W = img.shape[:2]
        ya, yb, xa, xb = int(y0 * H), int((y0 + h) * H), int(x0 * W), int((x0 + w) * W)
        ctx.materials.photos[idx] = np.ascontiguousarray(img[ya:yb, xa:xb], np.float32) * np.float32(1.0 / 255.0)
        sources.append((k, ya, yb, xa, xb))
    return sources


# -- rigid movers -------------------------------------------------------------------------------


class RigidMover:
    """A rigid mover (box, panel, drum): parts moving together along a path, at a fixed yaw.

    Parts are meshes in the object's frame (z up, base at ``z = 0``); the object sits ``lift``
    metres above the floor (on a trolley, or carried), turns at ``spin`` rad/s and bobs by
    ``bob`` metres while it moves.
    """

    kind = "rigid"

    def __init__(self, parts: list[tuple[Mesh, int]], radius: float, height: float, instance_id: int = 0, cls: int = BOX) -> None:
        self.class_id = cls
        self.instance_id = instance_id
        self.templates = [m for m, _ in parts]
        self.part_mats = [mat for _, mat in parts]
        self.tris = TriangleSet([Part(m, mat, cls, instance_id) for m, mat in parts])
        self.radius = radius
        self.height = height
        self.path: Path2D | None = None
        self.ground = np.eye(4)
        self.yaw = 0.0
        self.spin = 0.0
        self.lift = 0.0
        self.bob = 0.0
        self.catalogue_kind = ""

    def local(self, t: float) -> np.ndarray:
        """Ground <- object at time ``t``."""
        pos, _, dist, frac = self.path.state(t)
        z = self.lift + self.bob * frac * math.sin(2 * math.pi * dist / 0.9)
        return _tf(_rot_z(self.yaw + self.spin * t), (pos[0], pos[1], z))

    def part_transforms(self, t: float) -> np.ndarray:
        T = self.ground @ self.local(t)
        return np.repeat(T[None], len(self.templates), axis=0)

    def position(self, t: float) -> np.ndarray:
        return self.local(t)[:2, 3]

    def outline(self, t: float) -> np.ndarray:
        """Ground points of the object's outline at ``t`` (for keeping clear of the camera)."""
        T = self.local(t)
        v = np.concatenate([m.v for m in self.templates])
        lo, hi = v[:, :2].min(0), v[:, :2].max(0)
        c = np.array(
            [[lo[0], lo[1]], [hi[0], lo[1]], [hi[0], hi[1]], [lo[0], hi[1]], [(lo[0] + hi[0]) / 2, lo[1]], [(lo[0] + hi[0]) / 2, hi[1]], [lo[0], (lo[1] + hi[1]) / 2], [hi[0], (lo[1] + hi[1]) / 2]]
        )
        return c @ T[:2, :2].T + T[:2, 3]


class DoorMover(RigidMover):
    """A door swinging about a vertical hinge at ``hinge``: shut at ``angle0``, open by ``swing``.

    One cycle: opening (``move`` s), open (``rest`` s), shutting (``move`` s), shut (``rest`` s),
    starting ``start`` s into the cycle. Its :attr:`path` is the arc of the door's middle.
    """

    def __init__(self, parts: list[tuple[Mesh, int]], width: float, height: float) -> None:
        super().__init__(parts, 0.5 * width + 0.1, height)
        self.width = width
        self.hinge = np.zeros(2)
        self.angle0 = 0.0
        self.swing = 1.4
        self.move = 1.5
        self.rest = 1.0
        self.start = 0.0

    def opening(self, t: float) -> float:
        """How far open (0 shut, 1 open) the door is at ``t``."""
        period = 2 * (self.move + self.rest)
        r = (t + self.start) % period
        if r < self.move:
            return 0.5 - 0.5 * math.cos(math.pi * r / self.move)
        if r < self.move + self.rest:
            return 1.0
        if r < 2 * self.move + self.rest:
            return 0.5 + 0.5 * math.cos(math.pi * (r - self.move - self.rest) / self.move)
        return 0.0

    def local(self, t: float) -> np.ndarray:
        a = self.angle0 + self.swing * self.opening(t)
        return _tf(_rot_z(a), (self.hinge[0], self.hinge[1], 0.0))

    def footprint(self) -> np.ndarray:
        a = self.angle0 + self.swing * np.linspace(0, 1, 12)
        r = np.linspace(0.2, 1.0, 4)[:, None, None] * self.width
        pts = self.hinge + r * np.stack([-np.sin(a), np.cos(a)], -1)[None]
        return pts.reshape(-1, 2)

    def set_path(self) -> None:
        self.path = Path2D(self.footprint()[-12:], False, 1.0, 0.0)


class CarriedBox(RigidMover):
    """A box held at hand height in front of a walking person (``carrier``)."""

    def __init__(self, parts: list[tuple[Mesh, int]], radius: float, height: float, carrier: Mover, ahead: float, z: float) -> None:
        super().__init__(parts, radius, height)
        self.carrier = carrier
        self.ahead, self.z = ahead, z

    def local(self, t: float) -> np.ndarray:
        pos, heading, dist, frac = self.carrier.path.state(t)
        bob = 0.012 * self.carrier.height * frac * math.cos(2 * (2 * np.pi * dist / self.carrier.stride + self.carrier.gait0))
        return _tf(_rot_z(heading), (pos[0], pos[1], 0.0)) @ _tf(t=(self.ahead, 0.0, self.z + bob))


# -- shapes -------------------------------------------------------------------------------------


def _materials(ctx: SceneContext, rng: np.random.Generator, n: int, photo: bool, width_m: float) -> list[int]:
    if photo:
        return [ctx.photo_material(rng, width_m * rng.uniform(0.6, 1.4)) for _ in range(n)]
    return [ctx.materials.add(rng) for _ in range(n)]


def box_parts(ctx: SceneContext, rng: np.random.Generator, sx: float, sy: float, sz: float, photo: bool = False) -> list[tuple[Mesh, int]]:
    """A box with its base at ``z = 0``; sometimes a band or lid of a second material."""
    m = _materials(ctx, rng, 2, photo, max(sx, sy, sz))
    parts = [(box_mesh(sx, sy, sz, (0, 0, sz / 2)), m[0])]
    u = rng.random()
    if u < 0.3:  # a band round the middle
        h = sz * rng.uniform(0.1, 0.25)
        parts.append((box_mesh(sx * 1.02, sy * 1.02, h, (0, 0, sz * rng.uniform(0.3, 0.7))), m[1]))
    elif u < 0.55:  # a lid
        h = sz * rng.uniform(0.08, 0.2)
        parts.append((box_mesh(sx * 1.04, sy * 1.04, h, (0, 0, sz - h / 2 + 0.01)), m[1]))
    return parts


def panel_parts(ctx: SceneContext, rng: np.random.Generator, w: float, h: float, th: float, photo: bool = False) -> list[tuple[Mesh, int]]:
    """A flat panel ``w`` wide (along y), ``h`` high and ``th`` thick (along x); sometimes framed."""
    m = _materials(ctx, rng, 2, photo, w)
    parts = [(box_mesh(th, w, h, (0, 0, h / 2)), m[0])]
    if rng.random() < 0.4:
        f = min(w, h) * rng.uniform(0.04, 0.09)
        t2 = th * 1.6
        parts += [
            (box_mesh(t2, w, f, (0, 0, f / 2)), m[1]),
            (box_mesh(t2, w, f, (0, 0, h - f / 2)), m[1]),
            (box_mesh(t2, f, h, (0, -w / 2 + f / 2, h / 2)), m[1]),
            (box_mesh(t2, f, h, (0, w / 2 - f / 2, h / 2)), m[1]),
        ]
    return parts


def drum_parts(ctx: SceneContext, rng: np.random.Generator, r: float, h: float, photo: bool = False) -> list[tuple[Mesh, int]]:
    m = _materials(ctx, rng, 1, photo, 2 * r)
    return [(cylinder_mesh(r, h, 24, r * rng.uniform(0.8, 1.0)), m[0])]


def _rigid(parts: list[tuple[Mesh, int]]) -> RigidMover:
    v = np.concatenate([m.v for m, _ in parts])
    return RigidMover(parts, float(np.linalg.norm(v[:, :2], axis=1).max()) + 0.05, float(v[:, 2].max()))


def _line(ctx: SceneContext, rng: np.random.Generator, dist: float, half: float, lateral: float = 0.0, across: bool = True, tilt: float = 0.35) -> np.ndarray:
    """A straight path at ``dist`` ahead of the first view: across it (or along it), ``half`` m each way."""
    yaw = rng.uniform(-0.3, 0.3)
    f = ctx.fwd(yaw)
    left = np.array([-f[1], f[0]])
    mid = ctx.home + dist * f + lateral * left
    a = math.atan2(left[1], left[0]) + rng.uniform(-tilt, tilt) if across else math.atan2(f[1], f[0]) + rng.uniform(-tilt, tilt)
    u = np.linspace(-half, half, 32)[:, None]
    return mid + u * np.array([math.cos(a), math.sin(a)])


def _dist(ctx: SceneContext, rng: np.random.Generator) -> float:
    return rng.uniform(ctx.dmin, max(ctx.dmin, ctx.dmax))


def _facing(ctx: SceneContext, rng: np.random.Generator, spread: float) -> float:
    """A yaw that turns an object's x axis (a panel's thickness) towards the first view, give or take ``spread``."""
    return ctx.yaw0 + rng.uniform(-spread, spread)


def _person(ctx: SceneContext, rng: np.random.Generator) -> Mover:
    m = Mover("person", 0, rng, ctx.materials)
    m.ground = ctx.ground
    return m


# -- the kinds ----------------------------------------------------------------------------------
# each proposes a unit (movers placed together, the first one leading) and redraws its motion per attempt


@dataclass
class Unit:
    movers: list
    propose: Callable[[int], None]  # draw the motion anew (attempt number)
    clearance: float | None = None  # how close to the camera; None: the scene's
    lead: object = None

    def __post_init__(self) -> None:
        self.lead = self.movers[0]


def _walker(ctx: SceneContext, rng: np.random.Generator, kind: str = "person") -> Unit:
    m = Mover(kind, 0, rng, ctx.materials)
    m.ground = ctx.ground

    def propose(attempt: int) -> None:
        size = 1.0 - 0.6 * attempt / 80
        m.path = make_path(rng, ctx.home, ctx.yaw0 + rng.uniform(-0.4, 0.4), ctx.dmin, ctx.dmax, kind, size)

    return Unit([m], propose)


def _slider(ctx: SceneContext, rng: np.random.Generator, m: RigidMover, dist: Callable[[], float], half: tuple[float, float], speed: tuple[float, float]) -> Callable[[int], None]:
    def propose(attempt: int) -> None:
        shrink = 1.0 - 0.5 * attempt / 80
        pts = _line(ctx, rng, dist(), rng.uniform(*half) * shrink, rng.uniform(-0.4, 0.4))
        m.path = Path2D(pts, False, rng.uniform(*speed), rng.uniform(0, 2 * np.pi))

    return propose


def _box(ctx: SceneContext, rng: np.random.Generator) -> RigidMover:
    """A box of a random size, on the floor or (about a third of them) lifted, at a random yaw."""
    sx, sy, sz = rng.uniform(0.3, 0.9), rng.uniform(0.3, 0.9), rng.uniform(0.3, 1.2)
    m = _rigid(box_parts(ctx, rng, sx, sy, sz))
    if rng.random() < 0.35:  # on a trolley or a hidden conveyor
        m.lift = rng.uniform(0.1, 0.6)
    m.yaw = ctx.yaw0 + rng.uniform(-np.pi, np.pi)
    return m


def _pausing(ctx: SceneContext, rng: np.random.Generator, m, half: tuple[float, float], speed: tuple[float, float], tilt: float = 0.35) -> Callable[[int], None]:
    """Proposals of a to-and-fro path for ``m`` (``half`` m each way, either direction) that holds
    still for 1 to 2.5 s at each end, the first hold a moment after the start."""

    def propose(attempt: int) -> None:
        shrink = 1.0 - 0.5 * attempt / 80
        pts = _line(ctx, rng, _dist(ctx, rng), rng.uniform(*half) * shrink, rng.uniform(-0.4, 0.4), tilt=tilt)
        if rng.random() < 0.5:
            pts = pts[::-1].copy()
        path = PausingPath(pts, rng.uniform(*speed), rng.uniform(1.0, 2.5))
        path.start = path.leg - rng.uniform(0.2, 0.8)
        m.path = path

    return propose


def box_slide(ctx: SceneContext, rng: np.random.Generator) -> Unit:
    m = _box(ctx, rng)
    m.spin = rng.uniform(-0.3, 0.3) if rng.random() < 0.4 else 0.0
    return Unit([m], _slider(ctx, rng, m, lambda: _dist(ctx, rng), (0.8, 2.0), (0.3, 1.0)))


def box_pause(ctx: SceneContext, rng: np.random.Generator) -> Unit:
    """A box (on the floor or a trolley) sliding to and fro across the view at 0.4 to 0.9 m/s,
    easing into a hold at each end: a mover that slows down and stops, of another kind than
    ``person_pause``."""
    m = _box(ctx, rng)
    return Unit([m], _pausing(ctx, rng, m, (0.5, 1.2), (0.4, 0.9)))


def panel_slide(ctx: SceneContext, rng: np.random.Generator) -> Unit:
    w, h, th = rng.uniform(0.5, 1.4), rng.uniform(0.4, 1.8), rng.uniform(0.02, 0.05)
    m = _rigid(panel_parts(ctx, rng, w, h, th))
    m.lift = rng.uniform(0.0, max(0.0, min(0.7, 2.2 - h)))
    m.yaw = _facing(ctx, rng, 0.6)
    return Unit([m], _slider(ctx, rng, m, lambda: _dist(ctx, rng), (0.8, 2.0), (0.3, 1.0)))


def door_swing(ctx: SceneContext, rng: np.random.Generator) -> Unit:
    w, h, th = rng.uniform(0.7, 1.0), rng.uniform(1.9, 2.15), rng.uniform(0.03, 0.05)
    mats = [ctx.materials.add(rng) for _ in range(3)]
    parts = [(box_mesh(th, w, h, (0, w / 2, h / 2)), mats[0])]
    if rng.random() < 0.5:  # panels moulded into the leaf
        for z0, z1 in ((0.15, 0.45), (0.55, 0.9)):
            parts.append((box_mesh(th * 1.3, w * 0.7, h * (z1 - z0), (0, w / 2, h * (z0 + z1) / 2)), mats[1]))
    hx = rng.choice([-1.0, 1.0])
    parts += [(box_mesh(0.05, 0.12, 0.025, (hx * (th / 2 + 0.03), w - 0.1, 1.0)), mats[2])]
    d = DoorMover(parts, w, h)

    def propose(attempt: int) -> None:
        f = ctx.fwd(rng.uniform(-0.35, 0.35))
        left = np.array([-f[1], f[0]])
        d.hinge = ctx.home + _dist(ctx, rng) * f + rng.uniform(-0.8, 0.8) * left
        d.angle0 = math.atan2(f[1], f[0]) + rng.uniform(-0.5, 0.5) + (np.pi / 2 if rng.random() < 0.5 else -np.pi / 2)
        d.swing = rng.choice([-1.0, 1.0]) * rng.uniform(1.0, 1.75)
        d.move, d.rest = rng.uniform(0.8, 2.0), rng.uniform(0.3, 1.5)
        d.start = rng.uniform(0, 2 * (d.move + d.rest))
        d.set_path()

    return Unit([d], propose)


def carried_box(ctx: SceneContext, rng: np.random.Generator) -> Unit:
    sx, sy, sz = rng.uniform(0.2, 0.45), rng.uniform(0.25, 0.55), rng.uniform(0.15, 0.45)
    parts = box_parts(ctx, rng, sx, sy, sz)
    if rng.random() < 0.65:  # carried by a person
        p = _person(ctx, rng)
        p.carry = True
        H = p.height
        box = CarriedBox(parts, 0.3, sz, p, 0.2 * H + sx / 2, 0.62 * H - sz / 2)

        def propose(attempt: int) -> None:
            size = 1.0 - 0.6 * attempt / 80
            p.path = make_path(rng, ctx.home, ctx.yaw0 + rng.uniform(-0.4, 0.4), ctx.dmin, ctx.dmax, "person", size)

        return Unit([p, box], propose)
    m = _rigid(parts)  # alone, at hand height
    m.lift = rng.uniform(0.6, 1.1)
    m.bob = rng.uniform(0.0, 0.03)
    m.yaw = ctx.yaw0 + rng.uniform(-np.pi, np.pi)

    def propose_alone(attempt: int) -> None:
        size = 1.0 - 0.6 * attempt / 80
        m.path = make_path(rng, ctx.home, ctx.yaw0 + rng.uniform(-0.4, 0.4), ctx.dmin, ctx.dmax, "person", size)

    return Unit([m], propose_alone)


def person_across(ctx: SceneContext, rng: np.random.Generator) -> Unit:
    p = _person(ctx, rng)

    def propose(attempt: int) -> None:
        shrink = 1.0 - 0.5 * attempt / 80
        pts = _line(ctx, rng, _dist(ctx, rng), rng.uniform(1.6, 2.6) * shrink, rng.uniform(-0.3, 0.3), tilt=0.25)
        p.path = Path2D(pts, False, rng.uniform(0.8, 1.5), rng.uniform(0, 2 * np.pi))

    return Unit([p], propose)


def person_towards(ctx: SceneContext, rng: np.random.Generator) -> Unit:
    p = _person(ctx, rng)

    def propose(attempt: int) -> None:
        near = max(0.9, ctx.dmin - 0.3)
        far = ctx.dmax + rng.uniform(0.3, 1.2) * (1.0 - 0.5 * attempt / 80)
        pts = _line(ctx, rng, 0.5 * (near + far), 0.5 * (far - near), rng.uniform(-0.4, 0.4), across=False, tilt=0.3)
        p.path = Path2D(pts, False, rng.uniform(0.6, 1.2), rng.uniform(0, 2 * np.pi))

    return Unit([p], propose, clearance=0.7)


def person_pause(ctx: SceneContext, rng: np.random.Generator) -> Unit:
    p = _person(ctx, rng)
    return Unit([p], _pausing(ctx, rng, p, (0.6, 1.5), (0.6, 1.2), tilt=0.8))


def close_large(ctx: SceneContext, rng: np.random.Generator) -> Unit:
    dist = rng.uniform(0.75, 1.1)
    view_w = 2 * dist * math.tan(ctx.hfov / 2)
    cover = rng.uniform(0.45, 0.7)
    shape = rng.choice(["panel", "box", "person"], p=[0.4, 0.3, 0.3])
    if shape == "person":
        p = _person(ctx, rng)
        dist = rng.uniform(0.65, 0.85)

        def propose_person(attempt: int) -> None:
            pts = _line(ctx, rng, dist, rng.uniform(1.0, 1.6), 0.0, tilt=0.15)
            p.path = Path2D(pts, False, rng.uniform(0.6, 1.1), rng.uniform(0, 2 * np.pi))

        return Unit([p], propose_person, clearance=0.3)
    h = ctx.cam_height + dist * math.tan(ctx.vfov / 2) + 0.2
    w = cover * view_w
    parts = panel_parts(ctx, rng, w, h, rng.uniform(0.03, 0.06)) if shape == "panel" else box_parts(ctx, rng, rng.uniform(0.4, 0.7), w, h)
    m = _rigid(parts)
    m.yaw = _facing(ctx, rng, 0.25)
    depth = 0.5 * (parts[0][0].v[:, 0].max() - parts[0][0].v[:, 0].min())

    def propose(attempt: int) -> None:
        pts = _line(ctx, rng, dist + depth, 0.5 * w + rng.uniform(0.6, 1.2), 0.0, tilt=0.15)
        m.path = Path2D(pts, False, rng.uniform(0.3, 0.8), rng.uniform(0, 2 * np.pi))

    return Unit([m], propose, clearance=0.3)


def camouflage(ctx: SceneContext, rng: np.random.Generator) -> Unit:
    u = rng.random()
    if u < 0.25:  # a person dressed in the scene's own photos
        p = _person(ctx, rng)
        photo = ctx.photo_material(rng, rng.uniform(0.3, 0.8))
        mats = [photo if n.startswith(("torso", "pelvis", "thigh", "shin", "uarm")) else mat for n, mat in zip(p.part_names, p.part_mats)]
        p.part_mats = mats
        p.tris = TriangleSet([Part(t, mat, p.class_id, 0) for t, mat in zip(p.templates, mats)])

        def propose_person(attempt: int) -> None:
            shrink = 1.0 - 0.5 * attempt / 80
            pts = _line(ctx, rng, _dist(ctx, rng), rng.uniform(1.0, 2.2) * shrink, rng.uniform(-0.4, 0.4))
            p.path = Path2D(pts, False, rng.uniform(0.6, 1.3), rng.uniform(0, 2 * np.pi))

        return Unit([p], propose_person)
    if u < 0.55:
        parts = box_parts(ctx, rng, rng.uniform(0.4, 1.0), rng.uniform(0.4, 1.0), rng.uniform(0.4, 1.3), photo=True)
    elif u < 0.85:
        h = rng.uniform(0.6, 1.8)
        parts = panel_parts(ctx, rng, rng.uniform(0.6, 1.4), h, rng.uniform(0.02, 0.05), photo=True)
    else:
        parts = drum_parts(ctx, rng, rng.uniform(0.2, 0.4), rng.uniform(0.5, 1.1), photo=True)
    m = _rigid(parts)
    m.yaw = _facing(ctx, rng, 0.6)
    m.lift = rng.uniform(0.0, 0.4) if rng.random() < 0.4 else 0.0
    return Unit([m], _slider(ctx, rng, m, lambda: _dist(ctx, rng), (0.8, 1.8), (0.3, 0.9)))


@dataclass(frozen=True)
class MoverKind:
    name: str
    summary: str
    build: Callable[[SceneContext, np.random.Generator], Unit]


#: every kind of the catalogue, by name
KINDS: dict[str, MoverKind] = {
    k.name: k
    for k in (
        MoverKind("person_walk", "a person on a random path (line, arc, loop or zig-zag), as in the default scenes", lambda c, r: _walker(c, r, "person")),
        MoverKind("dog", "a dog on a random path, as in the default scenes", lambda c, r: _walker(c, r, "dog")),
        MoverKind("box_slide", "a rigid box, on the floor or a trolley, sliding sideways across the view", box_slide),
        MoverKind("panel_slide", "a flat panel (sometimes framed) sliding sideways", panel_slide),
        MoverKind("box_pause", "a rigid box sliding to and fro, easing into a hold of 1 to 2.5 s at each end", box_pause),
        MoverKind("door_swing", "a door swinging about its hinge, open and shut, resting in between", door_swing),
        MoverKind("carried_box", "a box at hand height, carried by a walking person or alone on a path", carried_box),
        MoverKind("person_across", "a person walking straight across the whole view", person_across),
        MoverKind("person_towards", "a person walking towards the camera and away again", person_towards),
        MoverKind("person_pause", "a person holding still for 1 to 2.5 s at each end of the path", person_pause),
        MoverKind("close_large", "a large panel, box or person passing close, covering up to 70 % of the view", close_large),
        MoverKind("camouflage", "a box, panel, drum or person textured with crops of the scene's own frames", camouflage),
    )
}


def check_kinds(kinds: list[str]) -> None:
    bad = [k for k in kinds if k not in KINDS]
    if bad:
        raise ConfigError(f"synthetic.movers: unknown mover kind(s) {', '.join(map(repr, bad))}; the catalogue has {', '.join(KINDS)}")


# -- placement ----------------------------------------------------------------------------------


def in_view(K, ground: np.ndarray, times: list[float], poses: np.ndarray, depths: list[np.ndarray] | None = None, step: int = 4) -> Callable[[object], float]:
    """A function of a mover: the share of ``times`` at which a point of its axis (30, 60 or 90 % of
    its height) is in the view of the camera at ``poses`` (camera-to-world), and in front of
    ``depths`` (metres, subsampled by ``step``; 0 = no reading) where given."""
    inv = [np.linalg.inv(P) for P in poses]

    def visible(m) -> float:
        seen = 0
        lift = getattr(m, "lift", 0.0)
        for k, (t, Tinv) in enumerate(zip(times, inv)):
            xy = m.position(t)
            ok = False
            for frac in (0.3, 0.6, 0.9):
                pc = Tinv @ (ground @ np.array([xy[0], xy[1], lift + frac * m.height, 1.0]))
                if pc[2] < 0.3:
                    continue
                u, v = K.fx * pc[0] / pc[2] + K.cx, K.fy * pc[1] / pc[2] + K.cy
                if not (0.05 * K.width <= u < 0.95 * K.width and 0.05 * K.height <= v < 0.95 * K.height):
                    continue
                if depths is None:
                    ok = True
                    break
                real = depths[k][int(v) // step, int(u) // step]
                ok = ok or real <= 0 or real > pc[2] - 0.1
            seen += ok
        return seen / max(len(times), 1)

    return visible


def _footprint(m) -> np.ndarray:
    if isinstance(m, DoorMover):
        return m.footprint()
    return m.path.sample(64)


def _near(m, t: float) -> np.ndarray:
    """Ground points of ``m`` at ``t`` and how far they reach beyond them (for clearance)."""
    if isinstance(m, RigidMover) and not isinstance(m, CarriedBox):
        return m.outline(t)
    return m.position(t)[None]


def describe(movers: list) -> str:
    """``kind`` or ``kind x n`` for each kind, in order."""
    kinds = [m.catalogue_kind for m in movers if not isinstance(m, CarriedBox)]
    return ", ".join(k if kinds.count(k) == 1 else f"{k} x {kinds.count(k)}" for k in dict.fromkeys(kinds))


def build_movers(kinds: list[str], ctx: SceneContext, rng: np.random.Generator, attempts: int = 60) -> list:
    """One mover (two for a carried box) per catalogue kind, placed clear of walls, obstacles, the camera and each other.

    Each mover's ``catalogue_kind`` is the kind it was built for; ``instance_id`` is 0 (the scene assigns them).
    """
    check_kinds(kinds)
    placed: list[tuple[Unit, np.ndarray]] = []
    out = []
    for kind in kinds:
        unit = KINDS[kind].build(ctx, rng)
        clear = ctx.clearance if unit.clearance is None else unit.clearance
        best, best_bad = None, np.inf
        for attempt in range(attempts):
            unit.propose(attempt)
            lead = unit.lead
            traj = np.stack([lead.position(t) for t in ctx.t_check])
            bad = ctx.penalty(_footprint(lead))
            for t, c in zip(ctx.t_check, ctx.cam_xy):
                pts = _near(lead, t)
                r = 0.0 if pts.shape[0] > 1 else lead.radius
                bad += max(clear - (float(np.linalg.norm(pts - c, axis=1).min()) - r), 0.0)
            if ctx.visible is not None:  # real backgrounds: in view, not behind what the frames show
                bad += 5.0 * max(0.6 - ctx.visible(lead), 0.0)
            for o, ot in placed:
                bad += float(np.sum(np.maximum(lead.radius + o.lead.radius - np.linalg.norm(traj - ot, axis=1), 0)))
            if bad < best_bad:
                best, best_bad = _snapshot(unit), bad
            if bad == 0:
                break
        _restore(unit, best)
        if best_bad > 0:
            log.debug("%s: no placement clear of obstacles, camera and other movers (penalty %.2f)", kind, best_bad)
        placed.append((unit, np.stack([unit.lead.position(t) for t in ctx.t_check])))
        for m in unit.movers:
            m.catalogue_kind = kind
            m.ground = ctx.ground
            out.append(m)
    return out


_STATE = ("path", "hinge", "angle0", "swing", "move", "rest", "start")


def _snapshot(unit: Unit) -> list[dict]:
    return [{k: getattr(m, k) for k in _STATE if hasattr(m, k)} for m in unit.movers]


def _restore(unit: Unit, snap: list[dict]) -> None:
    for m, s in zip(unit.movers, snap):
        for k, v in s.items():
            setattr(m, k, v)


def set_instance(m, instance_id: int) -> None:
    """Give mover ``m`` its instance id (in its triangles too)."""
    m.instance_id = instance_id
    m.tris.inst[:] = instance_id


def keep_out(movers: list, duration: float) -> list[tuple[np.ndarray, float]]:
    """Ground points each mover passes and its radius: where static furniture must not stand."""
    out = []
    for m in movers:
        pts = np.stack([m.position(t) for t in np.linspace(0, duration, 80)])
        extra = [_footprint(m)] if not isinstance(m, CarriedBox) else []
        if isinstance(m, RigidMover) and not isinstance(m, CarriedBox):
            extra += [m.outline(t) for t in np.linspace(0, duration, 20)]
        out.append((np.concatenate([pts, *extra]), m.radius))
    return out


__all__ = ["KINDS", "MoverKind", "SceneContext", "RigidMover", "DoorMover", "CarriedBox", "build_movers", "describe", "fill_photos", "keep_out", "set_instance", "check_kinds"]
