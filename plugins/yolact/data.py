"""COCO-format instance data for YOLACT: reading, augmentation, splitting, batching.

A data folder holds ``annotations.json`` (COCO instances: polygons or RLE)
and the images it names, relative to the folder. Images may carry a
``scene`` field; the train/validation split then keeps whole scenes apart.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
from pycocotools import mask as mask_utils

from semslam import SourceError
from semslam_plugins.yolact.config import PIXEL_MEAN_RGB, PIXEL_STD_RGB
from semslam_plugins.yolact.loss import Target

log = logging.getLogger(__name__)

ANNOTATIONS = "annotations.json"


def annotations_path(data_dir: str | Path) -> Path:
    p = Path(data_dir)
    return p if p.suffix == ".json" else p / ANNOTATIONS


def read_coco(data_dir: str | Path) -> dict[str, Any]:
    """Read and sanity-check a COCO instances json; raise :class:`SourceError` naming the file."""
    path = annotations_path(data_dir)
    try:
        coco = json.loads(path.read_text())
    except OSError as e:
        raise SourceError(f"{path}: cannot read COCO annotations ({e.strerror or e}); render a set with `semslam yolact render`") from e
    except json.JSONDecodeError as e:
        raise SourceError(f"{path}: not valid JSON ({e})") from e
    for key in ("images", "annotations", "categories"):
        if key not in coco or not isinstance(coco[key], list):
            raise SourceError(f"{path}: expected a COCO instances file with a list {key!r}")
    if not coco["categories"]:
        raise SourceError(f"{path}: no categories")
    return coco


def ann_to_mask(ann: dict[str, Any], h: int, w: int) -> np.ndarray:
    """Decode a polygon / RLE / uncompressed-RLE segmentation into an ``h x w`` uint8 mask."""
    seg = ann["segmentation"]
    if isinstance(seg, list):
        rles = mask_utils.frPyObjects(seg, h, w)
        rle = mask_utils.merge(rles)
    elif isinstance(seg.get("counts"), list):
        rle = mask_utils.frPyObjects(seg, h, w)
    else:
        rle = seg
    return mask_utils.decode(rle)


@dataclass
class Record:
    file: Path
    width: int
    height: int
    image_id: int
    scene: Any
    anns: list[dict[str, Any]]


class CocoIndex:
    """Images, categories and annotations of a COCO set, with contiguous 0-based labels."""

    def __init__(self, data_dir: str | Path) -> None:
        self.path = annotations_path(data_dir)
        self.root = self.path.parent
        self.coco = read_coco(data_dir)
        cats = sorted(self.coco["categories"], key=lambda c: c["id"])
        self.cat_ids = [c["id"] for c in cats]
        self.class_names = [c["name"] for c in cats]
        self.label_of = {cid: i for i, cid in enumerate(self.cat_ids)}
        by_image: dict[int, list[dict[str, Any]]] = {}
        for a in self.coco["annotations"]:
            if a.get("iscrowd", 0):
                continue
            if a["category_id"] not in self.label_of:
                raise SourceError(f"{self.path}: annotation {a.get('id')} has unknown category {a['category_id']}")
            by_image.setdefault(a["image_id"], []).append(a)
        self.records = [
            Record(self.root / im["file_name"], im["width"], im["height"], im["id"], im.get("scene", im["id"]), by_image.get(im["id"], []))
            for im in sorted(self.coco["images"], key=lambda im: im["id"])
        ]

    def __len__(self) -> int:
        return len(self.records)


def split_indices(records: list[Record], val_fraction: float = 0.15, seed: int = 0) -> tuple[list[int], list[int]]:
    """Seeded train/validation split by scene (images without a ``scene`` are their own scene).

    A scene goes to validation when a seeded hash of its name falls in the
    lowest ``val_fraction`` of the range, so the split of a scene never
    changes when more scenes are added to the set; with few scenes the
    fraction is met exactly by taking the lowest hashes.
    """
    scenes = sorted({str(r.scene) for r in records})
    if len(scenes) < 2 or val_fraction <= 0:
        return list(range(len(records))), []

    def h(name: str) -> float:
        digest = hashlib.sha1(f"{seed}:{name}".encode()).digest()
        return int.from_bytes(digest[:8], "big") / 2**64

    if len(scenes) < 40:
        n_val = max(1, round(len(scenes) * val_fraction))
        val_scenes = set(sorted(scenes, key=h)[:n_val])
    else:
        val_scenes = {s for s in scenes if h(s) < val_fraction}
    train = [i for i, r in enumerate(records) if str(r.scene) not in val_scenes]
    val = [i for i, r in enumerate(records) if str(r.scene) in val_scenes]
    return train, val


# -- augmentation -----------------------------------------------------------------------------


@dataclass
class AugmentOptions:
    """The paper's augmentation: stretch / scale, small rotation, horizontal flip, photometric noise."""

    enabled: bool = True
    zoom: tuple[float, float] = (0.6, 1.6)  # isotropic scale factor range (<1 zooms out, mean-padded)
    stretch: float = 0.25  # aspect stretch: x/y scale ratio in [1/(1+s), 1+s]
    rotate_deg: float = 10.0
    flip: bool = True
    brightness: float = 32.0  # additive, in grey levels
    contrast: tuple[float, float] = (0.7, 1.3)
    saturation: tuple[float, float] = (0.7, 1.3)
    hue_deg: float = 9.0
    noise_sigma: float = 6.0  # Gaussian pixel noise (max sigma)
    min_box_px: float = 4.0  # drop instances narrower/shorter than this after augmentation
    blur: float = 0.0  # probability of a Gaussian or horizontal / vertical motion blur
    grey: float = 0.0  # probability of a greyscale image
    jpeg: float = 0.0  # probability of a JPEG re-encoding at quality 30-90
    channel_gain: float = 0.0  # per-channel gain in [1 - g, 1 + g] (white balance), half the time

    @classmethod
    def strong(cls) -> AugmentOptions:
        """Stronger photometric and geometric augmentation (``--augment strong``): zoom 0.45-2.2 (a
        zoom-in crops, cutting instances at the border), more stretch and rotation, larger colour
        changes, white balance, blur, greyscale and JPEG artefacts."""
        return cls(
            zoom=(0.45, 2.2),
            stretch=0.35,
            rotate_deg=15.0,
            brightness=48.0,
            contrast=(0.55, 1.45),
            saturation=(0.4, 1.6),
            hue_deg=18.0,
            noise_sigma=10.0,
            blur=0.3,
            grey=0.05,
            jpeg=0.3,
            channel_gain=0.2,
        )


