"""ORB-SLAM3 backend: ATE and speed on 7-Scenes and on composited movers, per dynamic mask and image fill.

Scenes (every frame is read or rendered once, then shared by all runs of the scene):

* ``7scenes``  the shared 7-Scenes excerpt (static, real), detector ``none``
* ``board``    7-Scenes with a large textured board carried in front of the camera
  (:class:`semslam_orbslam3.scenes.CarriedBoard`, about 30 % of the view)
* ``people``   7-Scenes with synthetic people composited in (``SyntheticOptions.background``)

The dynamic scenes run with each of ``--detectors`` (default ``none``, ``oracle``
and ``lk_vibe_rgbd`` when that detector is installed). ``--fills`` repeats the
``oracle`` runs with each image fill of the backend's ``mask_fill`` option.

Columns: ``ATE`` is the final (ORB-SLAM3 bundle-adjusted, keyframe-relative)
trajectory's SE(3)-aligned RMSE, ``ATE per-frame`` the same for the poses as
tracked; ``on movers`` the share of ORB-SLAM3's keypoints that lie on
ground-truth movers; ``fps`` the whole pipeline's frame rate, ``track ms`` the
wall time of ORB-SLAM3's tracking call per frame and ``track cpu ms`` the
tracking thread's own CPU time per frame (local mapping and loop closing run
on their own threads), which a loaded machine disturbs much less than wall
time: ``1000 / track cpu ms`` is the tracking rate the CPU allows.

A vocabulary is needed: ``--vocabulary PATH`` or ``$SEMSLAM_ORB_VOCABULARY``;
without either, one is built from 7-Scenes (k=10, L=4) into ``--cache``.

Examples::

    python benchmarks/bench_orbslam3.py
    python benchmarks/bench_orbslam3.py --scenes board --fills none,mean,blur,inpaint
    python benchmarks/bench_orbslam3.py --vocabulary ORBvoc.txt --frames 100
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
import tempfile
import time
from pathlib import Path
from typing import TYPE_CHECKING

from tables import markdown_table

if TYPE_CHECKING:
    from semslam.apps.compare import CachedSource

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("SEMSLAM_SHARED_DATA", REPO.parent / "shared" / "data"))
SEVEN_SCENES = SHARED / "7scenes_000-099"
PLUGIN = "semslam_orbslam3"


def _import_plugin() -> None:
    import importlib.util

    if importlib.util.find_spec(PLUGIN) is None:
        sys.path.insert(0, str(REPO / "plugins" / "orbslam3"))


def load_scene(name: str, frames: int, people: int, seed: int) -> CachedSource:
    from semslam.apps.compare import CachedSource  # frames read once, every run gets its own copy
    from semslam.config import SourceOptions, SyntheticOptions
    from semslam.datasets.tum import TumSequence

    if name in ("7scenes", "board"):
        seq = TumSequence(SEVEN_SCENES, SourceOptions(frames=frames))
        if name == "board":
            from semslam_orbslam3.scenes import CarriedBoard

            seq = CarriedBoard(seq)
        return CachedSource.read(seq)
    if name == "people":
        from semslam.sim import SyntheticSequence

        seq = SyntheticSequence(SyntheticOptions(seed=seed, frames=frames, people=people, background=str(SEVEN_SCENES)))
        return CachedSource.read(seq)
    raise SystemExit(f"unknown scene {name!r}; scenes: 7scenes, board, people")


def vocabulary(path: str | None, cache: Path) -> Path:
    from semslam_orbslam3.vocab import ENV_VAR, build_vocabulary, collect_images

    if path or os.environ.get(ENV_VAR):
        return Path(path or os.environ[ENV_VAR])
    out = cache / "orb_vocab_7scenes_k10_L4.txt"
    if not out.is_file():
        t = time.perf_counter()
        rep = build_vocabulary(out, collect_images([SEVEN_SCENES]), k=10, levels=4)
        print(f"# built {out}: {rep.words} words from {rep.descriptors} descriptors of {rep.images} images in {time.perf_counter() - t:.0f} s", flush=True)
    return out


def run(source: CachedSource, detector: str, vocab: Path, fill: str) -> dict:
    from semslam import runner
    from semslam.config import build_config

    with tempfile.TemporaryDirectory() as tmp:
        cfg = build_config(
            source="benchmark",
            detectors=[detector],
            odometry="orbslam3",
            writers=[],
            plugins=[PLUGIN],
            out=Path(tmp) / "run",
            recording={"enabled": False},
            components={"orbslam3": {"vocabulary": str(vocab), "mask_fill": fill}},
        )
        m = runner.run(cfg, source=source).metrics
    nan = float("nan")
    return {
        "ate_cm": 100 * m.get("ate_rmse_m", nan),
        "ate_pf_cm": 100 * m.get("orbslam3_ate_rmse_per_frame_m", nan),
        "leak": 100 * m.get("orbslam3_keypoints_on_movers", nan),
        "fps": m.get("fps", nan),
        "track_ms": m.get("orbslam3_track_ms_mean", nan),
        "track_cpu_ms": m.get("orbslam3_track_cpu_ms_mean", nan),
        "lost": m.get("orbslam3_lost_frames", 0),
        "maps": m.get("orbslam3_maps", 0),
    }


def corner_study(frames: int, feathers=(0, 8, 16)) -> None:
    """Without ORB-SLAM3: FAST corners (threshold 7, ORB-SLAM3's lower one) on the board and new ones at its border, per fill."""
    import cv2
    import numpy as np

    from semslam.config import SourceOptions
    from semslam.datasets.tum import TumSequence
    from semslam_orbslam3.masking import FILLS, masked_inputs
    from semslam_orbslam3.scenes import CarriedBoard

    base = TumSequence(SEVEN_SCENES, SourceOptions(frames=frames))
    board = CarriedBoard(base)
    fast = cv2.FastFeatureDetector_create(7)
    idx = list(range(0, len(base), max(1, len(base) // 10)))
    header = ["fill", "feather px", "corners on mover", "new corners within 20 px outside", "ms per frame"]
    rows = []
    for fill in FILLS:
        for feather in feathers if fill != "none" else (0,):
            on, new, ms = 0, 0, []
            for i in idx:
                f, f0 = board.frame(i), base.frame(i)
                mask = cv2.dilate(f.gt_dynamic.astype(np.uint8), np.ones((11, 11), np.uint8)).astype(bool)  # the pipeline's 5 px dilation
                t = time.perf_counter()
                g, _ = masked_inputs(f.gray, f.depth, mask, fill, feather)
                ms.append((time.perf_counter() - t) * 1e3)
                xy = np.array([k.pt for k in fast.detect(g)]).round().astype(int).reshape(-1, 2)
                on += int(f.gt_dynamic[xy[:, 1], xy[:, 0]].sum())
                ring = cv2.dilate(mask.astype(np.uint8), np.ones((41, 41), np.uint8)).astype(bool) & ~f.gt_dynamic
                xy = xy[ring[xy[:, 1], xy[:, 0]]]
                ref = np.zeros(f.gt_dynamic.shape, np.uint8)
                for k in fast.detect(f0.gray):
                    ref[int(round(k.pt[1])), int(round(k.pt[0]))] = 1
                ref = cv2.dilate(ref, np.ones((5, 5), np.uint8)).astype(bool)  # a corner of the real image within 2 px
                new += int((~ref[xy[:, 1], xy[:, 0]]).sum())
            rows.append([fill, str(feather), f"{on / len(idx):.1f}", f"{new / len(idx):.1f}", f"{np.median(ms):.1f}"])
    print(f"# FAST corners per frame, mean over {len(idx)} frames of the board scene")
    print(markdown_table(rows, header))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scenes", default="7scenes,board,people")
    ap.add_argument("--detectors", default=None, help="for the dynamic scenes (default: none,oracle and lk_vibe_rgbd when installed)")
    ap.add_argument("--fills", default="blur", help="image fills for the oracle runs, comma separated (none, mean, blur, inpaint)")
    ap.add_argument("--frames", type=int, default=100)
    ap.add_argument("--people", type=int, default=4, help="people composited into the 'people' scene")
    ap.add_argument("--seed", type=int, default=3, help="seed of the 'people' scene")
    ap.add_argument("--vocabulary", default=None, help="DBoW2 text vocabulary (default: $SEMSLAM_ORB_VOCABULARY, else one built from 7-Scenes)")
    ap.add_argument("--cache", type=Path, default=Path(tempfile.gettempdir()) / "semslam-bench-orbslam3", help="where a built vocabulary is kept")
    ap.add_argument("--corners", action="store_true", help="only the corner study of the image fills (no ORB-SLAM3)")
    ap.add_argument("-v", "--verbose", action="store_true")
    a = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO if a.verbose else logging.ERROR, format="%(levelname)s %(name)s: %(message)s")
    if not SEVEN_SCENES.is_dir():
        print(f"shared data {SEVEN_SCENES} is not present (set SEMSLAM_SHARED_DATA)", file=sys.stderr)
        return 2
    if a.corners:
        _import_plugin()
        corner_study(a.frames)
        return 0
    try:
        import pyorbslam3  # noqa: F401
    except ImportError:
        print("pyorbslam3 is not installed (pip install -e plugins/orbslam3)", file=sys.stderr)
        return 2
    _import_plugin()
    from semslam.registry import Registry, get_plugin_manager

    installed = Registry(get_plugin_manager()).names("detector")
    detectors = a.detectors.split(",") if a.detectors else ["none", "oracle"] + (["lk_vibe_rgbd"] if "lk_vibe_rgbd" in installed else [])
    fills = a.fills.split(",")
    a.cache.mkdir(parents=True, exist_ok=True)
    vocab = vocabulary(a.vocabulary, a.cache)
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"# {os.cpu_count()} cores, load average {load:.1f} at start; vocabulary {vocab}", flush=True)
    header = ["scene", "detector", "fill", "ATE cm", "ATE per-frame cm", "on movers %", "lost", "maps", "fps", "track ms", "track cpu ms"]
    rows = []
    for scene in a.scenes.split(","):
        scene = scene.strip()
        t = time.perf_counter()
        src = load_scene(scene, a.frames, a.people, a.seed)
        logging.getLogger("bench").info("%s: %d frames loaded in %.0f s", scene, len(src), time.perf_counter() - t)
        runs = [("none", "none")] if scene == "7scenes" else [(d, f) for d in detectors for f in (fills if d != "none" else ["none"])]
        for det, fill in runs:
            r = run(src, det, vocab, fill)
            rows.append(
                [
                    scene,
                    det,
                    fill,
                    f"{r['ate_cm']:.2f}",
                    f"{r['ate_pf_cm']:.2f}",
                    f"{r['leak']:.1f}",
                    str(r["lost"]),
                    str(r["maps"]),
                    f"{r['fps']:.1f}",
                    f"{r['track_ms']:.1f}",
                    f"{r['track_cpu_ms']:.1f}",
                ]
            )
            print(markdown_table(rows[-1:], header).splitlines()[-1], flush=True)
        del src
    print()
    print(markdown_table(rows, header))
    return 0


if __name__ == "__main__":
    sys.exit(main())
