# Types of the diffcalib package (python/diffcalib/__init__.py holds the docs).
import os
from typing import Callable, List, Optional, Sequence, Tuple, Union

import numpy as np
import numpy.typing as npt

__version__: str
__all__: List[str]

PathLike = Union[str, os.PathLike]
Size = Union[None, int, Tuple[int, int], Sequence[int], str]
Progress = Callable[[str, int, int], Optional[bool]]

class Cancelled(Exception): ...

def model_folder() -> str: ...
def devices() -> List[dict]: ...
def result_complete(folder: PathLike, fingerprint: str) -> bool: ...
def solve(incident: Union[npt.ArrayLike, PathLike], image_size: Size = None, solver: str = "4dof",
          reference_quirks: bool = False) -> Camera: ...

class Camera:
    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    inlier_ratio_x: float
    inlier_ratio_y: float
    warnings: List[str]
    def __init__(self, fx: float, fy: float, cx: float, cy: float, width: int, height: int,
                 inlier_ratio_x: float = 1.0, inlier_ratio_y: float = 1.0, warnings: Sequence[str] = ()) -> None: ...
    @property
    def K(self) -> npt.NDArray[np.float64]: ...

class Result(Camera):
    fx_std: float
    fy_std: float
    source: str
    @property
    def incident(self) -> npt.NDArray[np.float32]: ...
    @property
    def depth(self) -> npt.NDArray[np.float32]: ...
    def points(self) -> Tuple[npt.NDArray[np.float32], npt.NDArray[np.uint8]]: ...
    @property
    def intrinsics(self) -> dict: ...
    @property
    def fingerprint(self) -> str: ...
    def write(self, folder: PathLike) -> dict: ...

class Calibrator:
    precision: str
    def __init__(self, model: Optional[PathLike] = None, device: Optional[Union[int, str]] = None,
                 precision: str = "fp32", max_device_memory: Optional[float] = None) -> None: ...
    @property
    def model(self) -> str: ...
    @property
    def device(self) -> str: ...
    def calibrate(self, image: Union[PathLike, npt.NDArray[np.uint8], npt.NDArray[np.float32]], steps: int = 10,
                  ensemble: int = 10, seed: int = 42, solver: str = "4dof", processing_res: Size = None,
                  progress: Optional[Progress] = None, batch: int = 0) -> Result: ...
    def fingerprint(self, path: PathLike, steps: int = 10, ensemble: int = 10, seed: int = 42, solver: str = "4dof",
                    processing_res: Size = None) -> str: ...
