"""``semslam compare``: every combination on the same frames, tables equal to each run's metrics."""

from __future__ import annotations

import json
import math
import re

import pytest

from semslam.apps.compare import CSV_COLUMNS, compare, parse_detector_sets, read_csv, source_names
from semslam.errors import ConfigError, SemslamError, UnknownComponentError
from semslam.recording import read_entities
from tests._open3d import open3d_repeats_exactly

PROBE = "tests.plugins.probe"
COMBOS = [("none", "open3d"), ("none", "ground_truth"), ("oracle", "open3d"), ("oracle", "ground_truth")]
NUMBERS = ("frames", "ate_rmse_m", "ate_mean_m", "ate_max_m", "rpe_trans_m", "rpe_rot_deg", "rpe_delta_s", "mask_f1", "mask_iou", "mask_precision", "mask_recall", "tracking_failures")


def _run(out, jobs=1):
    # deterministic: Open3D on one thread, so that runs in this process and in workers can be compared exactly;
    # from the constant-velocity guess: started from the tracks' motion, Open3D's odometry on this
    # fronto-parallel plane at 80 x 60 pixels turns the last-bit differences of its sums (on CPUs
    # where they depend on its buffers' addresses) into ATEs 25 % apart (0.94-1.18 cm, `oracle`)
    return compare(["plane"], "none,oracle", "open3d,ground_truth", out, frames=6, jobs=jobs, plugins=[PROBE], writers=[], deterministic=True, components={"open3d": {"motion_prior": False}})


@pytest.fixture(scope="module")
def sequential(tmp_path_factory):
    out = tmp_path_factory.mktemp("cmp") / "seq"
    return out, _run(out)


def test_every_combination_writes_its_results_folder_and_the_comparison(sequential):
    out, res = sequential
    for name in ("comparison.md", "comparison.csv", "trajectories.png", "errors.png", "comparison.rrd"):
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name
    for det, odo in COMBOS:
        d = out / "plane" / f"{det}__{odo}"
        for name in ("recording.rrd", "trajectory.tum", "metrics.json", "config.yaml"):
            assert (d / name).is_file(), f"{d.name}/{name}"
    assert [(r["detectors"], r["odometry"]) for r in res.rows] == COMBOS
    assert all(r["status"] == "ok" for r in res.rows), [r["error"] for r in res.rows]


def test_csv_numbers_equal_each_runs_metrics(sequential):
    out, _ = sequential
    rows = read_csv(out / "comparison.csv")
    assert len(rows) == 4
    assert list(rows[0]) == list(CSV_COLUMNS)
    for r in rows:
        m = json.loads((out / r["results"] / "metrics.json").read_text())
        for k in (*NUMBERS, "fps", "wall_s", "cpu_ms_per_frame", "peak_rss_mb", "run_mem_mb"):
            assert r[k] == m[k], (r["results"], k)
        assert m["peak_rss_mb"] > 50 and m["fps"] > 0 and m["cpu_ms_per_frame"] > 0
    gt = [r for r in rows if r["odometry"] == "ground_truth"]
    assert all(r["ate_rmse_m"] < 1e-9 for r in gt)
    oracle, none = (next(r for r in rows if r["detectors"] == d and r["odometry"] == "open3d") for d in ("oracle", "none"))
    assert oracle["mask_f1"] == 1.0 and none["mask_f1"] == 0.0
    md = (out / "comparison.md").read_text()
    assert f"| oracle | open3d | {oracle['ate_rmse_m']:.4f} |" in md
    assert "mask F1" in md


def test_the_shared_recording_holds_every_combination(sequential):
    out, _ = sequential
    ents = read_entities(out / "comparison.rrd")
    for det, odo in COMBOS:
        p = f"plane/{det}__{odo}"
        for sub in ("world/camera", "world/camera/image/rgb", f"world/camera/image/dynamic/{det}", "world/trajectory/estimated", "metrics/ape_m"):
            assert f"{p}/{sub}" in ents, f"{p}/{sub}"
    assert not any(e.startswith("world/") for e in ents)  # nothing outside the subtrees
    # one recording, so the runs share the frame/time timelines
    from rerun.chunk import RrdReader

    assert len(RrdReader(out / "comparison.rrd").recordings()) == 1


