"""The GPU path (teleview.depth.gpu, teleview.views.gpu) run with xp=numpy: the very array code CuPy would run.

Two oracles. (1) The CPU implementation (numba/OpenCV: ``depth.complete``, ``views.render``, ``views.fill_holes``,
``cv2.resize``): where the GPU path does the same arithmetic the agreement is exact or to float32 rounding (numba's
fastmath may fuse or reorder float32 operations: relative 1e-5 bounds); where it necessarily differs (exact
bilinear upsampling against OpenCV's fixed-point INTER_LINEAR; z-buffer ties between surfaces less than one
float32 step apart) the bound is one grey level or a share of pixels. (2) The ground truth the CPU tests use:
Middlebury motorcycle disparity and right image (scikit-image), KITTI held-out lidar points, the sim's exact
renders; the GPU path must meet the same quality pins as tests/test_depth_completion.py and tests/test_views.py.
"""

from __future__ import annotations

import sys
import types
from pathlib import Path

import cv2
import numpy as np
import pytest
from test_depth_completion import _kitti_frame  # the same KITTI projection oracle as the CPU test
from test_views import seen_by_some_camera, two_camera_scene  # the CPU test's scene and oracle

from teleview.depth import CompletionConfig, complete
from teleview.depth import gpu as dgpu
from teleview.geometry import CameraModel, as_transform, resize_to
from teleview.rig import CameraSpec, Rig
from teleview.views import RenderConfig, fill_holes, render
from teleview.views import gpu as vgpu

# Middlebury motorcycle at a quarter of full size (skimage.data.stereo_motorcycle docstring)
MB_F_PX, MB_BASELINE_M, MB_DOFFS_PX, MB_CX, MB_CY = 994.978, 0.193001, 31.086, 311.193, 254.877


def psnr(a, b, mask):
    err = (a.astype(np.float64) - b.astype(np.float64))[mask]
    return 10 * np.log10(255.0**2 / max(np.mean(err**2), 1e-12))


def rel_diff(a, b):
    return np.abs(a.astype(np.float64) - b) / np.maximum(np.abs(a.astype(np.float64)), 1e-6)


def assert_float32_agreement(cpu, gpu, what=""):
    """Same arithmetic, different float32 rounding: 99.99 % of the pixels within 1e-5 relative, every pixel within
    1e-3 (a colour distance on the edge of a colour-weight table bin may fall in the next bin; measured worst
    1.3e-4 on KITTI 000000, 29 of 453 000 pixels above 1e-5)."""
    r = rel_diff(cpu, gpu)
    assert np.quantile(r, 0.9999) < 1e-5 and r.max() < 1e-3, (
        what,
        float(np.quantile(r, 0.9999)),
        float(r.max()),
    )


# -- selection ---------------------------------------------------------------------------------------------------
@pytest.mark.skipif(Path("/dev/nvidiactl").exists(), reason="a CUDA device may be present on this machine")
def test_available_is_false_without_cuda_and_array_module_falls_back_to_numpy():
    # this machine has no NVIDIA device node; with or without CuPy installed there is no GPU path
    assert dgpu.available() is False
    assert dgpu.array_module() is np


def test_available_never_raises(monkeypatch):
    monkeypatch.setitem(sys.modules, "cupy", None)  # "import cupy" raises ImportError
    assert dgpu.available() is False

    class _NoDriver:
        def __getattr__(self, name):
            raise RuntimeError("cudaErrorInsufficientDriver: CUDA driver version is insufficient")

    broken = types.ModuleType("cupy")
    broken.cuda = _NoDriver()  # what CuPy does on a machine without a driver: the device query raises
    monkeypatch.setitem(sys.modules, "cupy", broken)
    assert dgpu.available() is False


def test_array_module_names_what_it_accepts():
    assert dgpu.array_module("numpy") is np and dgpu.array_module(np) is np
    with pytest.raises(ValueError, match="xp must be None, numpy, cupy"):
        dgpu.array_module("torch")


