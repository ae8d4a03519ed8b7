"""The semslam benchmark suite: per-stage cost, frames/s, memory and recording size of the standard configurations.

One command::

    python benchmarks/run_all.py              # 100 frames per configuration, 3000-frame memory run
    python benchmarks/run_all.py --quick      # 30 frames, 600-frame memory run (a smoke test of the suite)
    python benchmarks/run_all.py --frames 200 --long-frames 0 --configs lk_vibe_rgbd+kiss_icp+map_ply+rec

Frames: a synthetic sequence (640x480, seed 0) is rendered once and exported as a TUM folder
(``--data-dir`` keeps it between runs), so rendering is never timed; the shared 7-Scenes excerpt
(``<repo>/../shared/data/7scenes_000-099``, or ``$SEMSLAM_SHARED_DATA/7scenes_000-099``) is
added when present. Every configuration runs in its own child process (so peak RSS is its own)
through :func:`semslam.runner.run`, with the reader thread prefetching as in a normal run.

Columns:

* ``read`` .. ``logging``: per-stage milliseconds per frame. ``wall`` is what ``metrics.json``
  reports (``stage_ms_per_frame``); ``cpu`` is process CPU time spent in the stage (all threads,
  the reader thread's own time taken out), measured by a pluggy wrapper around each stage's hook.
  ``read`` cpu is the reader thread's CPU time; ``logging`` is the ``observers`` stage (the
  recorder). On a shared machine the wall figures mostly measure the other work; the CPU figures
  do not.
* ``cpu/frame``: the whole process's CPU time per frame over the run loop (all threads, rerun's
  own included; imports, start-up and writing the outputs left out).
* ``fps``: frames / wall second of the run loop; ``fps(cpu)``: frames per CPU second, what one
  core would give with the machine to itself (a lower bound on what two cores give).
* Every per-frame figure leaves out the first ``--warmup`` frames (default 5): loading the
  compiled kernels, ViBe's and KISS-ICP's first frames and the recorder's first messages are a
  one-off cost, shown as ``warm-up s`` (the wall time from the loop's start to the end of the
  last warm-up frame).
* ``rss``: the child's peak resident set size. ``rrd/frame``: ``recording.rrd`` bytes per frame.
* ``rec overhead``: extra CPU (and wall) of a configuration with recording over the same one without.

Detectors are timed one at a time (each configuration runs a single detector), so ``detect`` is
that detector's cost.

The memory run plays the exported frames forwards and backwards (downscaled to 320x240) for
``--long-frames`` frames with recording on, once with ``lk_vibe_rgbd + kiss_icp + map_ply`` and once
with ground-truth poses instead of ``kiss_icp`` (odometry drift makes the looped map grow; true
poses keep it bounded), and reports peak and current RSS and the map's size after each quarter.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from tables import markdown_table

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("SEMSLAM_SHARED_DATA", REPO.parent / "shared" / "data"))
SEVEN_SCENES = SHARED / "7scenes_000-099"

#: name -> (detectors, odometry, writers, recording)
CONFIGS = {
    "none+open3d": ("none", "open3d", [], False),
    "lk_vibe_rgbd+open3d": ("lk_vibe_rgbd", "open3d", [], False),
    "lk_vibe_rgbd+open3d+map_ply+rec": ("lk_vibe_rgbd", "open3d", ["map_ply"], True),
    "lk_vibe_rgbd+kiss_icp+map_ply+rec": ("lk_vibe_rgbd", "kiss_icp", ["map_ply"], True),
    "lk_vibe_rgbd+kiss_icp+map_ply": ("lk_vibe_rgbd", "kiss_icp", ["map_ply"], False),
    # memory runs only: ground-truth poses keep the looped map from growing with odometry drift
    "lk_vibe_rgbd+ground_truth+map_ply+rec": ("lk_vibe_rgbd", "ground_truth", ["map_ply"], True),
}
#: configurations the table shows by default
TABLE_CONFIGS = [c for c in CONFIGS if "ground_truth" not in c]
STAGES = ("read", "detect", "odometry", "mapping", "logging")
LONG_CONFIGS = ("lk_vibe_rgbd+kiss_icp+map_ply+rec", "lk_vibe_rgbd+ground_truth+map_ply+rec")


# -- child side -------------------------------------------------------------------------------


class StageCPU:
    """Observer plugin: process CPU time per stage (hook wrappers), the reader thread's time taken out."""

    name = "bench_stage_cpu"

    def __init__(self, warmup: int = 0) -> None:
        self.cpu: dict[str, float] = {}
        self.warmup = warmup  # frames left out of the per-frame figures
        self.frames_seen = 0
        self.reader_clock: int | None = None
        self._reader_last = 0.0
        self.map_points = 0.0
        self.warm_at: tuple[float, float] | None = None  # (wall, process CPU) when the warm-up ended

    def _reader(self) -> float:
        if self.reader_clock is not None:
            try:
                self._reader_last = time.clock_gettime(self.reader_clock)
            except OSError:  # the reader thread has finished
                self.reader_clock = None
        return self._reader_last

    def _now(self) -> float:
        return time.process_time() - self._reader()

    def _timed(self, stage: str):
        t = self._now()
        result = yield
        if self.frames_seen >= self.warmup:
            self.cpu[stage] = self.cpu.get(stage, 0.0) + self._now() - t
        return result

    def frame_finished(self) -> None:
        self.frames_seen += 1
        if self.frames_seen == self.warmup:
            self.warm_at = (time.perf_counter(), time.process_time())


