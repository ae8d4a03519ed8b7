"""End-to-end frames/s of ``--detectors lk_vibe,yolact`` with the yolact segmentation worker on and off.

The default synthetic sequence (seed 0, 640x480) is rendered once and exported as a TUM folder
(``--data-dir`` keeps it between runs), so rendering is never timed. Each run is a child
process of its own (``semslam.runner.run``, the reader thread prefetching as in a normal run)
with ``--threads`` torch threads (the ``yolact`` option ``threads``; default the detector's own:
1 with the worker, torch's choice without), optionally pinned to
``--cpus`` (``0,1``: two cores of a larger machine). Printed per run: frames/s over the frames
after the first ``--warmup`` (the wall clock between their ``semslam_frame_done`` calls), the
whole loop's ``fps`` from ``metrics.json``, the process CPU time per frame (all threads: on a
shared machine a steadier figure than the wall clock; two idle cores give at most
``2000 / cpu_ms`` frames/s), the per-stage milliseconds per frame
(``stage_ms_per_frame`` of ``metrics.json``: with the worker, ``segment`` is only the wait for
the worker's result), and the network's own ms per frame (``metrics.json`` ``yolact``).

    python benchmarks/bench_pipeline_yolact.py [--frames 100] [--repeat 2] [--threads N] [--cpus 0,1]
        [--odometry kiss_icp] [--writers map_ply] [--no-record] [--weights FILE] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def child(spec: dict) -> dict:
    """One run in this process; its figures."""
    import logging

    if spec.get("cpus"):
        os.sched_setaffinity(0, spec["cpus"])
    import torch

    if spec["threads"]:
        torch.set_num_threads(spec["threads"])
    logging.disable(logging.WARNING)
    from semslam import hookimpl, runner
    from semslam.config import build_config

    class Clock:
        """Observer: the wall time at each frame's end."""

        name = "bench_clock"

        def __init__(self) -> None:
            self.t: list[float] = []
            self.cpu: list[float] = []

        @hookimpl
        def semslam_frame_done(self, result, ctx):
            self.t.append(time.perf_counter())
            self.cpu.append(time.process_time())

    cfg = build_config(
        None,
        source=spec["source"],
        detectors=["lk_vibe", "yolact"],
        odometry=spec["odometry"],
        writers=spec["writers"],
        out=Path(spec["out"]),
        recording={"enabled": spec["record"]},
        source_options={"frames": spec["frames"]},
        components={
            "yolact": {"worker": spec["worker"], **({"threads": spec["threads"]} if spec["threads"] else {}), "device": "cpu", **({"weights": spec["weights"]} if spec.get("weights") else {})}
        },
    )
    clock = Clock()
    summary = runner.run(cfg, observers=[clock])
    m = summary.metrics
    w = min(spec["warmup"], max(len(clock.t) - 2, 0))
    timed = clock.t[w:]
    fps = (len(timed) - 1) / (timed[-1] - timed[0]) if len(timed) > 1 else m["fps"]
    cpu = clock.cpu[w:]
    cpu_ms = (cpu[-1] - cpu[0]) / (len(cpu) - 1) * 1e3 if len(cpu) > 1 else None
    return {
        "worker": spec["worker"],
        "frames": m["frames"],
        "fps": fps,
        "fps_loop": m["fps"],
        "cpu_ms_per_frame": cpu_ms,
        "stage_ms_per_frame": m.get("stage_ms_per_frame", {}),
        "network_ms_per_frame": (m.get("yolact") or {}).get("network_ms_per_frame"),
        "fused_f1": (m.get("mask_scores_by_detector") or {}).get("fuser", {}).get("f1"),
        "mask_f1": (m.get("mask_pixel_scores") or {}).get("f1"),
        "ate_rmse_m": m.get("ate_rmse_m"),
        "cpus": len(os.sched_getaffinity(0)),
    }


def run_child(spec: dict) -> dict:
    cmd = [sys.executable, str(Path(__file__).resolve()), "--child", json.dumps(spec)]
    p = subprocess.run(cmd, capture_output=True, text=True, cwd=REPO)
    if p.returncode != 0:
        raise RuntimeError(f"worker={spec['worker']} failed:\n{p.stderr[-3000:]}")
    return json.loads(p.stdout.strip().splitlines()[-1])


