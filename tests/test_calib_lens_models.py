"""Lens models by choice: the free coefficients of a calibration and coefficients held at a given value, on the
OpenCV stereo chessboard set (left camera, 13 views, 9x6 inner corners, 30 mm squares).

Oracle: OpenCV on the same corners, with the flags that mean the same model, run to full convergence
(1000 iterations, eps 1e-16; 1e-12 for the fisheye solver):

- ``k1k2`` (Zhang's model) = ``CALIB_ZERO_TANGENT_DIST | CALIB_FIX_K3``
- ``k1k2k3`` = ``CALIB_ZERO_TANGENT_DIST``; ``pinhole4`` = ``CALIB_FIX_K3``; ``pinhole5`` = default flags
- ``rational8`` = ``CALIB_RATIONAL_MODEL``; ``fisheye`` = ``cv2.fisheye.calibrate`` (``CALIB_FIX_SKEW``)
- a held value = ``CALIB_USE_INTRINSIC_GUESS`` with ``CALIB_FIX_Kn`` / ``CALIB_FIX_PRINCIPAL_POINT`` and the value
  in the guess (OpenCV's fisheye holds a coefficient only at 0, so its held case is at 0)

OpenCV gathers the corners as float32, so both solvers get the float32 corners. Tolerance: 1e-6 relative on
fx, fy, cx, cy and every distortion coefficient OpenCV leaves free (the issue's target for Zhang's model), met with
margin: measured 1e-12 for k1k2, at most 1e-6 for k3 of pinhole5 (k3 moves the cost only in its 16th digit).
rational8's eight coefficients are nearly degenerate (values of tens, each trading against the others), so from
a perturbed start it is held to the same focal lengths and principal point and to the same distortion in pixels.

Measured (left camera): k1k2 fx 532.2048 fy 532.3015 cx 341.5184 cy 232.7739, k1 -0.31041 k2 0.16237; pinhole4
(Bouguet's model) cx 341.744 cy 233.162 against Bouguet's published 341.586, 234.259 (14 views, his own corners).
"""

from __future__ import annotations

import sys

import cv2
import numpy as np
import pytest

from teleview.calibration import calibrate
from teleview.calibration.models import LENS_MODELS, lens_model

pytestmark = pytest.mark.data

SIZE = (640, 480)
CRITERIA = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 1000, 1e-16)
#: OpenCV's fisheye solver would run all 1000 iterations at eps 1e-16 (13 s); at 1e-12 it stops in 0.2 s with fx
#: within 1e-12 relative of that result
FISHEYE_CRITERIA = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 1000, 1e-12)
RTOL = 1e-6
#: our model name -> OpenCV's flags for the same free coefficients, and how many coefficients OpenCV returns
OPENCV_FLAGS = {
    "k1k2": (cv2.CALIB_ZERO_TANGENT_DIST | cv2.CALIB_FIX_K3, 5),
    "k1k2k3": (cv2.CALIB_ZERO_TANGENT_DIST, 5),
    "pinhole4": (cv2.CALIB_FIX_K3, 5),
    "pinhole5": (0, 5),
    "rational8": (cv2.CALIB_RATIONAL_MODEL, 8),
}
FISHEYE_FLAGS = cv2.fisheye.CALIB_RECOMPUTE_EXTRINSIC | cv2.fisheye.CALIB_FIX_SKEW
K_GUESS = np.array([[530.0, 0, 320], [0, 530.0, 240], [0, 0, 1]])


@pytest.fixture(scope="module")
def corners(data_dir):
    from teleview.calibration.detect import detect_images
    from teleview.calibration.targets import Board

    images = sorted((data_dir / "calib" / "opencv_stereo").glob("left*.jpg"))
    det = detect_images(images, Board("chessboard", 9, 6, 0.030))
    assert len(det.detections) == 13
    obj = [d.object_points.astype(np.float32) for d in det.detections]
    img = [d.image_points.astype(np.float32) for d in det.detections]
    return obj, img


def _ours(corners, model, fix=None):
    obj, img = corners
    cal = calibrate(
        [o.astype(np.float64) for o in obj],
        [i.astype(np.float64) for i in img],
        SIZE,
        model=model,
        fix=fix,
        reject_outliers=False,
    )
    return cal


def _opencv(corners, flags, dist_guess=None):
    obj, img = corners
    if dist_guess is None:
        _, k, d, _, _ = cv2.calibrateCamera(obj, img, SIZE, None, None, flags=flags, criteria=CRITERIA)
    else:
        flags |= cv2.CALIB_USE_INTRINSIC_GUESS
        d0 = np.array(dist_guess, dtype=np.float64)
        _, k, d, _, _ = cv2.calibrateCamera(
            obj, img, SIZE, K_GUESS.copy(), d0, flags=flags, criteria=CRITERIA
        )
    return k, d.ravel()