def _make_stage_cpu(warmup: int = 0):
    from semslam import hookimpl

    class _Impl(StageCPU):
        @hookimpl(wrapper=True)
        def semslam_segment(self, frame, ctx):
            return (yield from self._timed("segment"))

        @hookimpl(wrapper=True)
        def semslam_detect_dynamic(self, frame, ctx):
            return (yield from self._timed("detect"))

        @hookimpl(wrapper=True)
        def semslam_fuse_masks(self, frame, masks, ctx):
            return (yield from self._timed("fuse"))

        @hookimpl(wrapper=True)
        def semslam_estimate_pose(self, frame, static_mask, ctx):
            return (yield from self._timed("odometry"))

        @hookimpl(wrapper=True)
        def semslam_update_map(self, frame, pose, static_mask, ctx):
            return (yield from self._timed("mapping"))

        @hookimpl(wrapper=True)
        def semslam_frame_done(self, result, ctx):
            self.map_points = result.metrics.get("map_points", self.map_points)
            try:
                return (yield from self._timed("observers"))
            finally:
                self.frame_finished()

        @hookimpl
        def semslam_run_start(self, run):
            self.loop_start = (time.perf_counter(), time.process_time())
            if self.warmup == 0:
                self.warm_at = self.loop_start

        @hookimpl(tryfirst=True)
        def semslam_run_end(self, run):
            self.loop_end = (time.perf_counter(), time.process_time())

    return _Impl(warmup)


class TimedSource:
    """Wraps a source; keeps the CPU time of the thread that reads (the pipeline's reader thread)."""

    def __init__(self, src, stage_cpu: StageCPU) -> None:
        self.src, self.stage_cpu = src, stage_cpu
        self.intrinsics, self.description = src.intrinsics, src.description
        self.read_cpu = 0.0  # over the frames after the warm-up
        self.reads = 0

    def __len__(self) -> int:
        return len(self.src)

    def frame(self, i: int):
        import threading

        if self.stage_cpu.reader_clock is None and threading.current_thread() is not threading.main_thread():
            self.stage_cpu.reader_clock = time.pthread_getcpuclockid(threading.get_ident())
        t = time.thread_time()
        try:
            return self.src.frame(i)
        finally:
            if i >= self.stage_cpu.warmup:
                self.read_cpu += time.thread_time() - t
                self.reads += 1


class LoopSource:
    """A TUM folder played forwards and backwards for ``n`` frames, downscaled by ``scale`` (memory run)."""

    def __init__(self, folder: Path, n: int, scale: float) -> None:
        from semslam.datasets.tum import TumSequence

        self.seq = TumSequence(folder)
        self.n, self.scale = n, scale
        k = self.seq.intrinsics
        self.intrinsics = k.scaled(round(k.width * scale), round(k.height * scale))
        self.description = f"{self.seq.folder.name} looped ({n} frames, {self.intrinsics.width}x{self.intrinsics.height})"

    def __len__(self) -> int:
        return self.n

    def frame(self, i: int):
        import cv2

        from semslam.types import Frame

        m = len(self.seq)
        j = i % (2 * m - 2) if m > 1 else 0
        j = j if j < m else 2 * m - 2 - j
        f = self.seq.frame(j)
        size = (self.intrinsics.width, self.intrinsics.height)
        rgb = cv2.resize(f.rgb, size, interpolation=cv2.INTER_AREA)
        depth = cv2.resize(f.depth, size, interpolation=cv2.INTER_NEAREST)
        gt_dyn = cv2.resize(f.gt_dynamic.astype("uint8"), size, interpolation=cv2.INTER_NEAREST) > 0 if f.gt_dynamic is not None else None
        t = i / 30.0
        return Frame(i, t, rgb, depth, self.intrinsics, gt_pose=f.gt_pose, gt_dynamic=gt_dyn, rgb_name=f"{t:.6f}")


