"""The fused CPU kernel of the GTAO pass's values (private; Numba).

:func:`slice_sums` computes, without a graph, what :func:`ssao_torch.gtao._chunk_sum` computes
chunk by chunk — per pixel ``Σ_k projectedNormalVecLength · (iarc0 + iarc1)`` over the slices —
in one pass over the image: per row of pixels and slice, the slice-level terms (view vector,
slice plane, projected normal, low horizons), then per step the two sides' sample offsets, their
texel reads and the falloff-weighted horizon cosines, the per-side max (τ = 0) or the relaxed
max (τ > 0, the same ``m + Σ e·(v − m)/Σ e`` with the exponents floored at −60 as
:func:`ssao_torch.gtao._smooth_max`), and the analytic integral. Nothing of sample size is
written to memory (the torch path: ~40 elementwise passes over ``2 · slices · steps`` values per
pixel).

Used by :func:`ssao_torch.gtao._gtao` for every graph-free forward on the CPU when
:func:`usable` (Numba enabled, plain CPU float32/float64 tensors, not under ``torch.compile`` /
``torch.func``) — the eager no-grad forward and the compiled no-grad forward's opaque op; the
torch path (:func:`~ssao_torch.gtao._chunk_sum`) stays the reference and runs elsewhere
(``SSAO_TORCH_NUMBA=0`` selects it on the CPU). Gradients take the torch paths.

Same formulas, same order of operations, in the tensors' dtype; where the torch path calls a
transcendental function the kernel either takes the torch path's own values or its own:

* the slice directions ``cos φ, sin φ`` and the step distances ``base^SampleDistributionPower``
  depend only on the noise (periodic: 64×64 for ``"hilbert"``, 4×4 ``"tile4"``, 1×1 ``"none"``),
  the slice, the step and the view: they are computed by torch with the torch path's ops on one
  period of rows (:func:`_tables`) and read by the kernel, so the sample offsets — and with
  ``lookup="nearest"`` the texels they round to — are the torch path's;
* ``sin``/``cos`` of the projected normal's angle and of the integral's ``2h − n`` are computed in
  float64 (:func:`_sincos`: a Cody–Waite reduction by π/2 and Taylor polynomials, arithmetic
  only, so that the loops vectorise; within ~1 float64 ulp) and rounded to the dtype; the relaxed
  max's ``exp`` is :mod:`ssao_torch._ssao_numba`'s arithmetic one (float32: within one ulp);
* the bilinear lookup rounds as ``grid_sample``'s CPU kernel (its fused multiply-adds).

So the results agree with the torch path to rounding, not bit for bit (measured and tested:
``tests/test_gtao_numba.py``). Non-finite inputs (possible with ``validate=False``) never index
out of bounds (a NaN coordinate reads texel 0); their values may differ from the torch path's.

Layout: one row of ``W`` pixels at a time; per row a flat scratch buffer with constant row
offsets (so that LLVM vectorises the per-pixel loops without alias checks): (1) pixel terms,
(2) per slice the slice terms, (3) per step the offsets and lookup coordinates (vectorised),
the texel reads (scalar gathers), the horizon cosines and the running max (vectorised), (4) the
relaxed max and the integral. Rows are split into ``nb`` contiguous blocks (``nb`` = torch's
intra-op thread count), one serial kernel call per block on a Python thread pool (the kernel
releases the GIL), as :mod:`ssao_torch._ssao_numba`.
"""
from __future__ import annotations

import numpy as np
import torch

from . import _numba
from ._ssao_numba import _blocks, _cast_like, _exp_like, _fma, _np
from .gtao import _NOISE_PERIODS

__all__ = ["usable", "slice_sums"]

#: the largest flat index + 1 of the kernel's int32 texel indices
_MAX_INDEX = 2 ** 31 - 1


def usable(*tensors) -> bool:
    """True if the kernel may run on these tensors: :func:`ssao_torch._numba.plain_cpu` (Numba
    enabled, not under ``torch.compile`` or a ``torch.func`` transform, plain CPU tensors) and
    float32/float64; a texture whose padded size ``numel + B·(W + 1)`` passes 2^31 − 1 takes the
    torch path (int32 indices)."""
    if not _numba.plain_cpu(*tensors):
        return False
    for t in tensors:
        if t is None:
            continue
        if t.dtype not in (torch.float32, torch.float64):
            return False
        if t.dim() == 4 and t.numel() + t.shape[0] * (t.shape[-1] + 1) > _MAX_INDEX:
            return False
    return True