def _opencv_fisheye(corners, flags=0, dist_guess=None):
    obj, img = corners
    o = [p.reshape(-1, 1, 3).astype(np.float64) for p in obj]
    i = [p.reshape(-1, 1, 2).astype(np.float64) for p in img]
    k0 = d0 = None
    if dist_guess is not None:
        flags |= cv2.fisheye.CALIB_USE_INTRINSIC_GUESS
        k0, d0 = K_GUESS.copy(), np.array(dist_guess, dtype=np.float64).reshape(4, 1)
    _, k, d, _, _ = cv2.fisheye.calibrate(
        o, i, SIZE, k0, d0, flags=FISHEYE_FLAGS | flags, criteria=FISHEYE_CRITERIA
    )
    return k, d.ravel()


def _intrinsics(k):
    return np.array([k[0, 0], k[1, 1], k[0, 2], k[1, 2]])


def _relative(ours_k, ours_d, k, d):
    """Largest relative difference over fx, fy, cx, cy and the coefficients OpenCV leaves non-zero."""
    d = np.asarray(d, dtype=np.float64)
    mine = np.zeros(d.size)
    n = min(d.size, ours_d.size)
    mine[:n] = ours_d[:n]
    nz = d != 0
    rel_k = np.abs(_intrinsics(ours_k) - _intrinsics(k)) / np.abs(_intrinsics(k))
    rel_d = np.abs(mine[nz] - d[nz]) / np.abs(d[nz])
    return float(max(rel_k.max(), rel_d.max(initial=0.0))), mine


def test_zhangs_model_equals_opencv_zero_tangent_fix_k3(corners):
    """The issue's target: k1, k2 only, equal to CALIB_ZERO_TANGENT_DIST | CALIB_FIX_K3 within 1e-6 relative."""
    cal = _ours(corners, "k1k2")
    k, d = _opencv(corners, cv2.CALIB_ZERO_TANGENT_DIST | cv2.CALIB_FIX_K3)
    rel, mine = _relative(cal.camera.K, cal.camera.dist, k, d)
    print(f"\nk1k2: relative difference to OpenCV {rel:.1e}; K {_intrinsics(cal.camera.K)}, dist {mine}")
    assert rel < RTOL
    # p1, p2, k3 held exactly at 0, and reported with no uncertainty
    assert np.all(cal.camera.dist[2:] == 0)
    assert cal.std["p1"] == cal.std["p2"] == 0 and cal.std["k1"] > 0
    assert cal.rig.lens.describe() == "k1k2 (free k1 k2; held p1 = 0, p2 = 0, k3 = 0)"
    # the wrong reading, k1 k2 p1 p2 (Bouguet's model), is another camera: the test can tell them apart
    k4, d4 = _opencv(corners, cv2.CALIB_FIX_K3)
    assert _relative(cal.camera.K, cal.camera.dist, k4, d4)[0] > 1e-3


@pytest.mark.parametrize("model", ["k1k2k3", "pinhole4", "pinhole5", "rational8"])
def test_each_pinhole_model_equals_opencvs_flags(corners, model):
    flags, _ = OPENCV_FLAGS[model]
    cal = _ours(corners, model)
    k, d = _opencv(corners, flags)
    rel, _ = _relative(cal.camera.K, cal.camera.dist, k, d)
    print(f"\n{model}: relative difference to OpenCV {rel:.1e}")
    assert rel < RTOL


def test_fisheye_equals_opencv_fisheye(corners):
    cal = _ours(corners, "fisheye")
    k, d = _opencv_fisheye(corners)
    rel, _ = _relative(cal.camera.K, cal.camera.dist, k, d)
    print(f"\nfisheye: relative difference to OpenCV {rel:.1e}")
    assert rel < RTOL


@pytest.mark.parametrize(
    ("model", "fix", "flags", "guess"),
    [
        ("k1k2", {"k3": 0.01}, cv2.CALIB_ZERO_TANGENT_DIST | cv2.CALIB_FIX_K3, [0, 0, 0, 0, 0.01]),
        ("pinhole5", {"k1": -0.3, "k3": 0.0}, cv2.CALIB_FIX_K1 | cv2.CALIB_FIX_K3, [-0.3, 0, 0, 0, 0]),
        ("pinhole5", {"cx": 320.0, "cy": 240.0}, cv2.CALIB_FIX_PRINCIPAL_POINT, [0, 0, 0, 0, 0]),
        (
            "pinhole4",
            {"p1": 0.001, "p2": -0.001},
            cv2.CALIB_FIX_K3 | cv2.CALIB_FIX_TANGENT_DIST,
            [0, 0, 0.001, -0.001, 0],
        ),
    ],
)
def test_held_values_equal_opencvs_fix_with_intrinsic_guess(corners, model, fix, flags, guess):
    cal = _ours(corners, model, fix)
    k, d = _opencv(corners, flags, guess)
    rel, mine = _relative(cal.camera.K, cal.camera.dist, k, d)
    print(f"\n{model} {fix}: relative difference to OpenCV {rel:.1e}")
    assert rel < RTOL
    values = dict(
        zip(
            ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3"),
            [*_intrinsics(cal.camera.K), *mine],
            strict=True,
        )
    )
    for name, value in fix.items():
        assert values[name] == value and cal.std[name] == 0


