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


@_numba.njit(inline="always", error_model="numpy")
def _dfacos(x, one, zero, fk, fhp, eps, mhalf):  # pragma: no cover - compiled
    """d/dx of :func:`_facos` as autograd differentiates it (:func:`ssao_torch._gtao_chunk._dfacos`:
    0 at ``x = 0``, the ``sqrt`` floor's gradient 0 below ``eps``)."""
    a = abs(x)
    one_m = one - a
    sq = np.sqrt(one_m if one_m > eps else eps)
    dsq = mhalf / sq if one_m >= eps else zero
    dres = fk * sq + (fk * a + fhp) * dsq
    return dres if x != zero else zero          # (× |sgn x|: the x < 0 branch π − res has the same slope)


# extra scratch rows of the gradient kernel: per-pixel accumulators, slice terms kept for the reverse
(_AZ, _AN0, _AN1, _AN2, _AR, _AFR, _ASDP, _ATHIN, _AXX, _AXY, _AXZ, _PX, _PY, _PZ, _PLEN, _PLEN2, _COSQ, _SGN,
 _SA, _SB, _CN, _GH0, _GH1, _GL0, _GL1, _MV0, _MV1, _CNT0, _CNT1, _GLS0, _GLS1, _SDX, _SDY, _SDZ, _SS1, _SS2,
 _CR0, _CR1) = range(32, 70)
_NROWS_G = 70                                   # + 2·T rows of horizon cosines, 2·T of depths (+ 4·T bilinear)

#: the gradient kernel's switches (``flg[9:]``)
_F_TEX, _F_Z, _F_N, _F_R, _F_FR, _F_SDP, _F_THIN = range(9, 16)