# -- depth completion ----------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def motorcycle():
    skd = pytest.importorskip("skimage.data")
    left, right, disp = skd.stereo_motorcycle()
    valid = np.isfinite(disp) & (disp > 0)
    depth = np.zeros(disp.shape, np.float32)
    depth[valid] = MB_F_PX * MB_BASELINE_M / (disp[valid] + MB_DOFFS_PX)
    sampled = np.zeros_like(valid)
    sampled[::6, ::2] = True  # the lidar-like pattern: every 6th row, every 2nd column
    sparse = np.where(sampled & valid, depth, 0).astype(np.float32)
    return left, right, disp, valid, depth, sampled, sparse


def _disparity(depth_m):
    return np.where(depth_m > 0, MB_F_PX * MB_BASELINE_M / np.maximum(depth_m, 1e-6) - MB_DOFFS_PX, 0)


def _mb_errors(out, disp, ev):
    err = _disparity(out)[ev] - disp[ev]
    return float(np.sqrt(np.mean(err**2))), float(np.mean(np.abs(err) > 1))


def test_completion_agrees_with_cpu_and_guided_beats_ipbasic_on_middlebury(motorcycle):
    left, _, disp, valid, _, sampled, sparse = motorcycle
    ev = valid & ~sampled
    cpu, gpu, metrics = {}, {}, {}
    for method in ("ipbasic", "guided"):
        cpu[method] = complete(sparse, left, method=method)
        gpu[method] = dgpu.complete(sparse, left, method=method, xp=np)
        assert gpu[method].dtype == np.float32 and gpu[method].shape == sparse.shape
        # same arithmetic: equal to float32 rounding (measured max relative 6e-6 guided, 7e-6 IP-Basic)
        assert_float32_agreement(cpu[method], gpu[method], method)
        metrics[method] = (_mb_errors(cpu[method], disp, ev), _mb_errors(gpu[method], disp, ev))
        assert abs(metrics[method][0][0] - metrics[method][1][0]) < 1e-3, method
    # guided: at least half the pixels bit-identical to the numba kernels (measured 75 %)
    assert np.mean(cpu["guided"] == gpu["guided"]) > 0.5
    # the quality pins of test_depth_completion.py, met by the GPU path itself (measured 1.91 px / 6.1 %,
    # IP-Basic 2.30 px)
    (g_rmse, g_bad), (i_rmse, _) = metrics["guided"][1], metrics["ipbasic"][1]
    assert g_rmse < i_rmse and g_rmse < 2.2 and g_bad < 0.07 and i_rmse < 3.0


@pytest.mark.parametrize(
    "config",
    [CompletionConfig(radius=1), CompletionConfig(inverse_depth=False), CompletionConfig(colour_sigma=20)],
)
def test_guided_options_agree_with_cpu(motorcycle, config):
    left, _, _, _, _, _, sparse = motorcycle
    ignore = np.zeros(sparse.shape, bool)
    ignore[120:260, 200:420] = True  # a region filled by distance only (an occluder's pixels)
    a = complete(sparse, left, config=config, ignore_colour=ignore)
    b = dgpu.complete(sparse, left, config=config, ignore_colour=ignore, xp=np)
    assert_float32_agreement(a, b, config)
    s = sparse > 0
    # samples kept (to the float32 round trip through inverse depth), the same values as on the CPU
    np.testing.assert_array_equal(b[s], a[s])
    assert rel_diff(sparse[s], b[s]).max() < 1e-6


@pytest.mark.data
@pytest.mark.parametrize("fid", ["000000", "000001"])
def test_guided_beats_ipbasic_on_kitti_held_out_points(data_dir, fid):
    img, depth = _kitti_frame(data_dir / "kitti" / "object", fid)
    vv, uu = np.nonzero(depth)
    hold = np.random.default_rng(0).random(vv.size) < 0.10  # the seed and share of test_depth_completion.py
    sparse = depth.copy()
    sparse[vv[hold], uu[hold]] = 0
    truth = depth[vv[hold], uu[hold]]
    rmse = {}
    for method in ("ipbasic", "guided"):
        a = complete(sparse, img, method=method)
        b = dgpu.complete(sparse, img, method=method, xp=np)
        assert_float32_agreement(a, b, method)
        rmse[method] = float(np.sqrt(np.mean((b[vv[hold], uu[hold]] - truth) ** 2)))
        assert rmse[method] == pytest.approx(
            float(np.sqrt(np.mean((a[vv[hold], uu[hold]] - truth) ** 2))), rel=1e-4
        )
    # measured (CPU and GPU path alike, to 7 digits): 000000 ipbasic 3.35 m, guided 3.16 m; 000001 1.15, 1.10 m
    assert rmse["guided"] < rmse["ipbasic"]


