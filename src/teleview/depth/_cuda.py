"""Fused CUDA kernels for the GPU path (opt-in: ``teleview.depth.gpu.FUSED_KERNELS``), and their loader.

The array code of :mod:`teleview.depth.gpu` runs dozens of small CuPy operations per pyramid level (each a kernel
launch); these kernels do one level's push or pull in one launch, with the arithmetic of the numba kernels in
:mod:`teleview.depth.completion` (compiled with ``--fmad=false``: no fused multiply-adds, like NumPy).

**Not run on a GPU in this project yet.** The sources are compiled by NVRTC in the tests where CuPy and NVRTC are
installed, and compiled for the host with a C++ compiler (CUDA builtins replaced by :data:`HOST_PRELUDE`) and
checked against the array code; the launch itself (grid, CuPy arguments) is untested.

Every kernel body is a grid-stride ``TV_FOR_EACH(i, n)`` loop, so the host build runs all ``i`` in one call.
"""

from __future__ import annotations

__all__ = ["CUDA_PRELUDE", "HOST_PRELUDE", "COMPLETION_SOURCE", "module", "launch"]

CUDA_PRELUDE = r"""
#define TV_FOR_EACH(i, n) \
    for (long long i = (long long)blockDim.x * blockIdx.x + threadIdx.x; i < (long long)(n); \
         i += (long long)blockDim.x * gridDim.x)
"""

HOST_PRELUDE = r"""
#include <algorithm>
#include <cmath>
#include <cstring>
#define __global__
#define __device__
#define TV_FOR_EACH(i, n) for (long long i = 0; i < (long long)(n); ++i)
using std::floor;
using std::max;
using std::min;
static inline unsigned int __float_as_uint(float f) { unsigned int u; std::memcpy(&u, &f, 4); return u; }
static inline unsigned long long atomicMin(unsigned long long* a, unsigned long long v) {
    unsigned long long o = *a; if (v < o) *a = v; return o; }
static inline int atomicAdd(int* a, int v) { int o = *a; *a += v; return o; }
"""