def test_worker_processes_give_the_same_numbers(sequential, tmp_path):
    out, _ = sequential
    par = _run(tmp_path / "par", jobs=2)
    a = {(r["detectors"], r["odometry"]): r for r in read_csv(out / "comparison.csv")}
    b = {(r["detectors"], r["odometry"]): r for r in read_csv(tmp_path / "par" / "comparison.csv")}
    assert a.keys() == b.keys()
    # where Open3D's own sums depend on its buffers' addresses, its runs agree only to the last bits
    apart = [key for key in a if key[1] == "open3d" and any(a[key][k] != b[key][k] for k in NUMBERS)]
    loose = bool(apart) and not open3d_repeats_exactly()
    for key in a:
        assert b[key]["status"] == "ok", b[key]["error"]
        tol = 0.01 if loose and key[1] == "open3d" else 1e-12  # the pose 6 frames in: 0.1 % apart in rotation error (RPE) between two runs
        for k in NUMBERS:
            x, y = a[key][k], b[key][k]
            assert x == y or (isinstance(x, float) and math.isclose(x, y, rel_tol=tol, abs_tol=min(tol, 1e-4))), (key, k, x, y)
    assert not (tmp_path / "par" / ".frames").exists()  # the shared frame cache is removed
    assert len(par.rows) == 4
    # the workers read the frames from the disk cache: the intrinsics keep where they came from
    sources = {json.loads(m.read_text())["intrinsics"]["source"] for m in (tmp_path / "par").rglob("metrics.json")}
    assert sources == {"probe"}


def test_detector_sets_sources_and_errors(tmp_path):
    assert parse_detector_sets("none, lk_vibe+yolact,none") == [("none",), ("lk_vibe", "yolact")]
    with pytest.raises(ConfigError, match="empty part"):
        parse_detector_sets("lk_vibe+")
    assert source_names(["synthetic", "/data/rgbd_dataset_freiburg3_walking_xyz/", "x/rgbd_dataset_freiburg3_walking_xyz"]) == [
        "synthetic",
        "rgbd_dataset_freiburg3_walking_xyz",
        "rgbd_dataset_freiburg3_walking_xyz-2",
    ]
    with pytest.raises(UnknownComponentError, match="no_such_detector"):
        compare(["plane"], "none,no_such_detector", "open3d", tmp_path / "x", frames=2, plugins=[PROBE])
    with pytest.raises(ConfigError, match="executor"):
        compare(["plane"], "none", "open3d", tmp_path / "y", frames=2, plugins=[PROBE], executor="dask")


def test_fused_detectors_and_the_command_line(tmp_path):
    from typer.testing import CliRunner

    from semslam.apps.cli import app

    out = tmp_path / "cli"
    r = CliRunner().invoke(app, ["compare", "plane", "--detectors", "none+oracle", "--odometry", "ground_truth", "--frames", "3", "--out", str(out), "-p", PROBE, "--writers", "", "--no-record"])
    assert r.exit_code == 0, r.output
    rows = read_csv(out / "comparison.csv")
    assert [(x["detectors"], x["odometry"]) for x in rows] == [("none+oracle", "ground_truth")]
    m = json.loads((out / "plane" / "none+oracle__ground_truth" / "metrics.json").read_text())
    assert m["detectors"] == ["none", "oracle"] and rows[0]["mask_f1"] == m["mask_f1"] == 1.0
    assert not (out / "comparison.rrd").exists()


def test_ray_executor_is_explained_when_missing(tmp_path, monkeypatch):
    import builtins

    real = builtins.__import__

    def no_ray(name, *a, **k):
        if name == "ray" or name.startswith("ray."):
            raise ImportError("No module named 'ray'")
        return real(name, *a, **k)

    monkeypatch.setattr(builtins, "__import__", no_ray)
    with pytest.raises(SemslamError, match="pip install"):
        compare(["plane"], "none", "ground_truth", tmp_path / "r", frames=2, plugins=[PROBE], executor="ray", writers=[], record=False)


