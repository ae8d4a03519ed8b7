"""Hostile and careless input: every boundary refuses it with a semslam error that names the
file (and line), and the command line ends with ``error: ...`` and exit status 2, no traceback.

Real frames of 7-Scenes in a crafted TUM folder (``tiny_tum``), real PNG/JPEG headers patched
into decompression bombs, real YAML bombs, real non-UTF-8 bytes.
"""

from __future__ import annotations

import os
import struct
import time
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from semslam.apps.cli import app
from semslam.config import MAX_CONFIG_BYTES, SourceOptions, build_config, read_config_file, read_env
from semslam.datasets.tum import TumSequence, read_camera_txt, read_list
from semslam.errors import ConfigError, EvaluationError, FrameError, SourceError
from semslam.eval import trajectory_errors
from semslam.io import image_header_size, image_size_problem
from semslam.trajectory import read_trajectory, write_trajectory

from .conftest import helix_poses

runner = CliRunner()


def _cli(*args: str, env: dict[str, str] | None = None):
    return runner.invoke(app, list(args), env=env)


def _user_error(r, *needles: str) -> None:
    """Exit status 2, ``error: ...`` naming each needle, and no traceback."""
    assert r.exit_code == 2, r.output
    assert "error:" in r.output and "Traceback" not in r.output, r.output
    flat = " ".join(r.output.split())
    for n in needles:
        assert n in flat, (n, r.output)


def _first_line(lst: Path) -> tuple[int, str]:
    for n, line in enumerate(lst.read_text().splitlines(), 1):
        if line and not line.startswith("#"):
            return n, line
    raise AssertionError(lst)


def _replace_line(lst: Path, n: int, new: str) -> None:
    lines = lst.read_text().splitlines()
    lines[n - 1] = new
    lst.write_text("\n".join(lines) + "\n")


@pytest.fixture
def secret(tmp_path) -> Path:
    """A real image outside every dataset folder."""
    out = tmp_path / "outside"
    out.mkdir()
    p = out / "secret.png"
    cv2.imwrite(str(p), np.full((480, 640, 3), 7, np.uint8))
    return p


def _run_args(folder: Path, tmp_path: Path) -> list[str]:
    return ["run", str(folder), "--frames", "2", "--detector", "none", "--odometry", "ground_truth", "--writers", "map_ply", "--no-record", "--out", str(tmp_path / "res")]


# -- 1. inputs stay inside their dataset --------------------------------------------------------


@pytest.mark.parametrize("how", ["dotdot", "absolute", "symlink_file", "symlink_dir"])
def test_list_line_outside_the_folder_is_refused_naming_file_and_line(tiny_tum, secret, tmp_path, how):
    lst = tiny_tum / "rgb.txt"
    n, line = _first_line(lst)
    stamp, name = line.split()[:2]
    if how == "dotdot":
        rel = os.path.relpath(secret, tiny_tum)
        assert rel.startswith("..")
        _replace_line(lst, n, f"{stamp} {rel}")
    elif how == "absolute":
        _replace_line(lst, n, f"{stamp} {secret}")
    elif how == "symlink_file":
        (tiny_tum / name).unlink()
        (tiny_tum / name).symlink_to(secret)
    else:  # the whole rgb/ folder a link to somewhere else
        moved = tmp_path / "elsewhere_rgb"
        (tiny_tum / "rgb").rename(moved)
        (tiny_tum / "rgb").symlink_to(moved, target_is_directory=True)
    with pytest.raises(SourceError, match=rf"rgb\.txt:{n}: .*outside the dataset folder") as e:
        TumSequence(tiny_tum)
    assert "allow_outside" in str(e.value)
    r = _cli(*_run_args(tiny_tum, tmp_path))
    _user_error(r, f"rgb.txt:{n}:", "outside the dataset folder")
    assert not (tmp_path / "res" / "trajectory.tum").exists()


