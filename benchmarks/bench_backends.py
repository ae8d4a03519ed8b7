"""Compare the odometry backends: ATE / RPE and speed on real and synthetic sequences.

Scenes:

* ``7scenes``        the shared 7-Scenes excerpt (static, real; detector ``none``)
* ``movers-none``    7-Scenes with synthetic people composited in, detector ``none``
* ``movers-oracle``  the same frames, detector ``oracle`` (ground-truth masks); ``movers-DET``
  for any other detector (``movers-lk_vibe``); ``--people`` and ``--mover-distance`` set how
  many people walk and how near
* ``loop``           a synthetic room sequence whose camera returns to its start (detector ``oracle``)
* ``synthetic``      the default synthetic sequence (``synthetic-S``: seed S; detector ``oracle``,
  ``--synthetic-frames`` frames at 640x480)

Backends: ``open3d`` (frame-to-keyframe, its default), ``open3d-f2f``
(``open3d`` in frame-to-frame mode), ``kiss_icp``, ``keyframe_graph``. Every
run goes through :func:`semslam.runner.run` (recording off, no map writer); a
scene's frames are read or rendered once and shared by every backend, so the
figures compare backends on identical input. ``backend ms`` is the odometry
stage's mean wall time per frame and ``backend fps`` its inverse; ``cpu ms``
is the process CPU time spent in the backend per frame (all threads), a
figure that a machine shared with other work disturbs less.

``--set BACKEND.OPTION=VALUE`` (repeatable) changes a backend's option for every scene
(``--set kiss_icp.block_tol=0``); ``--tune`` instead runs ``kiss_icp`` alone on 7-Scenes with one
option changed at a time from its defaults (``--set`` applies beneath each change; the first table
in ``plugins/kiss_icp_backend.py`` was taken this way with the defaults of its time).

Examples::

    python benchmarks/bench_backends.py
    python benchmarks/bench_backends.py --scenes 7scenes,loop --backends kiss_icp,keyframe_graph
    python benchmarks/bench_backends.py --scenes synthetic,synthetic-11 --backends kiss_icp --set kiss_icp.block_tol=0
    python benchmarks/bench_backends.py --tune
"""

from __future__ import annotations

import argparse
import json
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

BACKENDS = {
    "open3d": ("open3d", {}),
    "open3d-f2f": ("open3d", {"mode": "frame_to_frame"}),
    "kiss_icp": ("kiss_icp", {}),
    "keyframe_graph": ("keyframe_graph", {}),
}

#: per-scene option overrides: the synthetic loop's room reaches past the Open3D backends' 6 m default
SCENE_OPTIONS = {
    "loop": {"open3d": {"depth_max": 7.0}, "keyframe_graph": {"depth_max": 7.0}, "kiss_icp": {"max_range": 7.0}},
}

TUNE = [
    ("defaults", {}),
    ("KISS-ICP defaults (LiDAR)", {"voxel_size": 1.0, "max_points_per_voxel": 20, "initial_threshold": 2.0, "min_motion_th": 0.1, "max_range": 100.0, "min_range": 0.0, "max_iterations": 500}),
    ("voxel_size 0.02", {"voxel_size": 0.02}),
    ("voxel_size 0.08", {"voxel_size": 0.08}),
    ("max_points_per_voxel 20", {"max_points_per_voxel": 20}),
    ("stride 2", {"stride": 2}),
    ("stride 8", {"stride": 8}),
    ("initial_threshold 0.5", {"initial_threshold": 0.5}),
    ("min_motion_th 0.1", {"min_motion_th": 0.1}),
    ("max_range 2.5", {"max_range": 2.5}),
]