def test_fisheye_held_coefficient_equals_opencv_fisheye_fix(corners):
    cal = _ours(corners, "fisheye", {"k4": 0.0})
    k, d = _opencv_fisheye(corners, cv2.fisheye.CALIB_FIX_K4)
    rel, mine = _relative(cal.camera.K, cal.camera.dist, k, d)
    print(f"\nfisheye k4 = 0: relative difference to OpenCV {rel:.1e}")
    assert rel < RTOL and mine[3] == 0


@pytest.mark.parametrize("model", ["k1k2", "k1k2k3", "pinhole5", "rational8", "fisheye"])
def test_our_solver_reaches_the_optimum_from_a_poor_start(corners, model, monkeypatch):
    """The start comes from OpenCV; here it is spoilt (focal lengths and principal point 1 % off, free
    distortion 0) so that the result is our Levenberg-Marquardt's, not OpenCV's start handed through.
    pinhole5's k3 (0.0047) then lands 1e-5 relative from OpenCV's (6e-8, a millionth of its standard deviation:
    the cost is flat there to double precision), so its coefficients are held to 1e-4 standard deviations."""
    module = sys.modules["teleview.calibration.calibrate"]
    start = module._opencv_start

    def poor_start(obj, img, size, lens):
        params, poses = start(obj, img, size, lens)
        params = params.copy()
        params[:4] *= 1.01
        params[4:][lens.free_mask()[4:]] = 0.0
        return params, poses

    monkeypatch.setattr(module, "_opencv_start", poor_start)
    cal = _ours(corners, model)
    if model == "fisheye":
        k, d = _opencv_fisheye(corners)
    else:
        k, d = _opencv(corners, OPENCV_FLAGS[model][0])
    if model == "rational8":
        rel_k = np.abs(_intrinsics(cal.camera.K) - _intrinsics(k)) / _intrinsics(k)
        assert rel_k.max() < RTOL
        # the same distortion in pixels over the image (the eight coefficients trade against each other)
        u, v = np.meshgrid(np.linspace(0, SIZE[0] - 1, 17), np.linspace(0, SIZE[1] - 1, 13))
        pix = np.column_stack([u.ravel(), v.ravel()]).reshape(-1, 1, 2)
        rays = cv2.undistortPoints(pix, k, d).reshape(-1, 2)
        pts = np.column_stack([rays, np.ones(len(rays))])
        a = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), k, d)[0].reshape(-1, 2)
        b = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), cal.camera.K, cal.camera.dist)[0].reshape(-1, 2)
        assert np.abs(a - b).max() < 1e-4
        return
    if model == "pinhole5":
        rel_k = np.abs(_intrinsics(cal.camera.K) - _intrinsics(k)) / _intrinsics(k)
        std = np.array([cal.std[n] for n in ("k1", "k2", "p1", "p2", "k3")])
        assert rel_k.max() < RTOL
        assert np.all(np.abs(cal.camera.dist[:5] - d[:5]) < 1e-4 * std)
        return
    rel, _ = _relative(cal.camera.K, cal.camera.dist, k, d)
    print(f"\n{model} from a poor start: relative difference to OpenCV {rel:.1e}")
    assert rel < RTOL


def test_lens_model_names_and_bad_fixes():
    assert set(LENS_MODELS) == {"k1k2", "k1k2k3", "pinhole4", "pinhole5", "rational8", "fisheye"}
    assert lens_model("zhang") == lens_model("k1k2")
    assert lens_model("k1k2").free == ("fx", "fy", "cx", "cy", "k1", "k2")
    # fixing k3 of Zhang's model (which has none) holds it in the five-coefficient layout
    m = lens_model("k1k2", {"k3": 0.01})
    assert m.layout == "pinhole5" and m.held_values() == {"p1": 0.0, "p2": 0.0, "k3": 0.01}
    with pytest.raises(ValueError, match="lens model must be one of"):
        lens_model("k1k2p2")
    with pytest.raises(ValueError, match="not a parameter of the fisheye"):
        lens_model("fisheye", {"p1": 0.0})
    with pytest.raises(ValueError, match="finite"):
        lens_model("pinhole5", {"k1": float("nan")})
