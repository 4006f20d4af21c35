"""The Python package as users call it (scripts/test-python installs it into a clean
virtual environment first): the same numbers and files as the command line, arrays
equal to paths, cancelling, bad input as exceptions, and threads."""

import json
import os
import pathlib
import subprocess
import sys
import threading

import numpy as np
import pytest

import diffcalib

ROOT = pathlib.Path(__file__).resolve().parents[2]
STREET = ROOT / "examples" / "street.png"
GOLDEN = ROOT / "tests" / "golden"
CLI = os.environ.get("DIFFCALIB_CLI", str(ROOT / "build" / "diffcalib"))
SMALL = dict(steps=2, ensemble=2)


@pytest.fixture(scope="module")
def cal():
    return diffcalib.Calibrator()


def read_ppm(path):
    """A binary PPM (P6, 8-bit) as an H x W x 3 uint8 array."""
    data = pathlib.Path(path).read_bytes()
    fields, pos = [], 0
    while len(fields) < 4:
        while data[pos:pos + 1].isspace():
            pos += 1
        if data[pos:pos + 1] == b"#":
            pos = data.index(b"\n", pos)
            continue
        end = pos
        while not data[end:end + 1].isspace():
            end += 1
        fields.append(data[pos:end])
        pos = end
    assert fields[0] == b"P6" and fields[3] == b"255"
    w, h = int(fields[1]), int(fields[2])
    return np.frombuffer(data[pos + 1:pos + 1 + w * h * 3], dtype=np.uint8).reshape(h, w, 3)


def incident_map(fx, fy, cx, cy, w, h):
    """The exact map of a pinhole camera (pixel centres, unit rays), as calib/intrinsics.cpp makes it."""
    i, j = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    x, y = (i - cx) / fx, (j - cy) / fy
    n = np.sqrt(x * x + y * y + 1)
    return np.stack([x / n, y / n, 1 / n], axis=-1).astype(np.float32)


def test_results_equal_the_command_lines(cal, tmp_path):
    assert os.access(CLI, os.X_OK), f"no command line at {CLI}: build it (scripts/setup), or set DIFFCALIB_CLI"
    out = tmp_path / "cli"
    subprocess.run([CLI, "calibrate", str(STREET), "--steps", "2", "--ensemble", "3", "--seed", "7", "--quiet",
                    "--model", diffcalib.model_folder(), "--out", str(out)], check=True)
    cli = json.loads((out / "intrinsics.json").read_text())
    r = cal.calibrate(str(STREET), steps=2, ensemble=3, seed=7)
    for key in ("fx", "fy", "cx", "cy", "width", "height"):
        assert getattr(r, key) == cli[key], key
    assert r.fx_std == cli["ensemble"]["fx_std"]
    # the files too: what write() leaves is what the command line leaves
    written = r.write(tmp_path / "py")
    assert written == cli
    for name in ("incident.npy", "depth.npy", "cameras.txt", "points.ply", "scene.glb", "incident.exr"):
        assert (tmp_path / "py" / name).read_bytes() == (out / name).read_bytes(), name
    assert np.array_equal(np.load(out / "incident.npy"), r.incident)
    assert r.K.shape == (3, 3) and r.K[0, 2] == r.cx and r.K[1, 1] == r.fy
    assert r.fingerprint == cli["fingerprint"]
    assert diffcalib.result_complete(tmp_path / "py", r.fingerprint)
    assert not diffcalib.result_complete(tmp_path / "py", "0" * 64)


def test_maps_are_views_that_keep_their_result(cal):
    r = cal.calibrate(str(STREET), **SMALL)
    incident = r.incident
    del r
    assert incident.shape[2] == 3 and incident.dtype == np.float32
    assert not incident.flags.writeable
    assert not incident.flags.owndata  # the engine's memory, not a copy
    assert np.all(np.abs(incident) <= 1.0) and np.isfinite(incident).all()


