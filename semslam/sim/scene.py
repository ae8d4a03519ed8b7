"""The static room of the simulator: walls, floor, ceiling and their details, and furniture built
from boxes, cylinders and ellipsoids, placed clear of the camera and the movers' paths.

World frame of the room: ``z`` up, floor at ``z = 0``, the room spans
``[0, Lx] x [0, Ly] x [0, Lz]``.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from semslam.classes import class_id
from semslam.sim.geometry import Mesh, Part, _rot_y, _rot_z, _tf, box_mesh, cylinder_mesh, ellipsoid_mesh
from semslam.sim.materials import CHECKER, DOTS, GRADIENT, MARBLE, NOISE, STRIPES, WOOD, Materials

log = logging.getLogger(__name__)


@dataclass
class StaticObject:
    """Ground truth of one static object (axis-aligned box in world coordinates)."""

    instance_id: int
    class_id: int
    class_name: str
    center: np.ndarray
    extent: np.ndarray


# -- the room scene ----------------------------------------------------------------------------


def _box_part(sx, sy, sz, center, mat, cid, iid) -> Part:
    return Part(box_mesh(sx, sy, sz, center), mat, cid, iid)


def _furniture(kind: str, rng: np.random.Generator, M: Materials) -> tuple[list[tuple[Mesh, int]], bool]:
    """Meshes of one piece of furniture in its own frame (floor at z=0, front towards +x); and whether it stands against a wall."""
    out: list[tuple[Mesh, int]] = []
    m1, m2 = M.add(rng), M.add(rng)
    if kind == "table":
        h = rng.uniform(0.68, 0.78)
        th = rng.uniform(0.025, 0.05)
        if rng.random() < 0.3:
            r = rng.uniform(0.35, 0.6)
            out.append((cylinder_mesh(r, th, 28).transformed(_tf(t=(0, 0, h - th))), m1))
            out.append((cylinder_mesh(0.04, h - th, 10), m2))
            out.append((cylinder_mesh(r * 0.5, 0.03, 20), m2))
        else:
            w, d = rng.uniform(0.8, 1.8), rng.uniform(0.6, 1.0)
            out.append((box_mesh(d, w, th, (0, 0, h - th / 2)), m1))
            ins = rng.uniform(0.03, 0.1)
            round_legs = rng.random() < 0.5
            lr = rng.uniform(0.025, 0.045)
            for sx in (-1, 1):
                for sy in (-1, 1):
                    x, y = sx * (d / 2 - ins - lr), sy * (w / 2 - ins - lr)
                    if round_legs:
                        out.append((cylinder_mesh(lr, h - th, 10).transformed(_tf(t=(x, y, 0))), m2))
                    else:
                        out.append((box_mesh(2 * lr, 2 * lr, h - th, (x, y, (h - th) / 2)), m2))
        return out, rng.random() < 0.3
    if kind == "chair":
        s = rng.uniform(0.4, 0.52)
        sh = rng.uniform(0.42, 0.5)
        out.append((box_mesh(s, s, 0.05, (0, 0, sh)), m1))
        lr = rng.uniform(0.015, 0.03)
        for sx in (-1, 1):
            for sy in (-1, 1):
                out.append((box_mesh(2 * lr, 2 * lr, sh - 0.025, (sx * (s / 2 - lr), sy * (s / 2 - lr), (sh - 0.025) / 2)), m2))
        bh = rng.uniform(0.35, 0.5)
        out.append((box_mesh(0.04, s, bh, (-s / 2 + 0.02, 0, sh + 0.025 + bh / 2)), m1 if rng.random() < 0.5 else m2))
        return out, False
    if kind == "office_chair":  # mostly in the dull colours of real ones
        if rng.random() < 0.6:
            m1 = M.add_dull(rng)
        if rng.random() < 0.8:
            m2 = M.add_dull(rng)
        return _office_chair(rng, M, m1, m2), False
    if kind == "cabinet":
        w, d, h = rng.uniform(0.5, 1.6), rng.uniform(0.35, 0.6), rng.uniform(0.7, 2.0)
        out.append((box_mesh(d, w, h - 0.08, (0, 0, 0.08 + (h - 0.08) / 2)), m1))
        out.append((box_mesh(d - 0.04, w - 0.04, 0.08, (0.0, 0, 0.04)), m2))
        doors = int(rng.integers(1, 4))
        dw = (w - 0.04) / doors
        m3 = M.add(rng)
        for k in range(doors):
            y = -w / 2 + 0.02 + dw * (k + 0.5)
            out.append((box_mesh(0.02, dw - 0.015, h - 0.14, (d / 2 + 0.01, y, 0.08 + (h - 0.08) / 2)), m2))
            out.append((box_mesh(0.03, 0.02, 0.14, (d / 2 + 0.035, y + 0.35 * dw * (1 if k % 2 else -1), 0.08 + (h - 0.08) * 0.55)), m3))
        return out, True
    if kind == "sofa":
        w, d = rng.uniform(1.4, 2.4), rng.uniform(0.8, 1.0)
        bh, ah, backh = rng.uniform(0.35, 0.45), rng.uniform(0.55, 0.68), rng.uniform(0.8, 0.95)
        arm = rng.uniform(0.12, 0.22)
        out.append((box_mesh(d, w, bh - 0.08, (0, 0, 0.08 + (bh - 0.08) / 2)), m1))
        out.append((box_mesh(0.2, w, backh - 0.08, (-d / 2 + 0.1, 0, 0.08 + (backh - 0.08) / 2)), m1))
        for s in (-1, 1):
            out.append((box_mesh(d, arm, ah - 0.08, (0, s * (w / 2 - arm / 2), 0.08 + (ah - 0.08) / 2)), m1))
        n = int(rng.integers(2, 4))
        cw = (w - 2 * arm) / n
        for k in range(n):
            y = -w / 2 + arm + cw * (k + 0.5)
            out.append((box_mesh(d - 0.25, cw - 0.02, 0.12, (0.1, y, bh + 0.06)), m2))
            out.append((box_mesh(0.12, cw - 0.04, backh - bh - 0.15, (-d / 2 + 0.26, y, bh + 0.12 + (backh - bh - 0.15) / 2)), m2))
        for sx in (-1, 1):
            for sy in (-1, 1):
                out.append((cylinder_mesh(0.03, 0.08, 8).transformed(_tf(t=(sx * (d / 2 - 0.06), sy * (w / 2 - 0.06), 0))), M.add(rng)))
        return out, True
    if kind == "tv":
        w = rng.uniform(0.7, 1.5)
        h = w * 9 / 16
        zc = rng.uniform(0.95, 1.3)
        screen = M.add(rng, kind=int(rng.choice([NOISE, GRADIENT, STRIPES, DOTS])))
        out.append((box_mesh(0.06, w, h, (0, 0, zc)), m1))
        out.append((box_mesh(0.005, w - 0.04, h - 0.04, (0.032, 0, zc)), screen))
        out.append((box_mesh(0.05, 0.08, zc - h / 2, (-0.02, 0, (zc - h / 2) / 2)), m2))
        out.append((box_mesh(0.4, 0.5, 0.03, (0, 0, 0.015)), m2))
        return out, True
    if kind == "plant":
        pr = rng.uniform(0.12, 0.25)
        ph = rng.uniform(0.2, 0.45)
        out.append((cylinder_mesh(pr * 0.75, ph, 18, r_top=pr), m1))
        leaves = M.add(rng)
        leaves2 = M.add(rng)
        top = max(rng.uniform(0.5, 1.6), ph + 0.1)  # a tall pot under a short stem: leaves sit on the pot
        out.append((cylinder_mesh(0.02, top - ph * 0.5, 8).transformed(_tf(t=(0, 0, ph * 0.5))), m2))
        for k in range(int(rng.integers(3, 8))):
            r = rng.uniform(0.12, 0.3) * (0.5 + top / 2)
            z = rng.uniform(ph + 0.1, top)
            off = rng.normal(scale=0.12, size=2)
            out.append(
                (ellipsoid_mesh(r, r * rng.uniform(0.6, 1.0), r * rng.uniform(0.5, 1.0), 6, 10).transformed(_tf(_rot_z(rng.uniform(0, 6.3)), (off[0], off[1], z))), leaves if k % 2 else leaves2)
            )
        return out, False
    # box (a stack of one to three cardboard-like boxes)
    z = 0.0
    s0 = rng.uniform(0.3, 0.7)
    for k in range(int(rng.integers(1, 4))):
        sx, sy, sz = s0 * rng.uniform(0.6, 1.0), s0 * rng.uniform(0.6, 1.2), rng.uniform(0.2, 0.5)
        out.append((box_mesh(sx, sy, sz).transformed(_tf(_rot_z(rng.uniform(-0.25, 0.25)), (rng.uniform(-0.04, 0.04), rng.uniform(-0.04, 0.04), z + sz / 2))), m1 if k % 2 == 0 else m2))
        z += sz
        s0 *= 0.85
    return out, rng.random() < 0.4


def _office_chair(rng: np.random.Generator, M: Materials, fabric: int, frame: int) -> list[tuple[Mesh, int]]:
    """A swivel office chair: five-spoke base on casters, gas column, seat, a tilted backrest
    (square or rounded, low or tall), sometimes armrests. Its build and size vary widely: seen
    from the side or the back it has a person's outline at a desk, which a person detector must
    learn to tell apart."""
    out: list[tuple[Mesh, int]] = []
    spoke = rng.uniform(0.26, 0.36)
    base_z = rng.uniform(0.06, 0.1)
    yaw0 = rng.uniform(0, 2 * np.pi / 5)
    caster = M.add(rng) if rng.random() < 0.3 else frame
    for k in range(5):
        a = yaw0 + 2 * np.pi * k / 5
        R = _rot_z(a)
        out.append((box_mesh(spoke, 0.045, 0.035, (spoke / 2, 0, base_z)).transformed(_tf(R)), frame))
        c = R @ np.array([spoke - 0.02, 0.0, 0.0])
        out.append((ellipsoid_mesh(0.028, 0.022, 0.028, 5, 8).transformed(_tf(t=(c[0], c[1], 0.028))), caster))
    sh = rng.uniform(0.42, 0.56)
    cr = rng.uniform(0.022, 0.04)
    out.append((cylinder_mesh(cr, sh - base_z, 10).transformed(_tf(t=(0, 0, base_z))), frame))
    sw, sd, st = rng.uniform(0.42, 0.54), rng.uniform(0.4, 0.52), rng.uniform(0.05, 0.11)
    if rng.random() < 0.5:
        out.append((box_mesh(sd, sw, st, (0, 0, sh + st / 2)), fabric))
    else:
        out.append((ellipsoid_mesh(sd / 2, sw / 2, st / 2 + 0.01, 6, 14).transformed(_tf(t=(0, 0, sh + st / 2))), fabric))
    bw = sw * rng.uniform(0.8, 1.05)
    bh = rng.uniform(0.35, 0.8)  # low backrest to a tall executive one
    bt = rng.uniform(0.04, 0.1)
    gap = rng.uniform(0.06, 0.16)
    tilt = rng.uniform(0.05, 0.3)  # leaning back
    back_fabric = fabric if rng.random() < 0.75 else M.add(rng)
    pivot = np.array([-sd / 2 + bt / 2, 0.0, sh + st + gap])
    R = _rot_y(-tilt)
    if rng.random() < 0.5:
        back = box_mesh(bt, bw, bh, (0, 0, bh / 2))
    else:
        back = ellipsoid_mesh(bt / 2 + 0.01, bw / 2, bh / 2, 8, 14).transformed(_tf(t=(0, 0, bh / 2)))
    out.append((back.transformed(_tf(R, pivot)), back_fabric))
    out.append((box_mesh(0.03, 0.05, gap + 0.12, (-sd / 2 + bt / 2 - 0.015, 0, sh + st + gap / 2 - 0.04)), frame))  # the backrest's support
    if rng.random() < 0.5:  # armrests
        ah = rng.uniform(0.18, 0.26)
        for s in (-1, 1):
            y = s * (sw / 2 - 0.02)
            out.append((box_mesh(0.04, 0.03, ah, (0, y, sh + st + ah / 2)), frame))
            out.append((box_mesh(rng.uniform(0.22, 0.3), 0.06, 0.03, (0.02, y, sh + st + ah)), frame))
    return out


FURNITURE_KINDS = ("table", "chair", "cabinet", "sofa", "tv", "plant", "box")


def _rect_dist(p: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Distance of 2D points to an axis-aligned rectangle (0 inside)."""
    d = np.maximum(np.maximum(lo - p, p - hi), 0.0)
    return np.linalg.norm(d, axis=-1)