@pytest.mark.slow
@pytest.mark.skipif(not __import__("os").environ.get("SEMSLAM_TEST_RAY"), reason="starts a local Ray (tens of seconds); set SEMSLAM_TEST_RAY=1")
def test_ray_executor_gives_the_same_numbers(sequential, tmp_path):
    pytest.importorskip("ray")
    out, _ = sequential
    compare(["plane"], "none,oracle", "open3d,ground_truth", tmp_path / "ray", frames=6, jobs=2, plugins=[PROBE], writers=[], executor="ray")
    a = {(r["detectors"], r["odometry"]): r for r in read_csv(out / "comparison.csv")}
    b = {(r["detectors"], r["odometry"]): r for r in read_csv(tmp_path / "ray" / "comparison.csv")}
    for key in a:
        assert b[key]["status"] == "ok", b[key]["error"]
        m = json.loads((tmp_path / "ray" / b[key]["results"] / "metrics.json").read_text())
        assert b[key]["ate_rmse_m"] == m["ate_rmse_m"]
        assert math.isclose(a[key]["ate_rmse_m"], b[key]["ate_rmse_m"], rel_tol=1e-3, abs_tol=1e-12)
        assert a[key]["mask_f1"] == b[key]["mask_f1"]
    assert "plane/oracle__open3d/world/camera" in read_entities(tmp_path / "ray" / "comparison.rrd")


STOPPER = '''
import numpy as np
from semslam import DynamicMask, hookimpl


class Stopper:
    """Acts like Ctrl-C at frame 3."""

    name = "stopper"

    def __init__(self, options):
        pass

    @hookimpl
    def semslam_detect_dynamic(self, frame, ctx):
        if frame.index == 3:
            raise KeyboardInterrupt
        return DynamicMask(self.name, np.zeros(frame.shape, bool))


@hookimpl
def semslam_register_detectors():
    return [Stopper]
'''


def test_an_interrupted_comparison_keeps_what_it_has(tmp_path):
    plugin = tmp_path / "stopper_plugin.py"
    plugin.write_text(STOPPER)
    res = compare(["plane"], "none,stopper,oracle", "ground_truth", tmp_path / "i", frames=6, plugins=[PROBE, str(plugin)], writers=[], record=False)
    assert res.interrupted
    assert [(r["detectors"], r["status"], r["frames"]) for r in res.rows] == [("none", "ok", 6), ("stopper", "interrupted", 3)]
    assert "stopper (interrupted)" in (tmp_path / "i" / "comparison.md").read_text()


# -- --repeat ------------------------------------------------------------------------------------


def test_one_repeat_writes_todays_output(sequential):
    out, res = sequential
    assert res.repeats == 1
    assert (out / "comparison.csv").read_text().splitlines()[0] == ",".join(CSV_COLUMNS)  # no repeat column
    assert not any(p.name.startswith("repeat-") for p in out.rglob("*"))
    md = (out / "comparison.md").read_text()
    assert not re.search(r"\(\d[\d.]*–", md)  # one number per cell, no range
    assert "--repeat" not in md


def test_repeats_keep_every_run_and_give_median_and_range(tmp_path):
    from semslam.apps.compare import REPEAT_CSV_COLUMNS, RunOutcome, median_runs

    out = tmp_path / "rep"
    res = compare(["plane"], "none,oracle", "open3d,ground_truth", out, frames=4, repeat=3, plugins=[PROBE], writers=[])
    assert res.repeats == 3
    rows = read_csv(out / "comparison.csv")
    assert list(rows[0]) == list(REPEAT_CSV_COLUMNS)
    assert [(r["detectors"], r["odometry"], r["repeat"]) for r in rows] == [(d, o, k) for d, o in COMBOS for k in (1, 2, 3)]
    for r in rows:  # each repeat its own results folder, the CSV equal to its metrics
        assert r["status"] == "ok", r["error"]
        assert r["results"] == f"plane/{r['detectors']}__{r['odometry']}/repeat-{r['repeat']}"
        assert r["ate_rmse_m"] == json.loads((out / r["results"] / "metrics.json").read_text())["ate_rmse_m"]
    md = (out / "comparison.md").read_text()
    assert "--repeat 3" in md and "median" in md
    for d, o in COMBOS:
        v = sorted(r["ate_rmse_m"] for r in rows if (r["detectors"], r["odometry"]) == (d, o))
        assert f"| {d} | {o} | {v[1]:.4f} ({v[0]:.4f}–{v[2]:.4f}) |" in md
    # the plots and the shared recording show each combination's median run, under the combination's own subtree
    shown = median_runs([RunOutcome(c, out / r["results"], True) for c, r in zip(_combos_of(rows), rows)], rows)
    assert len(shown) == 4
    for o in shown:
        runs = sorted((r["ate_rmse_m"], r["repeat"]) for r in rows if (r["detectors"], r["odometry"]) == (o.combination.detectors_label, o.combination.odometry))
        assert o.combination.repeat == runs[1][1]
    ents = read_entities(out / "comparison.rrd")
    assert "plane/oracle__open3d/world/camera" in ents
    assert not any("repeat-" in e for e in ents)
    assert (out / "trajectories.png").is_file() and (out / "errors.png").is_file()