def _rss_peak_mb() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return r / 1024 / 1024 if sys.platform == "darwin" else r / 1024


def _rss_now_mb() -> float:
    try:
        with open("/proc/self/statm") as fh:
            return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20
    except OSError:
        return float("nan")


def child(spec: dict) -> dict:
    """Run one configuration in this process; return its figures."""
    import logging

    from semslam import runner
    from semslam.config import build_config
    from semslam.pipeline import open_source
    from semslam.registry import Registry, get_plugin_manager

    logging.disable(logging.WARNING)
    det, odo, writers, rec = CONFIGS[spec["config"]]
    cfg = build_config(
        spec.get("config_file"),
        source=spec["source"],
        detectors=det,
        odometry=odo,
        writers=writers,
        out=Path(spec["out"]),
        recording={"enabled": rec},
        source_options={"frames": spec["frames"]} if not spec.get("loop") else {},
    )
    stage_cpu = _make_stage_cpu(spec.get("warmup", 0))
    if spec.get("loop"):
        src = LoopSource(Path(spec["source"]), spec["frames"], spec.get("scale", 0.5))
    else:
        src = open_source(cfg.source, Registry(get_plugin_manager(cfg.plugins)), cfg)
    source = TimedSource(src, stage_cpu)
    quarters: list[tuple[int, float, float, int]] = []

    def progress(i: int, total: int) -> None:
        if spec.get("loop") and (i * 4) // total != ((i - 1) * 4) // total:
            quarters.append((i, _rss_peak_mb(), _rss_now_mb(), int(stage_cpu.map_points)))

    rss0 = _rss_peak_mb()
    summary = runner.run(cfg, progress=progress, observers=[stage_cpu], source=source)
    m = summary.metrics
    done = max(int(m["frames"]), 1)
    warmup = stage_cpu.warmup if stage_cpu.warm_at is not None and done > stage_cpu.warmup else 0
    if warmup == 0:  # too short a run to leave anything out
        stage_cpu.warm_at = stage_cpu.loop_start
    timed = done - warmup
    (w0, c0), (w1, c1) = stage_cpu.warm_at, stage_cpu.loop_end
    rrd = summary.out_dir / "recording.rrd"
    wall_ms: dict[str, float] = {}
    processed = [r for r in map(json.loads, (summary.out_dir / "per_frame.jsonl").read_text().splitlines()) if not r.get("skipped")]
    for rec in processed[warmup:]:
        for k, v in rec["timings_ms"].items():
            wall_ms[k] = wall_ms.get(k, 0.0) + v / timed
    cpu_ms = {k: v / timed * 1e3 for k, v in stage_cpu.cpu.items()}
    cpu_ms["read"] = source.read_cpu / max(source.reads, 1) * 1e3
    wall_ms["logging"], cpu_ms["logging"] = wall_ms.pop("observers", 0.0), cpu_ms.pop("observers", 0.0)
    return {
        "config": spec["config"],
        "data": spec["data"],
        "frames": done,
        "warmup_frames": warmup,
        "warmup_s": w0 - stage_cpu.loop_start[0],
        "size": f"{src.intrinsics.width}x{src.intrinsics.height}",
        "fps": timed / (w1 - w0) if w1 > w0 else m["fps"],
        "fps_with_warmup": m["fps"],
        "wall_s": w1 - w0,
        "cpu_ms_per_frame": (c1 - c0) / timed * 1e3,
        "stage_wall_ms": wall_ms,
        "stage_cpu_ms": cpu_ms,
        "rss_peak_mb": _rss_peak_mb(),
        "rss_before_run_mb": rss0,
        "rrd_bytes_per_frame": rrd.stat().st_size / done if rrd.is_file() else None,
        "map_points": m.get("map_points"),
        "ate_rmse_m": m.get("ate_rmse_m") or m.get("ate_rmse"),
        "quarters": quarters,
    }


# -- parent side ------------------------------------------------------------------------------


def export_synthetic(folder: Path, frames: int, width: int = 640, height: int = 480) -> Path:
    """Render the synthetic sequence once into ``folder`` (reused when it already holds enough frames)."""
    from semslam.apps.export_tum import export_tum
    from semslam.datasets.tum import TumSequence
    from semslam.sim import SyntheticSequence

    if (folder / "rgb.txt").is_file():
        try:
            seq = TumSequence(folder)
            if len(seq) >= frames and (seq.intrinsics.width, seq.intrinsics.height) == (width, height):
                return folder
        except Exception:  # noqa: BLE001 - a half-written folder is rendered again
            pass
    print(f"rendering {frames} synthetic frames ({width}x{height}) into {folder} ...", flush=True)
    t = time.perf_counter()
    export_tum(SyntheticSequence({"frames": frames, "width": width, "height": height, "seed": 0}), folder)
    print(f"  done in {time.perf_counter() - t:.0f} s", flush=True)
    return folder


