"""Procedural materials of the simulator: random colours, the material table and the texture bank
that shades 3D points with noise, checker, stripe, gradient, wood, marble and dot patterns, and
photo materials (an image mapped onto each face along its dominant axis; camouflage movers wear
crops of the scene's own frames).
"""

from __future__ import annotations

import colorsys

import cv2
import numpy as np

from semslam.sim.geometry import _smoothstep

NOISE, CHECKER, STRIPES, GRADIENT, WOOD, MARBLE, DOTS, PHOTO = range(8)
_SCALES = {  # metres per texture period, per kind
    NOISE: (0.15, 1.2),
    CHECKER: (0.04, 0.45),
    STRIPES: (0.03, 0.35),
    GRADIENT: (0.6, 3.0),
    WOOD: (0.04, 0.25),
    MARBLE: (0.25, 1.2),
    DOTS: (0.04, 0.2),
}


def _random_color(rng: np.random.Generator, hue: float | None = None) -> np.ndarray:
    h = rng.random() if hue is None else hue % 1.0
    s = rng.uniform(0.1, 0.9)
    v = rng.uniform(0.25, 0.95)
    return np.array(colorsys.hsv_to_rgb(h, s, v))


class Materials:
    """A table of procedural materials; rows are gathered per pixel when shading."""

    def __init__(self) -> None:
        self._rows: list[tuple] = []
        self.photos: list[np.ndarray] = []  # H x W x 3 float32 images of the photo materials
        self.photo_of: dict[int, int] = {}  # material row -> index into ``photos``

    def add(self, rng: np.random.Generator, kind: int | None = None, scale: float | None = None) -> int:
        k = int(rng.integers(0, 7)) if kind is None else kind
        lo, hi = _SCALES[k]
        sc = float(np.exp(rng.uniform(np.log(lo), np.log(hi)))) if scale is None else scale
        c1 = _random_color(rng)
        # the second colour: a related hue (tone-on-tone) or a contrasting one
        hue2 = colorsys.rgb_to_hsv(*c1)[0] + (rng.uniform(-0.08, 0.08) if rng.random() < 0.5 else rng.random())
        c2 = _random_color(rng, hue2)
        d = rng.normal(size=3)
        d /= np.linalg.norm(d)
        off = rng.uniform(-50.0, 50.0, 3)
        sharp = rng.uniform(0.05, 0.9)
        self._rows.append((k, sc, c1, c2, d, off, sharp))
        return len(self._rows) - 1

    def add_dull(self, rng: np.random.Generator, kind: int | None = None) -> int:
        """A material as :meth:`add`, in the black, grey and faded colours of office upholstery and plastics."""
        i = self.add(rng, kind)
        k, sc, c1, c2, d, off, sharp = self._rows[i]
        v = rng.uniform(0.06, 0.55)
        s = rng.uniform(0.0, 0.3)
        h = rng.random()
        c1 = np.array(colorsys.hsv_to_rgb(h, s, v))
        c2 = np.array(colorsys.hsv_to_rgb(h, s * rng.uniform(0.5, 1.0), np.clip(v * rng.uniform(0.6, 1.4), 0.03, 0.7)))
        self._rows[i] = (k, sc, c1, c2, d, off, sharp)
        return i

    def add_photo(self, image: np.ndarray, rng: np.random.Generator, width_m: float) -> int:
        """A material showing ``image`` (H x W x 3 uint8 RGB), ``width_m`` metres wide, tiled mirrored.

        Texture points are projected along their surface's dominant axis (each face of a box
        shows the image), at a random offset.
        """
        self.photos.append(np.ascontiguousarray(image, np.float32) * np.float32(1.0 / 255.0))
        off = rng.uniform(0.0, 1.0, 3) * width_m
        self._rows.append((PHOTO, float(width_m), np.ones(3), np.zeros(3), np.array([1.0, 0.0, 0.0]), off, 0.5))
        self.photo_of[len(self._rows) - 1] = len(self.photos) - 1
        return len(self._rows) - 1

    def freeze(self) -> None:
        r = self._rows
        self.kind = np.array([x[0] for x in r], np.int8)
        self.scale = np.array([x[1] for x in r], np.float32)
        self.c1 = np.array([x[2] for x in r], np.float32)
        self.c2 = np.array([x[3] for x in r], np.float32)
        self.dir = np.array([x[4] for x in r], np.float32)
        self.offset = np.array([x[5] for x in r], np.float32)
        self.sharp = np.array([x[6] for x in r], np.float32)

    def __len__(self) -> int:
        return len(self._rows)