# ----------------------------------------------------------------------------------------------
# arithmetic-only sin / cos (vectorisable)
# ----------------------------------------------------------------------------------------------

_PIO2_1 = 1.57079632673412561417e+00    # first 33 bits of π/2 (q · _PIO2_1 exact for |q| < 2^20)
_PIO2_1T = 6.07710050650619224932e-11   # π/2 − _PIO2_1
_TWO_OVER_PI = 0.63661977236758134308


@_numba.njit(inline="always", error_model="numpy")
def _sincos(x):  # pragma: no cover - compiled
    """``(sin x, cos x)`` in float64 with arithmetic only (``|x|`` up to ~1e5 at float64 accuracy;
    the pass calls it with ``|x| < 8``): ``x = q·π/2 + r`` (Cody–Waite, two parts), Taylor
    polynomials of degree 17 / 18 on ``|r| <= π/4`` (truncation below 1e-19), the quadrant by
    selects. Within ~1 ulp of libm's; a NaN or infinite ``x`` gives NaN."""
    xd = np.float64(x)
    q = np.rint(xd * _TWO_OVER_PI)
    r = (xd - q * _PIO2_1) - q * _PIO2_1T
    z = r * r
    s = 1.0 / 355687428096000.0                 # 1/17!
    s = s * z - 1.0 / 1307674368000.0           # 1/15!
    s = s * z + 1.0 / 6227020800.0
    s = s * z - 1.0 / 39916800.0
    s = s * z + 1.0 / 362880.0
    s = s * z - 1.0 / 5040.0
    s = s * z + 1.0 / 120.0
    s = s * z - 1.0 / 6.0
    s = r + r * (z * s)
    c = 1.0 / 6402373705728000.0                # 1/18!
    c = c * z - 1.0 / 20922789888000.0          # 1/16!
    c = c * z + 1.0 / 87178291200.0
    c = c * z - 1.0 / 479001600.0
    c = c * z + 1.0 / 3628800.0
    c = c * z - 1.0 / 40320.0
    c = c * z + 1.0 / 720.0
    c = c * z - 1.0 / 24.0
    c = c * z + 0.5
    c = 1.0 - z * c
    n = np.int64(q) & 3 if q == q and abs(q) < 4.0e18 else 0
    sw = (n & 1) == 1
    sn = c if sw else s
    cs = s if sw else c
    sin_v = -sn if n >= 2 else sn
    cos_v = -cs if (n == 1) | (n == 2) else cs
    return sin_v, cos_v


@_numba.njit(inline="always", error_model="numpy")
def _facos(x, one, zero, fk, fhp, fpi, eps):  # pragma: no cover - compiled
    """XeGTAO_FastACos as :func:`ssao_torch.gtao._fast_acos`: ``(K·|x| + π/2)·sqrt(max(1 − |x|, eps))``,
    ``π − res`` for ``x < 0``."""
    a = abs(x)
    m = one - a
    m = m if m > eps else eps
    res = (fk * a + fhp) * np.sqrt(m)
    return res if x >= zero else fpi - res


# scratch rows of one image row (each W long)
_Z, _KX, _KY, _CX, _CY, _CZ, _VX, _VY, _VZ, _SSR, _MINS, _TOT = range(12)
_PLF, _COSN, _NANG, _SINN, _LOW0, _LOW1, _HC0, _HC1 = range(12, 20)
_OX, _OY, _Q0X, _Q0Y, _Q1X, _Q1Y, _S0, _S1, _F0X, _F0Y, _F1X, _F1Y = range(20, 32)
_NROWS = 32                                     # + 2·T rows of the samples' horizon cosines (τ > 0)

# the constants array (dtype): indices
(_C_CZS, _C_PI, _C_PIH, _C_FPI, _C_FHP, _C_FK, _C_CLOSE, _C_FUDGE, _C_EPS, _C_LEN, _C_IW, _C_IH, _C_2W, _C_2H,
 _C_WH, _C_HH, _C_HALF, _C_ONE, _C_ZERO, _C_WM1, _C_HM1, _C_TWO, _C_FOUR, _C_ITAU, _C_FLOOR) = range(25)


