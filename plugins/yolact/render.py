"""Render labelled COCO instance sets from semslam's synthetic dynamic scenes.

Each scene is one seed of :class:`semslam.sim.SyntheticSequence`;
frames are subsampled evenly so a set covers many layouts, appearances and
poses. Instances come from the frames' ``gt_instances`` ids, their class from
the majority ``gt_labels`` id inside the instance; only thing classes are
written, as compressed RLE.

With ``RenderOptions.backgrounds`` (static TUM-layout folders of real frames), a share of the
scenes (``real_share``) puts the generator's people and dogs into the real frames instead of
a synthetic room (:func:`scene_plan`). ``paste_share`` of those paste a synthetic room's
movers into real photos in 2D (:func:`paste_movers`: scaled, mirrored, anywhere from wholly in
view to mostly past the border); the others composite them in 3D
(:class:`semslam.sim.composite.CompositeScene`): they walk on the real floor, seen by the real
camera, hidden where the real depth is nearer, each scene at a drawn distance, near ones
(``near_share``) close enough to be cut by the image border. The movers' appearance is then varied in the image (``recolour``,
``photo_texture``): a hue / saturation / brightness change of the whole mover or of its
upper or lower part (other clothes), or a texture from a crop of a real photo under the
rendered shading.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from pycocotools import mask as mask_utils

from semslam import BY_ID, BY_NAME, THING_CLASSES, PluginError
from semslam_plugins.yolact.data import ANNOTATIONS

log = logging.getLogger(__name__)


def frame_instances(labels: np.ndarray, instances: np.ndarray, min_area: int = 16) -> list[tuple[int, np.ndarray]]:
    """``(class_id, mask)`` per instance id of a frame, thing classes only."""
    out = []
    for iid in np.unique(instances):
        if iid == 0:
            continue
        m = instances == iid
        area = int(m.sum())
        if area < min_area:
            continue
        ids, counts = np.unique(labels[m], return_counts=True)
        cid = int(ids[np.argmax(counts)])
        cls = BY_ID.get(cid)
        if cls is None or not cls.thing:
            continue
        out.append((cid, m))
    return out


def coco_annotation(ann_id: int, image_id: int, cid: int, mask: np.ndarray) -> dict[str, Any]:
    rle = mask_utils.encode(np.asfortranarray(mask.astype(np.uint8)))
    x, y, w, h = (float(v) for v in mask_utils.toBbox(rle))
    return {
        "id": ann_id,
        "image_id": image_id,
        "category_id": cid,
        "segmentation": {"size": [int(s) for s in rle["size"]], "counts": rle["counts"].decode("ascii")},
        "area": float(mask_utils.area(rle)),
        "bbox": [x, y, w, h],
        "iscrowd": 0,
    }


def categories() -> list[dict[str, Any]]:
    return [{"id": c.id, "name": c.name, "supercategory": "moving" if c.moving else "static"} for c in THING_CLASSES]


@dataclass
class RenderOptions:
    scenes: int = 40
    frames_per_scene: int = 12
    width: int = 640
    height: int = 480
    seed: int = 1000  # scene seeds are seed, seed+1, ...
    people: tuple[int, int] = (1, 3)  # people per scene, drawn per scene
    frames_span: int = 120  # sequence length the frames are subsampled from
    jpeg_quality: int = 92
    backgrounds: tuple[str, ...] = ()  # static TUM-layout folders of real frames to composite movers into
    real_share: float = 1.0  # with backgrounds: the share of scenes over a real background (the rest: synthetic rooms)
    near_share: float = 0.4  # real backgrounds: the share of scenes whose movers walk near (cut by the image border)
    near_distance: tuple[float, float] = (0.5, 1.3)  # m ahead of the first view, near scenes
    far_distance: tuple[float, float] = (1.0, 3.0)  # m, the other scenes
    paste_share: float = 0.5  # real-background scenes: the share pasting a synthetic room's movers into real photos (2D) instead of compositing them in 3D
    paste_scale: tuple[float, float] = (0.5, 1.6)  # pasted movers: scale range
    min_area_real: int = 150  # real backgrounds: smaller visible pieces of a mover are not annotated
    recolour: float = 0.0  # per mover and frame: the probability of a colour change (whole, upper or lower part)
    photo_texture: float = 0.0  # per mover and frame: the probability of a texture from a real photo crop
    office_chairs: int = 0  # swivel office chairs (class chair) in each synthetic room beside its furniture: hard negatives for the person class
    paste_chairs: bool = False  # 2D pasting: the room's chairs are pasted (and labelled) along with its movers


@dataclass(frozen=True)
class ScenePlan:
    """How one scene is made: ``room`` (a synthetic room), ``composite`` (movers walking in a real
    sequence, in 3D) or ``paste`` (a synthetic room's movers pasted into real photos, in 2D)."""

    mode: str = "room"
    background: str | None = None
    distance: tuple[float, float] | None = None


def scene_plan(seed: int, opts: RenderOptions) -> ScenePlan:
    """The plan of scene ``seed``, drawn from the seed alone (a rerun makes the same set)."""
    if not opts.backgrounds:
        return ScenePlan()
    rng = np.random.default_rng([seed, 0xB6])
    if rng.random() >= opts.real_share:
        return ScenePlan()
    bg = opts.backgrounds[int(rng.integers(len(opts.backgrounds)))]
    if rng.random() < opts.paste_share:
        return ScenePlan("paste", bg)
    near = rng.random() < opts.near_share
    return ScenePlan("composite", bg, tuple(float(v) for v in (opts.near_distance if near else opts.far_distance)))


def _real_files(folder: str) -> list[Path]:
    rgb = Path(folder) / "rgb"
    return sorted(rgb.glob("*.png")) + sorted(rgb.glob("*.jpg"))


def paste_movers(
    background: np.ndarray, rgb: np.ndarray, objs: list[tuple[int, np.ndarray]], rng: np.random.Generator, scale: tuple[float, float] = (0.5, 1.6)
) -> tuple[np.ndarray, list[tuple[int, np.ndarray]]]:
    """Paste the movers of a rendered frame (``objs``: class id and mask) into ``background``
    (resized to the frame), each scaled, moved and maybe mirrored, anywhere from wholly in view to
    mostly outside the border; later ones hide earlier ones. Returns the image and the visible masks."""
    h, w = rgb.shape[:2]
    out = cv2.resize(background, (w, h), interpolation=cv2.INTER_AREA).astype(np.float32)
    placed: list[tuple[int, np.ndarray]] = []
    for cid, m in objs:
        ys, xs = np.nonzero(m)
        if len(ys) < 30:
            continue
        y0, y1, x0, x1 = ys.min(), ys.max() + 1, xs.min(), xs.max() + 1
        s = float(np.exp(rng.uniform(np.log(scale[0]), np.log(scale[1]))))
        cw, ch = max(2, round((x1 - x0) * s)), max(2, round((y1 - y0) * s))
        crop = cv2.resize(rgb[y0:y1, x0:x1], (cw, ch), interpolation=cv2.INTER_LINEAR).astype(np.float32)
        cm = cv2.resize(m[y0:y1, x0:x1].astype(np.uint8), (cw, ch), interpolation=cv2.INTER_NEAREST)
        if rng.random() < 0.5:
            crop, cm = crop[:, ::-1], cm[:, ::-1]
        cx = rng.uniform(-0.1, 1.1) * w  # the centre may be past the border: a partial view
        cy = rng.uniform(0.35, 1.1) * h
        px, py = int(round(cx - cw / 2)), int(round(cy - ch / 2))
        dx0, dy0, dx1, dy1 = max(px, 0), max(py, 0), min(px + cw, w), min(py + ch, h)
        if dx1 - dx0 < 4 or dy1 - dy0 < 4:
            continue
        sub_m = cm[dy0 - py : dy1 - py, dx0 - px : dx1 - px]
        sub = crop[dy0 - py : dy1 - py, dx0 - px : dx1 - px]
        alpha = cv2.GaussianBlur(sub_m.astype(np.float32), (3, 3), 0.7)[..., None]  # a soft edge, no cut-out seam
        win = out[dy0:dy1, dx0:dx1]
        win[:] = alpha * sub + (1 - alpha) * win
        full = np.zeros((h, w), np.uint8)
        full[dy0:dy1, dx0:dx1] = sub_m
        placed = [(c, (pm & (1 - full))) for c, pm in placed]
        placed.append((cid, full))
    return np.clip(out, 0, 255).astype(np.uint8), placed


def _photo_pool(folder: str | None, rng: np.random.Generator, n: int = 4) -> list[np.ndarray]:
    """A few real photos to take textures from: frames of ``folder`` (a TUM-layout folder)."""
    if folder is None:
        return []
    files = sorted((Path(folder) / "rgb").glob("*.png")) + sorted((Path(folder) / "rgb").glob("*.jpg"))
    out = []
    for k in rng.choice(len(files), size=min(n, len(files)), replace=False) if files else []:
        img = cv2.imread(str(files[int(k)]), cv2.IMREAD_COLOR)
        if img is not None:
            out.append(cv2.cvtColor(img, cv2.COLOR_BGR2RGB))
    return out


def vary_appearance(rgb: np.ndarray, masks: list[np.ndarray], rng: np.random.Generator, opts: RenderOptions, photos: list[np.ndarray]) -> np.ndarray:
    """Change the movers' look in the image: per mask, with ``opts.recolour`` a hue / saturation /
    value change, with ``opts.photo_texture`` a real photo crop under the rendered shading; each on
    the whole mover or on its upper or lower part (a split row drawn inside its box)."""
    out = rgb
    for m in masks:
        ys, xs = np.nonzero(m)
        if len(ys) < 30:
            continue
        y0, y1, x0, x1 = ys.min(), ys.max() + 1, xs.min(), xs.max() + 1
        for op, p in (("colour", opts.recolour), ("photo", opts.photo_texture)):
            if rng.random() >= p or (op == "photo" and not photos):
                continue
            part = m[y0:y1, x0:x1].astype(bool).copy()
            cut = int(y0 + rng.uniform(0.3, 0.7) * (y1 - y0)) - y0
            which = rng.integers(3)  # whole, upper, lower
            if which == 1:
                part[cut:] = False
            elif which == 2:
                part[:cut] = False
            if part.sum() < 20:
                continue
            if out is rgb:
                out = rgb.copy()
            win = out[y0:y1, x0:x1]
            if op == "colour":
                hsv = cv2.cvtColor(win, cv2.COLOR_RGB2HSV).astype(np.float32)
                hsv[..., 0] = (hsv[..., 0] + rng.uniform(0, 180)) % 180
                hsv[..., 1] = np.clip(hsv[..., 1] * rng.uniform(0.3, 1.8) + rng.uniform(0, 60), 0, 255)
                hsv[..., 2] = np.clip(hsv[..., 2] * rng.uniform(0.5, 1.5), 0, 255)
                new = cv2.cvtColor(hsv.astype(np.uint8), cv2.COLOR_HSV2RGB)
            else:
                photo = photos[int(rng.integers(len(photos)))]
                ph, pw = photo.shape[:2]
                h, w = win.shape[:2]
                ch, cw = int(rng.integers(max(8, ph // 8), ph // 2 + 1)), int(rng.integers(max(8, pw // 8), pw // 2 + 1))
                py, px = int(rng.integers(0, ph - ch + 1)), int(rng.integers(0, pw - cw + 1))
                crop = cv2.resize(photo[py : py + ch, px : px + cw], (w, h), interpolation=cv2.INTER_LINEAR).astype(np.float32)
                grey = cv2.cvtColor(win, cv2.COLOR_RGB2GRAY).astype(np.float32)
                shade = grey / max(float(grey[part].mean()), 1.0)
                a = rng.uniform(0.6, 1.0)
                new = np.clip(a * crop * shade[..., None] + (1 - a) * win, 0, 255).astype(np.uint8)
            win[part] = new[part]
    return out


def _sequence(seed: int, frames: int, width: int, height: int, people: int, background: str | None = None, mover_distance: tuple[float, float] | None = None, office_chairs: int = 0):
    try:
        from semslam import SyntheticOptions
        from semslam.sim import SyntheticSequence
    except ImportError as e:
        raise PluginError(f"the synthetic generator is not available (semslam.sim: {e})") from e
    return SyntheticSequence(SyntheticOptions(seed=seed, frames=frames, width=width, height=height, people=people, background=background, mover_distance=mover_distance, office_chairs=office_chairs))


def _frames_showing_movers(seq, n: int, opts: RenderOptions, moving: set[int]) -> list[int]:
    cand = sorted(set(np.linspace(0, n - 1, min(3 * opts.frames_per_scene, n)).round().astype(int).tolist()))
    shown, empty = [], []
    for i in cand:
        f = seq.frame(i)
        vis = f.gt_dynamic is not None and int(f.gt_dynamic.sum()) >= opts.min_area_real
        (shown if vis else empty).append(i)
    if len(shown) > opts.frames_per_scene:
        shown = [shown[k] for k in np.linspace(0, len(shown) - 1, opts.frames_per_scene).round().astype(int)]
    return sorted(set(shown + empty[len(empty) // 2 : len(empty) // 2 + 1]))


def _render_scene(job: tuple[int, int, RenderOptions, str]) -> list[dict[str, Any]]:
    """Render the sampled frames of one scene; write their JPEGs; return image entries with annotations."""
    seed, people, opts, out = job
    plan = scene_plan(seed, opts)
    background = plan.background
    composite = plan.mode == "composite"
    seq = _sequence(seed, opts.frames_span, opts.width, opts.height, people, background if composite else None, plan.distance, 0 if composite else opts.office_chairs)
    n = len(seq.poses) if composite else opts.frames_span
    wanted = sorted(set(np.linspace(0, n - 1, min(opts.frames_per_scene, n)).round().astype(int).tolist()))
    rng = np.random.default_rng([seed, 0xA99])
    photos = _photo_pool(background or (opts.backgrounds[int(rng.integers(len(opts.backgrounds)))] if opts.backgrounds else None), rng) if opts.photo_texture > 0 else []
    moving = {c.id for c in THING_CLASSES if c.moving}
    pasted = moving | ({BY_NAME["chair"].id} if opts.paste_chairs else set())
    real_files = _real_files(background) if plan.mode == "paste" else []
    if plan.mode == "paste" and not real_files:
        raise PluginError(f"{background}: no rgb/*.png or rgb/*.jpg frames to paste movers into")
    if composite:  # the real views often miss the movers: look at 3x the frames, keep those that show one (and one that does not)
        wanted = _frames_showing_movers(seq, n, opts, moving)
    entries = []
    for i in wanted:
        frame = seq.frame(i)
        if frame.gt_instances is None or frame.gt_labels is None:
            raise PluginError(f"synthetic scene {seed}: frames carry no gt_instances / gt_labels")
        name = f"images/s{seed:05d}_f{i:04d}.jpg"
        objs = [(cid, m) for cid, m in frame_instances(frame.gt_labels, frame.gt_instances, min_area=opts.min_area_real if composite else 16)]
        rgb = frame.rgb
        if plan.mode == "paste":
            photo = cv2.imread(str(real_files[int(rng.integers(len(real_files)))]), cv2.IMREAD_COLOR)
            if photo is None:
                raise PluginError(f"{background}: cannot read a frame")
            rgb, objs = paste_movers(cv2.cvtColor(photo, cv2.COLOR_BGR2RGB), rgb, [(c, m.astype(np.uint8)) for c, m in objs if c in pasted], rng, opts.paste_scale)
            objs = [(c, m) for c, m in objs if int(m.sum()) >= opts.min_area_real]
        if opts.recolour > 0 or opts.photo_texture > 0:
            rgb = vary_appearance(rgb, [m for cid, m in objs if cid in moving], rng, opts, photos)
        cv2.imwrite(str(Path(out) / name), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, opts.jpeg_quality])
        h, w = rgb.shape[:2]
        entry = {"file_name": name, "width": w, "height": h, "scene": seed, "frame": i, "objects": [coco_annotation(0, 0, cid, m) for cid, m in objs]}
        if background:
            entry["background"] = Path(background).name
            entry["mode"] = plan.mode
        entries.append(entry)
    return entries


def _render_scene_safe(job: tuple[int, int, RenderOptions, str]) -> tuple[int, list[dict[str, Any]] | None, str | None]:
    """:func:`_render_scene` that reports a failing seed instead of stopping the whole set."""
    seed, _, _, out = job
    sidecar = Path(out) / "scenes" / f"s{seed:05d}.json"
    if sidecar.is_file():  # rendered by an earlier, interrupted run
        return seed, json.loads(sidecar.read_text()), None
    try:
        entries = _render_scene(job)
    except Exception as e:  # noqa: BLE001 - one broken scene must not cost the others
        return seed, None, f"{type(e).__name__}: {e}"
    tmp = sidecar.with_suffix(".tmp")
    tmp.write_text(json.dumps(entries))
    tmp.replace(sidecar)
    return seed, entries, None


def render_dataset(out_dir: str | Path, opts: RenderOptions, progress: Callable[[int, int], None] | None = None, workers: int = 1) -> Path:
    """Render ``opts.scenes`` synthetic scenes into a COCO folder (``images/``, ``annotations.json``).

    Each finished scene is kept in ``scenes/s<seed>.json``, and ``annotations.json``
    is rewritten as scenes finish, so an interrupted render is usable and a
    rerun with the same options only renders the missing scenes. A scene the
    generator fails on is skipped with a warning (and listed in the json's ``info``).

    :param workers: scenes rendered in parallel processes.
    """
    out = Path(out_dir)
    (out / "images").mkdir(parents=True, exist_ok=True)
    (out / "scenes").mkdir(exist_ok=True)
    rng = np.random.default_rng(opts.seed)
    jobs = [(opts.seed + s, int(rng.integers(opts.people[0], opts.people[1] + 1)), opts, str(out)) for s in range(opts.scenes)]
    done_scenes: dict[int, list[dict[str, Any]]] = {}
    failed: dict[int, str] = {}
    info = {"generator": "semslam.sim", "seeds": [opts.seed, opts.seed + opts.scenes - 1], "options": {**opts.__dict__, "backgrounds": [Path(b).name for b in opts.backgrounds]}}

    def flush() -> Path:
        images: list[dict[str, Any]] = []
        anns: list[dict[str, Any]] = []
        for seed in sorted(done_scenes):
            for e in done_scenes[seed]:
                image_id = len(images) + 1
                for a in e["objects"]:
                    anns.append({**a, "id": len(anns) + 1, "image_id": image_id})
                images.append({"id": image_id, **{k: v for k, v in e.items() if k != "objects"}})
        return write_coco(out, images, anns, {**info, "failed_seeds": failed, "scenes_done": len(done_scenes)})

    def collect(n: int, result) -> None:
        seed, entries, err = result
        if err is not None:
            failed[seed] = err
            log.warning("synthetic scene %d failed and is skipped: %s", seed, err)
        else:
            done_scenes[seed] = entries
        if n % 5 == 0:
            flush()
        if progress:
            progress(n, len(jobs))

    if workers > 1:
        import multiprocessing as mp

        with mp.get_context("spawn").Pool(workers) as pool:
            for n, result in enumerate(pool.imap_unordered(_render_scene_safe, jobs), 1):
                collect(n, result)
    else:
        for n, job in enumerate(jobs, 1):
            collect(n, _render_scene_safe(job))
    path = flush()
    if not done_scenes:
        raise PluginError(f"no synthetic scene could be rendered; first error: {next(iter(failed.values()), '?')}")
    log.info("rendered %d scenes (%d failed) into %s", len(done_scenes), len(failed), out)
    return path


def merge_datasets(out_dir: str | Path, sources: list[str | Path]) -> Path:
    """Join rendered COCO folders into one (``images/`` hard-linked where the file system allows,
    else copied; image and annotation ids renumbered; each image keeps its ``scene``, so the
    split by scene of a source's images is the same in the joined set). Two sources holding the
    same image name, or the same scene, are refused: their scenes would mix."""
    from semslam_plugins.yolact.data import read_coco

    out = Path(out_dir)
    (out / "images").mkdir(parents=True, exist_ok=True)
    images: list[dict[str, Any]] = []
    anns: list[dict[str, Any]] = []
    owner: dict[str, Path] = {}
    scenes: dict[str, Path] = {}
    infos = []
    for src in map(Path, sources):
        coco = read_coco(src)
        infos.append({"source": src.name, **{k: v for k, v in coco.get("info", {}).items() if k in ("seeds", "options")}})
        own_scenes = {str(im.get("scene", im["id"])) for im in coco["images"]}
        for sc in own_scenes:
            if sc in scenes:
                raise PluginError(f"{src}: scene {sc} is also in {scenes[sc]}; render the sets from different seeds")
            scenes[sc] = src
        by_image: dict[int, list[dict[str, Any]]] = {}
        for a in coco["annotations"]:
            by_image.setdefault(a["image_id"], []).append(a)
        for im in coco["images"]:
            name = im["file_name"]
            if name in owner:
                raise PluginError(f"{src}: image {name} is also in {owner[name]}")
            owner[name] = src
            dst = out / name
            dst.parent.mkdir(parents=True, exist_ok=True)
            if not dst.exists():
                try:
                    os.link(src / name, dst)
                except OSError:
                    shutil.copy2(src / name, dst)
            image_id = len(images) + 1
            for a in by_image.get(im["id"], []):
                anns.append({**a, "id": len(anns) + 1, "image_id": image_id})
            images.append({**im, "id": image_id})
    return write_coco(out, images, anns, {"merged": infos})


def write_coco(out: Path, images: list[dict], anns: list[dict], info: dict[str, Any] | None = None) -> Path:
    coco = {"info": {"description": "semslam synthetic instances", **(info or {})}, "images": images, "annotations": anns, "categories": categories()}
    p = out / ANNOTATIONS
    tmp = p.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(coco, default=str))
    tmp.replace(p)
    return p
