"""The Ray Data pipeline on a local cluster of 2 nodes: one worker process is killed
with SIGKILL mid-run, and the job still ends with exactly one complete result an
image, equal to the command line's."""

import json
import os
import pathlib
import signal
import subprocess
import threading
import time

import numpy as np

import diffcalib

import ray  # scripts/test-python installs it
from ray.cluster_utils import Cluster

from diffcalib.ray_data import calibrate_collection

ROOT = pathlib.Path(__file__).resolve().parents[2]
CLI = os.environ.get("DIFFCALIB_CLI", str(ROOT / "build" / "diffcalib"))
SYNTH = os.environ.get("DIFFCALIB_SYNTH", str(ROOT / "build" / "diffcalib-synth"))
SMALL = ["--steps", "2", "--ensemble", "2"]


def calibrate_workers():
    """The processes of the pool's actors (their titles name the class)."""
    import psutil
    found = []
    for p in psutil.process_iter(["pid", "cmdline"]):
        line = " ".join(p.info["cmdline"] or [])
        if line.startswith("ray::") and ("MapWorker" in line or "_Calibrate" in line):
            found.append(p.info["pid"])
    return found


def test_a_killed_worker_still_leaves_one_complete_result_an_image(tmp_path):
    for tool in (CLI, SYNTH):
        assert os.access(tool, os.X_OK), f"no {tool}: build it (scripts/setup), or set DIFFCALIB_CLI and DIFFCALIB_SYNTH"
    photos = tmp_path / "photos"
    for folder, seed in (("a", 21), ("b", 22)):
        subprocess.run([SYNTH, "--out", str(photos / folder), "--count", "12", "--long-side", "64", "--seed", str(seed)],
                       check=True, stdout=subprocess.DEVNULL)
    model = diffcalib.model_folder()
    ref = tmp_path / "cli"
    subprocess.run([CLI, "calibrate", str(photos), "--model", model, "--quiet", "--out", str(ref),
                    "--summary", str(tmp_path / "cli.jsonl"), *SMALL], check=True)
    images = sorted(p.relative_to(ref).parent for p in ref.rglob("intrinsics.json"))
    assert len(images) == 24

    out = tmp_path / "ray"
    killed = []

    def kill_one_worker():
        deadline = time.monotonic() + 240
        while time.monotonic() < deadline and not killed:
            if len(list(out.rglob("intrinsics.json"))) >= 4:
                workers = calibrate_workers()
                if workers:
                    os.kill(workers[0], signal.SIGKILL)
                    killed.append(workers[0])
                    return
            time.sleep(0.05)

    cluster = Cluster(initialize_head=True, head_node_args={"num_cpus": 1})
    cluster.add_node(num_cpus=1)
    try:
        ray.init(address=cluster.address, log_to_driver=False)
        killer = threading.Thread(target=kill_one_worker)
        killer.start()
        rows = calibrate_collection([str(photos)], out, model=model, steps=2, ensemble=2, actors=2, cpus_per_actor=1,
                                    summary=tmp_path / "ray.jsonl")
        killer.join()
        nodes = {r["host"] + ":" + str(r["pid"]) for r in rows}
    finally:
        ray.shutdown()
        cluster.shutdown()
    assert killed, "no worker was killed mid-run"
    assert len(nodes) >= 2, "the work did not spread over the actors"
    # one row an image: calibrated, or found complete by the retry after its worker died
    assert sorted(pathlib.Path(r["output"]).relative_to(out) for r in rows) == images
    assert all(r["status"] in ("ok", "skipped") for r in rows), [r for r in rows if r["status"] == "failed"]
    for rel in images:
        folder = out / rel
        assert not list(folder.glob(".diffcalib-partial-*")), f"{folder}: a staging folder was left"
        mine, theirs = json.loads((folder / "intrinsics.json").read_text()), json.loads((ref / rel / "intrinsics.json").read_text())
        assert mine["fingerprint"] == theirs["fingerprint"]
        assert diffcalib.result_complete(folder, mine["fingerprint"])
        assert [mine[k] for k in ("fx", "fy", "cx", "cy")] == [theirs[k] for k in ("fx", "fy", "cx", "cy")], rel
        for name in ("incident.npy", "depth.npy", "points.ply", "scene.glb"):
            assert (folder / name).read_bytes() == (ref / rel / name).read_bytes(), f"{rel}/{name}"
    # the summary reads as the command line's does
    table = subprocess.run([CLI, "summary", str(tmp_path / "ray.jsonl"), "--csv", "-"], check=True,
                           capture_output=True, text=True).stdout
    cli_table = subprocess.run([CLI, "summary", str(tmp_path / "cli.jsonl"), "--csv", "-"], check=True,
                               capture_output=True, text=True).stdout
    strip = lambda t: [",".join(row.split(",")[i] for i in (0, 2, 3, 4, 5, 6, 7, 8)) for row in t.splitlines()]
    assert strip(table) == strip(cli_table)
    assert np.array_equal(np.load(out / images[0] / "incident.npy"), np.load(ref / images[0] / "incident.npy"))