def run_child(spec: dict, timeout: float | None = None) -> dict:
    cmd = [sys.executable, str(Path(__file__).resolve()), "--child", json.dumps(spec)]
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, cwd=REPO)
    if p.returncode != 0:
        raise RuntimeError(f"{spec['config']} on {spec['data']} failed:\n{p.stderr[-3000:]}")
    return json.loads(p.stdout.strip().splitlines()[-1])


def _f(v, fmt="{:.1f}") -> str:
    return "-" if v is None else fmt.format(v)


def table(rows: list[dict]) -> str:
    head = ["data", "configuration", "frames", *(f"{s} wall/cpu" for s in STAGES), "cpu/frame", "fps", "fps(cpu)", "warm-up s", "rss MB", "rrd KB/frame"]
    lines = []
    for r in rows:
        st = [f"{r['stage_wall_ms'].get(s, 0):.1f}/{r['stage_cpu_ms'].get(s, 0):.1f}" for s in STAGES]
        rrd = r["rrd_bytes_per_frame"]
        lines.append(
            [
                r["data"],
                r["config"],
                str(r["frames"]),
                *st,
                f"{r['cpu_ms_per_frame']:.1f}",
                f"{r['fps']:.1f}",
                f"{1e3 / r['cpu_ms_per_frame']:.1f}",
                f"{r.get('warmup_s', 0):.2f}",
                f"{r['rss_peak_mb']:.0f}",
                _f(rrd / 1024 if rrd else None),
            ]
        )
    return markdown_table(lines, head)


def _timed_frames(r: dict) -> int:
    return r["frames"] - r.get("warmup_frames", 0)


def _overhead(r: dict, b: dict) -> tuple[float, float]:
    """(CPU, wall) per frame of run ``r`` over run ``b``, minus one."""
    return r["cpu_ms_per_frame"] / b["cpu_ms_per_frame"] - 1, (r["wall_s"] / _timed_frames(r)) / (b["wall_s"] / _timed_frames(b)) - 1