COMPLETION_SOURCE = r"""

// completion._push_all: one coarse cell per i; products in float, sums in double, in the numba loop's order
template <typename C, typename G>
__device__ void tv_push(const float* val, const float* wgt, const C* col, const G* guide,
                        const unsigned char* ign, int h, int w, int h2, int w2,
                        float* v2, float* w2a, float* c2, float* g2, unsigned char* i2) {
    TV_FOR_EACH(i, (long long)h2 * w2) {
        int r = (int)(i / w2), c = (int)(i - (long long)r * w2);
        double sw = 0.0, sv = 0.0, s0 = 0.0, s1 = 0.0, s2 = 0.0, m0 = 0.0, m1 = 0.0, m2 = 0.0;
        int n = 0;
        unsigned char ig = 0;
        for (int dr = 0; dr < 2; ++dr) {
            int rr = 2 * r + dr;
            if (rr >= h) continue;
            for (int dc = 0; dc < 2; ++dc) {
                int cc = 2 * c + dc;
                if (cc >= w) continue;
                long long k = (long long)rr * w + cc;
                n += 1;
                m0 += (double)guide[3 * k];
                m1 += (double)guide[3 * k + 1];
                m2 += (double)guide[3 * k + 2];
                if (ign[k]) ig = 1;
                float ww = wgt[k];
                if (ww > 0.0f) {
                    sw += (double)ww;
                    sv += (double)(ww * val[k]);
                    s0 += (double)(ww * (float)col[3 * k]);
                    s1 += (double)(ww * (float)col[3 * k + 1]);
                    s2 += (double)(ww * (float)col[3 * k + 2]);
                }
            }
        }
        g2[3 * i] = (float)(m0 / n);
        g2[3 * i + 1] = (float)(m1 / n);
        g2[3 * i + 2] = (float)(m2 / n);
        i2[i] = ig;
        if (sw > 0.0) {
            w2a[i] = (float)sw;
            v2[i] = (float)(sv / sw);
            c2[3 * i] = (float)(s0 / sw);
            c2[3 * i + 1] = (float)(s1 / sw);
            c2[3 * i + 2] = (float)(s2 / sw);
        } else {
            w2a[i] = 0.0f;
            v2[i] = 0.0f;
            c2[3 * i] = 0.0f;
            c2[3 * i + 1] = 0.0f;
            c2[3 * i + 2] = 0.0f;
        }
    }
}

// completion._pull_bilinear: one fine pixel per i, float32 weights, colour weight (1 / (1 + d^2 / sigma^2))^2
template <typename G>
__device__ void tv_pull(const float* val, const float* wgt, const G* guide, const unsigned char* ign,
                        const float* cval, const unsigned char* cok, const float* ccol,
                        int h, int w, int hc, int wc, float inv_s2, float* out, unsigned char* ok) {
    TV_FOR_EACH(i, (long long)h * w) {
        if (wgt[i] > 0.0f) {
            out[i] = val[i];
            ok[i] = 1;
            continue;
        }
        int r = (int)(i / w), c = (int)(i - (long long)r * w);
        double yr = (r + 0.5) * 0.5 - 0.5;
        int r0 = (int)floor(yr);
        float fy = (float)(yr - r0);
        double xc = (c + 0.5) * 0.5 - 0.5;
        int c0 = (int)floor(xc);
        float fx = (float)(xc - c0);
        float g0 = (float)guide[3 * i], g1 = (float)guide[3 * i + 1], g2 = (float)guide[3 * i + 2];
        bool ignore = ign[i] != 0;
        float sw = 0.0f, sv = 0.0f;
        for (int dr = 0; dr < 2; ++dr) {
            int rr = r0 + dr;
            if (rr < 0 || rr >= hc) continue;
            float wy = dr == 1 ? fy : 1.0f - fy;
            for (int dc = 0; dc < 2; ++dc) {
                int cc = c0 + dc;
                if (cc < 0 || cc >= wc) continue;
                long long k = (long long)rr * wc + cc;
                if (cok[k] == 0) continue;
                float wx = dc == 1 ? fx : 1.0f - fx;
                float ws = wx * wy + 0.05f;
                float ww;
                if (ignore) {
                    ww = ws;
                } else {
                    float e0 = ccol[3 * k] - g0, e1 = ccol[3 * k + 1] - g1, e2 = ccol[3 * k + 2] - g2;
                    float wcol = 1.0f / (1.0f + (e0 * e0 + e1 * e1 + e2 * e2) * inv_s2);
                    ww = ws * wcol * wcol + 1e-12f;
                }
                sw += ww;
                sv += ww * cval[k];
            }
        }
        if (sw > 0.0f) {
            out[i] = sv / sw;
            ok[i] = 1;
        } else {
            out[i] = 0.0f;
            ok[i] = 0;
        }
    }
}

extern "C" __global__ void tv_push_u8(const float* val, const float* wgt, const unsigned char* col,
                                      const unsigned char* guide, const unsigned char* ign, int h, int w,
                                      int h2, int w2, float* v2, float* w2a, float* c2, float* g2,
                                      unsigned char* i2) {
    tv_push<unsigned char, unsigned char>(val, wgt, col, guide, ign, h, w, h2, w2, v2, w2a, c2, g2, i2);
}
extern "C" __global__ void tv_push_f32(const float* val, const float* wgt, const float* col,
                                       const float* guide, const unsigned char* ign, int h, int w,
                                       int h2, int w2, float* v2, float* w2a, float* c2, float* g2,
                                       unsigned char* i2) {
    tv_push<float, float>(val, wgt, col, guide, ign, h, w, h2, w2, v2, w2a, c2, g2, i2);
}
extern "C" __global__ void tv_pull_u8(const float* val, const float* wgt, const unsigned char* guide,
                                      const unsigned char* ign, const float* cval, const unsigned char* cok,
                                      const float* ccol, int h, int w, int hc, int wc,
                                      float inv_s2, float* out, unsigned char* ok) {
    tv_pull<unsigned char>(val, wgt, guide, ign, cval, cok, ccol, h, w, hc, wc, inv_s2, out, ok);
}
extern "C" __global__ void tv_pull_f32(const float* val, const float* wgt, const float* guide,
                                       const unsigned char* ign, const float* cval, const unsigned char* cok,
                                       const float* ccol, int h, int w, int hc, int wc,
                                       float inv_s2, float* out, unsigned char* ok) {
    tv_pull<float>(val, wgt, guide, ign, cval, cok, ccol, h, w, hc, wc, inv_s2, out, ok);
}
"""

_MODULES: dict[str, object] = {}
_BLOCK = 256


def module(source: str):
    """The ``cupy.RawModule`` of ``source`` (with :data:`CUDA_PRELUDE`), compiled once, no fused multiply-add."""
    mod = _MODULES.get(source)
    if mod is None:
        import cupy

        mod = _MODULES[source] = cupy.RawModule(code=CUDA_PRELUDE + source, options=("--fmad=false",))
    return mod


def launch(source: str, name: str, n: int, args: tuple) -> None:
    """Run kernel ``name`` of ``source`` over ``n`` items (grid-stride loop). ``args`` typed as the kernel takes
    them: device arrays, ``np.int32``, ``np.float32``, ``np.float64``."""
    kernel = module(source).get_function(name)
    grid = max(1, min((n + _BLOCK - 1) // _BLOCK, 65535))
    kernel((grid,), (_BLOCK,), args)
