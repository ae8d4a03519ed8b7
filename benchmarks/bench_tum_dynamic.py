"""ATE of every detector set × backend on the standard dynamic RGB-D sequences, beside published figures.

Looks under DATA_DIR (and one folder level below it) for the sequences as their archives unpack —
TUM RGB-D ``rgbd_dataset_freiburg3_walking_xyz``, ``..._walking_static``, ``..._walking_halfsphere``,
``..._walking_rpy``, ``..._sitting_static``, ``rgbd_dataset_freiburg2_desk_with_person``; Bonn RGB-D
Dynamic ``rgbd_bonn_crowd``, ``rgbd_bonn_person_tracking``, ... (``semslam datasets download`` unpacks the same
names) — and runs every ``--detectors`` set × ``--odometry`` backend on each one found through
:func:`semslam.apps.compare.compare` with ``--repeat N`` (default 3; one comparison folder per sequence
under ``--out``, recording off, no map writer). It prints one table: per sequence and detector set the
ATE RMSE of each backend as the median of the N runs and, in brackets, the smallest and largest, beside
the published ATE RMSE of ORB-SLAM2, DS-SLAM and DynaSLAM on the same sequence. Sequences not present
are listed as not found.

Published figures (ATE RMSE in metres, RGB-D) — a figure is in :data:`PUBLISHED` only where it was
checked against a cited source; every other cell prints ``n/v`` (not verified here: either the paper's
table has no such row, or its value was not checked yet — fill it in from the paper's table):

* **[DS]** C. Yu, Z. Liu, X. Liu, F. Xie, Y. Yang, Q. Wei, F. Qiao, "DS-SLAM: A Semantic Visual SLAM
  towards Dynamic Environments", IEEE/RSJ IROS 2018, arXiv:1809.08379 — the table of absolute
  trajectory error (ATE) on the TUM fr3 walking/sitting sequences, RMSE columns of ORB-SLAM2 and
  DS-SLAM. Checked: ORB-SLAM2 on fr3/walking_xyz, 0.7521 m, the figure of that comparison as quoted
  to the authors in github.com/ivipsourcecode/DS-SLAM/issues/13.
* **[Dyna]** B. Bescos, J. M. Fácil, J. Civera, J. Neira, "DynaSLAM: Tracking, Mapping and Inpainting
  in Dynamic Scenes", IEEE Robotics and Automation Letters, 2018, arXiv:1806.05620 — the RGB-D table
  of ATE RMSE on the TUM dynamic sequences (ORB-SLAM2 and DynaSLAM). No figure checked yet.

Neither paper reports the Bonn sequences (published 2019).

Examples::

    python benchmarks/bench_tum_dynamic.py data/tum                       # every default method × backend, 3 repeats
    python benchmarks/bench_tum_dynamic.py data --detectors none,lk_vibe --odometry open3d,kiss_icp --repeat 5
    python benchmarks/bench_tum_dynamic.py data --frames 300 --jobs 2 --out recordings/bench-dynamic
"""

from __future__ import annotations

import argparse
import importlib.util
import logging
import sys
import tempfile
import time
from pathlib import Path

from tables import markdown_table

#: folder name -> label in the table, in the order of the table
SEQUENCES = {
    "rgbd_dataset_freiburg3_walking_xyz": "fr3/walking_xyz",
    "rgbd_dataset_freiburg3_walking_static": "fr3/walking_static",
    "rgbd_dataset_freiburg3_walking_halfsphere": "fr3/walking_halfsphere",
    "rgbd_dataset_freiburg3_walking_rpy": "fr3/walking_rpy",
    "rgbd_dataset_freiburg3_sitting_static": "fr3/sitting_static",
    "rgbd_dataset_freiburg2_desk_with_person": "fr2/desk_with_person",
    "rgbd_bonn_crowd": "bonn/crowd",
    "rgbd_bonn_crowd2": "bonn/crowd2",
    "rgbd_bonn_crowd3": "bonn/crowd3",
    "rgbd_bonn_person_tracking": "bonn/person_tracking",
    "rgbd_bonn_person_tracking2": "bonn/person_tracking2",
    "rgbd_bonn_synchronous": "bonn/synchronous",
    "rgbd_bonn_synchronous2": "bonn/synchronous2",
    "rgbd_bonn_moving_nonobstructing_box": "bonn/moving_nonobstructing_box",
    "rgbd_bonn_moving_nonobstructing_box2": "bonn/moving_nonobstructing_box2",
}

#: the published columns: (header, paper)
PUBLISHED_COLUMNS = (("ORB-SLAM2 [DS]", "DS"), ("DS-SLAM [DS]", "DS"), ("ORB-SLAM2 [Dyna]", "Dyna"), ("DynaSLAM [Dyna]", "Dyna"))

#: published ATE RMSE (m) per sequence and column; only figures checked against the cited source
PUBLISHED: dict[str, dict[str, float]] = {
    "rgbd_dataset_freiburg3_walking_xyz": {"ORB-SLAM2 [DS]": 0.7521},
}

REFERENCES = (
    "[DS] Yu et al., DS-SLAM: A Semantic Visual SLAM towards Dynamic Environments, IROS 2018 (arXiv:1809.08379), table of absolute trajectory error (RMSE)",
    "[Dyna] Bescos et al., DynaSLAM: Tracking, Mapping and Inpainting in Dynamic Scenes, RA-L 2018 (arXiv:1806.05620), RGB-D table of ATE RMSE",
)

