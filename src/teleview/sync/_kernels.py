"""numba kernels behind :mod:`teleview.sync.pair`: the per-pair rule, the epipolar-band exact sum, the
all-pairs loop (a speed baseline) and the rejection sampler. Frames and units as in ``pair.py``.

The per-pair rule (``_pair``) is the one of :mod:`teleview.sync.uncertainty`, written with the scalar
triple product: with ``w = o_B - o_A`` and ``N_a = w × a``, the closest distance is
``|m| = |b·N_a| / |a×b|``, so ``|m| < s  <=>  (b·N_a)² < s²·|a×b|²`` and ``Δd = 2·sqrt(s²|a×b|² - (b·N_a)²)/|a×b|²``.

Why the band search is exact: a ray b of B can only pass within ``s`` of ray a when
``|b·N_a| < s·|a×b|``; ``b·N_a = 0`` is a's epipolar plane, so these rays form a band around a's epipolar
line in B's image. B's rays are grouped in pixel blocks, each bounded by a cone (centre ``c``, chord radius
``ρ = max |b - c|``); for every b in the block ``|b·N| >= |c·N| - ρ|N|`` and ``|a×b| <= |a×c| + ρ``, so a
block that fails ``|c·N| - ρ|N| <= s·min(1, |a×c| + ρ)`` holds no pair that counts and is skipped whole. The
same bound one level up (blocks of A against blocks of B) prunes block pairs first, and a block whose rays
all meet a's ray behind a camera (the closest-point numerators ``a·w - (a·b)(b·w)`` or ``(a·b)(a·w) - b·w``
bounded below zero over the cone) is skipped too. Every pair that is not
pruned is decided by ``_pair``, the same code the all-pairs loop runs.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

PARALLEL_SIN2 = 1e-15  # same as teleview.sync.uncertainty.PARALLEL_SIN2
#: reassociation only (vectorised sums); no FMA contraction or NaN/inf assumptions, so decisions match
_FAST = {"reassoc", "nsz"}


@njit(cache=True, inline="always")
def _pair(a0, a1, a2, n0, n1, n2, aw, ka, b0, b1, b2, bw, kb, s, zmin, zmax, w2):
    """(Δd, counts, parallel) for one pair, branch-free so that loops over it vectorise.

    ``counts`` is 1.0 where the pair has a real Δd (eq. 5.2 takes it), else 0.0; ``parallel`` is 1.0 for
    parallel rays within the reach (float flags: summed as floats, exact below 2**53).
    The closest-point parameters are λ = (a·w - c·b·w)/(1-c²), μ = (c·a·w - b·w)/(1-c²); their signs and
    depth limits are tested on the numerators (1-c² > 0 for non-parallel rays), without dividing.
    """
    x0 = a1 * b2 - a2 * b1
    x1 = a2 * b0 - a0 * b2
    x2 = a0 * b1 - a1 * b0
    den = x0 * x0 + x1 * x1 + x2 * x2
    q = b0 * n0 + b1 * n1 + b2 * n2
    ss = s * s
    lim = ss * den - q * q
    c = a0 * b0 + a1 * b1 + a2 * b2
    d1 = 1.0 - c * c
    ln = aw - c * bw
    mn = c * aw - bw
    za = ln * ka
    zb = mn * kb
    lo = zmin * d1
    hi = zmax * d1
    nonpar = den > PARALLEL_SIN2
    counts = (
        nonpar & (lim > 0.0) & (ln > 0.0) & (mn > 0.0) & (za >= lo) & (za <= hi) & (zb >= lo) & (zb <= hi)
    )
    dd = 2.0 * math.sqrt(max(lim, 0.0)) / max(den, PARALLEL_SIN2)
    parallel = (den <= PARALLEL_SIN2) & (w2 - aw * aw < ss)
    return dd, 1.0 if counts else 0.0, 1.0 if parallel else 0.0


@njit(cache=True)
def _dots(v, w):
    out = np.empty(v.shape[0])
    for j in range(v.shape[0]):
        out[j] = v[j, 0] * w[0] + v[j, 1] * w[1] + v[j, 2] * w[2]
    return out


@njit(cache=True, inline="always")
def _reach(speed, dt, ta, tb):
    return speed * abs(dt + tb - ta)


@njit(cache=True, fastmath=_FAST)
def _block_sums(
    a0, a1, a2, n0, n1, n2, aw, ka, ta, bx, by, bz, bw, bkz, bt, j0, j1, speed, dt, zmin, zmax, wn2
):
    """Sums over rays j0..j1 of B for one ray of A: (Σ Δd, pairs that count, parallel pairs). Vectorises."""
    acc = 0.0
    cnt = 0.0
    par = 0.0
    for j in range(j0, j1):
        s = _reach(speed, dt, ta, bt[j])
        dd, ok, pp = _pair(
            a0, a1, a2, n0, n1, n2, aw, ka, bx[j], by[j], bz[j], bw[j], bkz[j], s, zmin, zmax, wn2
        )
        acc += dd * ok
        cnt += ok
        par += pp
    return acc, cnt, par


@njit(cache=True, parallel=True, fastmath=_FAST)
def exact_sums(
    a_dirs, a_kz, a_t, a_bstart, a_bc, a_brho, a_btmin, a_btmax,
    b_dirs, b_kz, b_t, b_bstart, b_bc, b_brho, b_btmin, b_btmax,
    w, speed, dt, zmin, zmax, hist_max, nbins,
):  # fmt: skip
    """Exact per-ray sums: (sum_dd, count, parallel, visited pairs) per ray of A (NA,) and hist (nblocksA, nbins+1)."""
    na = a_dirs.shape[0]
    nab = a_bstart.shape[0] - 1
    nbb = b_bstart.shape[0] - 1
    w0, w1, w2 = w[0], w[1], w[2]
    wn2 = w0 * w0 + w1 * w1 + w2 * w2
    wn = math.sqrt(wn2)
    sum_dd = np.zeros(na)
    count = np.zeros(na, dtype=np.int64)
    npar = np.zeros(na, dtype=np.int64)
    visited = np.zeros(na, dtype=np.int64)
    hist = np.zeros((nab, nbins + 1), dtype=np.int64)
    bw_all = _dots(b_dirs, w)
    b_bw = _dots(b_bc, w)
    bx = np.ascontiguousarray(b_dirs[:, 0])
    by = np.ascontiguousarray(b_dirs[:, 1])
    bz = np.ascontiguousarray(b_dirs[:, 2])
    inv_bin = nbins / hist_max if nbins > 0 else 0.0
    tol = 1e-9  # relative safety margin on the pruning bounds against rounding
    for ib_a in prange(nab):
        cand = np.empty(nbb, dtype=np.int64)
        ncand = 0
        c0, c1, c2 = a_bc[ib_a, 0], a_bc[ib_a, 1], a_bc[ib_a, 2]
        rho_a = a_brho[ib_a]
        nc0 = w1 * c2 - w2 * c1
        nc1 = w2 * c0 - w0 * c2
        nc2 = w0 * c1 - w1 * c0
        ncn = math.sqrt(nc0 * nc0 + nc1 * nc1 + nc2 * nc2)
        for jb in range(nbb):
            e0, e1, e2 = b_bc[jb, 0], b_bc[jb, 1], b_bc[jb, 2]
            rho_b = b_brho[jb]
            s_max = speed * max(abs(dt + b_btmax[jb] - a_btmin[ib_a]), abs(dt + b_btmin[jb] - a_btmax[ib_a]))
            lhs = abs(e0 * nc0 + e1 * nc1 + e2 * nc2) - rho_b * (ncn + wn * rho_a) - wn * rho_a
            x0 = c1 * e2 - c2 * e1
            x1 = c2 * e0 - c0 * e2
            x2 = c0 * e1 - c1 * e0
            sx = math.sqrt(x0 * x0 + x1 * x1 + x2 * x2) + rho_a + rho_b
            if lhs > s_max * min(1.0, sx) + tol * (wn + s_max):
                continue
            # in front of both cameras, bounded over both cones (see the per-ray test below)
            cc = c0 * e0 + c1 * e1 + c2 * e2
            cw = c0 * w0 + c1 * w1 + c2 * w2
            ew = b_bw[jb]
            rr = rho_a + rho_b + rho_a * rho_b
            if cw - cc * ew + wn * (rho_a + rr * (1.0 + rho_b) + rho_b + tol) <= 0.0:
                continue
            if cc * cw - ew + wn * (rr * (1.0 + rho_a) + rho_a + rho_b + tol) <= 0.0:
                continue
            cand[ncand] = jb
            ncand += 1
        # B block outside, rays of the A block inside: a B block stays in cache while the A block's rays visit it
        i0 = a_bstart[ib_a]
        m = a_bstart[ib_a + 1] - i0
        pa = np.empty((m, 8))
        for ii in range(m):
            i = i0 + ii
            a0, a1, a2 = a_dirs[i, 0], a_dirs[i, 1], a_dirs[i, 2]
            pa[ii, 0] = w1 * a2 - w2 * a1
            pa[ii, 1] = w2 * a0 - w0 * a2
            pa[ii, 2] = w0 * a1 - w1 * a0
            pa[ii, 3] = math.sqrt(pa[ii, 0] ** 2 + pa[ii, 1] ** 2 + pa[ii, 2] ** 2)
            pa[ii, 4] = a0 * w0 + a1 * w1 + a2 * w2
        acc_l = np.zeros(m)
        cnt_l = np.zeros(m)
        par_l = np.zeros(m)
        vis_l = np.zeros(m, dtype=np.int64)
        for k in range(ncand):
            jb = cand[k]
            e0, e1, e2 = b_bc[jb, 0], b_bc[jb, 1], b_bc[jb, 2]
            rho_b = b_brho[jb]
            ew = b_bw[jb]
            j0 = b_bstart[jb]
            j1 = b_bstart[jb + 1]
            for ii in range(m):
                i = i0 + ii
                a0, a1, a2 = a_dirs[i, 0], a_dirs[i, 1], a_dirs[i, 2]
                n0, n1, n2, nn, aw = pa[ii, 0], pa[ii, 1], pa[ii, 2], pa[ii, 3], pa[ii, 4]
                ka = a_kz[i]
                ta = a_t[i]
                s_blk = speed * max(abs(dt + b_btmax[jb] - ta), abs(dt + b_btmin[jb] - ta))
                lhs = abs(e0 * n0 + e1 * n1 + e2 * n2) - rho_b * nn
                x0 = a1 * e2 - a2 * e1
                x1 = a2 * e0 - a0 * e2
                x2 = a0 * e1 - a1 * e0
                sx = math.sqrt(x0 * x0 + x1 * x1 + x2 * x2) + rho_b
                if lhs > s_blk * min(1.0, sx) + tol * (wn + s_blk):
                    continue
                # in front of both cameras: sign of the closest-point numerators, bounded over the block
                ac = a0 * e0 + a1 * e1 + a2 * e2
                slack = rho_b * wn * (2.0 + rho_b) + tol * wn
                if aw - ac * ew + slack <= 0.0 or ac * aw - ew + 2.0 * rho_b * wn + tol * wn <= 0.0:
                    continue
                vis_l[ii] += j1 - j0
                acc = 0.0
                cnt = 0.0
                par = 0.0
                if nbins == 0:
                    acc, cnt, par = _block_sums(
                        a0, a1, a2, n0, n1, n2, aw, ka, ta, bx, by, bz, bw_all, b_kz, b_t, j0, j1,
                        speed, dt, zmin, zmax, wn2,
                    )  # fmt: skip
                else:
                    for j in range(j0, j1):
                        s = _reach(speed, dt, ta, b_t[j])
                        dd, ok, pp = _pair(
                            a0, a1, a2, n0, n1, n2, aw, ka, bx[j], by[j], bz[j], bw_all[j], b_kz[j],
                            s, zmin, zmax, wn2,
                        )  # fmt: skip
                        if ok > 0.0:
                            acc += dd
                            cnt += 1.0
                            h = min(int(dd * inv_bin), nbins)
                            hist[ib_a, h] += 1
                        par += pp
                acc_l[ii] += acc
                cnt_l[ii] += cnt
                par_l[ii] += par
        for ii in range(m):
            sum_dd[i0 + ii] = acc_l[ii]
            count[i0 + ii] = np.int64(cnt_l[ii])
            npar[i0 + ii] = np.int64(par_l[ii])
            visited[i0 + ii] = vis_l[ii]
    return sum_dd, count, npar, visited, hist


@njit(cache=True, parallel=True, fastmath=_FAST)
def all_pairs_sums(a_dirs, a_kz, a_t, b_dirs, b_kz, b_t, w, speed, dt, zmin, zmax):
    """Every pair through ``_pair``, no pruning: the speed baseline for the band search."""
    na = a_dirs.shape[0]
    nb = b_dirs.shape[0]
    w0, w1, w2 = w[0], w[1], w[2]
    wn2 = w0 * w0 + w1 * w1 + w2 * w2
    bw_all = _dots(b_dirs, w)
    bx = np.ascontiguousarray(b_dirs[:, 0])
    by = np.ascontiguousarray(b_dirs[:, 1])
    bz = np.ascontiguousarray(b_dirs[:, 2])
    sum_dd = np.zeros(na)
    count = np.zeros(na, dtype=np.int64)
    npar = np.zeros(na, dtype=np.int64)
    for i in prange(na):
        a0, a1, a2 = a_dirs[i, 0], a_dirs[i, 1], a_dirs[i, 2]
        n0 = w1 * a2 - w2 * a1
        n1 = w2 * a0 - w0 * a2
        n2 = w0 * a1 - w1 * a0
        aw = a0 * w0 + a1 * w1 + a2 * w2
        acc = 0.0
        cnt = 0.0
        par = 0.0
        for j in range(nb):
            s = _reach(speed, dt, a_t[i], b_t[j])
            dd, ok, pp = _pair(
                a0, a1, a2, n0, n1, n2, aw, a_kz[i], bx[j], by[j], bz[j], bw_all[j], b_kz[j],
                s, zmin, zmax, wn2,
            )  # fmt: skip
            acc += dd * ok
            cnt += ok
            par += pp
        sum_dd[i] = acc
        count[i] = np.int64(cnt)
        npar[i] = np.int64(par)
    return sum_dd, count, npar


@njit(cache=True, inline="always")
def _propose(a_dirs, b_dirs, w0, w1, w2):
    """One uniform random pair (i of A, j of B) and the terms :func:`_pair` takes from it (numpy's global random
    state, seeded by the caller)."""
    i = np.random.randint(0, a_dirs.shape[0])
    j = np.random.randint(0, b_dirs.shape[0])
    a0, a1, a2 = a_dirs[i, 0], a_dirs[i, 1], a_dirs[i, 2]
    n0 = w1 * a2 - w2 * a1
    n1 = w2 * a0 - w0 * a2
    n2 = w0 * a1 - w1 * a0
    aw = a0 * w0 + a1 * w1 + a2 * w2
    b0, b1, b2 = b_dirs[j, 0], b_dirs[j, 1], b_dirs[j, 2]
    bw = b0 * w0 + b1 * w1 + b2 * w2
    return i, j, a0, a1, a2, n0, n1, n2, aw, b0, b1, b2, bw


@njit(cache=True)
def sample_pairs(a_dirs, a_kz, a_t, b_dirs, b_kz, b_t, w, speed, dt, zmin, zmax, k, max_proposals, seed):
    """Uniform pairs, kept when they count, until ``k`` kept or ``max_proposals`` drawn.

    Returns (kept Δd values, proposals drawn). Kept pairs are independent and uniform over the pairs that
    count, so their mean is an unbiased estimate of eq. 5.2.
    """
    np.random.seed(seed)
    w0, w1, w2 = w[0], w[1], w[2]
    wn2 = w0 * w0 + w1 * w1 + w2 * w2
    out = np.empty(k)
    kept = 0
    drawn = 0
    while kept < k and drawn < max_proposals:
        i, j, a0, a1, a2, n0, n1, n2, aw, b0, b1, b2, bw = _propose(a_dirs, b_dirs, w0, w1, w2)
        drawn += 1
        s = _reach(speed, dt, a_t[i], b_t[j])
        dd, ok, pp = _pair(a0, a1, a2, n0, n1, n2, aw, a_kz[i], b0, b1, b2, bw, b_kz[j], s, zmin, zmax, wn2)
        if ok > 0.0:
            out[kept] = dd
            kept += 1
    return out[:kept], drawn


@njit(cache=True)
def sample_pair_geometry(a_dirs, a_kz, b_dirs, b_kz, w, reach, zmin, zmax, k, max_proposals, seed):
    """Like ``sample_pairs`` for one global-shutter reach, keeping each pair's ``|m|²`` and ``sin²θ`` instead.

    The pairs that count at a smaller reach are a subset (``|m| < s`` only tightens; the other rules do not
    depend on s), so the kept pairs with ``|m|² < s²`` are uniform over the pairs that count at s.
    Returns (m2, sin2, proposals drawn).
    """
    np.random.seed(seed)
    w0, w1, w2 = w[0], w[1], w[2]
    wn2 = w0 * w0 + w1 * w1 + w2 * w2
    m2 = np.empty(k)
    sin2 = np.empty(k)
    kept = 0
    drawn = 0
    while kept < k and drawn < max_proposals:
        i, j, a0, a1, a2, n0, n1, n2, aw, b0, b1, b2, bw = _propose(a_dirs, b_dirs, w0, w1, w2)
        drawn += 1
        dd, ok, pp = _pair(
            a0, a1, a2, n0, n1, n2, aw, a_kz[i], b0, b1, b2, bw, b_kz[j], reach, zmin, zmax, wn2
        )
        if ok > 0.0:
            x0 = a1 * b2 - a2 * b1
            x1 = a2 * b0 - a0 * b2
            x2 = a0 * b1 - a1 * b0
            den = x0 * x0 + x1 * x1 + x2 * x2
            q = b0 * n0 + b1 * n1 + b2 * n2
            m2[kept] = q * q / den
            sin2[kept] = den
            kept += 1
    return m2[:kept], sin2[:kept], drawn