def load_scene(name: str, frames: int, loop_frames: int, loop_size: tuple[int, int], movers: dict | None = None, synthetic_frames: int = 60) -> tuple[CachedSource, str]:
    from semslam.apps.compare import CachedSource  # frames read once, every run gets its own copy
    from semslam.config import SourceOptions, SyntheticOptions

    if name == "7scenes":
        from semslam.datasets.tum import TumSequence

        seq = TumSequence(SEVEN_SCENES, SourceOptions(frames=frames))
        return CachedSource.read(seq), "none"
    from semslam.sim import SyntheticSequence

    if name.startswith("movers-"):
        opts = SyntheticOptions(**{"seed": 1, "frames": frames, "people": 2, "background": str(SEVEN_SCENES), **(movers or {})})
        detector = name.split("-", 1)[1]
    elif name == "loop":
        w, h = loop_size
        opts = SyntheticOptions(seed=2, frames=loop_frames, width=w, height=h, people=1, loop=True)
        detector = "oracle"
    elif name == "synthetic" or (name.startswith("synthetic-") and name[10:].isdigit()):
        opts = SyntheticOptions(seed=int(name[10:] or 0), frames=synthetic_frames)
        detector = "oracle"
    else:
        raise SystemExit(f"unknown scene {name!r}; scenes: 7scenes, movers-none, movers-oracle, movers-DETECTOR, loop, synthetic, synthetic-SEED")
    seq = SyntheticSequence(opts)
    return CachedSource.read(seq), detector


def run_backend(source: CachedSource, detector: str, odometry: str, options: dict) -> dict:
    from semslam.config import build_config
    from semslam.pipeline import Pipeline

    with tempfile.TemporaryDirectory() as tmp:
        cfg = build_config(source="benchmark", detectors=[detector], odometry=odometry, writers=[], out=Path(tmp) / "run", recording={"enabled": False}, components={odometry: options})
        pipe = Pipeline(cfg, source=source)
        cpu = [0.0, 0.0]

        def before(name, impls, kwargs):
            if name == "semslam_estimate_pose":
                cpu[1] = time.process_time()

        def after(outcome, name, impls, kwargs):
            if name == "semslam_estimate_pose":
                cpu[0] += time.process_time() - cpu[1]

        undo = pipe.pm.add_hookcall_monitoring(before, after)
        try:
            s = pipe.run()
        finally:
            undo()
        end = end_point_error(s.out_dir, source)
    m = s.metrics
    odo_ms = m["stage_ms_per_frame"]["odometry"]
    return {
        "ate_cm": 100 * m.get("ate_rmse_m", float("nan")),
        "rpe_cm": 100 * m.get("rpe_trans_m", float("nan")),
        "rpe_deg": m.get("rpe_rot_deg", float("nan")),
        "end_cm": 100 * end,
        "backend_fps": 1000.0 / odo_ms if odo_ms > 0 else float("inf"),
        "backend_ms": odo_ms,
        "backend_cpu_ms": 1000.0 * cpu[0] / max(m["frames"], 1),
        "fails": m.get("tracking_failures", 0),
        "loops": (m.get("keyframe_graph") or {}).get("loop_closures", ""),
    }


def end_point_error(out_dir: Path, source: CachedSource) -> float:
    """Distance between the last estimated and true positions, relative to the first (no alignment)."""
    import numpy as np

    from semslam.trajectory import read_trajectory

    _, poses = read_trajectory(out_dir / "trajectory.tum")
    g0, g1 = source.frames[0].gt_pose, source.frames[len(poses) - 1].gt_pose
    rel_est = np.linalg.inv(poses[0]) @ poses[-1]
    rel_gt = np.linalg.inv(g0) @ g1
    return float(np.linalg.norm(rel_est[:3, 3] - rel_gt[:3, 3]))


def parse_sets(items: list[str]) -> dict[str, dict]:
    """``["kiss_icp.block_tol=0", ...]`` as ``{"kiss_icp": {"block_tol": 0}}`` (values read as JSON where they parse)."""
    out: dict[str, dict] = {}
    for item in items:
        key, sep, value = item.partition("=")
        backend, dot, option = key.partition(".")
        if not (sep and dot and backend and option):
            raise SystemExit(f"--set {item!r}: expected BACKEND.OPTION=VALUE, e.g. kiss_icp.block_tol=0")
        try:
            parsed = json.loads(value)
        except json.JSONDecodeError:
            parsed = value
        out.setdefault(backend, {})[option] = parsed
    return out