def _photometric(img: np.ndarray, rng: np.random.Generator, o: AugmentOptions) -> np.ndarray:
    x = img.astype(np.float32)
    if rng.random() < 0.5:
        x += rng.uniform(-o.brightness, o.brightness)
    if rng.random() < 0.5:
        x = (x - 128.0) * rng.uniform(*o.contrast) + 128.0
    x = np.clip(x, 0, 255)
    if rng.random() < 0.5:
        hsv = cv2.cvtColor(x.astype(np.uint8), cv2.COLOR_RGB2HSV).astype(np.float32)
        hsv[..., 1] = np.clip(hsv[..., 1] * rng.uniform(*o.saturation), 0, 255)
        hsv[..., 0] = (hsv[..., 0] + rng.uniform(-o.hue_deg, o.hue_deg) / 2.0) % 180.0
        x = cv2.cvtColor(hsv.astype(np.uint8), cv2.COLOR_HSV2RGB).astype(np.float32)
    if o.channel_gain > 0 and rng.random() < 0.5:
        x *= rng.uniform(1 - o.channel_gain, 1 + o.channel_gain, 3).astype(np.float32)
    if o.grey > 0 and rng.random() < o.grey:
        x[:] = (x @ np.array([0.299, 0.587, 0.114], np.float32))[..., None]
    if o.blur > 0 and rng.random() < o.blur:
        k = int(rng.integers(1, 4)) * 2 + 1
        if rng.random() < 0.5:
            x = cv2.GaussianBlur(x, (k, k), 0)
        else:
            kern = np.zeros((k, k), np.float32)
            kern[k // 2, :] = 1.0 / k
            x = cv2.filter2D(x, -1, kern if rng.random() < 0.5 else kern.T)
    if rng.random() < 0.5:
        x += rng.normal(0.0, rng.uniform(0, o.noise_sigma), x.shape).astype(np.float32)
    if o.jpeg > 0 and rng.random() < o.jpeg:
        ok, buf = cv2.imencode(".jpg", np.clip(x, 0, 255).astype(np.uint8), [cv2.IMWRITE_JPEG_QUALITY, int(rng.integers(30, 91))])
        if ok:
            x = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED).astype(np.float32)
    return np.clip(x, 0, 255).astype(np.uint8)


