"""Calibrating a photo collection on a Ray cluster (docs/collections.md).

    from diffcalib.ray_data import calibrate_collection
    rows = calibrate_collection(["/shared/photos"], "/shared/out", summary="/shared/out/ray.jsonl")

or from a shell on any machine of the cluster::

    python -m diffcalib.ray_data /shared/photos --out /shared/out --summary /shared/out/ray.jsonl

The images, their folders under `out` and the files in them are the command line's
(`diffcalib calibrate DIR --out OUT --resume`): a folder that already holds a
complete result of the same model and options is skipped, every result is written
staged and renamed into place, and the summary has the command line's lines, so
`diffcalib summary` reads it. An actor pool holds one Calibrator per actor: one
actor per GPU on a cluster with GPUs, else one per `cpus_per_actor` CPUs. Ray
restarts an actor whose process dies and retries its image; the result check
before each write means that no image is written twice.
"""

from __future__ import annotations

import json
import os
import time
from typing import Iterable, List, Optional, Sequence

import diffcalib
from diffcalib import _diffcalib


class _Calibrate:
    """One actor: a Calibrator opened once, then one image a call."""

    def __init__(self, model, precision, run):
        self.cal = diffcalib.Calibrator(model=model, precision=precision)
        self.run = run

    def __call__(self, batch):
        lines = []
        for path, folder in zip(batch["path"], batch["folder"]):
            path, folder = str(path), str(folder)
            line = {"image": path, "output": folder, "host": os.uname().nodename, "pid": os.getpid()}
            t0 = time.monotonic()
            try:
                fp = self.cal.fingerprint(path, **self.run)
                line["fingerprint"] = fp
                if diffcalib.result_complete(folder, fp):  # done before, perhaps by a worker that then died
                    with open(os.path.join(folder, "intrinsics.json")) as f:
                        done = json.load(f)
                    line.update(status="skipped", **{k: done[k] for k in ("fx", "fy", "cx", "cy", "width", "height")})
                else:
                    r = self.cal.calibrate(path, **self.run)
                    r.write(folder)
                    line.update(status="ok", fx=r.fx, fy=r.fy, cx=r.cx, cy=r.cy, width=r.width, height=r.height,
                                seconds={"total": time.monotonic() - t0})
            except (ValueError, OSError) as e:  # this image's fault: reported, not retried
                line.update(status="failed", error=str(e), seconds={"total": time.monotonic() - t0})
            line["time"] = time.time()
            lines.append(json.dumps(line))
        return {"line": lines}


def calibrate_collection(inputs: Sequence, out, *, lists: Iterable = (), model: Optional[str] = None,
                         precision: str = "fp32", steps: int = 10, ensemble: int = 10, seed: int = 42,
                         solver: str = "4dof", processing_res=None, summary=None, actors: Optional[int] = None,
                         cpus_per_actor: float = 2, ray_address: Optional[str] = None) -> List[dict]:
    """Calibrates every image of `inputs` (files and folders) and `lists` (files of paths)
    into `out`, on the Ray cluster at `ray_address` (None: the one this process is
    connected to, else $RAY_ADDRESS, else a local one). Returns the summary rows, one
    an image, and appends them to `summary` (a .jsonl file) when given.

    actors: Calibrators in the pool; None: one per GPU, else one per `cpus_per_actor`
        CPUs of the cluster. Ray Data restarts an actor whose process dies and reruns
        its image (its defaults for actor pools); a failure the image itself causes
        (a bad file) is a "failed" row, not retried.
    """
    import ray

    out = os.fspath(out)
    images = _diffcalib.gather_images([os.fspath(i) for i in inputs], [os.fspath(x) for x in lists], out)
    run = dict(steps=steps, ensemble=ensemble, seed=seed, solver=solver, processing_res=processing_res)
    diffcalib._run_args(**run)  # bad options fail here, before the cluster starts work
    model = os.fspath(model) if model else (os.environ.get("DIFFCALIB_MODEL") or diffcalib.model_folder())
    if not os.path.isdir(model):
        raise FileNotFoundError(f"{model}: model folder not found")
    if not ray.is_initialized():
        ray.init(address=ray_address or os.environ.get("RAY_ADDRESS"), log_to_driver=False)
    resources = ray.cluster_resources()
    gpus = int(resources.get("GPU", 0))
    if actors is None:
        actors = gpus if gpus > 0 else max(1, int(resources.get("CPU", 1) // cpus_per_actor))
    items = [{"path": p, "folder": folder} for p, folder in images]
    ds = ray.data.from_items(items, override_num_blocks=len(items))  # one image a block: retries are per image
    ds = ds.map_batches(_Calibrate, fn_constructor_kwargs=dict(model=model, precision=precision, run=run),
                        batch_size=1, concurrency=actors, num_gpus=1 if gpus > 0 else 0,
                        num_cpus=0 if gpus > 0 else cpus_per_actor)
    log = _diffcalib.SummaryLog(os.fspath(summary)) if summary else None  # the command line's --summary
    rows = []
    for row in ds.iter_rows():
        rows.append(json.loads(row["line"]))
        if log:
            log.append(row["line"])
    return rows


def main(argv=None):
    import argparse

    p = argparse.ArgumentParser(prog="python -m diffcalib.ray_data",
                                description="Calibrate a photo collection on a Ray cluster (diffcalib calibrate's layout)")
    p.add_argument("inputs", nargs="*", help="images and folders of them")
    p.add_argument("--list", action="append", default=[], help="a file of image paths, one a line")
    p.add_argument("--out", required=True)
    p.add_argument("--model")
    p.add_argument("--precision", default="fp32", choices=["fp32", "fp16"])
    p.add_argument("--steps", type=int, default=10)
    p.add_argument("--ensemble", type=int, default=10)
    p.add_argument("--seed", type=int, default=42)
    p.add_argument("--solver", default="4dof", choices=["4dof", "1dof"])
    p.add_argument("--processing-res")
    p.add_argument("--summary", help="append one JSON line per image here (.jsonl)")
    p.add_argument("--actors", type=int, help="Calibrators (default: one per GPU, else one per --cpus-per-actor CPUs)")
    p.add_argument("--cpus-per-actor", type=float, default=2)
    p.add_argument("--address", help="the Ray cluster (default: $RAY_ADDRESS, else a local one)")
    a = p.parse_args(argv)
    try:
        rows = calibrate_collection(a.inputs, a.out, lists=a.list, model=a.model, precision=a.precision, steps=a.steps,
                                    ensemble=a.ensemble, seed=a.seed, solver=a.solver, processing_res=a.processing_res,
                                    summary=a.summary, actors=a.actors, cpus_per_actor=a.cpus_per_actor,
                                    ray_address=a.address)
    except (ValueError, OSError) as e:
        raise SystemExit(f"diffcalib.ray_data: error: {e}")
    failed = sum(r["status"] == "failed" for r in rows)
    print(f"{len(rows)} images: {sum(r['status'] == 'ok' for r in rows)} calibrated, "
          f"{sum(r['status'] == 'skipped' for r in rows)} complete already, {failed} failed")
    return 1 if failed else 0


if __name__ == "__main__":
    raise SystemExit(main())