def test_allow_outside_reads_it(tiny_tum, secret):
    lst = tiny_tum / "rgb.txt"
    n, line = _first_line(lst)
    _replace_line(lst, n, f"{line.split()[0]} {secret}")
    seq = TumSequence(tiny_tum, SourceOptions(allow_outside=True))
    assert (seq.frame(0).rgb == 7).all()
    cfg = build_config(source=str(tiny_tum), source_options={"allow_outside": True})
    assert cfg.source_options.allow_outside is True


def test_links_inside_the_folder_are_fine(tiny_tum):
    n, line = _first_line(tiny_tum / "rgb.txt")
    name = line.split()[1]
    (tiny_tum / "rgb" / "alias.png").symlink_to(tiny_tum / name)
    _replace_line(tiny_tum / "rgb.txt", n, f"{line.split()[0]} rgb/./alias.png")
    assert TumSequence(tiny_tum).frame(0).rgb.shape == (480, 640, 3)


@pytest.mark.parametrize("what", ["masks", "labels", "instances"])
def test_stamp_derived_images_that_link_outside_are_refused(tiny_tum, secret, what):
    seq0 = TumSequence(tiny_tum)
    stamp = seq0.timestamps()[0]
    (tiny_tum / "masks").mkdir(exist_ok=True)
    (tiny_tum / "labels").mkdir(exist_ok=True)
    (tiny_tum / what).mkdir(exist_ok=True)
    (tiny_tum / what / f"{stamp}.png").symlink_to(secret)
    seq = TumSequence(tiny_tum)
    with pytest.raises(FrameError, match=rf"{what}/{stamp}\.png: outside the dataset folder"):
        seq.frame(0)
    TumSequence(tiny_tum, SourceOptions(allow_outside=True)).frame(0)


@pytest.mark.parametrize("name", ["groundtruth.txt", "camera.txt"])
def test_fixed_files_that_link_outside_are_refused(tiny_tum, tmp_path, name):
    src = tmp_path / "outside" / name
    src.parent.mkdir(exist_ok=True)
    if name == "camera.txt":
        src.write_text("# fx fy cx cy w h s\n585 585 320 240 640 480 5000\n")
    else:
        src.write_bytes((tiny_tum / name).read_bytes())
        (tiny_tum / name).unlink()
    (tiny_tum / name).symlink_to(src)
    with pytest.raises(SourceError, match=rf"{name}: outside the dataset folder"):
        TumSequence(tiny_tum)
    assert TumSequence(tiny_tum, SourceOptions(allow_outside=True)).intrinsics.width == 640


# -- 2. image sizes from the header, before decoding -------------------------------------------


def _png_bomb(real_png: bytes, w: int, h: int) -> bytes:
    """A real PNG whose IHDR claims ``w`` x ``h`` (CRC fixed, so a decoder believes it)."""
    ihdr = bytearray(real_png[12:29])
    ihdr[4:12] = struct.pack(">II", w, h)
    return real_png[:8] + real_png[8:12] + bytes(ihdr) + struct.pack(">I", zlib.crc32(bytes(ihdr))) + real_png[33:]


def _jpeg_bomb(real_jpeg: bytes, w: int, h: int) -> bytes:
    i = real_jpeg.index(b"\xff\xc0")
    return real_jpeg[: i + 5] + struct.pack(">HH", h, w) + real_jpeg[i + 9 :]