def _row(scene: str, label: str, r: dict, loops: str) -> list[str]:
    """One table row of a backend's figures."""
    figures = (r["ate_cm"], r["rpe_cm"], r["rpe_deg"]), (r["end_cm"], r["backend_ms"], r["backend_cpu_ms"])
    return [scene, label, *(f"{v:.2f}" for v in figures[0]), *(f"{v:.1f}" for v in figures[1]), f"{r['backend_fps']:.0f}", str(r["fails"]), loops]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scenes", default="7scenes,movers-none,movers-oracle,loop")
    ap.add_argument("--backends", default=",".join(BACKENDS))
    ap.add_argument("--frames", type=int, default=100, help="frames of 7-Scenes (with and without movers)")
    ap.add_argument("--loop-frames", type=int, default=90, help="frames of the synthetic loop")
    ap.add_argument("--loop-size", default="320x240", help="image size of the synthetic loop")
    ap.add_argument("--people", type=int, default=2, help="people composited into the movers-* scenes")
    ap.add_argument("--mover-distance", default=None, help="NEAR,FAR metres from the camera the movers-* people walk at (default: where the view meets the floor)")
    ap.add_argument("--movers-seed", type=int, default=1, help="seed of the movers-* compositing")
    ap.add_argument("--synthetic-frames", type=int, default=60, help="frames of the synthetic and synthetic-SEED scenes")
    ap.add_argument("--set", action="append", default=[], metavar="BACKEND.OPTION=VALUE", help="a backend option for every scene (VALUE as JSON, else a string); repeatable")
    ap.add_argument("--tune", action="store_true", help="kiss_icp option sweep on 7-Scenes instead")
    ap.add_argument("-v", "--verbose", action="store_true")
    a = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO if a.verbose else logging.ERROR, format="%(levelname)s %(name)s: %(message)s")
    if not SEVEN_SCENES.is_dir():
        print(f"shared data {SEVEN_SCENES} is not present (set SEMSLAM_SHARED_DATA)", file=sys.stderr)
        return 2
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"# {os.cpu_count()} cores, load average {load:.1f} at start")
    header = ["scene", "backend", "ATE cm", "RPE cm/s", "RPE deg/s", "end-point cm", "backend ms", "cpu ms", "backend fps", "fails", "loops"]
    rows = []
    overrides = parse_sets(a.set)
    names = sorted({odometry for odometry, _ in BACKENDS.values()})
    unknown = sorted(set(overrides) - set(names))
    if unknown:
        raise SystemExit(f"--set {unknown[0]}.…: no such backend; --set takes the odometry components' names: {', '.join(names)}")
    if a.tune:
        src, det = load_scene("7scenes", a.frames, 0, (0, 0))
        for label, opts in TUNE:
            t = time.perf_counter()
            r = run_backend(src, det, "kiss_icp", {**overrides.get("kiss_icp", {}), **opts})
            rows.append(_row("7scenes", f"kiss_icp {label}", r, ""))
            logging.getLogger("bench").info("%s: %.1f s", label, time.perf_counter() - t)
            print(markdown_table(rows[-1:], header).splitlines()[-1], flush=True)
        print()
        print(markdown_table(rows, header))
        return 0
    w, h = (int(x) for x in a.loop_size.lower().split("x"))
    movers = {"people": a.people, "seed": a.movers_seed}
    if a.mover_distance:
        movers["mover_distance"] = tuple(float(v) for v in a.mover_distance.split(","))
    for scene in a.scenes.split(","):
        src, det = load_scene(scene.strip(), a.frames, a.loop_frames, (w, h), movers, a.synthetic_frames)
        for b in a.backends.split(","):
            odometry, opts = BACKENDS[b.strip()]
            opts = {**SCENE_OPTIONS.get(scene.strip(), {}).get(odometry, {}), **opts, **overrides.get(odometry, {})}
            r = run_backend(src, det, odometry, opts)
            rows.append(_row(f"{scene} ({det})", b, r, str(r["loops"])))
            print(markdown_table(rows[-1:], header).splitlines()[-1], flush=True)
        del src
    print()
    print(markdown_table(rows, header))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
