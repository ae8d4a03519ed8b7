"""Dynamic rejection on mover kinds that tuning never saw: mask F1 and ATE, flagged where rejection hurts.

Builds, per catalogue kind (:mod:`semslam.sim.catalogue`), one sequence per background of the
chosen set — a synthetic room and the kind's movers composited over each real static background —
and runs every ``--detectors`` set × ``--odometry`` backend on it through
:func:`semslam.apps.compare.compare` (recording off, no map writer). It prints one table per set:
per kind, sequence and detector set the mask F1 (the mean of the frames' F1; median over the
backends and runs), the pooled F1 (over every pixel of the sequence: a frame without a mover
counts by its false positives alone, where its own F1 is 1 or 0) and each backend's ATE RMSE
(median of ``--repeat`` runs); ``none`` (no rejection) and ``oracle`` (the ground-truth mask)
are rows of every group. The ``flags`` column names every backend where a
detector set's ATE is worse than ``1.1 × none + 1 mm``, and ``orbslam3`` where it is worse than
``1.5 × oracle``.

**Tuning and evaluation sets** (:data:`SETS`): the tuning set is the tuning kinds on the tuning
backgrounds with seeds below 100 (and, when named with ``--kinds``, the tuning-only
:data:`TUNING_EXTRA_KINDS` with seeds 100-199); the evaluation set is every other kind — the
evaluation-only kinds among them — on the evaluation-only backgrounds with seeds from 1000 on.
The evaluation-only kinds, backgrounds and seeds are never used for tuning.

Examples::

    python benchmarks/bench_rejection.py --set evaluation --kinds person_pause,camouflage --frames 40 \\
        --detectors none,oracle,lk_vibe --odometry open3d,kiss_icp
    python benchmarks/bench_rejection.py --set both --repeat 3 --out recordings/bench-rejection
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib.util
import json
import logging
import os
import statistics
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

from tables import markdown_table

REPO = Path(__file__).resolve().parents[1]
DATA = Path(os.environ.get("SEMSLAM_SHARED_DATA", REPO.parent / "shared" / "data"))

#: kinds that tuning may use (the default generator's movers among them)
TUNING_KINDS = ("person_walk", "dog", "box_slide", "panel_slide", "carried_box", "person_across")
#: kinds kept for evaluation only: never used for tuning
EVALUATION_KINDS = ("door_swing", "person_towards", "person_pause", "close_large", "camouflage")
#: tuning kinds run only when named (``--kinds``), with seeds of their own: the tuning set's
#: default sequences (and their figures) stay as they were
TUNING_EXTRA_KINDS = ("box_pause",)
#: seeds: tuning below 100, evaluation from 1000 on (never used for tuning)
TUNING_SEEDS = range(0, 100)
EVALUATION_SEEDS = range(1000, 1000_000)


@dataclass(frozen=True)
class BenchSet:
    name: str
    kinds: tuple[str, ...]
    backgrounds: tuple[str, ...]  # "synthetic" (a seeded room) or a static TUM-layout folder under the data folder
    seed: int  # the first seed; each (kind, background) pair of the set has its own from there
    seeds: range
    extra_kinds: tuple[str, ...] = ()  # kinds run only when named, each (kind, background) pair seeded from extra_seeds
    extra_seeds: range = range(0)


#: the sets: what tuning may see, what is kept for evaluation only, and real recordings of real
#: movers (evaluation only; no ground-truth masks, so no oracle row and no mask F1)
SETS = {
    "tuning": BenchSet("tuning", TUNING_KINDS, ("synthetic", "7scenes_000-099"), 1, TUNING_SEEDS, TUNING_EXTRA_KINDS, range(100, 200)),
    "evaluation": BenchSet("evaluation", TUNING_KINDS + EVALUATION_KINDS, ("synthetic", "7scenes_100-199", "7scenes_400-499"), 1000, EVALUATION_SEEDS),
    "real": BenchSet("real", ("real_people",), ("bonn_crowd_830-909",), 0, range(0, 1)),
}

DEFAULT_DETECTORS = "none,oracle,lk_vibe,lk_vibe_rgbd,depth_check,dsslam,yolact,lk_vibe_rgbd+yolact"
DEFAULT_ODOMETRY = "open3d,kiss_icp,keyframe_graph"
NONE_FACTOR, NONE_SLACK_M, ORB_ORACLE_FACTOR = 1.1, 0.001, 1.5
#: the label suffix of a detector set run with the mask guard off (``--guard both``)
UNGUARDED = " (unguarded)"


def default_odometry() -> str:
    """The default backends, and ``orbslam3`` where its plugin and ``pyorbslam3`` are installed."""
    from semslam.registry import Registry, get_plugin_manager

    have = "orbslam3" in Registry(get_plugin_manager()).names("odometry") and importlib.util.find_spec("pyorbslam3") is not None
    return DEFAULT_ODOMETRY + (",orbslam3" if have else "")


def sequences(bset: BenchSet, kinds: list[str], data: Path, frames: int, size: tuple[int, int], draw: int = 0) -> list[tuple[str, str, dict]]:
    """(kind, sequence label, ``synthetic`` options) of every sequence of the set.

    Each (kind, background) pair has its own seed, the same whichever kinds and backgrounds are run.
    ``draw`` k > 0 gives every pair the seed ``k`` blocks of the set's pairs further on (new rooms,
    new movers' looks, sizes and paths over the same real frames), from the set's own seeds (a
    seed outside them is refused).
    """
    out = []
    full = SETS[bset.name]
    if bset.name == "real":  # recorded as they are: the folder is the source
        return [(kind, bg, {"folder": str(data / bg)}) for kind in kinds for bg in bset.backgrounds]
    for kind in kinds:
        for bg in bset.backgrounds:
            base, stride = split_stride(bg)
            # a kind run only when named has seeds of its own
            group, seeds, first = (full.kinds, bset.seeds, bset.seed) if kind in full.kinds else (full.extra_kinds, full.extra_seeds, full.extra_seeds.start)
            seed = first + (draw * len(group) + group.index(kind)) * len(full.backgrounds) + full.backgrounds.index(base)
            if seed not in seeds:
                raise SystemExit(f"seed {seed} is outside the {bset.name} seeds ({seeds.start}-{seeds.stop - 1}): --draw {draw} is too large")
            opts: dict = {"movers": [kind], "seed": seed, "frames": frames}
            if bg == "synthetic":
                opts.update(width=size[0], height=size[1])
                label = f"synthetic/{seed}"
            else:
                opts["background"] = str(data / base)
                if stride > 1:
                    opts["background_stride"] = stride
                label = f"{bg}/{seed}"
            out.append((kind, label, opts))
    return out


def split_stride(background: str) -> tuple[str, int]:
    """``NAME@N`` (every N-th frame of the real background NAME: a camera N times as fast, the
    same seed and movers as NAME) as ``(NAME, N)``; any other name as ``(name, 1)``."""
    name, at, n = background.partition("@")
    if not at:
        return background, 1
    if not n.isdigit() or int(n) < 1 or name == "synthetic":
        raise SystemExit(f"background {background!r}: expected NAME@N, a real background and a whole stride of at least 1")
    return name, int(n)


def _median(values: list[float]) -> float | None:
    vals = [v for v in values if v is not None]
    return statistics.median(vals) if vals else None


def flags_for(ate: dict[str, float | None], none: dict[str, float | None], oracle: dict[str, float | None], detectors: str) -> list[str]:
    """The backends where this detector set's ATE is worse than the targets."""
    out = []
    if detectors == "none":
        return out
    for o, v in ate.items():
        if v is None:
            out.append(f"{o} failed")
            continue
        if none.get(o) is not None and v > NONE_FACTOR * none[o] + NONE_SLACK_M:
            out.append(f"{o} > 1.1×none+1mm")
        if o == "orbslam3" and detectors != "oracle" and oracle.get(o) is not None and v > ORB_ORACLE_FACTOR * oracle[o]:
            out.append(f"{o} > 1.5×oracle")
    return out