def test_completion_bad_input_as_on_the_cpu():
    img = np.zeros((20, 30, 3), np.uint8)
    cases = [
        (dict(sparse=np.zeros((20, 30), np.float32), image=img, method="nearest"), "method must be one of"),
        (
            dict(sparse=np.zeros((20, 30), np.float32), image=np.zeros((20, 31, 3), np.uint8)),
            r"\(H, W, 3\) uint8",
        ),
        (dict(sparse=np.zeros((20, 30), np.float32), image=None), "needs the RGB image"),
        (dict(sparse=np.zeros((20, 30, 1), np.float32), image=img), r"must be \(H, W\)"),
        (
            dict(sparse=np.zeros((20, 30), np.float32), image=img, ignore_colour=np.zeros((3, 3), bool)),
            "ignore_colour",
        ),
    ]
    for kwargs, message in cases:
        with pytest.raises(ValueError, match=message) as cpu_err:
            complete(**kwargs)
        with pytest.raises(ValueError, match=message) as gpu_err:
            dgpu.complete(**kwargs, xp=np)
        assert str(gpu_err.value) == str(cpu_err.value)
    for method in ("guided", "ipbasic"):  # no sample: all unknown, no exception
        out = dgpu.complete(np.zeros((20, 30), np.float32), img, method=method, xp=np)
        assert out.shape == (20, 30) and out.dtype == np.float32 and not out.any()


def test_non_finite_and_negative_samples_count_as_unknown(motorcycle):
    left, _, _, _, _, _, sparse = motorcycle
    bad = sparse.copy()
    bad[0, :60] = np.nan
    bad[6, :60] = np.inf
    bad[12, :60] = -3.0
    clean = np.where(np.isfinite(bad) & (bad > 0), bad, 0).astype(np.float32)
    for method in ("guided", "ipbasic"):
        out = dgpu.complete(bad, left, method=method, xp=np, to_host=False)  # numpy stays numpy
        assert isinstance(out, np.ndarray) and np.isfinite(out).all()
        np.testing.assert_array_equal(out, dgpu.complete(clean, left, method=method, xp=np))


# -- novel views -----------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def motorcycle_rig(motorcycle):
    left, right, disp, valid, depth, _, _ = motorcycle
    h, w = disp.shape
    cam_l = CameraModel("left", w, h, [[MB_F_PX, 0, MB_CX], [0, MB_F_PX, MB_CY], [0, 0, 1]])
    cam_r = CameraModel(
        "right",
        w,
        h,
        [[MB_F_PX, 0, MB_CX + MB_DOFFS_PX], [0, MB_F_PX, MB_CY], [0, 0, 1]],
        world_from_camera=as_transform(None, [MB_BASELINE_M, 0, 0]),
    )
    rig = Rig("middlebury", {"left": CameraSpec(cam_l)})
    return rig, cam_l, cam_r, left, right, complete(depth, left)


def _same_render(a, b):
    assert np.array_equal(a.covered, b.covered) and np.array_equal(a.depth, b.depth)
    assert a.n_holes == b.n_holes and a.n_cameras == b.n_cameras
    assert b.image.dtype == np.uint8 and b.depth.dtype == np.float32


def test_motorcycle_left_warped_to_the_right_camera_as_on_the_cpu(motorcycle_rig):
    rig, cam_l, cam_r, left, right, dense = motorcycle_rig
    a = render(rig, {"left": left}, {"left": dense}, cam_r)
    b = vgpu.render(rig, {"left": left}, {"left": dense}, cam_r, xp=np)
    _same_render(a, b)
    np.testing.assert_array_equal(b.image, a.image)  # measured: identical, pixel for pixel
    everything = np.ones(right.shape[:2], bool)
    # the pins of test_views.py (measured 27.0 dB covered, 23.4 dB all, unwarped 12.6 dB)
    assert psnr(b.image, right, b.covered) > 25.0 and psnr(b.image, right, everything) > 21.0
    assert psnr(b.image, right, everything) > psnr(left, right, everything) + 8
    same = vgpu.render(rig, {"left": left}, {"left": dense}, cam_l, xp=np)
    assert same.covered.mean() > 0.999 and psnr(same.image, left, same.covered) > 45