def _geometry(w: int, h: int, size: int, rng: np.random.Generator | None, o: AugmentOptions) -> tuple[np.ndarray, bool]:
    """2x3 affine from the source image to the ``size x size`` network input, and whether it flips."""
    sx, sy = size / w, size / h
    if rng is None or not o.enabled:
        return np.array([[sx, 0, 0], [0, sy, 0]], np.float64), False
    z = math.exp(rng.uniform(math.log(o.zoom[0]), math.log(o.zoom[1])))
    s = math.exp(rng.uniform(-math.log1p(o.stretch), math.log1p(o.stretch)))
    ax, ay = sx * z * math.sqrt(s), sy * z / math.sqrt(s)
    th = math.radians(rng.uniform(-o.rotate_deg, o.rotate_deg))
    c, si = math.cos(th), math.sin(th)
    # scale, rotate about the image centre, then move the centre to a random place that keeps content in view
    A = np.array([[c * ax, -si * ay], [si * ax, c * ay]])
    centre_src = np.array([w / 2.0, h / 2.0])
    half_extent = np.abs(A) @ centre_src  # half size of the transformed image
    slack = np.abs(size / 2.0 - half_extent)
    centre_dst = size / 2.0 + rng.uniform(-1, 1, 2) * slack
    t = centre_dst - A @ centre_src
    M = np.hstack([A, t[:, None]])
    flip = bool(o.flip and rng.random() < 0.5)
    if flip:
        M = np.array([[-1, 0, size], [0, 1, 0]], np.float64) @ np.vstack([M, [0, 0, 1]])
    return M, flip