@pytest.mark.parametrize("fmt", ["png", "jpeg"])
def test_decompression_bomb_is_refused_before_decoding(tiny_tum, tmp_path, monkeypatch, fmt):
    n, line = _first_line(tiny_tum / "rgb.txt")
    path = tiny_tum / line.split()[1]
    real = path.read_bytes()
    if fmt == "png":
        bomb = _png_bomb(real, 100_000, 100_000)
    else:
        ok, buf = cv2.imencode(".jpg", cv2.imread(str(path)))
        bomb = _jpeg_bomb(buf.tobytes(), 60_000, 60_000)
    assert image_header_size(bomb)[1:] in ((100_000, 100_000), (60_000, 60_000))
    path.write_bytes(bomb)
    (tiny_tum / "camera.txt").write_text("# fx fy cx cy w h s\n585 585 320 240 640 480 5000\n")
    seq = TumSequence(tiny_tum)
    calls = []
    monkeypatch.setattr(cv2, "imdecode", lambda *a: calls.append(a))  # must never be reached
    with pytest.raises(FrameError, match=rf"{path.name}: rgb image: .*over the limit of 40 MP") as e:
        seq.frame(0)
    assert e.value.path == str(path) and calls == []
    monkeypatch.undo()
    r = _cli(*_run_args(tiny_tum, tmp_path), env={"SEMSLAM_SOURCE_OPTIONS__ON_BAD_FRAME": "error"})
    _user_error(r, path.name, "over the limit")


def test_max_image_pixels_option(tiny_tum):
    with pytest.raises(FrameError, match=r"640x480 \(0\.3 MP\), over the limit of 0\.1 MP"):
        TumSequence(tiny_tum, SourceOptions(max_image_pixels=100_000))  # the first frame gives the size
    assert TumSequence(tiny_tum, SourceOptions(max_image_pixels=0)).frame(0).rgb.shape == (480, 640, 3)
    with pytest.raises(ConfigError, match="max_image_pixels"):
        build_config(source_options={"max_image_pixels": -1})


def test_header_sizes_of_real_encodings(tiny_tum):
    img = cv2.imread(str(tiny_tum / _first_line(tiny_tum / "rgb.txt")[1].split()[1]))
    small = img[:123, :321]
    for ext, fmt in ((".png", "PNG"), (".jpg", "JPEG"), (".tiff", "TIFF"), (".bmp", "BMP"), (".webp", "WebP"), (".ppm", "PNM")):
        ok, buf = cv2.imencode(ext, small)
        assert ok
        assert image_header_size(buf.tobytes()) == (fmt, 321, 123), ext
    depth = cv2.imread(str(tiny_tum / _first_line(tiny_tum / "depth.txt")[1].split()[1]), cv2.IMREAD_UNCHANGED)
    ok, buf = cv2.imencode(".tiff", depth.astype(np.float32))
    assert image_header_size(buf.tobytes()) == ("TIFF", 640, 480)
    assert image_header_size(b"GIF89a....") is None
    assert "not a PNG" in image_size_problem(b"garbage", 10)
    assert image_size_problem(b"garbage", 10, unknown_ok=True) is None


def test_bag_compressed_image_bomb_is_refused():
    from types import SimpleNamespace

    from semslam.datasets.rosbag import decode_color

    ok, buf = cv2.imencode(".png", np.zeros((24, 32, 3), np.uint8))
    msg = SimpleNamespace(format="png", data=np.frombuffer(_png_bomb(buf.tobytes(), 90_000, 90_000), np.uint8))
    with pytest.raises(ValueError, match="over the limit"):
        decode_color(msg)


# -- 3. text decoded with the file and line of a bad byte ---------------------------------------


def _bad_byte_at_line(p: Path, n: int) -> None:
    lines = p.read_bytes().split(b"\n")
    lines[n - 1] = lines[n - 1][:3] + b"\xff" + lines[n - 1][3:]
    p.write_bytes(b"\n".join(lines))


@pytest.mark.parametrize("name", ["rgb.txt", "depth.txt", "groundtruth.txt", "camera.txt"])
def test_non_utf8_dataset_text_names_file_line_and_column(tiny_tum, tmp_path, name):
    p = tiny_tum / name
    if name == "camera.txt":
        p.write_text("# fx fy cx cy w h s\n585 585 320 240 640 480 5000\n")
    n = _first_line(p)[0]
    _bad_byte_at_line(p, n)
    with pytest.raises(SourceError, match=rf"{name}:{n}: not UTF-8 text \(byte 0xff at column 4\)"):
        TumSequence(tiny_tum)
    _user_error(_cli(*_run_args(tiny_tum, tmp_path)), f"{name}:{n}: not UTF-8 text")