@pytest.mark.parametrize("width", [740, 741])
def test_a_view_mostly_of_holes_is_filled_as_on_the_cpu(motorcycle_rig, width):
    # far from the camera most of the view is holes: both paths fill it at half resolution
    rig, _, cam_r, left, _, dense = motorcycle_rig
    far = CameraModel("far", width, 500, cam_r.K, world_from_camera=as_transform(None, [1.5, -0.3, -1.0]))
    a = render(rig, {"left": left}, {"left": dense}, far)
    b = vgpu.render(rig, {"left": left}, {"left": dense}, far, xp=np)
    _same_render(a, b)
    assert a.n_holes > 0.7 * far.width * far.height
    diff = np.abs(a.image.astype(int) - b.image).max(axis=2)
    # covered pixels: identical but where two surfaces lie within one float32 step (measured 1 pixel)
    assert np.mean(diff[a.covered] == 0) > 0.999
    if width % 2 == 0:
        # holes: the half-resolution fill is identical, the upsampling differs from OpenCV's fixed point by
        # at most one level (but next to a covered pixel that differs)
        assert np.mean(diff[~a.covered] <= 1) > 0.999
    assert psnr(a.image, b.image, np.ones(diff.shape, bool)) > 50  # measured 63 dB (740), 60 dB (741)


def test_the_nearer_surface_wins_and_cameras_blend():
    rig, images, depths, virtual = two_camera_scene()
    res = vgpu.render(rig, images, depths, virtual, RenderConfig(fill_holes=False), xp=np)
    centre = res.image[25:35, 35:45]
    assert (centre[..., 0] > 150).all() and (centre[..., 2] < 50).all()  # the near square, not the wall
    assert np.allclose(res.depth[25:35, 35:45], 2.0, rtol=1e-3)
    assert (res.image[5, 5] == (0, 0, 200)).all() and res.depth[5, 5] == pytest.approx(10.0, rel=1e-3)
    _same_render(render(rig, images, depths, virtual, RenderConfig(fill_holes=False)), res)


def test_magnified_splats_and_skip_masks_as_on_the_cpu():
    # a virtual camera at twice the resolution, moved towards the scene: splats of half-size 1-2 (equal depths
    # tie: the first source pixel wins on both paths); camera b's left half skipped
    rig, images, depths, virtual = two_camera_scene()
    big = virtual.scaled(2.0).with_pose(as_transform(None, [0.05, 0.02, 0.8]))
    skip = {"b": np.zeros((60, 80), bool)}
    skip["b"][:, :40] = True
    a = render(rig, images, depths, big, skip=skip)
    b = vgpu.render(rig, images, depths, big, skip=skip, xp=np)
    _same_render(a, b)
    np.testing.assert_array_equal(b.image, a.image)


def test_render_without_inputs_is_black_and_uncovered():
    cam = CameraModel("v", 40, 30, [[30.0, 0, 19.5], [0, 30.0, 14.5], [0, 0, 1]])
    rig = Rig("r", {"a": CameraSpec(CameraModel("a", 40, 30, cam.K))})
    res = vgpu.render(rig, {}, {}, cam, xp=np)
    assert not res.covered.any() and not res.image.any() and res.n_cameras == 0 and res.n_holes == 40 * 30
    res = vgpu.render(rig, {"a": np.zeros((30, 40, 3), np.uint8)}, {}, cam, xp=np)  # a frame without a depth
    assert res.n_cameras == 0


def test_fill_holes_is_the_cpu_fill(rng):
    img = rng.integers(0, 256, (37, 53, 3), dtype=np.uint8)  # odd sizes: the pyramid's edge cells
    known = rng.random((37, 53)) < 0.3
    depth = rng.uniform(1, 20, (37, 53)).astype(np.float32)
    for d in (depth, None):
        np.testing.assert_array_equal(vgpu.fill_holes(img, known, d, xp=np), fill_holes(img, known, d))


