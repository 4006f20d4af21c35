"""diffcalib: a camera's intrinsics, incident-ray map and depth from one photo.

DiffCalib (AAAI'25) on any Vulkan device, GPU or CPU (Mesa's lavapipe)::

    import diffcalib
    cal = diffcalib.Calibrator()              # the shipped model, the best device
    r = cal.calibrate("photo.jpg")            # a path, or an H x W x 3 NumPy array
    r.fx, r.fy, r.cx, r.cy, r.K               # pixels, at the photo's size
    r.incident, r.depth                       # NumPy views of the maps
    r.write("out")                            # the files `diffcalib calibrate` writes

A Calibrator opens its model once and runs one calibration at a time; use one
per thread to run several at once. Bad input raises ValueError (FileNotFoundError
for a missing file or model folder) with the engine's one-line message, a device
failure RuntimeError, and a progress callback that returns False Cancelled.
"""

from __future__ import annotations

import json
import os
from typing import Callable, Optional, Sequence, Tuple, Union

import numpy as np

from . import _diffcalib
from ._diffcalib import Cancelled

__version__: str = _diffcalib.__version__
__all__ = ["Calibrator", "Result", "Camera", "Cancelled", "solve", "devices", "model_folder", "result_complete", "__version__"]

_SOLVERS = ("4dof", "1dof")


def model_folder() -> str:
    """The folder of the model shipped inside the package (what Calibrator() opens)."""
    return os.path.join(os.path.dirname(os.path.abspath(__file__)), "models", "diffcalib-default")


def devices() -> list:
    """The Vulkan devices diffcalib can run on: a dict each (index, name, type, driver,
    vulkan, device_local_bytes, matrix_units). Empty where no Vulkan driver is installed."""
    try:
        return _diffcalib.devices()
    except RuntimeError:
        return []