@_numba.njit(error_model="numpy")
def _grad_kernel(q0, q1, tex, dc, nrm, cst, prm, cph, sph, bpt, lgb, flg, out, J, coef, look_i,
                 look_g):  # pragma: no cover - compiled
    """Rows ``q0 .. q1``: the values (as :func:`_values_kernel`) and the per-pixel reverse pass
    of :func:`ssao_torch._gtao_chunk._slice_reverse` / ``_normal_reverse`` with output gradient 1:
    ``J (B, 8, H, W)`` (the channels of ``flg``'s switches; the others are left as they are), and
    with ``need_tex`` per sample ``coef (B, K, 2, T, H, W)`` (the derivative to the depth read) and
    its lookup: ``look_i`` the flat texel index (nearest, ``b·H·W`` included) or ``look_g (B, K, 2,
    T, H, W, 2)`` the ``grid_sample`` point (bilinear). ``lgb (K, T, P, W)``: ``log(base)`` (0 at
    base 0). Other inputs as :func:`_values_kernel`; ``flg[9:16]``: need tex, z, n, R, fr, sdp,
    thin."""
    H, W, K, T = flg[0], flg[1], flg[2], flg[3]
    bil, relaxed, floor, soft, P = flg[4] != 0, flg[5] != 0, flg[6] != 0, flg[7] != 0, flg[8]
    n_tex, n_z, n_n, n_R, n_fr, n_sdp, n_thin = (flg[_F_TEX] != 0, flg[_F_Z] != 0, flg[_F_N] != 0, flg[_F_R] != 0,
                                                 flg[_F_FR] != 0, flg[_F_SDP] != 0, flg[_F_THIN] != 0)
    n_sdp = n_sdp and bil
    need_pos = n_tex or n_z or (bil and (n_R or n_sdp))
    need_smp = need_pos or n_R or n_fr or n_thin or n_sdp
    need_gg = bil and (n_z or n_R or n_sdp)
    czs, pih, fpi, fhp, fk, close, fudge, eps, lenf = (cst[_C_CZS], cst[_C_PIH], cst[_C_FPI], cst[_C_FHP],
                                                       cst[_C_FK], cst[_C_CLOSE], cst[_C_FUDGE], cst[_C_EPS],
                                                       cst[_C_LEN])
    iw, ih, w2, h2, wh, hh, half, one, zero = (cst[_C_IW], cst[_C_IH], cst[_C_2W], cst[_C_2H], cst[_C_WH],
                                               cst[_C_HH], cst[_C_HALF], cst[_C_ONE], cst[_C_ZERO])
    wm1, hm1, two, four, itau, efl = cst[_C_WM1], cst[_C_HM1], cst[_C_TWO], cst[_C_FOUR], cst[_C_ITAU], cst[_C_FLOOR]
    mhalf = -half
    quarter = one / four
    one_m_fudge = one - fudge
    SH = _NROWS_G                        # rows of the samples' horizon cosines (side, t)
    SD = _NROWS_G + 2 * T                # their read depths
    SF = _NROWS_G + 4 * T                # bilinear: fx, fy (side, t)
    buf = np.zeros((_NROWS_G + 8 * T) * W, dtype=dc.dtype)
    idx = np.zeros(2 * T * W, dtype=np.int32)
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
        inv_den_fr = one / den_fr
        tk = thin + one
        tk2 = tk * tk
        v = (_cast_like(i, one) + half) * ih
        ky = my * v + ay
        mxw = mx * iw
        myh = my * ih
        hx = mx * half
        hy = my * half
        gy_c = two * v - one
        tb = b * (HW + W + 1)
        ir = i % P
        fi = _cast_like(i, one)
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
            buf[_CX * W + j] = cx
            buf[_CY * W + j] = cy
            buf[_CZ * W + j] = z
            buf[_VX * W + j] = -cx * inv_c
            buf[_VY * W + j] = -cy * inv_c
            buf[_VZ * W + j] = -z * inv_c
            buf[_SSR * W + j] = ssr
            buf[_MINS * W + j] = close / ssr
            buf[_TOT * W + j] = zero
            for a in range(_AZ, _ATHIN + 1):
                buf[a * W + j] = zero
        for k in range(K):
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
                buf[_AXX * W + j] = axx
                buf[_AXY * W + j] = axy
                buf[_AXZ * W + j] = axz
                buf[_PX * W + j] = px
                buf[_PY * W + j] = py
                buf[_PZ * W + j] = pz
                buf[_PLEN * W + j] = plen
                buf[_PLEN2 * W + j] = plen2
                buf[_COSQ * W + j] = cos_q
                buf[_SGN * W + j] = sign_n
                buf[_SA * W + j] = _cast_like(s_a, one)
                buf[_SB * W + j] = _cast_like(s_b, one)
                buf[_CN * W + j] = _cast_like(c_n, one)
            # ---- forward: the samples' depths and horizon cosines (kept per side and step) ----------------
            for t in range(T):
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
                if bil:
                    for j in range(W):
                        u = (_cast_like(j, one) + half) * iw
                        gx_c = two * u - one
                        ox2 = buf[_OX * W + j] * w2
                        oy2 = buf[_OY * W + j] * h2
                        for side in range(2):
                            gx = gx_c + ox2 if side == 0 else gx_c - ox2
                            gy = gy_c + oy2 if side == 0 else gy_c - oy2
                            if n_tex:
                                look_g[b, k, side, t, i, j, 0] = gx
                                look_g[b, k, side, t, i, j, 1] = gy
                            ix = _fma(gx + one, wh, -half)
                            iy = _fma(gy + one, hh, -half)
                            ix = ix if ix > zero else zero
                            ix = ix if ix < wm1 else wm1
                            iy = iy if iy > zero else zero
                            iy = iy if iy < hm1 else hm1
                            x0 = np.floor(ix)
                            y0 = np.floor(iy)
                            buf[(SF + 2 * (side * T + t)) * W + j] = ix - x0
                            buf[(SF + 2 * (side * T + t) + 1) * W + j] = iy - y0
                            idx[(side * T + t) * W + j] = np.int32(y0) * W32 + np.int32(x0)
                    for j in range(W):
                        for side in range(2):
                            p0 = tb + idx[(side * T + t) * W + j]
                            fx = buf[(SF + 2 * (side * T + t)) * W + j]
                            fy = buf[(SF + 2 * (side * T + t) + 1) * W + j]
                            ex = one - fx
                            sy = one - fy
                            buf[(SD + side * T + t) * W + j] = _fma(tex[p0 + W + 1], fy * fx, _fma(
                                tex[p0 + W], fy * ex, _fma(tex[p0 + 1], sy * fx, tex[p0] * (sy * ex))))
                else:
                    for j in range(W):
                        fj = _cast_like(j, one)
                        offx = buf[_OX * W + j]
                        offy = buf[_OY * W + j]
                        for side in range(2):
                            c = fj + offx if side == 0 else fj - offx
                            r = fi + offy if side == 0 else fi - offy
                            c = c if c > zero else zero
                            c = c if c < wm1 else wm1
                            r = r if r > zero else zero
                            r = r if r < hm1 else hm1
                            idx[(side * T + t) * W + j] = np.int32(r) * W32 + np.int32(c)
                    for j in range(W):
                        for side in range(2):
                            ii = idx[(side * T + t) * W + j]
                            buf[(SD + side * T + t) * W + j] = tex[tb + ii]
                            if n_tex:
                                look_i[b, k, side, t, i, j] = np.int32(b * HW) + ii
                for j in range(W):
                    offx = buf[_OX * W + j]
                    offy = buf[_OY * W + j]
                    kx = buf[_KX * W + j]
                    cx = buf[_CX * W + j]
                    cy = buf[_CY * W + j]
                    cz = buf[_CZ * W + j]
                    vx = buf[_VX * W + j]
                    vy = buf[_VY * W + j]
                    vz = buf[_VZ * W + j]
                    dqx = offx * mxw
                    dqy = offy * myh
                    for side in range(2):
                        sz = buf[(SD + side * T + t) * W + j]
                        qx = kx + dqx if side == 0 else kx - dqx
                        qy = ky + dqy if side == 0 else ky - dqy
                        dx = qx * sz - cx
                        dy = qy * sz - cy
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
                        buf[(SH + side * T + t) * W + j] = shc
                        hc = buf[(_HC0 + side) * W + j]
                        buf[(_HC0 + side) * W + j] = shc if shc > hc else hc     # the exact max (m)
            # ---- the max (exact, or relaxed) and its reverse coefficients per side -----------------------
            for j in range(W):
                for side in range(2):
                    low = buf[(_LOW0 + side) * W + j]
                    m = buf[(_HC0 + side) * W + j]
                    mv = buf[(SH + side * T) * W + j]            # the samples' max (τ = 0)
                    for t in range(1, T):
                        sv = buf[(SH + side * T + t) * W + j]
                        mv = sv if sv > mv else mv
                    if relaxed:
                        den = zero
                        num = zero
                        for t in range(T):
                            d = buf[(SH + side * T + t) * W + j] - m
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
                        corr = num / den
                        buf[(_HC0 + side) * W + j] = corr + m
                        buf[(_MV0 + side) * W + j] = m
                        buf[(_CNT0 + side) * W + j] = one / den      # inv_den
                        buf[(_CR0 + side) * W + j] = corr
                    else:
                        buf[(_MV0 + side) * W + j] = mv
                        cnt = zero
                        for t in range(T):
                            cnt = cnt + (one if buf[(SH + side * T + t) * W + j] == mv else zero)
                        buf[(_CNT0 + side) * W + j] = cnt
            # ---- the integral and its reverse to the horizons ------------------------------------------
            for j in range(W):
                hc0 = buf[_HC0 * W + j]
                hc1 = buf[_HC1 * W + j]
                h0 = -_facos(hc1, one, zero, fk, fhp, fpi, eps)
                h1 = _facos(hc0, one, zero, fk, fhp, fpi, eps)
                n_ang = buf[_NANG * W + j]
                cos_n = buf[_COSN * W + j]
                sin_n = buf[_SINN * W + j]
                plen_f = buf[_PLF * W + j]
                s0, c0 = _sincos(two * h0 - n_ang)
                s1, c1 = _sincos(two * h1 - n_ang)
                iarc0 = (cos_n + two * h0 * sin_n - _cast_like(c0, one)) / four
                iarc1 = (cos_n + two * h1 * sin_n - _cast_like(c1, one)) / four
                buf[_TOT * W + j] = buf[_TOT * W + j] + plen_f * (iarc0 + iarc1)
                t0 = _cast_like(s0, one)
                t1 = _cast_like(s1, one)
                g_h0 = plen_f * (sin_n + t0) * half
                g_h1 = plen_f * (sin_n + t1) * half
                g4_0 = g_h1 * _dfacos(hc0, one, zero, fk, fhp, eps, mhalf)
                g4_1 = -g_h0 * _dfacos(hc1, one, zero, fk, fhp, eps, mhalf)
                buf[_GH0 * W + j] = g4_0
                buf[_GH1 * W + j] = g4_1
                if n_n:
                    # the normal's part that does not go through the low horizons (_normal_reverse)
                    g_n = plen_f * (two * (h0 + h1) * buf[_CN * W + j] - t0 - t1) * quarter
                    buf[_SS1 * W + j] = g_n
                    buf[_SS2 * W + j] = one_m_fudge * (iarc0 + iarc1)
                for side in range(2):
                    g4 = g4_0 if side == 0 else g4_1
                    low = buf[(_LOW0 + side) * W + j]
                    if relaxed:
                        m = buf[(_MV0 + side) * W + j]
                        corr = buf[(_CR0 + side) * W + j]
                        g4w = g4 * buf[(_CNT0 + side) * W + j]
                        d_low = low - m
                        e_low = d_low * itau
                        if floor:
                            f = one if e_low > -efl else zero
                            e_low = e_low if e_low > -efl else -efl
                            e_low = _exp_like(e_low, one) * f
                        else:
                            e_low = _exp_like(e_low, one)
                        buf[(_GL0 + side) * W + j] = ((d_low - corr) * itau + one) * e_low * g4w
                        buf[(_GLS0 + side) * W + j] = g4w
                    else:
                        mv = buf[(_MV0 + side) * W + j]
                        dl = low - mv
                        gl = ((one if dl > zero else (-one if dl < zero else zero)) + one) * half
                        buf[(_GL0 + side) * W + j] = g4 * gl
                        buf[(_GLS0 + side) * W + j] = g4 * (one - gl) / buf[(_CNT0 + side) * W + j]
                buf[_SDX * W + j] = zero
                buf[_SDY * W + j] = zero
                buf[_SDZ * W + j] = zero
            # ---- sample level: the reverse of each side and step -----------------------------------------
            for t in range(T):
                for j in range(W):
                    bp = bpt[b, k, t, ir, j]
                    mins = buf[_MINS * W + j]
                    ssr = buf[_SSR * W + j]
                    s = bp + mins
                    s_ssr = s * ssr
                    cphi = cph[k, ir, j]
                    sphi = sph[k, ir, j]
                    offx = s_ssr * cphi
                    offy = s_ssr * (-sphi)
                    if not bil:
                        offx = np.rint(offx)
                        offy = np.rint(offy)
                    kx = buf[_KX * W + j]
                    cx = buf[_CX * W + j]
                    cy = buf[_CY * W + j]
                    cz = buf[_CZ * W + j]
                    vx = buf[_VX * W + j]
                    vy = buf[_VY * W + j]
                    vz = buf[_VZ * W + j]
                    dqx = offx * mxw
                    dqy = offy * myh
                    g_gx0 = zero
                    g_gy0 = zero
                    g_gx1 = zero
                    g_gy1 = zero
                    for side in range(2):
                        low = buf[(_LOW0 + side) * W + j]
                        shc = buf[(SH + side * T + t) * W + j]
                        if relaxed:
                            m = buf[(_MV0 + side) * W + j]
                            d = shc - m
                            e = d * itau
                            if floor:
                                f = one if e > -efl else zero
                                e = e if e > -efl else -efl
                                e = _exp_like(e, one) * f
                            else:
                                e = _exp_like(e, one)
                            corr = buf[(_CR0 + side) * W + j]
                            g_c = ((d - corr) * itau + one) * e * buf[(_GLS0 + side) * W + j]
                        else:
                            g_c = buf[(_GLS0 + side) * W + j] if shc == buf[(_MV0 + side) * W + j] else zero
                        sz = buf[(SD + side * T + t) * W + j]
                        qx = kx + dqx if side == 0 else kx - dqx
                        qy = ky + dqy if side == 0 else ky - dqy
                        dx = qx * sz - cx
                        dy = qy * sz - cy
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
                            gate = one if wq == wgt else zero
                            ifr = inv_fr
                        else:
                            wq = (R - fbase) / den_fr
                            sw = wq if wq > zero else zero
                            sw = sw if sw < one else one
                            wgt = sw if pos else (one if fbase < R else zero)
                            gate = one if ((wq >= zero) & (wq <= one) & pos) else zero
                            ifr = inv_den_fr
                        if n_n:
                            buf[(_GL0 + side) * W + j] = buf[(_GL0 + side) * W + j] + (g_c - g_c * wgt)
                        if need_smp:
                            g_q = g_c * (shc_raw - low) * gate * ifr
                            if n_R or n_fr:
                                gqq = g_q * wq
                                if n_R:
                                    buf[_AR * W + j] = buf[_AR * W + j] + (g_q - fr * gqq)
                                if n_fr:
                                    buf[_AFR * W + j] = buf[_AFR * W + j] - gqq * R
                            g_fa = (g_q if af >= eps else zero) / fbase
                            if n_thin:
                                buf[_ATHIN * W + j] = buf[_ATHIN * W + j] + g_fa * dz2 * (-tk)
                            if need_pos:
                                g_nd = g_c * wgt / dist
                                g_da = (g_nd * shc_raw if ad >= eps else zero) / dist
                                g_z2 = g_da + g_fa * tk2
                                g_xy2 = g_fa + g_da
                                g_dx = g_nd * vx - dx * g_xy2
                                g_dy = g_nd * vy - dy * g_xy2
                                g_dz = g_nd * vz - dz * g_z2
                                cf = g_dz + g_dx * qx + g_dy * qy
                                if n_tex:
                                    coef[b, k, side, t, i, j] = cf
                                buf[_SDX * W + j] = buf[_SDX * W + j] + g_dx
                                buf[_SDY * W + j] = buf[_SDY * W + j] + g_dy
                                buf[_SDZ * W + j] = buf[_SDZ * W + j] + g_dz
                                if need_gg:
                                    u = (_cast_like(j, one) + half) * iw
                                    gx_c = two * u - one
                                    gx = gx_c + offx * w2 if side == 0 else gx_c - offx * w2
                                    gy = gy_c + offy * h2 if side == 0 else gy_c - offy * h2
                                    ix = _fma(gx + one, wh, -half)
                                    iy = _fma(gy + one, hh, -half)
                                    gmx = wh if ((ix > zero) & (ix < wm1)) else zero
                                    gmy = hh if ((iy > zero) & (iy < hm1)) else zero
                                    p0 = tb + idx[(side * T + t) * W + j]
                                    fx = buf[(SF + 2 * (side * T + t)) * W + j]
                                    fy = buf[(SF + 2 * (side * T + t) + 1) * W + j]
                                    v00 = tex[p0]
                                    v01 = tex[p0 + 1]
                                    v10 = tex[p0 + W]
                                    v11 = tex[p0 + W + 1]
                                    gix = ((one - fy) * (v01 - v00) + fy * (v11 - v10)) * gmx * cf
                                    giy = ((one - fx) * (v10 - v00) + fx * (v11 - v01)) * gmy * cf
                                    ggx = gix + g_dx * sz * hx
                                    ggy = giy + g_dy * sz * hy
                                    if side == 0:
                                        g_gx0 = ggx
                                        g_gy0 = ggy
                                    else:
                                        g_gx1 = ggx
                                        g_gy1 = ggy
                    if need_gg:
                        g_offx = (g_gx0 - g_gx1) * w2
                        g_offy = (g_gy0 - g_gy1) * h2
                        g_sssr = g_offx * cphi - g_offy * sphi
                        g_s = g_sssr * ssr
                        if n_sdp:
                            buf[_ASDP * W + j] = buf[_ASDP * W + j] + g_s * bp * lgb[k, t, ir, j]
                        gssr = g_sssr * s - g_s * mins / ssr
                        if n_R:
                            buf[_AR * W + j] = buf[_AR * W + j] + gssr * ssr / R
                        if n_z:
                            buf[_AZ * W + j] = buf[_AZ * W + j] - gssr * ssr / buf[_Z * W + j]
            # ---- pixel level of the slice: the centre depth and the normal ---------------------------------
            for j in range(W):
                if need_pos and n_z:
                    buf[_AZ * W + j] = buf[_AZ * W + j] - (buf[_KX * W + j] * buf[_SDX * W + j] +
                                                           ky * buf[_SDY * W + j] + buf[_SDZ * W + j])
                if n_n:
                    n_ang = buf[_NANG * W + j]
                    plen_f = buf[_PLF * W + j]
                    cos_n = buf[_COSN * W + j]
                    g_n = buf[_SS1 * W + j] - buf[_SA * W + j] * buf[_GL0 * W + j] - \
                        buf[_SB * W + j] * buf[_GL1 * W + j]
                    g_cos = plen_f * half + g_n * buf[_SGN * W + j] * _dfacos(cos_n, one, zero, fk, fhp, eps, mhalf)
                    plen = buf[_PLEN * W + j]
                    plen2 = buf[_PLEN2 * W + j]
                    cos_q = buf[_COSQ * W + j]
                    pc = plen if plen > lenf else lenf
                    g_r = g_cos if cos_q == cos_n else zero
                    g_pdv = g_r / pc
                    g_plen = buf[_SS2 * W + j] - (g_r * cos_q / pc if plen >= lenf else zero)
                    g_pl = g_plen / plen if plen2 >= eps else zero
                    gpx = g_pl * buf[_PX * W + j] + g_pdv * buf[_VX * W + j]
                    gpy = g_pl * buf[_PY * W + j] + g_pdv * buf[_VY * W + j]
                    gpz = g_pl * buf[_PZ * W + j] + g_pdv * buf[_VZ * W + j]
                    axx = buf[_AXX * W + j]
                    axy = buf[_AXY * W + j]
                    axz = buf[_AXZ * W + j]
                    dot = axx * gpx + axy * gpy + axz * gpz
                    buf[_AN0 * W + j] = buf[_AN0 * W + j] + (gpx - axx * dot)
                    buf[_AN1 * W + j] = buf[_AN1 * W + j] + (gpy - axy * dot)
                    buf[_AN2 * W + j] = buf[_AN2 * W + j] + (gpz - axz * dot)
        for j in range(W):
            out[b, i, j] = buf[_TOT * W + j]
        if n_z:
            for j in range(W):
                J[b, 0, i, j] = buf[_AZ * W + j]
        if n_n:
            for j in range(W):
                J[b, 1, i, j] = buf[_AN0 * W + j]
                J[b, 2, i, j] = buf[_AN1 * W + j]
                J[b, 3, i, j] = buf[_AN2 * W + j]
        if n_R:
            for j in range(W):
                J[b, 4, i, j] = buf[_AR * W + j]
        if n_fr:
            for j in range(W):
                J[b, 5, i, j] = buf[_AFR * W + j]
        if n_sdp:
            for j in range(W):
                J[b, 6, i, j] = buf[_ASDP * W + j]
        if n_thin:
            for j in range(W):
                J[b, 7, i, j] = buf[_ATHIN * W + j]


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