DEFAULT_DETECTORS = "none,lk_vibe,lk_vibe_rgbd,lk_vibe_rgbd+yolact,dsslam,depth_check"
DEFAULT_ODOMETRY = "open3d,kiss_icp,keyframe_graph"


def default_odometry() -> str:
    """The default backends, and ``orbslam3`` where its plugin and ``pyorbslam3`` are installed."""
    from semslam.registry import Registry, get_plugin_manager

    have = "orbslam3" in Registry(get_plugin_manager()).names("odometry") and importlib.util.find_spec("pyorbslam3") is not None
    return DEFAULT_ODOMETRY + (",orbslam3" if have else "")


def find_sequences(data_dir: Path) -> dict[str, Path]:
    """Folder name -> path of every known sequence at DATA_DIR itself, in it or one level below."""
    found: dict[str, Path] = {}
    for name in SEQUENCES:
        for cand in (data_dir if data_dir.name == name else None, data_dir / name, *sorted(data_dir.glob(f"*/{name}"))):
            if cand is not None and cand.is_dir():
                found[name] = cand
                break
    return found


def published_cells(name: str) -> list[str]:
    figures = PUBLISHED.get(name, {})
    return [f"{figures[h]:.4f}" if h in figures else "n/v" for h, _ in PUBLISHED_COLUMNS]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("data_dir", type=Path, help="folder holding the unpacked sequences (or one sequence folder)")
    ap.add_argument("--detectors", default=DEFAULT_DETECTORS, help=f"detector sets, comma separated (default {DEFAULT_DETECTORS})")
    ap.add_argument("--odometry", default=None, help=f"backends, comma separated (default {DEFAULT_ODOMETRY}, and orbslam3 when installed)")
    ap.add_argument("--repeat", type=int, default=3, help="runs per combination (default 3)")
    ap.add_argument("--frames", type=int, default=None, help="at most N frames of every sequence (default: all)")
    ap.add_argument("--jobs", type=int, default=1, help="runs in parallel (worker processes)")
    ap.add_argument("--out", type=Path, default=Path(tempfile.gettempdir()) / "semslam-bench-tum-dynamic", help="comparison folders, one per sequence")
    ap.add_argument("--record", action="store_true", help="write each run's recording.rrd and a comparison.rrd per sequence")
    ap.add_argument("-v", "--verbose", action="store_true")
    a = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO if a.verbose else logging.ERROR, format="%(levelname)s %(name)s: %(message)s")

    from semslam.apps.compare import aggregate_rows, compare, format_spread, parse_detector_sets, parse_names
    from semslam.errors import SemslamError

    odometry = parse_names(a.odometry or default_odometry(), "--odometry")
    det_sets = ["+".join(d) for d in parse_detector_sets(a.detectors)]
    found = find_sequences(a.data_dir)
    missing = [n for n in SEQUENCES if n not in found]
    if not found:
        print(f"no known sequence under {a.data_dir}; not found: {', '.join(missing)}", file=sys.stderr)
        return 2

    header = ["sequence", "detectors", *(f"{o} ATE m" for o in odometry), *(h for h, _ in PUBLISHED_COLUMNS)]
    rows: list[list[str]] = []
    notes: list[str] = []
    for k, (name, path) in enumerate(found.items()):
        label = SEQUENCES[name]
        print(f"# {label} ({k + 1}/{len(found)}): {len(det_sets)} detector sets × {len(odometry)} backends × {a.repeat} runs", file=sys.stderr, flush=True)
        t = time.perf_counter()
        try:
            res = compare([str(path)], det_sets, odometry, a.out / name, frames=a.frames, repeat=a.repeat, jobs=a.jobs, writers=[], record=a.record)
        except SemslamError as e:
            rows.append([label, "–", *(f"error: {e}" for _ in odometry), *published_cells(name)])
            continue
        cells = {(g["detectors"], g["odometry"]): g for g in aggregate_rows(res.rows)}
        for d in det_sets:
            line = [label, d]
            for o in odometry:
                g = cells.get((d, o))
                if g is None:
                    line.append("not run")
                    continue
                v = format_spread(g["ate_rmse_m"], "{:.4f}") if g["ok_runs"] else "failed"
                line.append(v if g["status"] == "ok" or not g["ok_runs"] else f"{v} [{g['status']}]")
            rows.append(line + published_cells(name))
        notes += [f"- {label} {r['detectors']}__{r['odometry']} repeat {r['repeat']}: {r['error']}" for r in res.rows if r["status"] != "ok"]
        frames = sorted({r["frames"] for r in res.rows if r.get("frames") is not None})
        print(f"#   {', '.join(map(str, frames)) or '?'} frames, {time.perf_counter() - t:.0f} s, results in {res.out_dir}", file=sys.stderr, flush=True)

    print(f"ATE RMSE (m) per backend: median (min–max) of {a.repeat} run(s); published figures beside (n/v: not verified)\n")
    print(markdown_table(rows, header))
    print()
    for ref in REFERENCES:
        print(ref)
    if notes:
        print("\nfailed runs:")
        print("\n".join(notes))
    if missing:
        print(f"\nnot found under {a.data_dir}: {', '.join(missing)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
