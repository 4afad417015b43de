"""The calibration's Levenberg-Marquardt against scipy's ``least_squares`` on the same problems, side by side.

Each problem is taken from the calibration as it runs (its residual function, start, Jacobian pattern and
colouring, caught at the solver's door), then solved twice from the same start:

- teleview: ``calibration.least_squares.levenberg_marquardt`` as the calibration calls it (dense normal
  equations for the board bundle adjustment, the Schur complement for the feature tracks);
- scipy: ``scipy.optimize.least_squares`` (trust region reflective, the same sparsity pattern as
  ``jac_sparsity``, ``x_scale="jac"``, its default tolerances, at most 100 evaluations), the library the solver
  would otherwise be.

Problems: the OpenCV stereo chessboard set (26 real images, 13 pairs), the simulated dolly with the rig constraint
(3 x 5 views, 12 placements) and the dolly's feature tracks (2000 scene points, 15 views; plain squares on both
sides (a Huber scale of 1e9 px): scipy's loss acts on each residual, the tracks' Huber loss on each observation's two).

    python benchmarks/bench_least_squares.py [--data ../shared/data] [--repeats 3]
        -> results/least_squares.json
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import environment, write  # noqa: E402

#: scipy's evaluations at most (its default tolerances, 1e-8): at tolerances of 1e-12 it had not finished the two
#: board problems after 17 minutes (teleview: about 2 s for both)
MAX_NFEV = 100


def _catch(module, name: str, run):
    """The arguments of the first call of ``module.name`` while ``run()`` runs."""
    caught = []
    original = getattr(module, name)

    def spy(*args, **kwargs):
        if not caught:
            caught.append(args)
        return original(*args, **kwargs)

    setattr(module, name, spy)
    try:
        run()
    finally:
        setattr(module, name, original)
    return caught[0]


def _stereo(data: Path):
    from teleview.calibration import bundle
    from teleview.calibration.calibrate import calibrate_rig, views_from_detections
    from teleview.calibration.detect import detect_images
    from teleview.calibration.targets import Board

    folder = data / "calib" / "opencv_stereo"
    images = sorted(folder.glob("left*.jpg")) + sorted(folder.glob("right*.jpg"))
    det = detect_images(images, Board("chessboard", 9, 6, 0.030))
    views, sizes = views_from_detections(det.detections)
    return _catch(bundle, "_solve", lambda: calibrate_rig(views, sizes, model="pinhole4"))


def _dolly():
    from teleview.calibration import bundle
    from teleview.calibration.calibrate import calibrate_rig
    from teleview.calibration.simulate import DollyConfig, simulate_dolly

    data = simulate_dolly(DollyConfig())
    return _catch(
        bundle, "_solve", lambda: calibrate_rig(data.views(True), data.image_sizes(True), model="pinhole5")
    )


def _tracks():
    from teleview.calibration import track_bundle

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
    from test_calib_track_bundle import _dolly_tracks, _perturbed_start

    rng = np.random.default_rng(0)
    cfg, data, keys, cams, pts, tracks = _dolly_tracks(rng, noise_px=0.2, n_points=2000)
    start, pts0 = _perturbed_start(rng, cams, pts)
    a, b = keys.index((0, 0)), keys.index((0, 4))
    cam_of_view, pos_of_view = np.array([c for c, _ in keys]), np.array([p for _, p in keys])
    return _catch(
        track_bundle,
        "_solve",
        lambda: track_bundle.bundle_adjust_tracks(
            tracks,
            cam_of_view,
            pos_of_view,
            start,
            pts0,
            rig=True,
            known_distance=(a, b, 4 * cfg.dolly_step_m),
            model="pinhole5",
        ),
    )


def _scipy(fun, x0, rows, cols, size):
    from scipy.optimize import least_squares
    from scipy.sparse import csr_matrix

    n_res = int(rows.max()) + 1
    pattern = csr_matrix((np.ones(len(rows)), (rows, cols)), shape=(n_res, size))
    sol = least_squares(fun, x0, jac_sparsity=pattern, x_scale="jac", max_nfev=MAX_NFEV)
    return sol.x, float(sol.fun @ sol.fun), int(sol.nfev)


def _timed(call, repeats: int):
    times, out = [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = call()
        times.append(time.perf_counter() - t0)
    return statistics.median(times), out


def _board_case(name: str, args, repeats: int) -> dict:
    from teleview.calibration import bundle

    fun, x0, rows, cols, colours, size = args
    t_ours, (x, _, cost) = _timed(lambda: bundle._solve(fun, x0.copy(), rows, cols, colours, size), repeats)
    t_sp, (xs, cost_s, nfev) = _timed(lambda: _scipy(fun, x0.copy(), rows, cols, size), repeats)
    return _row(name, len(x0), int(rows.max()) + 1, t_ours, cost, t_sp, cost_s, nfev, x, xs)


def _tracks_case(args, repeats: int) -> dict:
    from teleview.calibration import track_bundle

    reprojection, distance, x0, rows, cols, colours, size, n_cam, _loss = args

    def ours():
        x = track_bundle._solve(reprojection, distance, x0.copy(), rows, cols, colours, size, n_cam, 1e9)
        r = reprojection(x)
        return x, float(r @ r + distance(x) ** 2)

    def both(x):
        return np.concatenate([reprojection(x), [distance(x)]])

    n = int(rows.max()) + 1
    t_ours, (x, cost) = _timed(ours, repeats)
    rows_s = np.concatenate([rows, np.full(n_cam, n)])
    cols_s = np.concatenate([cols, np.arange(n_cam)])
    t_sp, (xs, cost_s, nfev) = _timed(lambda: _scipy(both, x0.copy(), rows_s, cols_s, size), repeats)
    return _row("dolly feature tracks (Schur)", len(x0), n + 1, t_ours, cost, t_sp, cost_s, nfev, x, xs)


def _row(name, n_params, n_res, t_ours, cost, t_sp, cost_s, nfev, x, xs) -> dict:
    return {
        "problem": name,
        "parameters": n_params,
        "residuals": n_res,
        "teleview_s": round(t_ours, 3),
        "teleview_cost": cost,
        "scipy_s": round(t_sp, 3),
        "scipy_cost": cost_s,
        "scipy_evaluations": nfev,
        "scipy_over_teleview_time": round(t_sp / t_ours, 2),
        "cost_ratio_scipy_over_teleview": cost_s / cost,
        "max_parameter_difference": float(np.max(np.abs(x - xs))),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    default = Path(os.environ.get("TELEVIEW_DATA", Path(__file__).resolve().parents[2] / "shared" / "data"))
    ap.add_argument(
        "--data", type=Path, default=default, help="The real data folder (default $TELEVIEW_DATA)."
    )
    ap.add_argument("--repeats", type=int, default=3, help="Timed runs per solver; the median is kept.")
    args = ap.parse_args()
    rows = [
        _board_case("stereo chessboard set (real, 26 images)", _stereo(args.data), args.repeats),
        _board_case("simulated dolly, rig constraint", _dolly(), args.repeats),
        _tracks_case(_tracks(), args.repeats),
    ]
    for r in rows:
        print(
            f"{r['problem']:42s} {r['parameters']:6d} params: teleview {r['teleview_s']:7.3f} s, "
            f"scipy {r['scipy_s']:7.3f} s ({r['scipy_over_teleview_time']}x), "
            f"cost ratio {r['cost_ratio_scipy_over_teleview']:.6f}"
        )
    path = write(
        "least_squares",
        {
            "benchmark": "least_squares",
            "what": __doc__.split("\n\n")[0],
            "cases": rows,
            **environment(("scipy",)),
        },
    )
    print("wrote", path)


if __name__ == "__main__":
    main()