def overheads(rows: list[dict], rounds: dict[tuple[str, str], list[dict]] | None = None) -> list[str]:
    """Recording overhead of each ``+rec`` configuration against the same one without: of the
    median runs, and (given the rounds) the median of the rounds' paired ratios."""
    out = []
    by = {(r["data"], r["config"]): r for r in rows}
    for (data, name), r in by.items():
        if name.endswith("+rec") and (data, name[: -len("+rec")]) in by:
            base = name[: -len("+rec")]
            cpu, wall = _overhead(r, by[(data, base)])
            line = f"recording overhead, {name} on {data}: {100 * cpu:+.1f} % CPU, {100 * wall:+.1f} % wall (vs {base})"
            pairs = list(zip(rounds[(data, name)], rounds[(data, base)])) if rounds else []
            if len(pairs) > 1:
                ratios = [_overhead(x, y) for x, y in pairs]
                cpus, walls = sorted(c for c, _ in ratios), sorted(w for _, w in ratios)
                line += f"; paired by round, median {100 * cpus[len(cpus) // 2]:+.1f} % CPU, {100 * walls[len(walls) // 2]:+.1f} % wall (rounds: {', '.join(f'{100 * c:+.0f}/{100 * w:+.0f}' for c, w in ratios)})"
            out.append(line)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=None, help="frames per configuration (default 100; --quick: 30)")
    ap.add_argument("--quick", action="store_true", help="few frames and a 600-frame memory run")
    ap.add_argument("--configs", default=",".join(TABLE_CONFIGS), help=f"comma-separated, of: {', '.join(CONFIGS)}")
    ap.add_argument("--long-configs", default=",".join(LONG_CONFIGS), help="configurations of the memory run (comma-separated)")
    ap.add_argument("--long-frames", type=int, default=None, help="memory-run length (default 3000; --quick: 600; 0: skip)")
    ap.add_argument("--data-dir", type=Path, default=None, help="keep the exported synthetic frames here (default: a temporary folder)")
    ap.add_argument("--no-7scenes", action="store_true", help="skip the shared 7-Scenes excerpt even when present")
    ap.add_argument("--json", type=Path, default=None, help="also write every figure to this JSON file")
    ap.add_argument(
        "--repeat",
        type=int,
        default=1,
        help="runs per configuration, in rounds of every configuration once; the table shows the median run by CPU per frame, the overheads also the median of the rounds' paired ratios (run-to-run spread is several %%)",
    )
    ap.add_argument("--warmup", type=int, default=5, help="first frames of each run left out of the per-frame figures (their wall time is the warm-up column)")
    ap.add_argument(
        "--config",
        type=Path,
        default=None,
        help="YAML run config applied to every configuration (e.g. component options); the table's configurations override its detectors, odometry, writers and recording",
    )
    ap.add_argument("--child", help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.child:
        print(json.dumps(child(json.loads(a.child))))
        return 0
    frames = a.frames or (30 if a.quick else 100)
    long_frames = a.long_frames if a.long_frames is not None else (600 if a.quick else 3000)
    configs = [c.strip() for c in a.configs.split(",") if c.strip()]
    unknown = [c for c in [*configs, *a.long_configs.split(",")] if c.strip() and c.strip() not in CONFIGS]
    if unknown:
        ap.error(f"unknown configuration(s): {', '.join(unknown)}")
    config_file = None
    if a.config is not None:
        from semslam.config import build_config

        build_config(a.config)  # a bad file fails here, naming it, not in every child
        config_file = str(a.config.resolve())
    tmp = tempfile.TemporaryDirectory(prefix="semslam-bench-")
    root = Path(tmp.name)
    data_dir = a.data_dir or root / "data"
    datasets = {"synthetic": export_synthetic(data_dir / "synthetic_640x480", max(frames, 60))}
    if SEVEN_SCENES.is_dir() and not a.no_7scenes:
        datasets["7scenes"] = SEVEN_SCENES
    print(f"{os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f} at start; {frames} frames per configuration", flush=True)
    rows = []
    rounds: dict[tuple[str, str], list[dict]] = {}
    for data, folder in datasets.items():
        # repeats run in rounds (every configuration once per round), so that the machine's
        # drift over minutes falls on all configurations alike
        for _rep in range(max(1, a.repeat)):
            for name in configs:
                spec = {"config": name, "data": data, "source": str(folder), "frames": frames, "warmup": a.warmup, "out": str(root / f"{data}-{name}"), "config_file": config_file}
                rounds.setdefault((data, name), []).append(run_child(spec))
        for name in configs:
            runs = sorted(rounds[(data, name)], key=lambda r: r["cpu_ms_per_frame"])
            r = dict(runs[len(runs) // 2])  # the median run by CPU per frame
            r["repeats"] = [round(x["cpu_ms_per_frame"], 1) for x in rounds[(data, name)]]
            rows.append(r)
            spread = f" (runs in order: {', '.join(map(str, r['repeats']))})" if len(runs) > 1 else ""
            print(f"  {data:10s} {name:30s} {r['fps']:5.1f} fps, {r['cpu_ms_per_frame']:6.1f} CPU ms/frame{spread}", flush=True)
    print()
    print(table(rows))
    print()
    for line in overheads(rows, rounds):
        print(line)
    longs = []
    for name in [c.strip() for c in a.long_configs.split(",") if c.strip()] if long_frames > 0 else []:
        spec = {
            "config": name,
            "data": "synthetic looped 320x240",
            "source": str(datasets["synthetic"]),
            "frames": long_frames,
            "loop": True,
            "scale": 0.5,
            "out": str(root / f"long-{name}"),
            "config_file": config_file,
        }
        print(f"\nmemory run: {name}, {long_frames} frames ...", flush=True)
        long = run_child(spec)
        longs.append(long)
        print(
            f"memory run {name} ({long['size']}, {long['frames']} frames, {long['fps']:.1f} fps, {long['cpu_ms_per_frame']:.1f} CPU ms/frame, ATE {_f(long['ate_rmse_m'], '{:.2f}')} m): peak RSS {long['rss_peak_mb']:.0f} MB (before the loop {long['rss_before_run_mb']:.0f} MB), map {long['map_points']} voxels"
        )
        for i, peak, now, voxels in long["quarters"]:
            print(f"  after frame {i:5d}: peak RSS {peak:6.0f} MB, current {now:6.0f} MB, map {voxels} voxels")
    print(f"\nload average {os.getloadavg()[0]:.1f} at the end")
    if a.json:
        a.json.write_text(json.dumps({"rows": rows, "long": longs, "frames": frames, "cpus": os.cpu_count()}, indent=1))
    tmp.cleanup()
    return 0


if __name__ == "__main__":
    sys.exit(main())