def test_an_array_equals_its_file(cal):
    path = GOLDEN / "pipeline_image.ppm"
    pixels = read_ppm(path)
    by_path = cal.calibrate(path, processing_res=(64, 48), **SMALL)  # a pathlib.Path
    by_array = cal.calibrate(pixels, processing_res="64x48", **SMALL)
    by_float = cal.calibrate(pixels.astype(np.float32) * np.float32(1 / 255), processing_res=(64, 48), **SMALL)
    for r in (by_array, by_float):
        assert (r.fx, r.fy, r.cx, r.cy, r.width, r.height) == (by_path.fx, by_path.fy, by_path.cx, by_path.cy,
                                                              by_path.width, by_path.height)
        assert np.array_equal(r.incident, by_path.incident)
        assert np.array_equal(r.depth, by_path.depth)


def test_a_progress_callback_can_cancel(cal):
    seen = []

    def stop_after_two(stage, done, total):
        seen.append((stage, done, total))
        return len(seen) < 2

    with pytest.raises(diffcalib.Cancelled):
        cal.calibrate(str(STREET), progress=stop_after_two, **SMALL)
    assert len(seen) == 2 and seen[0] == ("encode", 1, 1) and seen[1][0] == "denoise"
    # an exception in the callback comes out as itself
    def boom(stage, done, total):
        raise KeyError("from the callback")
    with pytest.raises(KeyError, match="from the callback"):
        cal.calibrate(str(STREET), progress=boom, **SMALL)
    # and the Calibrator goes on working
    stages = set()
    r = cal.calibrate(str(STREET), progress=lambda s, d, t: stages.add(s), **SMALL)
    assert stages == {"encode", "denoise", "decode"} and r.fx > 0


@pytest.mark.parametrize("call, error, words", [
    (lambda c, d: c.calibrate(d / "missing.png"), FileNotFoundError, "no such file"),
    (lambda c, d: c.calibrate(d), ValueError, "a folder, not an image"),
    (lambda c, d: c.calibrate(d / "garbage.png"), ValueError, "garbage.png"),
    (lambda c, d: c.calibrate(np.zeros((8, 8), np.uint8)), ValueError, "H x W x 3"),
    (lambda c, d: c.calibrate(np.zeros((8, 8, 4), np.uint8)), ValueError, "H x W x 3"),
    (lambda c, d: c.calibrate(np.full((8, 8, 3), 2.0, np.float32)), ValueError, "[0, 1]"),
    (lambda c, d: c.calibrate(np.full((8, 8, 3), np.nan, np.float32)), ValueError, "finite"),
    (lambda c, d: c.calibrate(np.zeros((8, 8, 3), np.int32)), ValueError, "uint8 or float32"),
    (lambda c, d: c.calibrate(42), ValueError, "a path or an H x W x 3"),
    (lambda c, d: c.calibrate(STREET, steps=0), ValueError, "steps"),
    (lambda c, d: c.calibrate(STREET, ensemble=1.5), ValueError, "ensemble"),
    (lambda c, d: c.calibrate(STREET, seed=-1), ValueError, "seed"),
    (lambda c, d: c.calibrate(STREET, solver="2dof"), ValueError, "solver"),
    (lambda c, d: c.calibrate(STREET, processing_res="12x"), ValueError, "processing_res"),
    (lambda c, d: c.calibrate(STREET, processing_res=100), ValueError, "multiple of 8"),
    (lambda c, d: c.calibrate(STREET, progress=3), ValueError, "progress"),
    (lambda c, d: diffcalib.Calibrator(model=d / "no-model"), FileNotFoundError, "model folder not found"),
    (lambda c, d: diffcalib.Calibrator(model=d), ValueError, "config.json: cannot open"),
    (lambda c, d: diffcalib.Calibrator(precision="fp8"), ValueError, "precision"),
    (lambda c, d: diffcalib.Calibrator(device="no such gpu"), ValueError, "no Vulkan device matches"),
    (lambda c, d: diffcalib.Calibrator(max_device_memory=-1), ValueError, "max_device_memory"),
    (lambda c, d: diffcalib.solve(np.zeros((4, 4, 2), np.float32)), ValueError, "[H, W, 3]"),
    (lambda c, d: diffcalib.solve(d / "garbage.png"), ValueError, "not a .npy"),
])
def test_bad_input_raises_the_documented_exception(cal, tmp_path, call, error, words):
    (tmp_path / "garbage.png").write_bytes(b"not an image at all")
    with pytest.raises(error) as e:
        call(cal, tmp_path)
    assert words in str(e.value)
    assert "\n" not in str(e.value)


