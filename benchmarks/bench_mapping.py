"""Map quality with and without dynamic rejection (the numbers behind the seed paper's Figure 10).

Runs the synthetic sequence once per detector set and prints, for each: map points, noise and
ghost points of ``map.ply`` and ``semantic_map.ply``, the object count against the true count
(thing classes the camera saw), the centroid error of matched objects, and the speed.

    python benchmarks/bench_mapping.py                      # default sequence, ground-truth poses
    python benchmarks/bench_mapping.py --frames 60 --width 320 --height 240 --odometry open3d

Targets: with rejection, at least 10x fewer ghost points than ``none``; objects within 10 % of the
true count; centroid error under 10 cm. Results (one folder per set, ``bench_mapping.json`` and
``before_after.png``) go under ``--out``.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from pathlib import Path

from semslam import runner
from semslam.config import build_config
from semslam.errors import SemslamError
from semslam.io import atomic_write_json
from semslam.registry import Registry, get_plugin_manager
from semslam_plugins.maps.metrics import render_result_folders

log = logging.getLogger("bench_mapping")

DEFAULT_SETS = ["none", "oracle", "gt_labels", "oracle,gt_labels"]
OPTIONAL_SETS = ["lk_vibe_rgbd,yolact"]


def available(sets: list[str]) -> list[str]:
    names = set(Registry(get_plugin_manager()).names("detector"))
    out = []
    for s in sets:
        missing = [d for d in s.split(",") if d not in names]
        if missing:
            log.warning("skipping %s: detector(s) %s not registered", s, ", ".join(missing))
        else:
            out.append(s)
    return out


def run_set(dets: str, args, out: Path) -> dict:
    writers = ["map_ply", "semantic_map", "objects"] + (["tsdf_mesh"] if args.tsdf else [])
    ev = {"evaluation": {"surface_samples": args.surface_samples}}
    synthetic = {"seed": args.seed, "width": args.width, "height": args.height}
    if args.frames:
        synthetic["frames"] = args.frames
    cfg = build_config(
        source="synthetic",
        detectors=dets.split(","),
        odometry=args.odometry,
        writers=writers,
        out=out / dets.replace(",", "+"),
        synthetic=synthetic,
        recording={"enabled": args.record},
        components={w: dict(ev) for w in writers if w != "map_ply"},
    )
    t = time.perf_counter()
    s = runner.run(cfg)
    m = s.metrics
    mq, oq = m.get("map_quality", {}), m.get("objects_quality", {})
    return {
        "detectors": dets,
        "out_dir": str(s.out_dir),
        "wall_s": time.perf_counter() - t,
        "fps": m.get("fps"),
        "mapping_ms": m.get("stage_ms_per_frame", {}).get("mapping"),
        "ate_rmse_m": m.get("ate_rmse_m"),
        "map": mq.get("map_ply", {}),
        "semantic_map": mq.get("semantic_map", {}),
        "tsdf_mesh": mq.get("tsdf_mesh", {}),
        "objects": oq,
        "finish_errors": m.get("finish_errors"),
    }


def table(rows: list[dict]) -> str:
    base = next((r for r in rows if r["detectors"] == "none"), None)
    g0 = base["map"].get("ghost_points") if base else None
    head = f"{'detectors':<18} {'map pts':>8} {'noise':>7} {'ghost':>7} {'vs none':>8} {'sem ghost':>9} {'objects':>8} {'count err':>9} {'centroid':>9} {'box ctr':>8} {'fps':>5}"
    lines = [head, "-" * len(head)]
    for r in rows:
        mp, sm, ob = r["map"], r["semantic_map"], r["objects"]
        g = mp.get("ghost_points")
        ratio = ""
        if g0 is not None and g is not None and r is not base:
            ratio = f"{g0 / g:.0f}x" if g else f">{g0}x"
        objs = f"{ob.get('object_count', '-')}/{ob.get('true_object_count', '-')}"
        ce = ob.get("count_error_pct")
        cerr = ob.get("centroid_error_mean_m")
        berr = ob.get("box_center_error_mean_m")
        lines.append(
            f"{r['detectors']:<18} {mp.get('points', 0):>8} {mp.get('noise_points', '-'):>7} {g if g is not None else '-':>7} {ratio:>8} "
            f"{sm.get('ghost_points', '-'):>9} {objs:>8} {(f'{ce:+.0f}%' if ce is not None else '-'):>9} "
            f"{(f'{cerr * 100:.1f} cm' if cerr is not None else '-'):>9} {(f'{berr * 100:.0f} cm' if berr is not None else '-'):>8} {r['fps'] or 0:>5.1f}"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sets", nargs="*", default=None, help=f"detector sets (default: {' '.join(DEFAULT_SETS + OPTIONAL_SETS)} when registered)")
    ap.add_argument("--frames", type=int, default=None, help="sequence length (default: the synthetic default)")
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--height", type=int, default=480)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--odometry", default="ground_truth")
    ap.add_argument("--tsdf", action="store_true", help="also run the tsdf_mesh writer")
    ap.add_argument("--record", action="store_true", help="write recording.rrd for every set")
    ap.add_argument("--surface-samples", type=int, default=1_000_000)
    ap.add_argument("--out", type=Path, default=Path("recordings/bench_mapping"))
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    sets = args.sets or available(DEFAULT_SETS + OPTIONAL_SETS)
    rows = []
    for s in sets:
        log.info("running %s ...", s)
        try:
            rows.append(run_set(s, args, args.out))
        except SemslamError as e:  # e.g. a registered segmenter without its weights
            log.warning("skipping %s: %s", s, e)
    if not rows:
        return 1
    args.out.mkdir(parents=True, exist_ok=True)
    atomic_write_json(args.out / "bench_mapping.json", {"args": {k: str(v) for k, v in vars(args).items()}, "results": rows})
    sys.stdout.write(table(rows) + "\n(object columns need a segmenter in the set: gt_labels, yolact)\n")
    base = next((r for r in rows if r["detectors"] == "none"), None)
    others = [r for r in rows if r["detectors"] != "none"]
    best = max(others, key=lambda r: (r["objects"].get("matched", 0), -(r["map"].get("ghost_points") or 0)), default=None)
    if base and best:
        png = render_result_folders([Path(base["out_dir"]), Path(best["out_dir"])], args.out / "before_after.png", labels=["none", best["detectors"]])
        sys.stdout.write(f"before/after render: {png}\n")
    for r in rows:
        if r["finish_errors"]:
            sys.stdout.write(f"{r['detectors']}: {json.dumps(r['finish_errors'])}\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