def _combos_of(rows):
    from semslam.apps.compare import Combination

    return [Combination("plane", r["source"], tuple(r["detectors"].split("+")), r["odometry"], r["repeat"], 3) for r in rows]


def test_aggregate_rows_over_finished_runs():
    from semslam.apps.compare import aggregate_rows, format_spread, markdown_tables

    def row(rep, ate, status="ok"):
        return {"source": "s", "detectors": "none", "odometry": "open3d", "repeat": rep, "status": status, "ate_rmse_m": ate, "frames": 8, "error": "" if status == "ok" else "boom"}

    rows = [row(1, 0.03), row(2, 0.01), row(3, 0.02), row(4, 0.5, "failed")]
    (g,) = aggregate_rows(rows)
    assert g["status"] == "3/4 ok" and g["ok_runs"] == 3
    assert g["ate_rmse_m"] == (0.02, 0.01, 0.03, 3)  # the failed run's number left out
    assert format_spread(g["ate_rmse_m"], "{:.4f}") == "0.0200 (0.0100–0.0300)"
    assert format_spread(None, "{:.4f}") == "–"
    assert format_spread((0.5, 0.5, 0.5, 1), "{:.4f}") == "0.5000"
    md = markdown_tables(rows)
    assert "| none (3/4 ok) | open3d | 0.0200 (0.0100–0.0300) |" in md
    assert "- none__open3d repeat 4: boom" in md
    assert aggregate_rows([row(1, 0.1, "failed"), row(2, 0.2, "failed")])[0]["status"] == "failed"
    with pytest.raises(ConfigError, match="repeat"):
        compare(["plane"], "none", "ground_truth", "unused", frames=2, plugins=[PROBE], repeat=0)


def test_repeat_on_the_command_line(tmp_path):
    from typer.testing import CliRunner

    from semslam.apps.cli import app

    out = tmp_path / "cli"
    r = CliRunner().invoke(app, ["compare", "plane", "-d", "none", "-o", "ground_truth", "-n", "3", "--repeat", "2", "--out", str(out), "-p", PROBE, "--writers", "", "--no-record"])
    assert r.exit_code == 0, r.output
    assert [x["repeat"] for x in read_csv(out / "comparison.csv")] == [1, 2]
    assert (out / "plane" / "none__ground_truth" / "repeat-2" / "metrics.json").is_file()
    assert "| none | ground_truth | 0.0000 (0.0000–0.0000) |" in (out / "comparison.md").read_text()
    assert "plane" in r.output and "(0.0" in r.output  # the printed table has the ranges too


# -- plots with many combinations ----------------------------------------------------------------

DETS30 = ("none", "lk_vibe", "lk_vibe+yolact", "dsslam", "depth_check", "oracle")
ODOS30 = ("open3d", "kiss_icp", "keyframe_graph", "orbslam3", "ground_truth")