def test_no_vulkan_driver_is_a_runtime_error():
    code = ("import diffcalib\n"
            "assert diffcalib.devices() == []\n"
            "try:\n"
            "    diffcalib.Calibrator()\n"
            "except RuntimeError as e:\n"
            "    print('RuntimeError:', e)\n")
    env = dict(os.environ, VK_ICD_FILENAMES="/nonexistent/icd.json", VK_DRIVER_FILES="/nonexistent/icd.json")
    run = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr
    assert run.stdout.startswith("RuntimeError: no Vulkan device found"), run.stdout


def test_a_failed_write_leaves_nothing(cal, tmp_path):
    r = cal.calibrate(str(STREET), **SMALL)
    blocker = tmp_path / "file"
    blocker.write_text("a file where the folder would go")
    with pytest.raises(OSError):
        r.write(blocker / "out")
    assert blocker.read_text() == "a file where the folder would go"
    r.write(tmp_path / "ok")
    assert sorted(p.name for p in (tmp_path / "ok").iterdir()) == sorted(
        ["intrinsics.json", "incident.npy", "depth.npy", "incident.exr", "depth.exr", "incident.png", "depth.png",
         "cameras.txt", "points.ply", "scene.glb"])


def test_two_threads_give_the_single_threaded_numbers(tmp_path):
    images = [str(STREET), str(ROOT / "examples" / "room.png")]
    alone = [diffcalib.Calibrator().calibrate(p, **SMALL) for p in images]
    results = [None, None]
    ticks = [0]
    done = threading.Event()

    def work(i):
        results[i] = diffcalib.Calibrator().calibrate(images[i], **SMALL)

    def tick():  # runs only if the engine lets go of the GIL
        while not done.is_set():
            ticks[0] += 1
            done.wait(0.002)

    threads = [threading.Thread(target=work, args=(i,)) for i in range(2)]
    ticker = threading.Thread(target=tick)
    ticker.start()
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    done.set()
    ticker.join()
    for a, b in zip(alone, results):
        assert (a.fx, a.fy, a.cx, a.cy) == (b.fx, b.fy, b.cx, b.cy)
        assert np.array_equal(a.incident, b.incident)
    assert ticks[0] > 20, "the GIL was held while the engine ran"


def test_solve_recovers_an_exact_camera():
    m = incident_map(300.0, 320.0, 150.0, 95.0, 320, 200)
    k = diffcalib.solve(m)
    assert k.fx == pytest.approx(300.0, rel=1e-4) and k.fy == pytest.approx(320.0, rel=1e-4)
    assert k.cx == pytest.approx(150.0, abs=0.05) and k.cy == pytest.approx(95.0, abs=0.05)
    big = diffcalib.solve(m, image_size=(640, 400))
    assert big.fx == pytest.approx(2 * k.fx) and big.width == 640 and big.height == 400
    one = diffcalib.solve(m, solver="1dof")
    assert one.fx == one.fy


def test_the_api_is_documented():
    for obj in (diffcalib, diffcalib.Calibrator, diffcalib.Calibrator.calibrate, diffcalib.Result, diffcalib.solve,
                diffcalib.devices, diffcalib.Cancelled, diffcalib.result_complete):
        assert obj.__doc__ and len(obj.__doc__) > 40, obj
    stub = pathlib.Path(diffcalib.__file__).with_name("__init__.pyi").read_text()
    for name in diffcalib.__all__:
        assert name in stub, name
    assert diffcalib.__version__.count(".") == 2
    assert any(d["name"] for d in diffcalib.devices())