def prepare(
    rgb: np.ndarray,
    masks: np.ndarray,
    labels: np.ndarray,
    size: int,
    rng: np.random.Generator | None = None,
    aug: AugmentOptions | None = None,
) -> tuple[torch.Tensor, Target]:
    """Turn one image and its instance masks into a network input and a :class:`Target`.

    :param masks: ``n x H x W`` uint8; ``labels``: ``n`` 0-based.
    :param rng: random source; ``None`` = no augmentation (plain resize).
    """
    o = aug or AugmentOptions(enabled=rng is not None)
    h, w = rgb.shape[:2]
    M, _ = _geometry(w, h, size, rng, o)
    fill = tuple(float(v) for v in PIXEL_MEAN_RGB)
    img = cv2.warpAffine(rgb, M, (size, size), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=fill)
    if rng is not None and o.enabled:
        img = _photometric(img, rng, o)
    out_masks, out_labels, boxes = [], [], []
    for m, lab in zip(masks, labels):
        wm = cv2.warpAffine(m, M, (size, size), flags=cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        ys, xs = np.nonzero(wm)
        if len(xs) == 0:
            continue
        x0, x1, y0, y1 = xs.min(), xs.max() + 1, ys.min(), ys.max() + 1
        if x1 - x0 < o.min_box_px or y1 - y0 < o.min_box_px:
            continue
        out_masks.append(wm)
        out_labels.append(int(lab))
        boxes.append([x0 / size, y0 / size, x1 / size, y1 / size])
    x = (img.astype(np.float32) - np.asarray(PIXEL_MEAN_RGB, np.float32)) / np.asarray(PIXEL_STD_RGB, np.float32)
    tensor = torch.from_numpy(np.ascontiguousarray(x.transpose(2, 0, 1)))
    if out_masks:
        target = Target(
            boxes=torch.tensor(boxes, dtype=torch.float32),
            labels=torch.tensor(out_labels, dtype=torch.long),
            masks=torch.from_numpy(np.stack(out_masks)).to(torch.uint8),
        )
    else:
        target = Target(torch.zeros(0, 4), torch.zeros(0, dtype=torch.long), torch.zeros(0, size, size, dtype=torch.uint8))
    return tensor, target


def load_image(path: Path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise SourceError(f"{path}: cannot read image")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


class InstanceDataset(torch.utils.data.Dataset):
    """A COCO set (or a subset of it) as network inputs and targets, optionally augmented."""

    def __init__(
        self,
        index: CocoIndex,
        indices: list[int] | None,
        size: int,
        augment: bool,
        seed: int = 0,
        aug: AugmentOptions | None = None,
        cache: bool | dict = False,
    ) -> None:
        """:param cache: keep each decoded image and its masks in memory after first use, downscaled
        so the longer side is at most twice the network input (augmentation zooms stay sharp);
        pass a dict to share the cache between datasets (keyed by image file)."""
        self.index = index
        self.cache = bool(cache) or isinstance(cache, dict)
        self._cache: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]] = cache if isinstance(cache, dict) else {}
        self.indices = list(range(len(index))) if indices is None else list(indices)
        self.size = size
        self.augment = augment
        self.seed = seed
        self.aug = aug or AugmentOptions(enabled=augment)
        self.epoch = 0

    def __len__(self) -> int:
        return len(self.indices)

    def load(self, i: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        key = str(self.index.records[self.indices[i]].file)
        if key in self._cache:
            return self._cache[key]
        item = self._load(i)
        if self.cache:
            rgb, m, labels = item
            scale = 2 * self.size / max(rgb.shape[:2])
            if scale < 1:
                size = (round(rgb.shape[1] * scale), round(rgb.shape[0] * scale))
                rgb = cv2.resize(rgb, size, interpolation=cv2.INTER_AREA)
                m = np.stack([cv2.resize(x, size, interpolation=cv2.INTER_NEAREST) for x in m]) if len(m) else np.zeros((0, size[1], size[0]), np.uint8)
            item = (rgb, m, labels)
            self._cache[key] = item
        return item

    def _load(self, i: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        rec = self.index.records[self.indices[i]]
        rgb = load_image(rec.file)
        h, w = rgb.shape[:2]
        masks = [ann_to_mask(a, h, w) for a in rec.anns]
        labels = [self.index.label_of[a["category_id"]] for a in rec.anns]
        m = np.stack(masks).astype(np.uint8) if masks else np.zeros((0, h, w), np.uint8)
        return rgb, m, np.asarray(labels, np.int64)

    def __getitem__(self, i: int) -> tuple[torch.Tensor, Target]:
        rgb, masks, labels = self.load(i)
        rng = np.random.default_rng((self.seed, self.epoch, i)) if self.augment else None
        return prepare(rgb, masks, labels, self.size, rng, self.aug)


def collate(batch: list[tuple[torch.Tensor, Target]]) -> tuple[torch.Tensor, list[Target]]:
    images, targets = zip(*batch)
    return torch.stack(images), list(targets)