def export_synthetic(folder: Path, frames: int) -> Path:
    """The default synthetic sequence (seed 0, 640x480) as a TUM folder (reused when it holds enough frames)."""
    from semslam.apps.export_tum import export_tum
    from semslam.datasets.tum import TumSequence
    from semslam.sim import SyntheticSequence

    if (folder / "rgb.txt").is_file():
        try:
            if len(TumSequence(folder)) >= frames:
                return folder
        except Exception:  # noqa: BLE001 - a half-written folder is rendered again
            pass
    print(f"rendering {frames} synthetic frames (640x480) into {folder} ...", flush=True)
    export_tum(SyntheticSequence({"frames": frames, "width": 640, "height": 480, "seed": 0}), folder)
    return folder


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=100)
    ap.add_argument("--warmup", type=int, default=5, help="frames left out of the frames/s (model and kernels warming up)")
    ap.add_argument("--repeat", type=int, default=1, help="rounds of (worker on, worker off), alternating which goes first")
    ap.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: the detector's: 1 with the worker, torch's choice without)")
    ap.add_argument("--cpus", default=None, help="pin each run to these CPUs, e.g. 0,1")
    ap.add_argument("--odometry", default="kiss_icp")
    ap.add_argument("--writers", default="map_ply", help="map writers, comma separated ('' for none)")
    ap.add_argument("--no-record", action="store_true", help="without recording.rrd")
    ap.add_argument("--weights", default=None, help="the yolact weights file (default: the shipped default model)")
    ap.add_argument("--data-dir", type=Path, default=None, help="keep the exported frames here (default: a temporary folder)")
    ap.add_argument("--json", type=Path, default=None, help="write every run's figures here")
    ap.add_argument("--child", default=None, help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.child:
        print(json.dumps(child(json.loads(a.child))))
        return 0
    with tempfile.TemporaryDirectory(prefix="bench_pipeline_yolact_") as tmp:
        data = export_synthetic((a.data_dir or Path(tmp)) / "synthetic_640x480", a.frames)
        base = {
            "source": str(data),
            "frames": a.frames,
            "warmup": a.warmup,
            "threads": a.threads,
            "cpus": [int(c) for c in a.cpus.split(",")] if a.cpus else None,
            "odometry": a.odometry,
            "writers": [w for w in a.writers.split(",") if w],
            "record": not a.no_record,
            "weights": a.weights,
        }
        from semslam.pipeline import STAGES  # the pipeline's own stage order

        rows = []
        for r in range(a.repeat):
            for worker in (True, False) if r % 2 == 0 else (False, True):
                res = run_child({**base, "worker": worker, "out": str(Path(tmp) / f"run_{r}_{worker}")})
                rows.append(res)
                st = res["stage_ms_per_frame"]
                stages = "  ".join(f"{s} {st[s]:.1f}" for s in STAGES if s in st)
                print(
                    f"worker {'on ' if worker else 'off'}: {res['fps']:5.1f} frames/s ({res['fps_loop']:.1f} over the whole loop), process CPU {res['cpu_ms_per_frame']:.0f} ms/frame, "
                    f"yolact network {res['network_ms_per_frame']} ms/frame; stage ms/frame: {stages}",
                    flush=True,
                )
    load = os.getloadavg()
    print(
        f"lk_vibe,yolact + {a.odometry} + [{a.writers}]{'' if a.no_record else ' + recording'}, {a.frames} frames 640x480, {a.threads or 'default'} torch threads, {rows[0]['cpus']} CPUs; load average {load[0]:.1f}"
    )
    for worker in (True, False):
        f = sorted(r["fps"] for r in rows if r["worker"] == worker)
        print(f"  worker {'on ' if worker else 'off'}: median {f[len(f) // 2]:.1f} frames/s (min {f[0]:.1f}, max {f[-1]:.1f}, {len(f)} runs)")
    if a.json:
        a.json.write_text(json.dumps({"settings": {k: v for k, v in base.items() if k != "source"}, "load_average": load, "runs": rows}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