@_numba.njit(error_model="numpy")
def _values_kernel(q0, q1, tex, dc, nrm, cst, prm, cph, sph, bpt, flg, out):  # pragma: no cover - compiled
    """Rows ``q0 .. q1`` of the ``B·H`` image rows: ``out[b, i, :]`` = Σ over the slices.

    ``tex (B·(H·W + W + 1),)`` the views' sample depths, flat (background far; ``W + 1`` texels of padding that the
    bilinear reads past the right or bottom edge touch with weight 0); ``dc (B, H, W)`` centre
    depths; ``nrm (B, 3, H, W)`` (XeGTAO space, unit); ``cst``: :func:`_constants`; ``prm (B, 7)``:
    ``NDCToViewMul.xy, NDCToViewAdd.xy``, effective radius, falloff range, thin-occluder
    compensation; ``cph, sph (K, P, W)``: the slices' ``cos φ, sin φ`` for the rows ``i mod P``;
    ``bpt (B, K, T, P, W)``: ``base^SampleDistributionPower``; ``flg``: ``[H, W, K, T, bilinear,
    relaxed, floor, soft_edge, P]``."""
    H, W, K, T = flg[0], flg[1], flg[2], flg[3]
    bil, relaxed, floor, soft, P = flg[4] != 0, flg[5] != 0, flg[6] != 0, flg[7] != 0, flg[8]
    czs, pih, fpi, fhp, fk, close, fudge, eps, lenf = (cst[_C_CZS], cst[_C_PIH], cst[_C_FPI], cst[_C_FHP],
                                                       cst[_C_FK], cst[_C_CLOSE], cst[_C_FUDGE], cst[_C_EPS],
                                                       cst[_C_LEN])
    iw, ih, w2, h2, wh, hh, half, one, zero = (cst[_C_IW], cst[_C_IH], cst[_C_2W], cst[_C_2H], cst[_C_WH],
                                               cst[_C_HH], cst[_C_HALF], cst[_C_ONE], cst[_C_ZERO])
    wm1, hm1, two, four, itau, efl = cst[_C_WM1], cst[_C_HM1], cst[_C_TWO], cst[_C_FOUR], cst[_C_ITAU], cst[_C_FLOOR]
    buf = np.empty((_NROWS + 2 * T) * W, dtype=dc.dtype)
    idx = np.empty(8 * W, dtype=np.int32)
    W32 = np.int32(W)
    HW = H * W
    for q in range(q0, q1):
        b = q // H
        i = q - b * H
        mx, my, ax, ay, R, fr, thin = prm[b, 0], prm[b, 1], prm[b, 2], prm[b, 3], prm[b, 4], prm[b, 5], prm[b, 6]
        fr_abs = fr * R
        inv_fr = one / fr_abs
        pos = fr_abs > zero
        den_fr = fr_abs if pos else one
        tk = thin + one
        tk2 = tk * tk
        v = (_cast_like(i, one) + half) * ih
        ky = my * v + ay
        mxw = mx * iw
        myh = my * ih
        gy_c = two * v - one
        tb = b * (HW + W + 1)
        ir = i % P
        # (1) pixel terms
        for j in range(W):
            u = (_cast_like(j, one) + half) * iw
            z = dc[b, i, j] * czs
            kx = mx * u + ax
            cx = kx * z
            cy = ky * z
            n2 = cx * cx + cy * cy + z * z
            n2 = n2 if n2 > eps else eps
            inv_c = one / np.sqrt(n2)
            ssr = R / (z * mxw)
            buf[_Z * W + j] = z
            buf[_KX * W + j] = kx
            buf[_KY * W + j] = ky
            buf[_CX * W + j] = cx
            buf[_CY * W + j] = cy
            buf[_CZ * W + j] = z
            buf[_VX * W + j] = -cx * inv_c
            buf[_VY * W + j] = -cy * inv_c
            buf[_VZ * W + j] = -z * inv_c
            buf[_SSR * W + j] = ssr
            buf[_MINS * W + j] = close / ssr
            buf[_TOT * W + j] = zero
        for k in range(K):
            # (2) slice terms
            for j in range(W):
                cphi = cph[k, ir, j]
                sphi = sph[k, ir, j]
                vx = buf[_VX * W + j]
                vy = buf[_VY * W + j]
                vz = buf[_VZ * W + j]
                nx = nrm[b, 0, i, j]
                ny = nrm[b, 1, i, j]
                nz = nrm[b, 2, i, j]
                dv = cphi * vx + sphi * vy
                ox = cphi - dv * vx
                oy = sphi - dv * vy
                oz = -dv * vz
                axx = oy * vz - oz * vy
                axy = oz * vx - ox * vz
                axz = ox * vy - oy * vx
                a2 = axx * axx + axy * axy + axz * axz
                a2 = a2 if a2 > eps else eps
                ainv = one / np.sqrt(a2)
                axx = axx * ainv
                axy = axy * ainv
                axz = axz * ainv
                nda = nx * axx + ny * axy + nz * axz
                px = nx - axx * nda
                py = ny - axy * nda
                pz = nz - axz * nda
                so = ox * px + oy * py + oz * pz
                sign_n = one if so > zero else (-one if so < zero else zero)
                plen2 = px * px + py * py + pz * pz
                plen = np.sqrt(plen2 if plen2 > eps else eps)
                pdv = px * vx + py * vy + pz * vz
                cos_q = pdv / (plen if plen > lenf else lenf)
                cos_n = cos_q if cos_q > zero else zero
                cos_n = cos_n if cos_n < one else one
                n_ang = sign_n * _facos(cos_n, one, zero, fk, fhp, fpi, eps)
                s_a, c_a = _sincos(n_ang + pih)
                s_b, c_b = _sincos(n_ang - pih)
                s_n, c_n = _sincos(n_ang)
                low0 = _cast_like(c_a, one)
                low1 = _cast_like(c_b, one)
                buf[_PLF * W + j] = plen + fudge * (one - plen)
                buf[_COSN * W + j] = cos_n
                buf[_NANG * W + j] = n_ang
                buf[_SINN * W + j] = _cast_like(s_n, one)
                buf[_LOW0 * W + j] = low0
                buf[_LOW1 * W + j] = low1
                buf[_HC0 * W + j] = low0
                buf[_HC1 * W + j] = low1
            for t in range(T):
                # (3a) offsets (pixels) and lookup coordinates of both sides
                for j in range(W):
                    s = bpt[b, k, t, ir, j] + buf[_MINS * W + j]
                    s_ssr = s * buf[_SSR * W + j]
                    offx = s_ssr * cph[k, ir, j]
                    offy = s_ssr * (-sph[k, ir, j])
                    if not bil:
                        offx = np.rint(offx)
                        offy = np.rint(offy)
                    buf[_OX * W + j] = offx
                    buf[_OY * W + j] = offy
                    kx = buf[_KX * W + j]
                    dqx = offx * mxw
                    dqy = offy * myh
                    buf[_Q0X * W + j] = kx + dqx
                    buf[_Q0Y * W + j] = ky + dqy
                    buf[_Q1X * W + j] = kx - dqx
                    buf[_Q1Y * W + j] = ky - dqy
                if bil:
                    for j in range(W):
                        u = (_cast_like(j, one) + half) * iw
                        gx_c = two * u - one
                        ox2 = buf[_OX * W + j] * w2
                        oy2 = buf[_OY * W + j] * h2
                        for side in range(2):
                            gx = gx_c + ox2 if side == 0 else gx_c - ox2
                            gy = gy_c + oy2 if side == 0 else gy_c - oy2
                            ix = _fma(gx + one, wh, -half)      # grid_sample's unnormalize, border
                            iy = _fma(gy + one, hh, -half)
                            ix = ix if ix > zero else zero      # (NaN → 0)
                            ix = ix if ix < wm1 else wm1
                            iy = iy if iy > zero else zero
                            iy = iy if iy < hm1 else hm1
                            x0 = np.floor(ix)
                            y0 = np.floor(iy)
                            buf[(_F0X + 2 * side) * W + j] = ix - x0
                            buf[(_F0Y + 2 * side) * W + j] = iy - y0
                            idx[side * W + j] = np.int32(y0) * W32 + np.int32(x0)
                    for j in range(W):                          # the texel reads (scalar gathers)
                        for side in range(2):
                            p0 = tb + idx[side * W + j]
                            fx = buf[(_F0X + 2 * side) * W + j]
                            fy = buf[(_F0Y + 2 * side) * W + j]
                            ex = one - fx
                            sy = one - fy
                            buf[(_S0 + side) * W + j] = _fma(tex[p0 + W + 1], fy * fx, _fma(
                                tex[p0 + W], fy * ex, _fma(tex[p0 + 1], sy * fx, tex[p0] * (sy * ex))))
                else:
                    fi = _cast_like(i, one)
                    for j in range(W):
                        fj = _cast_like(j, one)
                        offx = buf[_OX * W + j]
                        offy = buf[_OY * W + j]
                        for side in range(2):
                            c = fj + offx if side == 0 else fj - offx
                            r = fi + offy if side == 0 else fi - offy
                            c = c if c > zero else zero         # clamp to the image (NaN → 0)
                            c = c if c < wm1 else wm1
                            r = r if r > zero else zero
                            r = r if r < hm1 else hm1
                            idx[side * W + j] = np.int32(r) * W32 + np.int32(c)
                    for j in range(W):
                        buf[_S0 * W + j] = tex[tb + idx[j]]
                        buf[_S1 * W + j] = tex[tb + idx[W + j]]
                # (3b) horizon cosines, the running max (τ = 0) or kept (τ > 0)
                for j in range(W):
                    cx = buf[_CX * W + j]
                    cy = buf[_CY * W + j]
                    cz = buf[_CZ * W + j]
                    vx = buf[_VX * W + j]
                    vy = buf[_VY * W + j]
                    vz = buf[_VZ * W + j]
                    for side in range(2):
                        sz = buf[(_S0 + side) * W + j]
                        dx = buf[(_Q0X + 2 * side) * W + j] * sz - cx
                        dy = buf[(_Q0Y + 2 * side) * W + j] * sz - cy
                        dz = sz - cz
                        dz2 = dz * dz
                        dxy2 = dx * dx + dy * dy
                        ad = dxy2 + dz2
                        dist = np.sqrt(ad if ad > eps else eps)
                        shc_raw = (dx * vx + dy * vy + dz * vz) / dist
                        af = dxy2 + dz2 * tk2
                        fbase = np.sqrt(af if af > eps else eps)
                        if soft:
                            wq = (R - fbase) * inv_fr
                            wgt = wq if wq > zero else zero
                            wgt = wgt if wgt < one else one
                        else:
                            wq = (R - fbase) / den_fr
                            wq = wq if wq > zero else zero
                            wq = wq if wq < one else one
                            wgt = wq if pos else (one if fbase < R else zero)
                        low = buf[(_LOW0 + side) * W + j]
                        shc = (shc_raw - low) * wgt + low
                        if relaxed:
                            buf[(_NROWS + side * T + t) * W + j] = shc
                        else:
                            hc = buf[(_HC0 + side) * W + j]
                            buf[(_HC0 + side) * W + j] = shc if shc > hc else hc
            # (4) the relaxed max; the integral
            if relaxed:
                for j in range(W):
                    for side in range(2):
                        low = buf[(_LOW0 + side) * W + j]
                        m = low
                        for t in range(T):
                            sv = buf[(_NROWS + side * T + t) * W + j]
                            m = sv if sv > m else m
                        den = zero
                        num = zero
                        for t in range(T):
                            d = buf[(_NROWS + side * T + t) * W + j] - m
                            e = d * itau
                            if floor:
                                f = one if e > -efl else zero
                                e = e if e > -efl else -efl
                                e = _exp_like(e, one) * f
                            else:
                                e = _exp_like(e, one)
                            den = den + e
                            num = num + d * e
                        d_low = low - m
                        e_low = d_low * itau
                        if floor:
                            f = one if e_low > -efl else zero
                            e_low = e_low if e_low > -efl else -efl
                            e_low = _exp_like(e_low, one) * f
                        else:
                            e_low = _exp_like(e_low, one)
                        den = den + e_low
                        num = num + e_low * d_low
                        buf[(_HC0 + side) * W + j] = num / den + m
            for j in range(W):
                h0 = -_facos(buf[_HC1 * W + j], one, zero, fk, fhp, fpi, eps)
                h1 = _facos(buf[_HC0 * W + j], one, zero, fk, fhp, fpi, eps)
                n_ang = buf[_NANG * W + j]
                cos_n = buf[_COSN * W + j]
                sin_n = buf[_SINN * W + j]
                s0, c0 = _sincos(two * h0 - n_ang)
                s1, c1 = _sincos(two * h1 - n_ang)
                iarc0 = (cos_n + two * h0 * sin_n - _cast_like(c0, one)) / four
                iarc1 = (cos_n + two * h1 * sin_n - _cast_like(c1, one)) / four
                buf[_TOT * W + j] = buf[_TOT * W + j] + buf[_PLF * W + j] * (iarc0 + iarc1)
        for j in range(W):
            out[b, i, j] = buf[_TOT * W + j]