class Camera:
    """Pinhole intrinsics at an image's size: fx, fy, cx, cy (pixels), width, height,
    the solver's inlier ratios, and warnings about what is suspect."""

    __slots__ = ("fx", "fy", "cx", "cy", "width", "height", "inlier_ratio_x", "inlier_ratio_y", "warnings")

    def __init__(self, fx, fy, cx, cy, width, height, inlier_ratio_x=1.0, inlier_ratio_y=1.0, warnings=()):
        self.fx, self.fy, self.cx, self.cy = float(fx), float(fy), float(cx), float(cy)
        self.width, self.height = int(width), int(height)
        self.inlier_ratio_x, self.inlier_ratio_y = float(inlier_ratio_x), float(inlier_ratio_y)
        self.warnings = list(warnings)

    @property
    def K(self) -> np.ndarray:
        """The 3 x 3 camera matrix [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] (float64)."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def __repr__(self) -> str:
        return (f"{type(self).__name__}(fx={self.fx:.3f}, fy={self.fy:.3f}, cx={self.cx:.3f}, cy={self.cy:.3f}, "
                f"width={self.width}, height={self.height})")


class Result(Camera):
    """One photo's calibration: the intrinsics at the photo's size (Camera's fields),
    their spread over the ensemble (fx_std, fy_std), the incident map [H, W, 3] and
    depth [H, W] at processing size as read-only NumPy views, and intrinsics.json as
    a dict. write(folder) writes the command line's files."""

    __slots__ = ("fx_std", "fy_std", "source", "_native")

    def __init__(self, native):
        super().__init__(native.fx, native.fy, native.cx, native.cy, native.width, native.height,
                         native.inlier_ratio_x, native.inlier_ratio_y, native.warnings)
        self.fx_std, self.fy_std = native.fx_std, native.fy_std
        self.source = native.source
        self._native = native

    @property
    def incident(self) -> np.ndarray:
        """The incident-ray map, float32 [H, W, 3] at processing size (a view, not a copy)."""
        return self._native.incident

    @property
    def depth(self) -> np.ndarray:
        """Relative depth, float32 [H, W] at processing size (a view, not a copy)."""
        return self._native.depth

    def points(self) -> Tuple[np.ndarray, np.ndarray]:
        """The coloured point cloud of points.ply and scene.glb: positions, float32 [N, 3] in the
        camera's frame (OpenCV axes: x right, y down, z forward; relative units), and colours,
        uint8 [N, 3]."""
        return self._native.points()

    @property
    def intrinsics(self) -> dict:
        """intrinsics.json's object (without the file sizes write() adds)."""
        return json.loads(self._native.intrinsics_json())

    @property
    def fingerprint(self) -> str:
        """What made the result (model, options, input bytes), as --resume checks it; empty for arrays."""
        return self._native.fingerprint

    def write(self, folder: Union[str, os.PathLike]) -> dict:
        """Writes intrinsics.json, the maps (.npy, .exr, .png), cameras.txt, points.ply and
        scene.glb into folder, staged so that a failure leaves no partial result, and
        returns the intrinsics.json it wrote."""
        return json.loads(self._native.write(os.fspath(folder)))


def _run_args(steps, ensemble, seed, solver, processing_res, batch=0, reference_quirks=False):
    a = _diffcalib.RunArgs()
    for name, value in (("steps", steps), ("ensemble", ensemble), ("batch", batch)):
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
            raise ValueError(f"{name} must be a whole number, not {value!r}")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or not 0 <= seed < 2**64:
        raise ValueError(f"seed must be a whole number in [0, 2**64), not {seed!r}")
    if steps < 1 or ensemble < 1 or batch < 0:
        raise ValueError(f"steps and ensemble must be at least 1 (and batch at least 0), not {steps}, {ensemble}, {batch}")
    if steps > 1000 or ensemble > 1000:
        raise ValueError(f"steps and ensemble must be at most 1000, not {steps}, {ensemble}")
    if solver not in _SOLVERS:
        raise ValueError(f"solver must be '4dof' or '1dof', not {solver!r}")
    a.steps, a.ensemble, a.seed, a.batch = int(steps), int(ensemble), int(seed), int(batch)
    a.one_dof = solver == "1dof"
    a.reference_quirks = bool(reference_quirks)
    a.width, a.height = _size(processing_res, "processing_res")
    return a


def _size(value, name) -> Tuple[int, int]:
    """None -> (0, 0); N -> (N, N); (W, H) or "WxH" -> (W, H)."""
    if value is None:
        return 0, 0
    if isinstance(value, str):
        parts = value.lower().split("x")
        if len(parts) == 1:
            parts = parts * 2
        try:
            w, h = (int(p) for p in parts)
        except ValueError:
            raise ValueError(f"{name} must be N, (W, H) or 'WxH', not {value!r}") from None
    elif isinstance(value, (int, np.integer)) and not isinstance(value, bool):
        w = h = int(value)
    elif isinstance(value, Sequence) and len(value) == 2:
        w, h = value
    else:
        raise ValueError(f"{name} must be N, (W, H) or 'WxH', not {value!r}")
    if not all(isinstance(v, (int, np.integer)) and not isinstance(v, bool) and 0 < v <= 65536 for v in (w, h)):
        raise ValueError(f"{name} must be whole numbers in 1..65536, not {value!r}")
    return int(w), int(h)


def _pixels(image: np.ndarray) -> np.ndarray:
    """An H x W x 3 array as C-ordered float32 in [0, 1]."""
    if image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f"image must be an H x W x 3 array (RGB), not shape {image.shape}")
    if image.shape[0] < 1 or image.shape[1] < 1:
        raise ValueError(f"image is empty (shape {image.shape})")
    if image.dtype == np.uint8:  # as the image decoder converts 8-bit files, so that an array equals its file
        return np.ascontiguousarray(image, dtype=np.float32) * np.float32(1.0 / 255.0)
    if image.dtype in (np.float32, np.float64):
        rgb = np.ascontiguousarray(image, dtype=np.float32)
        if not np.all(np.isfinite(rgb)) or rgb.min() < 0.0 or rgb.max() > 1.0:
            raise ValueError("image values must be finite and in [0, 1] (float) or 0..255 (uint8)")
        return rgb
    raise ValueError(f"image must be uint8 or float32 in [0, 1], not {image.dtype}")