def test_utf8_bom_and_crlf_are_read(tmp_path):
    p = tmp_path / "rgb.txt"
    p.write_bytes(b"\xef\xbb\xbf# colour\r\n1.0 rgb/1.png\r\n2.0 rgb/2.png\r\n")
    assert [e.path for e in read_list(p)] == ["rgb/1.png", "rgb/2.png"]
    assert [e.line for e in read_list(p)] == [2, 3]


def test_eval_with_a_non_utf8_trajectory(tmp_path):
    t = np.arange(10) / 10.0
    poses = [np.eye(4) for _ in t]
    for k, T in enumerate(poses):
        T[:3, 3] = [k, k * k, 0]
    write_trajectory(tmp_path / "g.tum", t, poses)
    write_trajectory(tmp_path / "e.tum", t, poses)
    _bad_byte_at_line(tmp_path / "e.tum", 4)
    with pytest.raises(SourceError, match=r"e\.tum:4: not UTF-8"):
        read_trajectory(tmp_path / "e.tum")
    _user_error(_cli("eval", str(tmp_path / "e.tum"), str(tmp_path / "g.tum")), "e.tum:4: not UTF-8 text (byte 0xff at column 4)")


def test_non_utf8_config_yaml(tmp_path):
    p = tmp_path / "cfg.yaml"
    p.write_bytes(b"source: synthetic\ndetectors: [lk_\xe9vibe]\n")
    with pytest.raises(ConfigError, match=r"cfg\.yaml:2: not UTF-8 text \(byte 0xe9 at column 16\)"):
        read_config_file(p)
    _user_error(_cli("config", "--config", str(p)), "cfg.yaml:2: not UTF-8")


# -- 4. YAML with limits -----------------------------------------------------------------------

BILLION_LAUGHS = 'a: &a ["lol","lol","lol","lol","lol","lol","lol","lol","lol"]\n' + "".join(f"{chr(98 + i)}: &{chr(98 + i)} [{','.join([f'*{chr(97 + i)}'] * 9)}]\n" for i in range(8))


@pytest.mark.parametrize(
    "text,needle",
    [
        (BILLION_LAUGHS, "aliases expand the document beyond"),
        ("components: " + "{a: " * 80 + "1" + "}" * 80 + "\n", "nested deeper than 64 levels"),
        ("a: " + "[" * 5000 + "]" * 5000 + "\n", "cfg.yaml:"),
        ("recording: &r {x: *r}\n", "recursive alias"),
        ("source: !!python/object/apply:os.system ['true']\n", "not valid YAML"),
        ("source_options: {frames: !!int abc}\n", "not valid YAML"),
        ("source: !!timestamp 2001-13-45\n", "not valid YAML"),
    ],
)
def test_yaml_bombs_and_tags_are_config_errors_fast(tmp_path, text, needle):
    p = tmp_path / "cfg.yaml"
    p.write_text(text)
    t0 = time.perf_counter()
    with pytest.raises(ConfigError, match="cfg.yaml") as e:
        build_config(p)
    assert needle in str(e.value) and time.perf_counter() - t0 < 2.0
    _user_error(_cli("config", "--config", str(p)), "cfg.yaml")


def test_large_config_file_is_refused(tmp_path):
    p = tmp_path / "cfg.yaml"
    p.write_text("# " + "x" * MAX_CONFIG_BYTES + "\n")
    _user_error(_cli("config", "--config", str(p)), "cfg.yaml: config file is larger than 1024 KiB")


def test_ordinary_aliases_still_work(tmp_path):
    p = tmp_path / "cfg.yaml"
    p.write_text("detectors: &d [none]\ncomponents: {x: {list: *d}}\n")
    assert build_config(p).components["x"]["list"] == ["none"]


# -- 5. settings from the environment -----------------------------------------------------------