def _thirty_outcomes(tmp_path):
    """6 detector sets × 5 backends on one source: trajectories written as the runs would, ground truth beside."""
    import numpy as np

    from semslam.apps.compare import Combination, RunOutcome
    from semslam.trajectory import write_trajectory

    t = np.arange(40) / 30.0
    gt = np.tile(np.eye(4), (40, 1, 1))
    gt[:, 0, 3] = 0.5 * np.sin(t)
    gt[:, 2, 3] = 0.3 * t
    rng = np.random.default_rng(0)
    outcomes = []
    for i, d in enumerate(DETS30):
        for j, o in enumerate(ODOS30):
            c = Combination("seq", "seq", tuple(d.split("+")), o)
            run = tmp_path / c.prefix
            run.mkdir(parents=True)
            est = gt.copy()
            est[:, :3, 3] += np.cumsum(rng.normal(0, 0.002 * (1 + i + j), (40, 3)), axis=0)
            write_trajectory(run / "trajectory.tum", t, est)
            outcomes.append(RunOutcome(c, run, True))
    return outcomes, {"seq": type("GT", (), {"ground_truth": (t, gt)})()}


def _outside_every_axes(fig, legends):
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    canvas = FigureCanvasAgg(fig)
    canvas.draw()  # the layout as it is saved
    r = canvas.get_renderer()
    boxes = [ax.get_window_extent(r) for ax in fig.axes]
    for legend in legends:
        bb = legend.get_window_extent(r)
        assert fig.bbox.x0 <= bb.x0 and bb.x1 <= fig.bbox.x1 + 1 and fig.bbox.y0 <= bb.y0 and bb.y1 <= fig.bbox.y1 + 1  # on the figure
        assert not any(bb.overlaps(b) for b in boxes), legend.get_title().get_text()


def test_plots_of_thirty_combinations_have_a_panel_per_backend_and_legends_outside(tmp_path):
    from semslam.apps.compare.plot import choose_layout, collect_curves, errors_figure, plot_comparison, trajectories_figure

    outcomes, caches = _thirty_outcomes(tmp_path)
    layout = choose_layout([o.combination for o in outcomes])
    assert (layout.panel_by, layout.panels, layout.colour_by, layout.members) == ("odometry", list(ODOS30), "detectors", list(DETS30))
    gt = {"seq": caches["seq"].ground_truth}
    curves = collect_curves(outcomes, gt)
    assert len(curves["seq"]) == 30

    fig = trajectories_figure(curves, gt, layout)
    assert len(fig.axes) == 5 * 4  # a row per backend: top view, x, y, z
    titles = [ax.get_title() for ax in fig.axes]
    for o in ODOS30:
        assert f"seq · {o}: top view" in titles and f"seq · {o}: z over time" in titles
    for ax in fig.axes:
        assert len(ax.get_lines()) == 1 + 6  # ground truth and one line per detector set
    (legend,) = fig.legends
    assert [t.get_text() for t in legend.get_texts()] == ["ground truth", *DETS30]
    _outside_every_axes(fig, [legend])
    # the same detector set has the same colour in every panel
    colours = {}
    for ax in fig.axes[::4]:
        for line, d in zip(ax.get_lines()[1:], DETS30):
            colours.setdefault(d, set()).add(line.get_color() if isinstance(line.get_color(), str) else tuple(line.get_color()))
    assert all(len(v) == 1 for v in colours.values()) and len({next(iter(v)) for v in colours.values()}) == 6

    fig = errors_figure(curves, layout)
    assert len(fig.axes) == 5
    for ax, o in zip(fig.axes, ODOS30):
        assert ax.get_title() == f"seq · {o}: absolute pose error over time"
        legend = ax.get_legend()
        texts = [t.get_text() for t in legend.get_texts()]
        assert [t.split(" (RMSE")[0] for t in texts] == list(DETS30) and all("m)" in t for t in texts)
    _outside_every_axes(fig, [ax.get_legend() for ax in fig.axes])

    files = plot_comparison(tmp_path, outcomes, caches)
    assert [p.name for p in files] == ["trajectories.png", "errors.png"]
    for p in files:
        assert p.is_file() and p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_plot_panels_follow_the_dimension_with_fewer_members():
    from semslam.apps.compare import Combination
    from semslam.apps.compare.plot import choose_layout

    many_backends = [Combination("s", "s", ("none",), o) for o in ODOS30] + [Combination("s", "s", ("oracle",), o) for o in ODOS30]
    layout = choose_layout(many_backends)
    assert (layout.panel_by, layout.panels, layout.members) == ("detectors", ["none", "oracle"], list(ODOS30))