def run_set(bset: BenchSet, kinds: list[str], det_sets: list[str], odometry: list[str], a: argparse.Namespace) -> tuple[list[list[str]], int, int]:
    """The table rows of one set, with the number of flagged and of compared cells."""
    from semslam.apps.compare import compare
    from semslam.errors import SemslamError

    rows: list[list[str]] = []
    flagged = cells = 0
    seqs = sequences(bset, kinds, a.data, a.frames, a.size, a.draw)
    for k, (kind, label, opts) in enumerate(seqs):
        tag = f"{kind}@{label}"
        print(f"# {bset.name} {tag} ({k + 1}/{len(seqs)}): {len(det_sets)} detector sets × {len(odometry)} backends × {a.repeat} runs", file=sys.stderr, flush=True)
        t = time.perf_counter()
        name = f"{'*' if kind in EVALUATION_KINDS else ''}{kind}"
        folder = a.out / bset.name / kind / label.replace("/", "_")
        runs_of: dict[str, list[dict]] = {}
        real = "folder" in opts
        sets = [d for d in det_sets if not (real and "oracle" in d.split("+"))]  # a real recording has no ground-truth mask
        labels = list(sets)
        source, extra = ([opts["folder"]], {}) if real else (["synthetic"], {"synthetic": opts})
        extra["deterministic"] = a.deterministic
        try:
            if a.guard != "off":
                res = compare(source, sets, odometry, folder, frames=a.frames, repeat=a.repeat, writers=[], record=False, **extra)
                runs_of.update({d: [_located(r, res.out_dir) for r in res.rows if r["detectors"] == d] for d in sets})
            if a.guard != "on":  # the same detector sets with the mask guard off (none and oracle: the guard never acts on them)
                plain = [d for d in sets if d not in ("none", "oracle")] if a.guard == "both" else sets
                if plain:
                    res = compare(source, plain, odometry, folder / "unguarded", frames=a.frames, repeat=a.repeat, writers=[], record=False, guard={"enabled": False}, **extra)
                    suffix = UNGUARDED if a.guard == "both" else ""
                    runs_of.update({d + suffix: [_located(r, res.out_dir) for r in res.rows if r["detectors"] == d] for d in plain})
                    if a.guard == "both":
                        labels += [d + UNGUARDED for d in plain]
        except SemslamError as e:
            rows.append([name, label, "–", "–", "–", *(f"error: {e}" for _ in odometry), ""])
            continue
        ate: dict[tuple[str, str], float | None] = {}
        f1: dict[str, float | None] = {}
        pooled: dict[str, float | None] = {}
        for d in labels:
            runs = runs_of[d]
            f1[d] = _median([r["mask_f1"] for r in runs if r["status"] == "ok" and isinstance(r.get("mask_f1"), (int, float))])
            pooled[d] = _median([v for v in (_pooled_f1(r) for r in runs if r["status"] == "ok") if v is not None])
            for o in odometry:
                ate[d, o] = _median([r["ate_rmse_m"] for r in runs if r["odometry"] == o and r["status"] == "ok"])
        none = {o: ate.get(("none", o)) for o in odometry}
        oracle = {o: ate.get(("oracle", o)) for o in odometry}
        for d in labels:
            mine = {o: ate[d, o] for o in odometry}
            fl = flags_for(mine, none, oracle, d)
            if d != "none":
                cells += len(odometry)
                flagged += len({f.split()[0] for f in fl})
            bad = {f.split()[0] for f in fl}
            ate_cells = [("failed" if v is None else f"{v:.4f}") + (" !" if o in bad else "") for o, v in mine.items()]
            scores = ["–" if v is None or d == "none" else f"{v:.3f}" for v in (f1[d], pooled[d])]
            rows.append([name, label, d, *scores, *ate_cells, "; ".join(fl)])
        print(f"#   {time.perf_counter() - t:.0f} s, results in {res.out_dir}", file=sys.stderr, flush=True)
    return rows, flagged, cells