@pytest.mark.parametrize(
    "value,expected",
    [("none", ["none"]), ("a,b", ["a", "b"]), (" a , b ,", ["a", "b"]), ('["a","b"]', ["a", "b"]), ("", ["lk_vibe_rgbd"])],
)
def test_env_lists_as_users_write_them(value, expected):
    r = _cli("config", env={"SEMSLAM_DETECTORS": value})
    assert r.exit_code == 0, r.output
    block = r.output.split("detectors:")[1].split("odometry:")[0]
    assert [x.strip("- ").strip() for x in block.strip().splitlines()] == expected


def test_env_nested_values():
    env = {"SEMSLAM_SOURCE_OPTIONS__INTRINSICS": "500,501,320,240", "SEMSLAM_SOURCE_OPTIONS__FRAMES": "none", "SEMSLAM_RECORDING": '{"jpeg_quality": 50}', "SEMSLAM_OUT": ""}
    data, origin = read_env(env)
    assert data == {"source_options": {"intrinsics": ["500", "501", "320", "240"], "frames": None}, "recording": {"jpeg_quality": 50}}
    assert origin[("recording",)] == "SEMSLAM_RECORDING"
    r = _cli("config", env=env)
    assert r.exit_code == 0 and "jpeg_quality: 50" in r.output and "500.0" in r.output, r.output


@pytest.mark.parametrize(
    "name,value,needle",
    [
        ("SEMSLAM_RECORDING__JPEG_QUALITY", "abc", "valid integer"),
        ("SEMSLAM_RECORDING__JPEG_QUALITY", "5", "greater than or equal to 10"),
        ("SEMSLAM_FUSION__DILATE_PX", "nan", "valid integer"),
        ("SEMSLAM_SYNTHETIC__FPS", "inf", "finite number"),
        ("SEMSLAM_RECORDING", "{bad", "expected a JSON object"),
        ("SEMSLAM_DETECTORS", "[1", "not a JSON list"),
        ("SEMSLAM_RECORDING__BOGUS", "1", "Extra inputs"),
        ("SEMSLAM_SOURCE_OPTIONS__INTRINSICS", "0,500,320,240", "focal lengths"),
    ],
)
def test_env_bad_values_name_the_variable(name, value, needle):
    r = _cli("config", env={name: value})
    _user_error(r, f"error: {name}:", needle)


def test_env_bad_value_overridden_by_the_file_is_fine(tmp_path):
    p = tmp_path / "cfg.yaml"
    p.write_text("recording: {jpeg_quality: 70}\n")
    r = _cli("config", "--config", str(p), env={"SEMSLAM_RECORDING__JPEG_QUALITY": "abc"})
    assert r.exit_code == 0 and "jpeg_quality: 70" in r.output, r.output


def test_env_non_utf8_value():
    with pytest.raises(ConfigError, match=r"SEMSLAM_SOURCE: not UTF-8 text \(byte 0xff at column 2\)"):
        read_env({"SEMSLAM_SOURCE": "a\udcffb"})
    import subprocess
    import sys

    env = {k: v for k, v in os.environb.items() if not k.startswith(b"SEMSLAM_")}
    env[b"SEMSLAM_ODOMETRY"] = b"open\xff3d"
    r = subprocess.run([sys.executable, "-m", "semslam.apps.cli", "config"], env=env, capture_output=True, timeout=120)
    err = r.stderr.decode()
    assert r.returncode == 2 and "error: SEMSLAM_ODOMETRY: not UTF-8" in " ".join(err.split()) and "Traceback" not in err, err


def test_other_semslam_variables_are_not_the_configs():
    data, _ = read_env({"SEMSLAM_SHARED_DATA": "/x", "SEMSLAM_TRACE_HOOKS": "1", "SEMSLAM_ODOMETRY": "kiss_icp"})
    assert data == {"odometry": "kiss_icp"}


# -- 6. numeric options reject nonsense ---------------------------------------------------------


