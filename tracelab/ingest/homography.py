"""Ground-plane homography: image pixels (u, v) to world metres (x, y).

A homography is estimated from 4 or more point correspondences with
:func:`cv2.findHomography` (least squares over all points, after checks that the points
determine one).  Sources, all accepted by :func:`resolve`:

* a CLI-style string ``"u1,v1:x1,y1;u2,v2:x2,y2;..."`` (image point ``:`` world point,
  correspondences separated by ``;``);
* a calibration file, JSON or YAML::

      {"image_points": [[u, v], ...], "world_points": [[x, y], ...]}

  or ``{"homography": [[h11, h12, h13], [...], [...]]}`` (pixels to world);
* a 3x3 array, or a :class:`Homography`.

Degenerate input (fewer than 4 points, (near-)collinear points, a singular or
ill-conditioned result) raises :class:`tracelab.errors.InputError` /
:class:`~tracelab.errors.FormatError` with a one-line message.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import yaml

from tracelab.errors import FormatError, InputError

__all__ = ["Homography", "from_correspondences", "parse_points", "load", "resolve"]


@dataclass(frozen=True)
class Homography:
    """A 3x3 pixel-to-world homography ``H`` (``[x, y, 1]^T ~ H [u, v, 1]^T``)."""

    H: np.ndarray
    rms_error: float = 0.0  # reprojection RMS of the calibration points in world units
    n_points: int = 0
    source: str = field(default="", compare=False)

    def __post_init__(self):
        H = np.asarray(self.H, dtype=np.float64)
        if H.shape != (3, 3) or not np.all(np.isfinite(H)):
            raise InputError("a homography must be a finite 3x3 matrix")
        _check_invertible(H, "the homography")
        object.__setattr__(self, "H", H)

    def apply(self, u, v) -> tuple[np.ndarray, np.ndarray]:
        """Map pixel coordinates to world coordinates (arrays of equal shape)."""
        return _project(self.H, u, v)

    def inverse(self, x, y) -> tuple[np.ndarray, np.ndarray]:
        """Map world coordinates back to pixels."""
        return _project(np.linalg.inv(self.H), x, y)

    def to_dict(self) -> dict:
        return {"homography": self.H.tolist(), "rms_error": self.rms_error, "n_points": self.n_points}


def _project(H: np.ndarray, u, v) -> tuple[np.ndarray, np.ndarray]:
    u = np.asarray(u, dtype=np.float64)
    v = np.asarray(v, dtype=np.float64)
    w = H[2, 0] * u + H[2, 1] * v + H[2, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        x = (H[0, 0] * u + H[0, 1] * v + H[0, 2]) / w
        y = (H[1, 0] * u + H[1, 1] * v + H[1, 2]) / w
    return x, y


def _check_invertible(H: np.ndarray, what: str) -> None:
    if not np.abs(H).max() > 0:
        raise InputError(f"{what} is singular (all zeros): check the calibration points")
    Hn = H / np.abs(H).max()
    s = np.linalg.svd(Hn, compute_uv=False)
    if s[-1] <= 1e-12 * s[0]:
        raise InputError(f"{what} is singular (not invertible): check the calibration points")


def _collinear(p: np.ndarray) -> bool:
    """True when the points are (nearly) on one line, relative to their spread."""
    c = p - p.mean(axis=0)
    s = np.linalg.svd(c, compute_uv=False)
    return s.size < 2 or s[0] == 0 or s[1] <= 1e-3 * s[0]


def _any_three_collinear(p: np.ndarray) -> bool:
    scale = max(float(np.ptp(p, axis=0).max()), 1e-300)
    n = p.shape[0]
    for i in range(n):
        for j in range(i + 1, n):
            for k in range(j + 1, n):
                a = p[j] - p[i]
                b = p[k] - p[i]
                if abs(a[0] * b[1] - a[1] * b[0]) <= 1e-3 * scale * scale:
                    return True
    return False


def from_correspondences(image_points, world_points, source: str = "") -> Homography:
    """Estimate the pixel-to-world homography from >= 4 correspondences."""
    # lazy: OpenCV is heavy and only needed for video/homography fitting
    import cv2

    try:
        img = np.asarray(image_points, dtype=np.float64)
        wld = np.asarray(world_points, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError("homography points must be numbers: [[u, v], ...] and [[x, y], ...]") from None
    if img.ndim != 2 or img.shape[1:] != (2,) or wld.ndim != 2 or wld.shape[1:] != (2,):
        raise InputError("homography points must be lists of 2-D points: [[u, v], ...] and [[x, y], ...]")
    if img.shape[0] != wld.shape[0]:
        raise InputError(f"homography needs as many image points as world points (got {img.shape[0]} and {wld.shape[0]})")
    n = img.shape[0]
    if n < 4:
        raise InputError(f"a homography needs at least 4 point correspondences (got {n})")
    if not (np.all(np.isfinite(img)) and np.all(np.isfinite(wld))):
        raise InputError("homography points must be finite numbers")
    for name, p in (("image", img), ("world", wld)):
        if _collinear(p):
            raise InputError(f"the {name} points of the homography are collinear: use points that span an area")
        if n == 4 and _any_three_collinear(p):
            raise InputError(f"three of the 4 {name} points of the homography are collinear: the homography is degenerate")
        if np.unique(p, axis=0).shape[0] < n:
            raise InputError(f"the {name} points of the homography contain duplicates")
    H, _ = cv2.findHomography(img.reshape(-1, 1, 2), wld.reshape(-1, 1, 2), 0)
    if H is None or not np.all(np.isfinite(H)):
        raise InputError("no homography fits these point correspondences (degenerate configuration)")
    _check_invertible(H, "the estimated homography")
    x, y = _project(H, img[:, 0], img[:, 1])
    err = np.sqrt(np.mean((x - wld[:, 0]) ** 2 + (y - wld[:, 1]) ** 2))
    if not np.isfinite(err):
        raise InputError("the estimated homography maps calibration points to infinity (points straddle the horizon)")
    return Homography(H, float(err), n, source)


def parse_points(spec: str) -> tuple[np.ndarray, np.ndarray]:
    """Parse ``"u1,v1:x1,y1;u2,v2:x2,y2;..."`` into (image_points, world_points)."""
    img, wld = [], []
    for k, item in enumerate(p for p in spec.replace(" ", "").split(";") if p):
        try:
            a, b = item.split(":")
            u, v = (float(s) for s in a.split(","))
            x, y = (float(s) for s in b.split(","))
        except ValueError:
            raise InputError(
                f"homography correspondence {k + 1} '{item}' is not 'u,v:x,y' "
                "(expected e.g. '10,20:0,0;600,20:30,0;600,400:30,20;10,400:0,20')"
            ) from None
        img.append((u, v))
        wld.append((x, y))
    return np.array(img).reshape(-1, 2), np.array(wld).reshape(-1, 2)


def load(path) -> Homography:
    """Read a JSON or YAML calibration file (see the module docstring)."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as e:
        raise InputError(f"cannot read calibration file '{path}': {e.strerror or e}") from None
    try:
        if path.suffix.lower() in (".yaml", ".yml"):
            data = yaml.safe_load(text)
        else:
            data = json.loads(text)
    except Exception as e:  # json.JSONDecodeError, yaml.YAMLError
        raise FormatError(f"calibration file '{path}' is not valid {path.suffix.lstrip('.').upper() or 'JSON'}: {str(e).splitlines()[0]}") from None
    if not isinstance(data, dict):
        raise FormatError(f"calibration file '{path}' must hold a mapping with image_points and world_points")
    if "homography" in data:
        try:
            return Homography(np.asarray(data["homography"], dtype=np.float64), source=str(path))
        except (TypeError, ValueError):
            raise FormatError(f"calibration file '{path}': 'homography' must be a 3x3 list of numbers") from None
    missing = [k for k in ("image_points", "world_points") if k not in data]
    if missing:
        raise FormatError(f"calibration file '{path}' lacks {' and '.join(missing)}")
    return from_correspondences(data["image_points"], data["world_points"], source=str(path))


def resolve(spec) -> Homography | None:
    """Turn any accepted homography specification (or ``None``) into a :class:`Homography`."""
    if spec is None or isinstance(spec, Homography):
        return spec
    if isinstance(spec, (str, os.PathLike)):
        s = os.fspath(spec)
        if ":" in s and ";" in s or (":" in s and "," in s and not Path(s).exists()):
            img, wld = parse_points(s)
            return from_correspondences(img, wld, source="points")
        return load(s)
    arr = np.asarray(spec, dtype=np.float64)
    return Homography(arr, source="matrix")