def _located(row: dict, out_dir: Path) -> dict:
    """A comparison row with the path of its run's results folder (``_dir``)."""
    return {**row, "_dir": out_dir / row["results"]}


def _pooled_f1(row: dict) -> float | None:
    """The run's mask F1 over every pixel of the sequence (``metrics.json``'s
    ``mask_pixel_scores``), where ``mask F1`` is the mean of the frames' F1."""
    path = row["_dir"] / "metrics.json"
    if not path.is_file():
        return None
    v = json.loads(path.read_text()).get("mask_pixel_scores", {}).get("f1")
    return float(v) if isinstance(v, (int, float)) else None


def parse_size(text: str) -> tuple[int, int]:
    w, _, h = text.lower().partition("x")
    return int(w), int(h)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument(
        "--set",
        choices=("tuning", "evaluation", "real", "both", "all"),
        default="evaluation",
        help="which set to run: tuning, evaluation, real (recorded people, evaluation only), both (tuning and evaluation) or all (default evaluation)",
    )
    ap.add_argument("--kinds", default=None, help="catalogue kinds, comma separated (default: every kind of the set)")
    ap.add_argument("--frames", type=int, default=60, help="frames per sequence (default 60)")
    ap.add_argument("--detectors", default=DEFAULT_DETECTORS, help=f"detector sets, comma separated (default {DEFAULT_DETECTORS})")
    ap.add_argument("--odometry", default=None, help=f"backends, comma separated (default {DEFAULT_ODOMETRY}, and orbslam3 when installed)")
    ap.add_argument("--repeat", type=int, default=1, help="runs per combination (default 1)")
    ap.add_argument("--draw", type=int, default=0, help="another draw of the set's sequences: each (kind, background) pair takes the seed this many blocks on (default 0; tuning has 8 draws, 0-7)")
    ap.add_argument(
        "--backgrounds",
        default=None,
        help="only these backgrounds of the set, comma separated (synthetic, 7scenes_100-199, ...; NAME@N: the real background NAME at every N-th frame, a camera N times as fast, with the seeds and movers of NAME)",
    )
    ap.add_argument("--size", type=parse_size, default=(640, 480), help="synthetic rooms' image size WxH (default 640x480)")
    ap.add_argument("--data", type=Path, default=DATA, help="folder holding the real static backgrounds")
    ap.add_argument("--out", type=Path, default=Path(tempfile.gettempdir()) / "semslam-bench-rejection", help="comparison folders, one per sequence")
    ap.add_argument("--guard", choices=("on", "off", "both"), default="on", help="the mask guard (semslam.guard) on, off, or both (each detector set also unguarded; default on)")
    ap.add_argument(
        "--deterministic",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="every run repeats exactly (Open3D on one thread; ORB-SLAM3 still varies); default on",
    )
    ap.add_argument("-v", "--verbose", action="store_true")
    a = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO if a.verbose else logging.ERROR, format="%(levelname)s %(name)s: %(message)s")

    from semslam.apps.compare import parse_detector_sets, parse_names
    from semslam.sim.catalogue import KINDS

    odometry = parse_names(a.odometry or default_odometry(), "--odometry")
    det_sets = ["+".join(d) for d in parse_detector_sets(a.detectors)]
    wanted = parse_names(a.kinds, "--kinds") if a.kinds else None
    unknown = [k for k in wanted or [] if k not in KINDS]
    if unknown:
        print(f"unknown kind(s): {', '.join(unknown)}; the catalogue has {', '.join(KINDS)}", file=sys.stderr)
        return 2
    names = {"both": ("tuning", "evaluation"), "all": ("tuning", "evaluation", "real")}.get(a.set, (a.set,))
    header = ["kind", "sequence", "detectors", "mask F1", "pooled F1", *(f"{o} ATE m" for o in odometry), "flags"]
    for name in names:
        bset = SETS[name]
        if a.backgrounds:
            keep = parse_names(a.backgrounds, "--backgrounds")
            # NAME@N: a set's real background NAME at every N-th frame (a faster camera)
            strided = tuple(b for b in keep if "@" in b and split_stride(b)[0] in bset.backgrounds)
            bset = dataclasses.replace(bset, backgrounds=tuple(b for b in bset.backgrounds if b in keep) + strided)
        kinds = [k for k in (wanted or bset.kinds) if k in bset.kinds or k in bset.extra_kinds]
        skipped = [k for k in wanted or [] if k not in kinds]
        if skipped:
            print(f"# {name}: {', '.join(skipped)} not in this set (evaluation only, or tuning only)", file=sys.stderr)
        rows, flagged, cells = run_set(bset, kinds, det_sets, odometry, a)
        drawn = f", draw {a.draw}" if a.draw else ""
        print(f"## {name} set{drawn}: {', '.join(bset.backgrounds)}; {a.frames} frames; ATE RMSE (m) median of {a.repeat} run(s)\n")
        print(markdown_table(rows, header))
        print(f"\n{flagged} of {cells} cells flagged (!): ATE worse than {NONE_FACTOR}×none + {NONE_SLACK_M * 1000:g} mm, or orbslam3 worse than {ORB_ORACLE_FACTOR}×oracle; * evaluation-only kind\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