def _constants(dtype, H: int, W: int, tau: float) -> np.ndarray:
    """The kernel's constants in the compute dtype, rounded as the torch path's Python-float
    scalars are (see the index names ``_C_*``)."""
    from .gtao import (_CENTER_Z_SCALE, _EXP_FLOOR, _FAST_HALF_PI, _FAST_K, _FAST_PI, _LEN_FLOOR, _PI, _PI_HALF,
                       _PIXEL_TOO_CLOSE, _PROJ_NORMAL_FUDGE, _SQRT_EPS)
    vals = [_CENTER_Z_SCALE, _PI, _PI_HALF, _FAST_PI, _FAST_HALF_PI, _FAST_K, _PIXEL_TOO_CLOSE, _PROJ_NORMAL_FUDGE,
            _SQRT_EPS, _LEN_FLOOR, 1.0 / W, 1.0 / H, 2.0 / W, 2.0 / H, W / 2, H / 2, 0.5, 1.0, 0.0, W - 1.0, H - 1.0,
            2.0, 4.0, (1.0 / tau) if tau > 0 else 0.0, _EXP_FLOOR]
    return np.array(vals, dtype=np.float32 if dtype == torch.float32 else np.float64)


#: the noise's period in rows by kind (:func:`ssao_torch.gtao.gtao_noise`: ``(x mod n, y mod n)``
#: of the Hilbert table)
PERIODS = _NOISE_PERIODS