def test_half_resolution_resampling_is_opencvs(rng):
    for h, w in ((36, 64), (37, 53)):
        img = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
        covered = rng.random((h, w)) < 0.8
        depth = rng.uniform(1, 20, (h, w)).astype(np.float32)
        hs, ws = (h + 1) // 2, (w + 1) // 2
        small, known, depth_s = vgpu._half(np, img, covered, depth)
        area = cv2.resize(img, (ws, hs), interpolation=cv2.INTER_AREA)
        assert np.abs(small.astype(int) - area).max() <= (0 if h % 2 == 0 else 1)
        cov = cv2.resize(covered.astype(np.float32), (ws, hs), interpolation=cv2.INTER_AREA) > 0.99
        np.testing.assert_array_equal(known, cov)
        np.testing.assert_array_equal(depth_s, cv2.resize(depth, (ws, hs), interpolation=cv2.INTER_NEAREST))
        up = cv2.resize(area, (w, h), interpolation=cv2.INTER_LINEAR)
        assert np.abs(vgpu._up2(np, area, h, w).astype(int) - up).max() <= 1


# -- the sim, through the pipeline's own inputs --------------------------------------------------------------------
SIM_W, SIM_H = 640, 360


@pytest.fixture(scope="module")
def sim_run():
    sim = pytest.importorskip("teleview.sim")
    from teleview.views import PipelineConfig, ViewPipeline

    drift = sim.MineDrift(sim.SimConfig(seed=0).with_camera_size(SIM_W, SIM_H))
    pipe = ViewPipeline(drift.rig, PipelineConfig())
    res = frames = None
    for seq in range(0, 8, 2):
        frames = {n: drift.camera_frame(n, seq) for n in drift.rig.cameras}
        res = pipe.process(frames, drift.lidar_scan(seq * 10 // 25))
    return drift, pipe, frames, res


def test_sim_depths_and_novel_views_as_on_the_cpu(sim_run):
    drift, pipe, frames, res = sim_run
    work = pipe.products  # the pipeline's per-scan inputs (sparse depth, occluder masks at depth resolution)
    cam_a = pipe.camera_a
    srcs = {}
    for name, dense in res.depths.items():
        dcam = pipe.depth_camera(name)
        small = resize_to(frames[name].image, dcam.height, dcam.width)
        ignore = work.masks_small.get(name) if name == cam_a else None
        b = dgpu.complete(work.sparse[name], small, ignore_colour=ignore, xp=np)
        assert_float32_agreement(dense, b, name)  # the pipeline's own completion, to float32 rounding
        srcs[name] = small
    dcam = pipe.depth_camera(cam_a)
    srcs[cam_a] = resize_to(res.augmented, dcam.height, dcam.width)  # the occluder refilled in A
    skip = {n: m for n, m in work.masks_small.items() if n != cam_a}
    for vname, vcam in pipe.novel_cameras.items():
        a = render(pipe.rig, srcs, res.depths, vcam, pipe.config.render, skip)
        np.testing.assert_array_equal(a.image, res.novel[vname])  # these are the pipeline's inputs
        b = vgpu.render(pipe.rig, srcs, res.depths, vcam, pipe.config.render, skip, xp=np)
        _same_render(a, b)
        diff = np.abs(a.image.astype(int) - b.image).max(axis=2)
        assert np.mean(diff[a.covered] == 0) > 0.999, vname
        # holes: within one grey level (upsampling), but around a covered pixel that differs (a z-buffer tie;
        # measured 1 in "behind", none in "between") the fill differs too (measured up to 4 levels, 19 pixels)
        assert np.mean(diff[~a.covered] <= 1) > 0.999, vname
        assert psnr(a.image, b.image, np.ones(diff.shape, bool)) > 50, vname
    # the PSNR pin of test_views.py over the pixels some camera sees (measured 35.8 dB at 1280x720)
    cam = pipe.novel_cameras["between"]
    img, depth = drift.render(cam, frames[cam_a].capture_ns, with_occluder=False)
    seen = seen_by_some_camera(drift, cam, depth, frames)
    assert seen.mean() > 0.5
    b = vgpu.render(pipe.rig, srcs, res.depths, cam, pipe.config.render, skip, xp=np)
    assert psnr(b.image, img, seen) >= 28


# -- the opt-in fused CUDA kernels (depth.gpu.FUSED_KERNELS) -------------------------------------------------------
def _kernel_sources():
    from teleview.depth import _cuda

    return _cuda, _cuda.COMPLETION_SOURCE + vgpu.SPLAT_SOURCE


def test_cuda_kernels_compile_with_nvrtc():
    """Where CuPy and NVRTC are installed (not in the project's default install), the kernels compile for sm_90."""
    pytest.importorskip("cupy")
    compiler = pytest.importorskip("cupy.cuda.compiler")
    _cuda, source = _kernel_sources()
    try:
        prog = compiler._NVRTCProgram(
            _cuda.CUDA_PRELUDE + source, "kern.cu", (), (), name_expressions=None, method="ptx"
        )
        ptx, _ = prog.compile(("--fmad=false", "-arch=compute_90"))
    except (OSError, RuntimeError, ImportError) as exc:  # NVRTC library not found: nothing to compile with
        if type(exc).__name__ == "CompileException":
            raise
        pytest.skip(f"NVRTC not available: {exc}")
    text = ptx.decode() if isinstance(ptx, bytes) else ptx
    for name in ("tv_push_u8", "tv_push_f32", "tv_pull_u8", "tv_pull_f32", "tv_splat"):
        assert f".entry {name}(" in text


@pytest.fixture(scope="module")
def host_kernels(tmp_path_factory):
    """The CUDA sources compiled for this CPU (CUDA builtins shimmed, no fused multiply-add), as a launcher."""
    import ctypes
    import shutil
    import subprocess

    cxx = shutil.which("g++") or shutil.which("c++")
    if cxx is None:
        pytest.skip("no C++ compiler to build the kernels for the host")
    _cuda, source = _kernel_sources()
    folder = tmp_path_factory.mktemp("kernels")
    (folder / "k.cpp").write_text(_cuda.HOST_PRELUDE + source)
    subprocess.run(
        [
            cxx,
            "-O1",
            "-ffp-contract=off",
            "-shared",
            "-fPIC",
            "-o",
            str(folder / "k.so"),
            str(folder / "k.cpp"),
        ],
        check=True,
        capture_output=True,
    )
    lib = ctypes.CDLL(str(folder / "k.so"))

    def launch(src, name, n, args):
        conv = []
        for a in args:
            if isinstance(a, np.ndarray):
                assert a.flags.c_contiguous, name
                conv.append(ctypes.c_void_p(a.ctypes.data))
            elif isinstance(a, np.int32):
                conv.append(ctypes.c_int(int(a)))
            elif isinstance(a, np.float32):
                conv.append(ctypes.c_float(float(a)))
            elif isinstance(a, np.float64):
                conv.append(ctypes.c_double(float(a)))
            else:
                raise TypeError(f"{name}: untyped kernel argument {a!r}")
        getattr(lib, name)(*conv)

    return launch


def test_fused_kernels_on_the_host_give_the_array_results(
    monkeypatch, host_kernels, motorcycle, motorcycle_rig
):
    """The fused path's plumbing (shapes, argument order and types) and kernel arithmetic, run on the CPU: the
    CuPy launch is replaced by a call of the host build. Only the launch on a device is left untested."""
    from teleview.depth import _cuda

    left, _, _, _, _, _, sparse = motorcycle
    rig, _, cam_r, _, _, dense = motorcycle_rig
    array_depth = dgpu.complete(sparse, left, xp=np)
    ignore = np.zeros(sparse.shape, bool)
    ignore[120:260, 200:420] = True
    array_ignored = dgpu.complete(sparse, left, ignore_colour=ignore, xp=np)
    big = cam_r.scaled(1.5)  # splats of half-size 1
    array_views = [vgpu.render(rig, {"left": left}, {"left": dense}, c, xp=np) for c in (cam_r, big)]
    monkeypatch.setattr(_cuda, "launch", host_kernels)
    monkeypatch.setattr(dgpu, "_fused", lambda xp: True)
    np.testing.assert_array_equal(dgpu.complete(sparse, left, xp=np), array_depth)
    np.testing.assert_array_equal(dgpu.complete(sparse, left, ignore_colour=ignore, xp=np), array_ignored)
    for cam, ref in zip((cam_r, big), array_views, strict=True):
        res = vgpu.render(rig, {"left": left}, {"left": dense}, cam, xp=np)
        _same_render(ref, res)
        np.testing.assert_array_equal(res.image, ref.image)