class Calibrator:
    """A DiffCalib model opened on a Vulkan device, for many calibrations.

    model: a model folder (docs/cli-and-model.md); None: $DIFFCALIB_MODEL, else the
        model shipped in the package.
    device: a Vulkan device index or a substring of its name; None: the best one.
    precision: "fp32" or "fp16" (weights and activations on the device).
    max_device_memory: GiB of device memory to use at most; None: the device heap
        (3/4 of RAM on CPU devices).
    """

    def __init__(self, model: Optional[Union[str, os.PathLike]] = None, device: Optional[Union[int, str]] = None,
                 precision: str = "fp32", max_device_memory: Optional[float] = None):
        if model is None:
            model = os.environ.get("DIFFCALIB_MODEL") or model_folder()
        model = os.fspath(model)
        if not os.path.isdir(model):
            raise FileNotFoundError(f"{model}: model folder not found")
        if precision not in ("fp32", "fp16"):
            raise ValueError(f"precision must be 'fp32' or 'fp16', not {precision!r}")
        if device is None:
            device = ""
        elif isinstance(device, (int, np.integer)) and not isinstance(device, bool):
            device = str(int(device))
        elif not isinstance(device, str):
            raise ValueError(f"device must be an index or a name, not {device!r}")
        if max_device_memory is None:
            limit = 0
        else:
            if isinstance(max_device_memory, bool) or not isinstance(max_device_memory, (int, float)) \
                    or not 0 < max_device_memory <= 1e6:
                raise ValueError(f"max_device_memory must be GiB in (0, 1e6], not {max_device_memory!r}")
            limit = int(max_device_memory * (1 << 30))
        self._native = _diffcalib.Calibrator(model, device, precision == "fp16", limit)
        self.precision = precision

    @property
    def model(self) -> str:
        """The model folder this Calibrator opened."""
        return self._native.model

    @property
    def device(self) -> str:
        """The name of the Vulkan device it runs on."""
        return self._native.device

    def calibrate(self, image, steps: int = 10, ensemble: int = 10, seed: int = 42, solver: str = "4dof",
                  processing_res=None, progress: Optional[Callable[[str, int, int], Optional[bool]]] = None,
                  batch: int = 0) -> Result:
        """Calibrates one photo.

        image: a path (str or os.PathLike) to PNG, JPEG, EXR, TIFF, ... (EXIF
            orientation applied), or an H x W x 3 RGB array, uint8 or float in [0, 1].
        steps, ensemble, seed: DDIM steps, ensemble members, the initial noise's seed.
        solver: "4dof" (fx, fy, cx, cy) or "1dof" (one focal length, centred).
        processing_res: N, (W, H) or "WxH"; None: the model's size.
        progress: called as progress(stage, done, total) with stage "encode",
            "denoise" or "decode"; returning False stops the run with Cancelled.
        batch: ensemble members per U-Net call; 0: as many as fit the memory.

        The GIL is released while the engine runs.
        """
        args = _run_args(steps, ensemble, seed, solver, processing_res, batch)
        if progress is not None and not callable(progress):
            raise ValueError("progress must be callable as progress(stage, done, total), or None")
        if isinstance(image, np.ndarray):
            return Result(self._native.calibrate_rgb(_pixels(image), args, progress))
        if isinstance(image, (str, os.PathLike)):
            path = os.fspath(image)
            if not os.path.exists(path):
                raise FileNotFoundError(f"{path}: no such file")
            if os.path.isdir(path):
                raise ValueError(f"{path}: a folder, not an image")
            return Result(self._native.calibrate_file(path, args, progress))
        raise ValueError(f"image must be a path or an H x W x 3 NumPy array, not {type(image).__name__}")

    def fingerprint(self, path: Union[str, os.PathLike], steps: int = 10, ensemble: int = 10, seed: int = 42,
                    solver: str = "4dof", processing_res=None) -> str:
        """The fingerprint calibrate(path, ...) records in intrinsics.json, without running it:
        with result_complete() it tells whether a folder already holds that result."""
        path = os.fspath(path)
        if not os.path.isfile(path):
            raise FileNotFoundError(f"{path}: no such file")
        return self._native.fingerprint(path, _run_args(steps, ensemble, seed, solver, processing_res))

    def __repr__(self) -> str:
        return f"Calibrator(model={self.model!r}, device={self.device!r}, precision={self.precision!r})"


def result_complete(folder: Union[str, os.PathLike], fingerprint: str) -> bool:
    """Whether folder holds a complete result with this fingerprint (every file intrinsics.json
    lists, at its size): what `diffcalib calibrate --resume` skips."""
    return _diffcalib.result_complete(os.fspath(folder), fingerprint)


def solve(incident, image_size=None, solver: str = "4dof", reference_quirks: bool = False) -> Camera:
    """Intrinsics from an incident map, float [H, W, 3] (an array, or a .npy path), with no
    network: at the map's size, or rescaled to image_size (W, H) or "WxH"."""
    if isinstance(incident, (str, os.PathLike)):
        path = os.fspath(incident)
        if not os.path.isfile(path):
            raise FileNotFoundError(f"{path}: no such file")
        try:
            incident = np.load(path, allow_pickle=False)
        except (ValueError, OSError) as e:
            raise ValueError(f"{path}: not a .npy array ({e})") from None
    incident = np.asarray(incident)
    if incident.ndim != 3 or incident.shape[2] != 3 or incident.dtype.kind != "f":
        raise ValueError(f"incident must be a float [H, W, 3] map, not {incident.dtype} {incident.shape}")
    if solver not in _SOLVERS:
        raise ValueError(f"solver must be '4dof' or '1dof', not {solver!r}")
    w, h = _size(image_size, "image_size")
    d = _diffcalib.solve(np.ascontiguousarray(incident, dtype=np.float32), w, h, solver == "1dof", bool(reference_quirks))
    return Camera(**d)