def _tables(noise, sdp, slices: int, steps: int, P: int, dtype):
    """``cos φ, sin φ (K, P, W)`` and ``base^sdp (B, K, T, P, W)`` of rows ``0 .. P − 1`` with the
    ops of :func:`ssao_torch.gtao._chunk_sum` (so the same values; the noise repeats every ``P``
    rows)."""
    from .gtao import _PI, _R1

    nz = noise[:P]                                                      # (P, W, 2)
    n_slice = nz[..., 0].reshape(1, 1, 1, P, -1)
    n_sample = nz[..., 1].reshape(1, 1, 1, P, -1)
    B = sdp.shape[0]
    ks = torch.arange(slices, dtype=dtype).view(1, slices, 1, 1, 1)
    phi = (ks + n_slice) / slices * _PI
    cphi, sphi = torch.cos(phi), torch.sin(phi)                         # (1, K, 1, P, W)
    js = torch.arange(steps, dtype=dtype).view(1, 1, steps, 1, 1)
    sn = n_sample + (ks + js * steps) * _R1
    sn = sn - torch.floor(sn)
    base = (js + sn) / steps
    bp = base ** sdp.reshape(B, 1, 1, 1, 1)
    return cphi[0, :, 0].contiguous(), sphi[0, :, 0].contiguous(), bp.contiguous()


