"""Ground-plane homography (ingest/homography.py): estimation from correspondences, the
projective map (with its perspective divide), the inverse, and the sources it accepts."""

from __future__ import annotations

import json

import numpy as np
import pytest

from tracelab.errors import FormatError, InputError
from tracelab.ingest.homography import Homography, from_correspondences, load, parse_points, resolve

# a projective map with a real perspective term (H[2, :2] != 0)
H = np.array([[0.05, 0.01, -3.0], [0.002, -0.06, 20.0], [1e-4, 2e-4, 1.0]])


def _map(u, v):
    w = H[2, 0] * u + H[2, 1] * v + H[2, 2]
    return (H[0, 0] * u + H[0, 1] * v + H[0, 2]) / w, (H[1, 0] * u + H[1, 1] * v + H[1, 2]) / w


IMG = np.array([[0.0, 0.0], [640.0, 0.0], [640.0, 480.0], [0.0, 480.0], [320.0, 240.0], [100.0, 400.0]])
WLD = np.stack(_map(IMG[:, 0], IMG[:, 1]), axis=1)


def test_apply_is_the_projective_map():
    h = Homography(H)
    u, v = np.array([10.0, 300.0, 600.0]), np.array([20.0, 200.0, 470.0])
    x, y = h.apply(u, v)
    xw, yw = _map(u, v)
    np.testing.assert_allclose(x, xw, rtol=1e-12)
    np.testing.assert_allclose(y, yw, rtol=1e-12)
    # by hand at the origin pixel: w = 1 -> (H13, H23); at (1000, 0): w = 1.1
    x0, y0 = h.apply(np.array([0.0, 1000.0]), np.array([0.0, 0.0]))
    np.testing.assert_allclose(x0, [-3.0, (50.0 - 3.0) / 1.1], rtol=1e-12)
    np.testing.assert_allclose(y0, [20.0, (2.0 + 20.0) / 1.1], rtol=1e-12)
    uu, vv = h.inverse(x, y)
    np.testing.assert_allclose(uu, u, rtol=1e-9)
    np.testing.assert_allclose(vv, v, rtol=1e-9)


def test_estimated_from_correspondences():
    h = from_correspondences(IMG, WLD)
    assert h.n_points == 6 and h.rms_error < 1e-6
    x, y = h.apply(IMG[:, 0], IMG[:, 1])
    np.testing.assert_allclose(np.stack([x, y], axis=1), WLD, atol=1e-6)
    np.testing.assert_allclose(h.H / h.H[2, 2], H / H[2, 2], rtol=1e-6, atol=1e-9)


def test_sources(tmp_path):
    spec = ";".join(f"{u:g},{v:g}:{float(x)!r},{float(y)!r}" for (u, v), (x, y) in zip(IMG[:4], WLD[:4]))
    img, wld = parse_points(spec)
    np.testing.assert_allclose(img, IMG[:4])
    np.testing.assert_allclose(wld, WLD[:4])
    h = resolve(spec)
    np.testing.assert_allclose(np.stack(h.apply(IMG[:, 0], IMG[:, 1]), axis=1), WLD, atol=1e-6)
    p = tmp_path / "cal.json"
    p.write_text(json.dumps({"homography": H.tolist()}))
    np.testing.assert_array_equal(load(p).H, H)
    p.write_text(json.dumps({"image_points": IMG.tolist(), "world_points": WLD.tolist()}))
    assert load(p).n_points == 6
    np.testing.assert_array_equal(resolve(H).H, H)


@pytest.mark.parametrize("img, wld, match", [
    (IMG[:3], WLD[:3], "at least 4"),
    ([[0, 0], [1, 1], [2, 2], [3, 3]], WLD[:4], "collinear"),
    (IMG[:4], WLD[:5], "as many"),
    ([[0, 0], [0, 0], [1, 0], [0, 1], [1, 1]], WLD[:5], "duplicates"),
])
def test_degenerate_correspondences(img, wld, match):
    with pytest.raises(InputError, match=match):
        from_correspondences(img, wld)


def test_bad_matrix_and_file(tmp_path):
    with pytest.raises(InputError, match="singular"):
        Homography(np.zeros((3, 3)))
    with pytest.raises(InputError, match="3x3"):
        Homography(np.eye(2))
    p = tmp_path / "cal.json"
    p.write_text("{not json")
    with pytest.raises(FormatError, match="not valid JSON"):
        load(p)
    p.write_text(json.dumps({"image_points": IMG.tolist()}))
    with pytest.raises(FormatError, match="lacks world_points"):
        load(p)