def pass_jacobians(tex, d_c, nrm, noise, consts, effr, fr, sdp, thin, H: int, W: int, slices: int, steps: int,
                   lookup: str, tau: float, soft_edge: bool, period: int, needs: dict):
    """The values and the hand-derived per-pixel derivatives of :class:`ssao_torch._gtao_chunk._GTAOPass`'s
    forward in one pass (:func:`_grad_kernel`; the formulas of ``_slice_reverse`` and
    ``_normal_reverse``, to rounding). Inputs as :func:`slice_sums`; ``needs``: which derivatives
    (keys ``tex, z, n, R, fr, sdp, thin``).

    Returns ``(total (B, H, W), J (B, 8, H, W), coef, look)``: ``J``'s channels as
    ``_gtao_chunk``'s (centre z scaled by ``_CENTER_Z_SCALE``, normal ×3, effective radius, falloff
    range, distribution power, thin-occluder compensation; 0 where not needed); with
    ``needs["tex"]`` ``coef (B, K, 2, T, H, W)`` the derivative to each sample's read depth and
    ``look`` its lookup — the flat texel index ``(B, K, 2, T, H, W)`` int32 (nearest) or the
    ``grid_sample`` point ``(B, K, 2, T, H, W, 2)`` (bilinear); else ``None, None``."""
    dtype = d_c.dtype
    B = d_c.shape[0]
    K, T = slices, steps
    with torch.no_grad():
        P = max(1, min(int(period), H))
        cph, sph, bpt = _tables(noise, sdp.detach(), slices, steps, P, dtype)
        lgb = _log_base(noise, slices, steps, P, dtype)
        texp = torch.cat((tex.detach().reshape(B, H * W), tex.new_zeros(B, W + 1)), dim=1)
        prm = torch.stack((consts[:, 0], consts[:, 1], consts[:, 2], consts[:, 3], effr, fr, thin), dim=1)
        out = torch.empty(B, H, W, dtype=dtype)
        J = torch.zeros(B, 8, H, W, dtype=dtype)
        bil = lookup == "bilinear"
        e6, e7 = (0,) * 6, (0,) * 7
        tx = bool(needs["tex"])
        coef = torch.empty((B, K, 2, T, H, W) if tx else e6, dtype=dtype)
        look_i = torch.empty((B, K, 2, T, H, W) if tx and not bil else e6, dtype=torch.int32)
        look_g = torch.empty((B, K, 2, T, H, W, 2) if tx and bil else e7, dtype=dtype)
        relaxed = tau > 0.0
        from .gtao import _EXP_FLOOR
        floor = relaxed and _EXP_FLOOR * tau < 2.5
        flg = np.array([H, W, slices, steps, int(bil), int(relaxed), int(floor), int(soft_edge), P]
                       + [int(bool(needs[k])) for k in ("tex", "z", "n", "R", "fr", "sdp", "thin")], dtype=np.int64)
        args = (_np(texp.reshape(-1)), _np(d_c.detach().reshape(B, H, W)), _np(nrm.detach()),
                _constants(dtype, H, W, tau), _np(prm.detach().contiguous()), _np(cph), _np(sph), _np(bpt), _np(lgb),
                flg, _np(out), _np(J), _np(coef), _np(look_i), _np(look_g))
        _blocks(lambda q0, q1, _b, *a: _grad_kernel(q0, q1, *a), B * H, args)
    if not needs["tex"]:
        return out, J, None, None
    return out, J, coef, (look_g if bil else look_i)


def _log_base(noise, slices: int, steps: int, P: int, dtype) -> torch.Tensor:
    """``log(base) (K, T, P, W)`` of the step distances' bases (:func:`_tables`), 0 where the base
    is 0 (``pow``'s exponent gradient there, as ``_gtao_chunk``)."""
    from .gtao import _R1

    nz = noise[:P]
    n_sample = nz[..., 1].reshape(1, 1, P, -1)
    ks = torch.arange(slices, dtype=dtype).view(slices, 1, 1, 1)
    js = torch.arange(steps, dtype=dtype).view(1, steps, 1, 1)
    sn = n_sample + (ks + js * steps) * _R1
    sn = sn - torch.floor(sn)
    base = (js + sn) / steps
    return torch.where(base > 0, torch.log(torch.where(base > 0, base, 1.0)), 0.0).contiguous()