def slice_sums(tex, d_c, nrm, noise, consts, effr, fr, sdp, thin, H: int, W: int, slices: int, steps: int,
               lookup: str, tau: float, soft_edge: bool, period: int) -> torch.Tensor:
    """``(B, H, W)``: Σ over the slices of every pixel, without a graph (the values of
    :func:`ssao_torch.gtao._gtao_sums_opaque`, to rounding). Inputs as there: ``tex, d_c (B, 1, H,
    W)``, ``nrm (B, 3, H, W)`` (XeGTAO space, unit), ``noise (H, W, 2)``, ``consts (B, 4)``,
    ``effr, fr, sdp, thin (B,)``, all in one dtype on the CPU. ``soft_edge``: every falloff range
    is known to be ``> 0`` (the soft form only; else both, selected per view). ``period``: the
    noise's period in rows (:data:`PERIODS`; the slice and step tables are built for
    ``min(period, H)`` rows)."""
    dtype = d_c.dtype
    B = d_c.shape[0]
    with torch.no_grad():
        P = max(1, min(int(period), H))
        cph, sph, bpt = _tables(noise, sdp.detach(), slices, steps, P, dtype)
        texp = torch.cat((tex.detach().reshape(B, H * W), tex.new_zeros(B, W + 1)), dim=1)
        prm = torch.stack((consts[:, 0], consts[:, 1], consts[:, 2], consts[:, 3], effr, fr, thin), dim=1)
        out = torch.empty(B, H, W, dtype=dtype)
        relaxed = tau > 0.0
        from .gtao import _EXP_FLOOR
        floor = relaxed and _EXP_FLOOR * tau < 2.5
        flg = np.array([H, W, slices, steps, int(lookup == "bilinear"), int(relaxed), int(floor), int(soft_edge), P],
                       dtype=np.int64)
        args = (_np(texp.reshape(-1)), _np(d_c.detach().reshape(B, H, W)), _np(nrm.detach()), _constants(dtype, H, W, tau),
                _np(prm.detach().contiguous()), _np(cph), _np(sph), _np(bpt), flg, _np(out))
        _blocks(lambda q0, q1, _b, *a: _values_kernel(q0, q1, *a), B * H, args)
    return out