def room_parts(rng: np.random.Generator, M: Materials, room_size: np.ndarray) -> list[Part]:
    """The parts of the empty room of size ``room_size`` (Lx, Ly, Lz): floor, ceiling, walls,
    baseboards, a door, pictures and sometimes a rug (all class wall / floor / ceiling, instance 0)."""
    Lx, Ly, Lz = room_size
    wall, floor, ceiling = class_id("wall"), class_id("floor"), class_id("ceiling")
    P: list[Part] = []
    t = 0.1
    fm = M.add(rng, kind=int(rng.choice([WOOD, CHECKER, MARBLE, NOISE, STRIPES])))
    P.append(_box_part(Lx + 2 * t, Ly + 2 * t, t, (Lx / 2, Ly / 2, -t / 2), fm, floor, 0))
    P.append(_box_part(Lx + 2 * t, Ly + 2 * t, t, (Lx / 2, Ly / 2, Lz + t / 2), M.add(rng), ceiling, 0))
    same = rng.random() < 0.4
    wm = M.add(rng)
    walls = [((t, Ly, Lz), (-t / 2, Ly / 2, Lz / 2)), ((t, Ly, Lz), (Lx + t / 2, Ly / 2, Lz / 2)), ((Lx, t, Lz), (Lx / 2, -t / 2, Lz / 2)), ((Lx, t, Lz), (Lx / 2, Ly + t / 2, Lz / 2))]
    for size, c in walls:
        P.append(_box_part(*size, c, wm if same else M.add(rng), wall, 0))
    # baseboards, a door, pictures, a rug: more texture for tracking, still wall / floor
    bm = M.add(rng)
    bh = rng.uniform(0.05, 0.12)
    P.append(_box_part(0.015, Ly, bh, (0.0075, Ly / 2, bh / 2), bm, wall, 0))
    P.append(_box_part(0.015, Ly, bh, (Lx - 0.0075, Ly / 2, bh / 2), bm, wall, 0))
    P.append(_box_part(Lx, 0.015, bh, (Lx / 2, 0.0075, bh / 2), bm, wall, 0))
    P.append(_box_part(Lx, 0.015, bh, (Lx / 2, Ly - 0.0075, bh / 2), bm, wall, 0))
    for k in range(int(rng.integers(2, 6))):
        side = int(rng.integers(0, 4))
        w, h = rng.uniform(0.3, 1.2), rng.uniform(0.3, 0.9)
        if k == 0:  # the door
            w, h = rng.uniform(0.8, 1.0), rng.uniform(1.95, 2.1)
            zc = h / 2
        else:
            zc = rng.uniform(1.1, 1.9)
        along = Ly if side < 2 else Lx
        a = rng.uniform(w / 2 + 0.2, along - w / 2 - 0.2)
        d = 0.03
        if side == 0:
            size, c = (d, w, h), (d / 2, a, zc)
        elif side == 1:
            size, c = (d, w, h), (Lx - d / 2, a, zc)
        elif side == 2:
            size, c = (w, d, h), (a, d / 2, zc)
        else:
            size, c = (w, d, h), (a, Ly - d / 2, zc)
        P.append(_box_part(*size, c, M.add(rng), wall, 0))
    if rng.random() < 0.6:
        rw, rd = rng.uniform(1.0, min(3.0, Lx - 1)), rng.uniform(0.8, min(2.5, Ly - 1))
        P.append(_box_part(rw, rd, 0.006, (rng.uniform(rw / 2 + 0.3, Lx - rw / 2 - 0.3), rng.uniform(rd / 2 + 0.3, Ly - rd / 2 - 0.3), 0.003), M.add(rng), floor, 0))
    return P