class TextureBank:
    """Tileable fractal noise tiles, looked up in two oblique planes to texture 3D points."""

    def __init__(self, rng: np.random.Generator, size: int = 256) -> None:
        self.size = size
        self.tiles = [self._fbm(rng, size, beta) for beta in (1.9, 1.2)]
        # two random orthonormal 2D projections of 3D space (no surface is degenerate for both)
        self.proj = []
        for _ in range(2):
            Q, _r = np.linalg.qr(rng.normal(size=(3, 3)))
            self.proj.append((Q[:, :2].T * size).astype(np.float32))

    @staticmethod
    def _fbm(rng: np.random.Generator, size: int, beta: float) -> np.ndarray:
        white = rng.normal(size=(size, size))
        fx = np.fft.fftfreq(size)[:, None]
        fy = np.fft.fftfreq(size)[None, :]
        f = np.sqrt(fx * fx + fy * fy)
        f[0, 0] = 1.0
        amp = 1.0 / f**beta
        amp[0, 0] = 0.0
        amp[f > 0.35] = 0.0
        img = np.real(np.fft.ifft2(np.fft.fft2(white) * amp))
        lo, hi = np.percentile(img, [1, 99])
        img = np.clip((img - lo) / (hi - lo), 0.0, 1.0)
        return ((img - 0.5) * 0.85 + 0.25).astype(np.float32)

    def noise3(self, q: np.ndarray, tile: int = 0) -> np.ndarray:
        """Noise in [0, 1] at 3D points ``q`` (float32 n x 3, in texture periods), seamless everywhere."""
        t = self.tiles[tile]
        n = len(q)
        q3 = np.ascontiguousarray(q, np.float32).reshape(-1, 1, 3)
        cols = 1024  # remap wants maps smaller than 32767 on a side, and is fastest on wide ones
        n0 = (n // cols) * cols
        acc = np.empty(n, np.float32)
        for k, P in enumerate(self.proj):
            uv = cv2.transform(q3, P)
            f = uv * np.float32(1.0 / self.size)  # uv mod size (np.mod is slow on float32)
            np.floor(f, out=f)
            f *= np.float32(self.size)
            uv -= f
            for a, b, shape in ((0, n0, (-1, cols, 2)), (n0, n, (1, -1, 2))):
                if b <= a:
                    continue
                r = cv2.remap(t, uv[a:b].reshape(shape), None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP).reshape(-1)
                if k == 0:
                    acc[a:b] = r
                else:
                    acc[a:b] += r
        return acc  # the tiles are scaled so that the sum of the two lookups is centred on 0.5

    def _pattern(self, q: np.ndarray, k: int, d: np.ndarray, sharp: float) -> tuple[np.ndarray, np.ndarray]:
        """Mixing weight in [0, 1] of texture kind ``k`` at points ``q`` (in texture periods), and the base noise."""
        nz = self.noise3(q)
        if k == NOISE:
            return nz, nz
        if k == CHECKER:
            fl = np.floor(q).reshape(-1, 1, 3)
            s = cv2.transform(fl, np.ones((1, 3), np.float32)).reshape(-1) * np.float32(0.5)
            par = s - np.floor(s)
            par *= 2.0
            return 0.8 * par + 0.2 * nz, nz
        proj = q @ d
        if k == STRIPES:
            s = np.sin((2 * np.pi) * proj)
            return 0.85 * _smoothstep((s + sharp) / (2 * sharp)) + 0.15 * nz, nz
        if k == GRADIENT:
            return 0.5 + 0.4 * np.sin(np.pi * proj) + 0.3 * (nz - 0.5), nz
        if k == WOOD:
            radial = q - proj[:, None] * d
            r = np.sqrt(np.einsum("ij,ij->i", radial, radial))
            ring = np.mod(r * 0.5 + 1.5 * nz, 1.0)
            return ring**2.5 * 0.85 + 0.15 * nz, nz
        if k == MARBLE:
            turb = self.noise3(q * 2.3 + 7.0, tile=1)
            return 1.0 - np.abs(np.sin((2 * np.pi) * (proj + 1.2 * nz + 0.6 * turb))) ** 0.35, nz
        fine = self.noise3(q * 1.7, tile=1)  # DOTS
        return _smoothstep((fine - 0.62) / 0.06) * 0.9 + 0.1 * nz, nz

    @staticmethod
    def _photo(q: np.ndarray, normals: np.ndarray | None, image: np.ndarray) -> np.ndarray:
        """Colours of ``image`` at points ``q`` (in image widths), projected along each normal's dominant axis."""
        h, w = image.shape[:2]
        if normals is None:
            axis = np.zeros(len(q), np.int64)
        else:
            axis = np.argmax(np.abs(normals), axis=1)
        a = np.where(axis == 0, q[:, 1], q[:, 0])
        b = np.where(axis == 2, q[:, 1], q[:, 2])
        uv = np.stack([a * w, -b * w], 1).astype(np.float32)
        period = np.float32([2 * w, 2 * h])
        uv -= np.floor(uv / period) * period  # mirrored tiling: fold into [0, 2w) x [0, 2h)
        uv = np.where(uv >= period / 2, period - 1 - uv, uv)
        np.clip(uv, 0, np.float32([w - 1, h - 1]), out=uv)
        n = len(uv)
        cols = 1024  # remap wants maps smaller than 32767 on a side
        pad = np.zeros((-n % cols, 2), np.float32)
        grid = np.concatenate([uv, pad]).reshape(-1, cols, 2)
        return cv2.remap(image, grid, None, cv2.INTER_LINEAR).reshape(-1, 3)[:n]

    def albedo(self, p: np.ndarray, mat: np.ndarray, M: Materials, light: np.ndarray | None = None, normals: np.ndarray | None = None) -> np.ndarray:
        """Surface colour (N x 3 float32 in [0, 1]) of texture-space points ``p`` with materials ``mat``.

        Pixels are grouped by material so that each group is shaded with scalar parameters;
        ``light`` (N,), if given, multiplies the result. ``normals`` (N x 3, in texture space)
        pick the projection of photo materials.
        """
        n = len(p)
        if n == 0:
            return np.zeros((0, 3), np.float32)
        if getattr(self, "_mix_for", None) is not M:
            self._mix = np.stack([M.c1, M.c2 - M.c1], axis=2).astype(np.float32)  # M x 3 x 2
            self._mix_for = M
        mat16 = mat.astype(np.int16 if len(M) < 32000 else np.int32)
        order = np.argsort(mat16, kind="stable")
        counts = np.bincount(mat16, minlength=len(M))
        ps = np.take(p, order, axis=0).astype(np.float32, copy=False)
        ls = light[order] if light is not None else None
        out = np.empty((n, 3), np.float32)
        start = 0
        for m in np.flatnonzero(counts):
            end = start + int(counts[m])
            inv = 1.0 / float(M.scale[m])
            A = np.concatenate([np.eye(3) * inv, (M.offset[m] * inv)[:, None]], 1).astype(np.float32)
            q = cv2.transform(ps[start:end].reshape(-1, 1, 3), A).reshape(-1, 3)
            if M.kind[m] == PHOTO:
                ns = None if normals is None else np.take(normals, order[start:end], axis=0)
                col = self._photo(q, ns, M.photos[M.photo_of[int(m)]])
                out[start:end] = col * ls[start:end, None] if ls is not None else col
                start = end
                continue
            t, nz = self._pattern(q, int(M.kind[m]), M.dir[m], float(M.sharp[m]))
            t = np.clip(t, 0.0, 1.0)
            shade = 0.88 + 0.24 * nz
            if ls is not None:
                shade *= ls[start:end]
            w = np.empty((end - start, 1, 2), np.float32)
            w[:, 0, 0] = shade
            w[:, 0, 1] = t * shade
            out[start:end] = cv2.transform(w, self._mix[m]).reshape(-1, 3)  # c1 * shade + (c2 - c1) * t * shade
            start = end
        inv = np.empty_like(order)
        inv[order] = np.arange(n, dtype=order.dtype)
        return np.take(out, inv, axis=0)