@pytest.fixture
def trajectories(tmp_path):
    t = np.arange(30) / 10.0
    poses = helix_poses(t)
    write_trajectory(tmp_path / "e.tum", t, poses)
    write_trajectory(tmp_path / "g.tum", t, poses)
    return str(tmp_path / "e.tum"), str(tmp_path / "g.tum")


@pytest.mark.parametrize("opt,value", [("--delta", "0"), ("--delta", "-1"), ("--delta", "nan"), ("--delta", "inf"), ("--max-diff", "0"), ("--max-diff", "-0.5"), ("--max-diff", "nan")])
def test_eval_options(trajectories, opt, value):
    _user_error(_cli("eval", *trajectories, opt, value), f"error: {opt}", "positive")


def test_eval_functions_check_too(trajectories):
    s, p = read_trajectory(Path(trajectories[0]))
    with pytest.raises(EvaluationError, match="delta_s"):
        trajectory_errors(s, p, s, p, delta_s=0)
    with pytest.raises(EvaluationError, match="max_diff_s"):
        trajectory_errors(s, p, s, p, max_diff_s=float("nan"))
    assert trajectory_errors(s, p, s, p)["ate_rmse_m"] < 1e-9


@pytest.mark.parametrize(
    "options,needle",
    [
        ({"intrinsics": [1e-300, 500, 320, 240]}, "focal lengths"),
        ({"intrinsics": [0, 500, 320, 240]}, "focal lengths"),
        ({"intrinsics": [-500, 500, 320, 240]}, "focal lengths"),
        ({"intrinsics": [500, 500, float("nan"), 240]}, "finite"),
        ({"intrinsics": [500, 1e300, 320, 240]}, "focal lengths"),
        ({"depth_scale": 0}, "greater than 0"),
        ({"depth_scale": -5000}, "greater than 0"),
        ({"depth_scale": 1e-300}, "depth scale"),
        ({"frames": 0}, "greater than or equal to 1"),
        ({"frames": -3}, "greater than or equal to 1"),
        ({"assoc_tolerance_s": float("nan")}, "finite"),
    ],
)
def test_source_options_reject_nonsense(tmp_path, options, needle):
    import yaml

    p = tmp_path / "cfg.yaml"
    p.write_text(yaml.safe_dump({"source_options": options}))
    with pytest.raises(ConfigError, match=needle):
        build_config(p)
    _user_error(_cli("config", "--config", str(p)), "cfg.yaml", "source_options.")


def test_run_frames_zero(tmp_path):
    _user_error(_cli("run", "synthetic", "--frames", "0", "--out", str(tmp_path / "r")), "source_options.frames")


@pytest.mark.parametrize(
    "line,needle",
    [
        ("1e-300 585 320 240 640 480 5000", "focal lengths"),
        ("0 585 320 240 640 480 5000", "focal lengths"),
        ("-585 585 320 240 640 480 5000", "focal lengths"),
        ("585 585 320 240 640 480 0", "depth scale"),
        ("585 585 320 240 640 480 -1", "depth scale"),
        ("585 585 320 240 640.5 480 5000", "whole numbers"),
        ("585 585 320 240 1e12 480 5000", "whole numbers"),
    ],
)
def test_camera_txt_rejects_nonsense(tiny_tum, tmp_path, line, needle):
    p = tiny_tum / "camera.txt"
    p.write_text(f"# fx fy cx cy w h s\n{line}\n")
    with pytest.raises(SourceError, match=rf"camera\.txt:2: .*{needle}"):
        read_camera_txt(p)
    _user_error(_cli(*_run_args(tiny_tum, tmp_path)), "camera.txt:2:", needle)


def test_synth_options_are_checked_before_anything_renders(tmp_path):
    _user_error(runner.invoke(app, ["synth", str(tmp_path / "a"), "--frames", "0"]), "frames")
    _user_error(runner.invoke(app, ["synth", str(tmp_path / "b"), "--mover-distance", "near,far"]), "--mover-distance")
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()
