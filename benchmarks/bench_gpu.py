"""The GPU path against the CPU path, stage by stage, on the sim at 1920x1080 (issue 3: at most 3 ms per frame).

    .venv/bin/pip install -e ".[gpu]"               # CuPy for CUDA 12 (on the GPU machine)
    .venv/bin/python benchmarks/bench_gpu.py [--width 1920 --height 1080 --frames 20 --warmup 3]
        [--depth-scale 0.5 --novel-scale 0.5] [--out NAME]

Per frame, the CPU ``ViewPipeline`` runs every stage (its ``stage_ms``); right after it, on the very inputs the
pipeline used (its sparse depths, occluder masks, frames, dense depths), the GPU path runs the stages it has:
``depth.gpu.complete`` per camera and ``views.gpu.render`` per novel view, each between two
``cupy.cuda.Stream.null.synchronize()`` calls, host-to-device and back included (the pipeline holds host arrays),
and once more with the inputs already on the device and the result left there (``device_only``). The CPU and GPU
numbers of a frame are measured side by side in the same run; medians over ``--frames`` frames after ``--warmup``
frames (CuPy compiles its kernels on first use; the pipeline warms numba up when built). The pipeline total with
the GPU stages is the CPU total less the CPU completion and novel views plus the GPU ones (the other stages:
filter, projection, pierce-through, ground, occluder, stay on the CPU). Where ``PipelineConfig`` has a ``backend``
field, the whole pipeline is also run with ``backend=--backend`` (default "gpu").

Each GPU result is compared with the CPU one (completion: relative difference; novel views: PSNR), so a run on a
GPU also checks CuPy's arithmetic against numba's. On a GPU the same stages run a second time with the opt-in
fused kernels (``depth.gpu.FUSED_KERNELS``: one kernel per pyramid level and per splat), timed and checked the same
way (``gpu_fused_kernels``; an error there is recorded in ``fused_kernels_error`` and the run goes on).

Writes benchmarks/results/gpu.json with commit, machine, GPU, versions and load average. Without a CUDA device
the GPU path's array code runs with NumPy on the CPU: a correctness run, not a GPU timing; it then writes
benchmarks/results/gpu_cpu_fallback.json and says so in the JSON.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))


def _args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--width", type=int, default=1920)
    p.add_argument("--height", type=int, default=1080)
    p.add_argument("--frames", type=int, default=20, help="frames timed (after the warm-up)")
    p.add_argument("--warmup", type=int, default=3, help="frames run first and not timed")
    p.add_argument("--depth-scale", type=float, default=0.5, help="PipelineConfig.depth_scale")
    p.add_argument("--novel-scale", type=float, default=0.5, help="PipelineConfig.novel_scale")
    p.add_argument("--backend", default="gpu", help="PipelineConfig.backend value for the GPU path, if wired")
    p.add_argument("--out", default=None, help="result name (default gpu, or gpu_cpu_fallback without CUDA)")
    return p.parse_args(argv)


def main(argv=None) -> None:
    args = _args(argv)
    import dataclasses

    import numpy as np
    from common import environment, write
    from rich.progress import track

    from teleview.depth import gpu as dgpu
    from teleview.evaluation.views import sim_stream
    from teleview.geometry import resize_to
    from teleview.sim import MineDrift, SimConfig
    from teleview.views import PipelineConfig, ViewPipeline, tune_allocator
    from teleview.views import gpu as vgpu

    on_gpu = dgpu.available()
    xp = dgpu.array_module()
    if on_gpu:
        import cupy

        def sync():
            cupy.cuda.Stream.null.synchronize()
            cupy.cuda.runtime.deviceSynchronize()
    else:

        def sync():
            pass

    def timed(fn, *a, **k):
        sync()
        t0 = time.perf_counter()
        out = fn(*a, **k)
        sync()
        return out, (time.perf_counter() - t0) * 1e3

    tune_allocator()
    load_before = os.getloadavg()
    drift = MineDrift(SimConfig(seed=0).with_camera_size(args.width, args.height))
    inputs = sim_stream(drift, args.warmup + args.frames, lambda r: track(r, description="sim frames"))
    cfg = PipelineConfig(depth_scale=args.depth_scale, novel_scale=args.novel_scale)
    pipe = ViewPipeline(drift.rig, cfg)
    cam_a = pipe.camera_a

    def gpu_stages(frames, res, work, tag):
        """Times (host arrays in and out; inputs on the device, result left there) and agreement with the CPU
        of the GPU completion per camera and novel view per virtual camera, on the pipeline's inputs."""
        t = {"complete": 0.0, "novel": 0.0, "complete_device_only": 0.0, "novel_device_only": 0.0}
        agree = {}
        srcs = {}
        for name, dense_cpu in res.depths.items():
            dcam = pipe.depth_camera(name)
            small = resize_to(frames[name].image, dcam.height, dcam.width)  # as the pipeline does (host)
            ignore = work.masks_small.get(name) if name == cam_a else None
            sparse = work.sparse[name]
            dense, ms = timed(dgpu.complete, sparse, small, ignore_colour=ignore)
            t["complete"] += ms
            dev = [xp.asarray(a) for a in (sparse, small)] + [None if ignore is None else xp.asarray(ignore)]
            _, ms = timed(dgpu.complete, dev[0], dev[1], ignore_colour=dev[2], to_host=False)
            t["complete_device_only"] += ms
            r = np.abs(dense.astype(np.float64) - dense_cpu) / np.maximum(dense_cpu, 1e-6)
            agree[f"{tag}complete_{name}_max_rel"] = float(r.max())
            agree[f"{tag}complete_{name}_p9999_rel"] = float(np.quantile(r, 0.9999))
            srcs[name] = small
        dcam = pipe.depth_camera(cam_a)
        if res.augmented is not None:
            srcs[cam_a] = resize_to(res.augmented, dcam.height, dcam.width)
        skip = {n: m for n, m in work.masks_small.items() if n != cam_a}
        dev_srcs = {n: xp.asarray(a) for n, a in srcs.items()}
        dev_depths = {n: xp.asarray(a) for n, a in res.depths.items()}
        dev_skip = {n: xp.asarray(a) for n, a in skip.items()}
        for vname, vcam in pipe.novel_cameras.items():
            out, ms = timed(vgpu.render, pipe.rig, srcs, res.depths, vcam, cfg.render, skip)
            t["novel"] += ms
            _, ms = timed(
                vgpu.render, pipe.rig, dev_srcs, dev_depths, vcam, cfg.render, dev_skip, to_host=False
            )
            t["novel_device_only"] += ms
            err = (out.image.astype(np.float64) - res.novel[vname]) ** 2
            agree[f"{tag}novel_{vname}_psnr_vs_cpu_db"] = float(
                10 * np.log10(255.0**2 / max(err.mean(), 1e-12))
            )
        return t, agree

    rows = []
    fused_error = None
    for i, (frames, scan) in enumerate(track(inputs, description="CPU pipeline + GPU stages")):
        res = pipe.process(frames, scan)
        work = pipe.products  # the per-scan inputs the pipeline just used (sparse depth, occluder masks)
        row = {"cpu": dict(res.stage_ms)}
        row["gpu"], row["agreement"] = gpu_stages(frames, res, work, "")
        if (
            on_gpu and fused_error is None
        ):  # the opt-in fused kernels, side by side (never run on a GPU before)
            dgpu.FUSED_KERNELS = True
            try:
                row["gpu_fused"], agree = gpu_stages(frames, res, work, "fused_")
                row["agreement"].update(agree)
            except Exception as exc:  # reported, not fatal: the array path's numbers stand
                fused_error = f"{type(exc).__name__}: {exc}"
            finally:
                dgpu.FUSED_KERNELS = False
        row["total_with_gpu_stages"] = (
            res.stage_ms["total"]
            - res.stage_ms["complete"]
            - res.stage_ms["novel"]
            + row["gpu"]["complete"]
            + row["gpu"]["novel"]
        )
        if i >= args.warmup:
            rows.append(row)

    def med(get):
        return float(np.median([get(r) for r in rows]))

    stages = list(rows[0]["cpu"])
    result = {
        "what": "GPU path (depth.gpu.complete, views.gpu.render) vs CPU path per stage, same frames, same run",
        "xp": xp.__name__,
        "cuda_device_present": on_gpu,
        "note": (
            "GPU timings: CuPy on the CUDA device below"
            if on_gpu
            else "NO CUDA DEVICE: the GPU path's array code ran with NumPy on the CPU. This is a correctness and "
            "plumbing run, not a GPU timing; its 'gpu' numbers are NumPy numbers."
        ),
        "config": {
            "camera_px": [args.width, args.height],
            "depth_px": [pipe.depth_camera(cam_a).width, pipe.depth_camera(cam_a).height],
            "novel_px": {n: [c.width, c.height] for n, c in pipe.novel_cameras.items()},
            "cameras": len(drift.rig.cameras),
            "lidar": [pipe.lidar.beams, pipe.lidar.columns],
            "frames_timed": len(rows),
            "warmup_frames": args.warmup,
            "timing": "perf_counter between cupy.cuda.Stream.null.synchronize() + deviceSynchronize() calls",
        },
        "environment": environment(
            ("numpy", "numba", "opencv-contrib-python-headless", "scipy", "cupy-cuda12x")
        ),
        "loadavg_1min_before_after": [load_before[0], os.getloadavg()[0]],
        "median_ms": {
            "cpu": {k: med(lambda r, k=k: r["cpu"][k]) for k in stages},
            "gpu": {k: med(lambda r, k=k: r["gpu"][k]) for k in rows[0]["gpu"]},
            "gpu_fused_kernels": (
                {k: med(lambda r, k=k: r["gpu_fused"][k]) for k in rows[0]["gpu"]}
                if all("gpu_fused" in r for r in rows)
                else None
            ),
            "pipeline_total_cpu": med(lambda r: r["cpu"]["total"]),
            "pipeline_total_with_gpu_stages": med(lambda r: r["total_with_gpu_stages"]),
        },
        "mean_ms": {
            "cpu": {k: float(np.mean([r["cpu"][k] for r in rows])) for k in stages},
            "gpu": {k: float(np.mean([r["gpu"][k] for r in rows])) for k in ("complete", "novel")},
            "pipeline_total_with_gpu_stages": float(np.mean([r["total_with_gpu_stages"] for r in rows])),
        },
        "speedup_cpu_over_gpu": {
            k: med(lambda r, k=k: r["cpu"][k]) / max(med(lambda r, k=k: r["gpu"][k]), 1e-9)
            for k in ("complete", "novel")
        },
        "fused_kernels_error": fused_error,
        "agreement_worst": {
            k: (min if k.endswith("_db") else max)(r["agreement"][k] for r in rows if k in r["agreement"])
            for k in rows[-1]["agreement"]
        },
        "targets": {"issue_gpu_ms_per_frame_1920x1080": 3.0, "thesis_gpu_ms": 50.0, "thesis_depth_ms": 37.0},
    }
    if on_gpu:
        import cupy

        props = cupy.cuda.runtime.getDeviceProperties(0)
        name = props["name"]
        result["gpu_device"] = {
            "name": name.decode() if isinstance(name, bytes) else str(name),
            "memory_gib": props["totalGlobalMem"] / 2**30,
            "cuda_runtime": cupy.cuda.runtime.runtimeGetVersion(),
            "cuda_driver": cupy.cuda.runtime.driverGetVersion(),
            "cupy": cupy.__version__,
        }
    if "backend" in {f.name for f in dataclasses.fields(PipelineConfig)}:
        try:
            gp = ViewPipeline(drift.rig, dataclasses.replace(cfg, backend=args.backend))
            whole = [gp.process(fr, sc).stage_ms for fr, sc in inputs]
            result["pipeline_backend"] = {
                "backend": args.backend,
                "median_ms": {k: float(np.median([w[k] for w in whole[args.warmup :]])) for k in whole[0]},
            }
        except Exception as exc:  # reported, not fatal: the per-stage numbers above stand
            result["pipeline_backend"] = {"backend": args.backend, "error": f"{type(exc).__name__}: {exc}"}
    name = args.out or ("gpu" if on_gpu else "gpu_cpu_fallback")
    path = write(name, result)
    m = result["median_ms"]
    print(f"{xp.__name__} ({'CUDA' if on_gpu else 'no CUDA: NumPy fallback'}) at {args.width}x{args.height}:")
    print(f"  complete  CPU {m['cpu']['complete']:.1f} ms  GPU path {m['gpu']['complete']:.1f} ms")
    print(f"  novel     CPU {m['cpu']['novel']:.1f} ms  GPU path {m['gpu']['novel']:.1f} ms")
    print(
        f"  total     CPU {m['pipeline_total_cpu']:.1f} ms  with GPU stages {m['pipeline_total_with_gpu_stages']:.1f} ms"
    )
    print(f"  wrote {path}")


if __name__ == "__main__":
    main()