def place_furniture(
    rng: np.random.Generator,
    M: Materials,
    room_size: np.ndarray,
    count: int,
    cam_xy: np.ndarray,
    keep_out: list[tuple[np.ndarray, float]],
    parts: list[Part],
    office_chairs: int = 0,
) -> list[StaticObject]:
    """Place up to ``count`` random pieces of furniture in the room, then up to ``office_chairs``
    swivel office chairs (class ``chair``); append their parts to ``parts``.

    A piece stays inside the room, clear of the camera path (ground-plane points ``cam_xy``), of
    the pieces placed before it, and of each ``(points, radius)`` in ``keep_out`` (the movers'
    ground-plane paths); a piece with no free place is skipped. Instance ids count from 1.
    """
    Lx, Ly, _ = room_size
    placed: list[tuple[np.ndarray, np.ndarray]] = []
    objects: list[StaticObject] = []
    order = list(rng.permutation(FURNITURE_KINDS))
    iid = 1
    for k in range(count + office_chairs):
        if k >= count:
            kind = "office_chair"
        else:
            kind = order[k % len(order)]
            if k % len(order) == len(order) - 1:
                order = list(rng.permutation(FURNITURE_KINDS))
        meshes, at_wall = _furniture(kind, rng, M)
        local = Mesh.merge([m for m, _ in meshes])
        lmin = local.v.min(0)
        ok = False
        for _attempt in range(60):
            if at_wall:
                side = int(rng.integers(0, 4))
                yaw = (0.0, np.pi, np.pi / 2, -np.pi / 2)[side]
                depth = -lmin[0] + 0.02
                if side == 0:
                    pos = (depth, rng.uniform(0.3, Ly - 0.3))
                elif side == 1:
                    pos = (Lx - depth, rng.uniform(0.3, Ly - 0.3))
                elif side == 2:
                    pos = (rng.uniform(0.3, Lx - 0.3), depth)
                else:
                    pos = (rng.uniform(0.3, Lx - 0.3), Ly - depth)
                yaw += rng.normal(0, 0.02)
            else:
                yaw = rng.uniform(-np.pi, np.pi) if rng.random() < 0.5 else rng.integers(0, 4) * np.pi / 2 + rng.normal(0, 0.1)
                pos = (rng.uniform(0.3, Lx - 0.3), rng.uniform(0.3, Ly - 0.3))
            Tw = _tf(_rot_z(float(yaw)), (pos[0], pos[1], 0.0))
            wv = local.v @ Tw[:3, :3].T + Tw[:3, 3]
            lo, hi = wv.min(0), wv.max(0)
            if lo[0] < 0.005 or lo[1] < 0.005 or hi[0] > Lx - 0.005 or hi[1] > Ly - 0.005:
                continue
            clearance = 0.7 if hi[2] < 1.2 else 1.4
            if _rect_dist(cam_xy, lo[:2], hi[:2]).min() < clearance:
                continue
            if any(_rect_dist(mp, lo[:2], hi[:2]).min() < radius + 0.1 for mp, radius in keep_out):
                continue
            if any(np.all(lo[:2] < phi[:2] + 0.08) and np.all(plo[:2] < hi[:2] + 0.08) for plo, phi in placed):
                continue
            ok = True
            break
        if not ok:
            log.debug("furniture %d (%s): no free place found, skipped", k, kind)
            continue
        name = "chair" if kind == "office_chair" else str(kind)
        cid = class_id(name)
        for mesh, mat in meshes:
            parts.append(Part(mesh.transformed(Tw), mat, cid, iid))
        placed.append((lo, hi))
        objects.append(StaticObject(iid, cid, name, (lo + hi) / 2, hi - lo))
        iid += 1
    return objects
