"""``benchmarks/bench_rejection.py``: the rejection table, on one kind and one short composite."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from tests._bench import bench

REPO = Path(__file__).resolve().parents[1]
SCRIPT = REPO / "benchmarks" / "bench_rejection.py"
DATA = Path(os.environ.get("SEMSLAM_SHARED_DATA", REPO.parent / "shared" / "data"))


def _bench():
    """The benchmark script as a module."""
    return bench("bench_rejection")


def test_the_split_keeps_evaluation_kinds_backgrounds_and_seeds_out_of_tuning():
    b = _bench()
    from semslam.sim.catalogue import KINDS

    tune, ev = b.SETS["tuning"], b.SETS["evaluation"]
    assert set(b.TUNING_KINDS) | set(b.EVALUATION_KINDS) | set(b.TUNING_EXTRA_KINDS) == set(KINDS)
    assert not (set(tune.kinds) | set(tune.extra_kinds)) & set(b.EVALUATION_KINDS) and not set(tune.extra_kinds) & set(ev.kinds)
    assert not set(tune.extra_seeds) & (set(tune.seeds) | set(ev.seeds))
    assert not (set(tune.backgrounds) - {"synthetic"}) & set(ev.backgrounds)
    assert not set(tune.seeds) & set(ev.seeds)
    seqs = b.sequences(ev, list(ev.kinds), DATA, 8, (64, 48))
    assert len({o["seed"] for _, _, o in seqs}) == len(seqs) and all(o["seed"] in ev.seeds for _, _, o in seqs)
    drawn = b.sequences(tune, list(tune.kinds), DATA, 8, (64, 48), draw=7)
    firsts = {o["seed"] for _, _, o in b.sequences(tune, list(tune.kinds), DATA, 8, (64, 48))}
    assert all(o["seed"] in tune.seeds and o["seed"] not in firsts for _, _, o in drawn) and len({o["seed"] for _, _, o in drawn}) == len(drawn)
    with pytest.raises(SystemExit, match="--draw 8 is too large"):
        b.sequences(tune, list(tune.kinds), DATA, 8, (64, 48), draw=8)
    # a tuning kind run only when named: seeds of its own, the others' as they were
    extra = [b.sequences(tune, list(tune.extra_kinds), DATA, 8, (64, 48), draw=d) for d in range(8)]
    seeds = [o["seed"] for seqs in extra for _, _, o in seqs]
    assert len(set(seeds)) == len(seeds) and all(s in tune.extra_seeds for s in seeds)
    assert [o["seed"] for _, _, o in b.sequences(tune, list(tune.kinds), DATA, 8, (64, 48))] == list(range(1, 13))
    # NAME@N: the background at every N-th frame, with NAME's seeds
    fast = b.sequences(b.BenchSet("tuning", tune.kinds, ("7scenes_000-099@2",), tune.seed, tune.seeds), list(tune.kinds), DATA, 8, (64, 48))
    plain = [o for _, label, o in b.sequences(tune, list(tune.kinds), DATA, 8, (64, 48)) if label.startswith("7scenes_000-099/")]
    assert [o["seed"] for _, _, o in fast] == [o["seed"] for o in plain] and all(o["background_stride"] == 2 for _, _, o in fast)
    assert all(o["background"] == p["background"] for (_, _, o), p in zip(fast, plain)) and fast[0][1].startswith("7scenes_000-099@2/")
    for bad in ("synthetic@2", "7scenes_000-099@x", "7scenes_000-099@0"):
        with pytest.raises(SystemExit, match="expected NAME@N"):
            b.split_stride(bad)
    assert b.flags_for({"open3d": 0.0125}, {"open3d": 0.01}, {"open3d": 0.01}, "lk_vibe") == ["open3d > 1.1×none+1mm"]
    assert b.flags_for({"orbslam3": 0.016}, {"orbslam3": 0.02}, {"orbslam3": 0.01}, "lk_vibe") == ["orbslam3 > 1.5×oracle"]
    assert b.flags_for({"open3d": 0.0105}, {"open3d": 0.01}, {"open3d": 0.01}, "lk_vibe") == []


@pytest.mark.skipif(not (DATA / "7scenes_400-499" / "rgb.txt").is_file(), reason="needs the shared 7-Scenes excerpt")
def test_the_table_has_the_kind_none_oracle_and_the_flags_column(tmp_path):
    cmd = [sys.executable, str(SCRIPT), "--set", "evaluation", "--kinds", "person_pause", "--backgrounds", "7scenes_400-499", "--frames", "8"]
    cmd += ["--detectors", "none,oracle", "--odometry", "open3d", "--out", str(tmp_path)]
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=600, cwd=REPO)
    assert p.returncode == 0, p.stderr
    assert "## evaluation set" in p.stdout
    table = [ln for ln in p.stdout.splitlines() if ln.startswith("|")]
    head = [c.strip() for c in table[0].strip("|").split("|")]
    assert head == ["kind", "sequence", "detectors", "mask F1", "pooled F1", "open3d ATE m", "flags"]
    rows = [[c.strip() for c in r.strip("|").split("|")] for r in table[2:]]
    assert [r[2] for r in rows] == ["none", "oracle"]
    assert all(r[0] == "*person_pause" and r[1].startswith("7scenes_400-499/") for r in rows)
    assert rows[1][3] == rows[1][4] == "1.000"  # the oracle's mask is the ground truth, by frame and pooled
    assert rows[0][3] == rows[0][4] == "–"
    assert all(float(r[5].rstrip(" !")) < 0.5 for r in rows)
    assert "cells flagged" in p.stdout
    assert (tmp_path / "evaluation" / "person_pause").is_dir()


def test_the_pooled_f1_is_read_from_each_runs_metrics(tmp_path):
    import json

    b = _bench()

    run = tmp_path / "seq" / "lk_vibe__open3d"
    run.mkdir(parents=True)
    (run / "metrics.json").write_text(json.dumps({"mask_f1": 0.31, "mask_pixel_scores": {"f1": 0.74, "precision": 0.7, "recall": 0.78}}))
    row = b._located({"results": "seq/lk_vibe__open3d", "status": "ok"}, tmp_path)
    assert b._pooled_f1(row) == 0.74
    assert b._pooled_f1(b._located({"results": "seq/missing", "status": "ok"}, tmp_path)) is None
