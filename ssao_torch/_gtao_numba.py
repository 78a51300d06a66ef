"""The fused CPU kernel of the GTAO pass: its values and its hand-derived derivatives (private; Numba).

One kernel, :func:`_kernel`, computes what :func:`ssao_torch.gtao._chunk_sum` computes chunk by
chunk — per pixel ``Σ_k projectedNormalVecLength · (iarc0 + iarc1)`` over the slices — in one
pass over the image: per tile of pixels and slice, the slice-level terms (view vector, slice
plane, projected normal, low horizons), then per step the two sides' sample offsets, their
texel reads and the falloff-weighted horizon cosines, the per-side max (τ = 0) or the relaxed
max (τ > 0, the same ``m + Σ e·(v − m)/Σ e`` with the exponents floored at −60 as
:func:`ssao_torch.gtao._smooth_max`), and the analytic integral. With its gradient switch it
also runs, per slice right after the samples, the reverse pass of
:func:`ssao_torch._gtao_chunk._slice_reverse` and ``_normal_reverse`` with output gradient 1
(the same formulas and autograd conventions: ties of the exact max split as ``maximum``/``amax``
split them, clamps pass the gradient at their bounds, the square roots' floors): the per-pixel
``J`` and, with a depth gradient, each sample's derivative to the depth it read and its lookup.
Nothing of sample size is written to memory except those per-sample outputs (the torch path:
~40 elementwise passes over ``2 · slices · steps`` values per pixel, as many again for the
reverse).

* :func:`slice_sums` — every graph-free forward on the CPU (:func:`ssao_torch.gtao._gtao`'s eager
  no-grad forward and the compiled no-grad forward's opaque op ``ssao_torch::gtao_slice_sums``);
* :func:`pass_jacobians` — the forward of the hand-derived backward
  (:class:`ssao_torch._gtao_chunk._GTAOPass`): the backward is then ``g · J`` and, with a depth
  gradient, the texture's: :func:`scatter_texture` (nearest: one pass, ``index_add_``'s order) or
  ``grid_sampler_2d_backward`` (bilinear) per row block.

Both where :func:`usable` (Numba enabled, plain CPU float32/float64 tensors, not under
``torch.compile`` / ``torch.func``); the torch path (:func:`~ssao_torch.gtao._chunk_sum` and its
hand reverse) stays the reference and runs elsewhere (CUDA, ``SSAO_TORCH_NUMBA=0`` on the CPU).

Same formulas, same order of operations, in the tensors' dtype; where the torch path calls a
transcendental function the kernel either takes the torch path's own values or its own:

* the slice directions ``cos φ, sin φ`` and the step distances ``base^SampleDistributionPower``
  (and ``log base``) depend only on the noise (periodic: 64×64 for ``"hilbert"``, 4×4 ``"tile4"``,
  1×1 ``"none"``), the slice, the step and the view: they are computed by torch with the torch
  path's ops on one period of rows (:func:`_tables`) and read by the kernel, so the sample
  offsets — and with ``lookup="nearest"`` the texels they round to — are the torch path's;
* ``sin``/``cos`` of the projected normal's angle and of the integral's ``2h − n`` are computed in
  float64 (:func:`_sincos`: a Cody–Waite reduction by π/2 and Taylor polynomials, arithmetic
  only, so that the loops vectorise; within ~1 float64 ulp) and rounded to the dtype; the relaxed
  max's ``exp`` is :mod:`ssao_torch._ssao_numba`'s arithmetic one (float32: within one ulp);
* the bilinear lookup rounds as ``grid_sample``'s CPU kernel (its fused multiply-adds).

So the results agree with the torch path to rounding, not bit for bit (``tests/test_gtao_numba.py``;
measured on the synthetic 48×64 G-buffer: values and every gradient within 1e-13 relative in
float64; in float32 the values within 5e-5 and the gradients as far from the float64 truth as
the torch path's own float32 ones; a reviewer's rough random scenes and exact planes reached 1e-7
relative at single pixels of the normal's gradient in float64 — conditioning, not a formula:
FastACos' ``1/sqrt(1 − |x|)`` near ±1 amplifies rounding, and moving the depth by 1 ± 1e-15
moves the torch path itself by up to 3e-8 there). Non-finite inputs (possible with ``validate=False``) never
index out of bounds (a NaN coordinate reads texel 0); their values may differ from the torch
path's.

Layout: tiles of :data:`_TL` pixels of one image row; per tile a flat scratch buffer whose rows
sit at constant offsets, per-side-and-step rows in their own small arrays, the two sides' loops
outside the pixel loops and no branch inside a pixel loop (switches select whole loops), so that
LLVM vectorises every per-pixel loop (checked in its IR: the pixel, slice, sample, integral and
reverse loops are 8-wide in float32); the texel reads are scalar gathers. Rows are split into
``nb`` contiguous blocks (``nb`` = torch's intra-op thread count), one serial kernel call per
block on a Python thread pool (the kernel releases the GIL), as :mod:`ssao_torch._ssao_numba`.
Compiled once per dtype and machine (Numba's cache).
"""
from __future__ import annotations

import numpy as np
import torch

from . import _numba
from ._ssao_numba import _blocks, _cast_like, _exp_like, _fma, _np

__all__ = ["usable", "slice_sums", "pass_jacobians", "scatter_texture"]

#: the largest flat index + 1 of the kernel's int32 texel indices
_MAX_INDEX = 2 ** 31 - 1


def usable(*tensors) -> bool:
    """True if the kernel may run on these tensors: :func:`ssao_torch._numba.plain_cpu` (Numba
    enabled, not under ``torch.compile`` or a ``torch.func`` transform, plain CPU tensors) and
    float32/float64; any 4-D tensor (the texture, but also the normals: conservative) whose
    padded size ``numel + B·(W + 1)`` passes 2^31 − 1 sends the call to the torch path (the texel
    indices are int32)."""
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
    n = q - 4.0 * np.floor(q * 0.25)            # the quadrant 0..3, in floating point (no int64 conversion:
    sw = (n == 1.0) | (n == 3.0)                 # AVX2 has no packed one, the loop would not vectorise)
    sn = c if sw else s
    cs = s if sw else c
    sin_v = -sn if n >= 2.0 else sn
    cos_v = -cs if (n == 1.0) | (n == 2.0) else cs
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


@_numba.njit(inline="always", error_model="numpy")
def _dfacos(x, one, zero, fk, fhp, eps, mhalf):  # pragma: no cover - compiled
    """d/dx of :func:`_facos` as autograd differentiates it (:func:`ssao_torch._gtao_chunk._dfacos`:
    0 at ``x = 0``, the ``sqrt`` floor's gradient 0 below ``eps``; the ``x < 0`` branch ``π − res``
    has the same slope)."""
    a = abs(x)
    one_m = one - a
    sq = np.sqrt(one_m if one_m > eps else eps)
    dsq = mhalf / sq if one_m >= eps else zero
    dres = fk * sq + (fk * a + fhp) * dsq
    return dres if x != zero else zero


#: pixels per tile: every scratch row below is this long, so that the rows sit at constant offsets
_TL = 64

# scratch rows (each _TL long) of one tile: pixel terms, slice terms, per-step terms, accumulators
(_Z, _KX, _CX, _CY, _CZ, _VX, _VY, _VZ, _SSR, _MINS, _TOT,
 _PLF, _COSN, _NANG, _SINN, _LOW0, _LOW1, _HC0, _HC1, _MV0, _MV1,
 _AXX, _AXY, _AXZ, _PX, _PY, _PZ, _PLEN, _PLEN2, _COSQ, _SGN, _SA, _SB, _CN,
 _DEN0, _DEN1, _NUM0, _NUM1, _CR0, _CR1, _G40, _G41, _GL0, _GL1, _SH0, _SH1, _GN, _GP,
 _OX, _OY, _GC0, _GC1, _CF0, _CF1, _GX0, _GX1, _GY0, _GY1,
 _SDX, _SDY, _SDZ, _AZ, _AN0, _AN1, _AN2, _AR, _AFR, _ASDP, _ATHIN, _FA0, _FA1, _WG0, _WG1) = range(73)
_NROWS = 73

# the constants array (dtype): indices
(_C_CZS, _C_PI, _C_PIH, _C_FPI, _C_FHP, _C_FK, _C_CLOSE, _C_FUDGE, _C_EPS, _C_LEN, _C_IW, _C_IH, _C_2W, _C_2H,
 _C_WH, _C_HH, _C_HALF, _C_ONE, _C_ZERO, _C_WM1, _C_HM1, _C_TWO, _C_FOUR, _C_ITAU, _C_FLOOR) = range(25)

#: the kernel's switches: ``flg[0:9]`` the pass, ``flg[9:17]`` the derivatives
_F_TEX, _F_Z, _F_N, _F_R, _F_FR, _F_SDP, _F_THIN, _F_GRAD = range(9, 17)


@_numba.njit(inline="always", error_model="numpy")
def _relax(v, m, itau, floor, efl, one, zero):  # pragma: no cover - compiled
    """``exp((v − m)/τ)`` as :func:`ssao_torch.gtao._smooth_max` (exponent floored at ``−efl``,
    and then the weight exactly 0, where ``floor``)."""
    e = (v - m) * itau
    if floor:
        f = one if e > -efl else zero
        e = e if e > -efl else -efl
        return _exp_like(e, one) * f
    return _exp_like(e, one)


@_numba.njit(inline="always", error_model="numpy")
def _falloff(fbase, R, inv_fr, den_fr, soft, pos, one, zero):  # pragma: no cover - compiled
    """``(q, clamp(q, 0, 1), weight)`` of :func:`ssao_torch.gtao._horizons`' falloff: ``q = (R −
    falloffBase)·(1/fr_abs)`` (every falloff range > 0: ``soft``) or ``/ den`` (both branches, the
    hard edge ``[falloffBase < R]`` where ``fr_abs <= 0``: ``not pos``)."""
    num = R - fbase
    wq = num * inv_fr if soft else num / den_fr
    wcl = wq if wq > zero else zero
    wcl = wcl if wcl < one else one
    return wq, wcl, (wcl if (soft | pos) else (one if fbase < R else zero))


@_numba.njit(inline="always", error_model="numpy")
def _horizon_cos(buf, j, side, sz, mxw, myh, ky, tk2, R, inv_fr, den_fr, soft, pos, eps, one,
                 zero):  # pragma: no cover - compiled
    """Pixel ``j``'s sample on ``side`` (0: + offset, 1: −) with read depth ``sz``: ``(horizon cosine
    lerped to the low horizon by the falloff weight, the raw cosine, the sample distance, the
    falloff distance, the two sqrt arguments)`` — :func:`ssao_torch.gtao._horizons`' ops in order;
    the offsets, pixel terms and low horizons from the tile's scratch rows."""
    dqx = buf[_OX * _TL + j] * mxw
    dqy = buf[_OY * _TL + j] * myh
    kx = buf[_KX * _TL + j]
    qx = kx + dqx if side == 0 else kx - dqx
    qy = ky + dqy if side == 0 else ky - dqy
    dx = qx * sz - buf[_CX * _TL + j]
    dy = qy * sz - buf[_CY * _TL + j]
    dz = sz - buf[_CZ * _TL + j]
    dz2 = dz * dz
    dxy2 = dx * dx + dy * dy
    ad = dxy2 + dz2
    dist = np.sqrt(ad if ad > eps else eps)
    shc_raw = (dx * buf[_VX * _TL + j] + dy * buf[_VY * _TL + j] + dz * buf[_VZ * _TL + j]) / dist
    af = dxy2 + dz2 * tk2
    fbase = np.sqrt(af if af > eps else eps)
    wgt = _falloff(fbase, R, inv_fr, den_fr, soft, pos, one, zero)[2]
    low = buf[(_LOW0 + side) * _TL + j]
    return (shc_raw - low) * wgt + low, shc_raw, dist, fbase, ad, af


@_numba.njit(error_model="numpy")
def _kernel(q0, q1, tex, dc, nrm, cst, prm, cph, sph, bpt, lgb, flg, out, J, coef, look_i,
            look_g):  # pragma: no cover - compiled
    """Image rows ``q0 .. q1`` of the ``B·H`` rows: ``out[b, i, :]`` = Σ over the slices and, with
    ``flg[_F_GRAD]``, the per-pixel reverse pass of :func:`ssao_torch._gtao_chunk._slice_reverse` /
    ``_normal_reverse`` with output gradient 1.

    ``tex (B·(H·W + W + 1),)`` the views' sample depths, flat (background far; ``W + 1`` texels of
    padding per view that the bilinear reads past the right or bottom edge touch with weight 0);
    ``dc (B, H, W)`` centre depths; ``nrm (B, 3, H, W)`` (XeGTAO space, unit); ``cst``:
    :func:`_constants`; ``prm (B, 7)``: ``NDCToViewMul.xy, NDCToViewAdd.xy``, effective radius,
    falloff range, thin-occluder compensation; ``cph, sph (K, P, W)``: the slices' ``cos φ, sin φ``
    for the rows ``i mod P``; ``bpt (B, K, T, P, W)``: ``base^SampleDistributionPower``; ``lgb (K, T,
    P, W)``: ``log(base)`` (0 at base 0); ``flg``: ``[H, W, K, T, bilinear, relaxed, floor, soft
    edge, P, need tex, z, n, R, fr, sdp, thin, grad]``.

    Outputs (gradients): ``J (B, 8, H, W)`` (the needed channels written, the others left as they
    are) and with ``need tex`` per sample ``coef (B, K, 2, T, H, W)`` (the derivative to the depth
    read) and its lookup: ``look_i`` the flat texel index (nearest, ``b·H·W`` included) or ``look_g
    (B, K, 2, T, H, W, 2)`` the ``grid_sample`` point (bilinear)."""
    H, W, K, T = flg[0], flg[1], flg[2], flg[3]
    bil, relaxed, floor, soft, P = flg[4] != 0, flg[5] != 0, flg[6] != 0, flg[7] != 0, flg[8]
    grad = flg[_F_GRAD] != 0
    n_tex, n_z, n_n, n_R, n_fr, n_sdp, n_thin = (flg[_F_TEX] != 0, flg[_F_Z] != 0, flg[_F_N] != 0, flg[_F_R] != 0,
                                                 flg[_F_FR] != 0, flg[_F_SDP] != 0, flg[_F_THIN] != 0)
    n_sdp = n_sdp and bil
    need_gg = grad and bil and (n_z or n_R or n_sdp)
    need_pos = n_tex or n_z or need_gg               # the reverse through the sample positions
    czs, pih, fpi, fhp, fk, close, fudge, eps, lenf = (cst[_C_CZS], cst[_C_PIH], cst[_C_FPI], cst[_C_FHP],
                                                       cst[_C_FK], cst[_C_CLOSE], cst[_C_FUDGE], cst[_C_EPS],
                                                       cst[_C_LEN])
    iw, ih, w2, h2, wh, hh, half, one, zero = (cst[_C_IW], cst[_C_IH], cst[_C_2W], cst[_C_2H], cst[_C_WH],
                                               cst[_C_HH], cst[_C_HALF], cst[_C_ONE], cst[_C_ZERO])
    wm1, hm1, two, four, itau, efl = cst[_C_WM1], cst[_C_HM1], cst[_C_TWO], cst[_C_FOUR], cst[_C_ITAU], cst[_C_FLOOR]
    mhalf = -half
    three = two + one
    quarter = one / four
    one_m_fudge = one - fudge
    ninf = -one / zero
    buf = np.zeros(_NROWS * _TL, dtype=dc.dtype)
    s_sz = np.zeros((2 * T, _TL), dtype=dc.dtype)          # per side and step: the depth read,
    s_shc = np.zeros((2 * T, _TL), dtype=dc.dtype)         # the horizon cosine,
    s_fx = np.zeros((2 * T, _TL), dtype=dc.dtype)          # the bilinear fractions,
    s_fy = np.zeros((2 * T, _TL), dtype=dc.dtype)
    s_ix = np.zeros((2 * T, _TL), dtype=np.int32)          # the texel index (bilinear: the top-left corner)
    s_v = np.zeros((4, _TL), dtype=dc.dtype)               # bilinear corners (the grid gradient)
    g_rows = 2 * T if grad else 1                          # with gradients, kept for the reverse:
    s_raw = np.zeros((g_rows, _TL), dtype=dc.dtype)        # the horizon cosine before the falloff,
    s_dist = np.zeros((g_rows, _TL), dtype=dc.dtype)       # the sample distance,
    s_fb = np.zeros((g_rows, _TL), dtype=dc.dtype)         # the falloff distance,
    s_ok = np.zeros((g_rows, _TL), dtype=dc.dtype)         # 1 where the sqrt floors did not act (else 0 / 1 / 2 / 3)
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
        ifr = inv_fr if soft else inv_den_fr
        tk = thin + one
        tk2 = tk * tk
        fi = _cast_like(i, one)
        v = (fi + half) * ih
        ky = my * v + ay
        mxw = mx * iw
        myh = my * ih
        hx = mx * half
        hy = my * half
        gy_c = two * v - one
        tb = b * (HW + W + 1)
        ir = i % P
        for j0 in range(0, W, _TL):
            L = min(_TL, W - j0)
            # ---- (1) pixel terms -----------------------------------------------------------------------
            for j in range(L):
                u = (_cast_like(j0 + j, one) + half) * iw
                z = dc[b, i, j0 + j] * czs
                kx = mx * u + ax
                cx = kx * z
                cy = ky * z
                n2 = cx * cx + cy * cy + z * z
                n2 = n2 if n2 > eps else eps
                inv_c = one / np.sqrt(n2)
                ssr = R / (z * mxw)
                buf[_Z * _TL + j] = z
                buf[_KX * _TL + j] = kx
                buf[_CX * _TL + j] = cx
                buf[_CY * _TL + j] = cy
                buf[_CZ * _TL + j] = z
                buf[_VX * _TL + j] = -cx * inv_c
                buf[_VY * _TL + j] = -cy * inv_c
                buf[_VZ * _TL + j] = -z * inv_c
                buf[_SSR * _TL + j] = ssr
                buf[_MINS * _TL + j] = close / ssr
                buf[_TOT * _TL + j] = zero
                buf[_AZ * _TL + j] = zero
                buf[_AN0 * _TL + j] = zero
                buf[_AN1 * _TL + j] = zero
                buf[_AN2 * _TL + j] = zero
                buf[_AR * _TL + j] = zero
                buf[_AFR * _TL + j] = zero
                buf[_ASDP * _TL + j] = zero
                buf[_ATHIN * _TL + j] = zero
            for k in range(K):
                # ---- (2) slice terms -------------------------------------------------------------------
                for j in range(L):
                    cphi = cph[k, ir, j0 + j]
                    sphi = sph[k, ir, j0 + j]
                    vx = buf[_VX * _TL + j]
                    vy = buf[_VY * _TL + j]
                    vz = buf[_VZ * _TL + j]
                    nx = nrm[b, 0, i, j0 + j]
                    ny = nrm[b, 1, i, j0 + j]
                    nz = nrm[b, 2, i, j0 + j]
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
                    buf[_PLF * _TL + j] = plen + fudge * (one - plen)
                    buf[_COSN * _TL + j] = cos_n
                    buf[_NANG * _TL + j] = n_ang
                    buf[_SINN * _TL + j] = _cast_like(s_n, one)
                    buf[_LOW0 * _TL + j] = low0
                    buf[_LOW1 * _TL + j] = low1
                    buf[_MV0 * _TL + j] = ninf
                    buf[_MV1 * _TL + j] = ninf
                    buf[_AXX * _TL + j] = axx
                    buf[_AXY * _TL + j] = axy
                    buf[_AXZ * _TL + j] = axz
                    buf[_PX * _TL + j] = px
                    buf[_PY * _TL + j] = py
                    buf[_PZ * _TL + j] = pz
                    buf[_PLEN * _TL + j] = plen
                    buf[_PLEN2 * _TL + j] = plen2
                    buf[_COSQ * _TL + j] = cos_q
                    buf[_SGN * _TL + j] = sign_n
                    buf[_SA * _TL + j] = _cast_like(s_a, one)
                    buf[_SB * _TL + j] = _cast_like(s_b, one)
                    buf[_CN * _TL + j] = _cast_like(c_n, one)
                # ---- (3) per step: offsets, lookups, horizon cosines; the samples' max ----------------------
                for t in range(T):
                    r0 = t
                    r1 = T + t
                    for j in range(L):
                        s = bpt[b, k, t, ir, j0 + j] + buf[_MINS * _TL + j]
                        s_ssr = s * buf[_SSR * _TL + j]
                        offx = s_ssr * cph[k, ir, j0 + j]
                        offy = s_ssr * (-sph[k, ir, j0 + j])
                        if not bil:
                            offx = np.rint(offx)
                            offy = np.rint(offy)
                        buf[_OX * _TL + j] = offx
                        buf[_OY * _TL + j] = offy
                    if bil:
                        for side in range(2):
                            for j in range(L):
                                u = (_cast_like(j0 + j, one) + half) * iw
                                gx_c = two * u - one
                                ox2 = buf[_OX * _TL + j] * w2
                                oy2 = buf[_OY * _TL + j] * h2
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
                                rr = r0 if side == 0 else r1
                                s_fx[rr, j] = ix - x0
                                s_fy[rr, j] = iy - y0
                                s_ix[rr, j] = np.int32(y0) * W32 + np.int32(x0)
                        for side in range(2):
                            for j in range(L):                          # the texel reads (scalar gathers)
                                rr = r0 if side == 0 else r1
                                p0 = tb + s_ix[rr, j]
                                fx = s_fx[rr, j]
                                fy = s_fy[rr, j]
                                ex = one - fx
                                sy = one - fy
                                s_sz[rr, j] = _fma(tex[p0 + W + 1], fy * fx, _fma(
                                    tex[p0 + W], fy * ex, _fma(tex[p0 + 1], sy * fx, tex[p0] * (sy * ex))))
                    else:
                        for side in range(2):
                            for j in range(L):
                                fj = _cast_like(j0 + j, one)
                                offx = buf[_OX * _TL + j]
                                offy = buf[_OY * _TL + j]
                                c = fj + offx if side == 0 else fj - offx
                                r = fi + offy if side == 0 else fi - offy
                                c = c if c > zero else zero         # clamp to the image (NaN → 0)
                                c = c if c < wm1 else wm1
                                r = r if r > zero else zero
                                r = r if r < hm1 else hm1
                                s_ix[r0 if side == 0 else r1, j] = np.int32(r) * W32 + np.int32(c)
                        for j in range(L):
                            s_sz[r0, j] = tex[tb + s_ix[r0, j]]
                            s_sz[r1, j] = tex[tb + s_ix[r1, j]]
                    if grad:                                        # (two loops: no branch in a pixel loop)
                        for side in range(2):
                            for j in range(L):
                                rr = r0 if side == 0 else r1
                                shc, shc_raw, dist, fbase, ad, af = _horizon_cos(
                                    buf, j, side, s_sz[rr, j], mxw, myh, ky, tk2, R, inv_fr, den_fr, soft, pos, eps,
                                    one, zero)
                                s_shc[rr, j] = shc
                                s_raw[rr, j] = shc_raw
                                s_dist[rr, j] = dist
                                s_fb[rr, j] = fbase
                                s_ok[rr, j] = (one if ad >= eps else zero) + (two if af >= eps else zero)
                                mv = buf[(_MV0 + side) * _TL + j]
                                buf[(_MV0 + side) * _TL + j] = shc if shc > mv else mv
                    else:
                        for side in range(2):
                            for j in range(L):
                                rr = r0 if side == 0 else r1
                                shc = _horizon_cos(buf, j, side, s_sz[rr, j], mxw, myh, ky, tk2, R, inv_fr, den_fr,
                                                   soft, pos, eps, one, zero)[0]
                                s_shc[rr, j] = shc
                                mv = buf[(_MV0 + side) * _TL + j]
                                buf[(_MV0 + side) * _TL + j] = shc if shc > mv else mv
                # ---- (4) the per-side max (exact or relaxed) ------------------------------------------------
                for side in range(2):
                    for j in range(L):
                        low = buf[(_LOW0 + side) * _TL + j]
                        mv = buf[(_MV0 + side) * _TL + j]
                        buf[(_HC0 + side) * _TL + j] = mv if mv > low else low   # m (XeGTAO's max)
                        buf[(_DEN0 + side) * _TL + j] = zero
                        buf[(_NUM0 + side) * _TL + j] = zero
                if relaxed:
                    for t in range(T):
                        for side in range(2):
                            for j in range(L):
                                m = buf[(_HC0 + side) * _TL + j]
                                sv = s_shc[t if side == 0 else T + t, j]
                                e = _relax(sv, m, itau, floor, efl, one, zero)
                                buf[(_DEN0 + side) * _TL + j] = buf[(_DEN0 + side) * _TL + j] + e
                                buf[(_NUM0 + side) * _TL + j] = buf[(_NUM0 + side) * _TL + j] + (sv - m) * e
                    for side in range(2):
                        for j in range(L):
                            low = buf[(_LOW0 + side) * _TL + j]
                            m = buf[(_HC0 + side) * _TL + j]
                            e_low = _relax(low, m, itau, floor, efl, one, zero)
                            den = buf[(_DEN0 + side) * _TL + j] + e_low
                            corr = (buf[(_NUM0 + side) * _TL + j] + e_low * (low - m)) / den
                            buf[(_DEN0 + side) * _TL + j] = one / den       # 1 / Σ e
                            buf[(_CR0 + side) * _TL + j] = corr
                            buf[(_SH0 + side) * _TL + j] = m                 # the shift m
                            buf[(_HC0 + side) * _TL + j] = corr + m
                elif grad:
                    for t in range(T):                               # ties with the samples' max (amax's rule)
                        for side in range(2):
                            for j in range(L):
                                sv = s_shc[t if side == 0 else T + t, j]
                                hit = one if sv == buf[(_MV0 + side) * _TL + j] else zero
                                buf[(_DEN0 + side) * _TL + j] = buf[(_DEN0 + side) * _TL + j] + hit
                # ---- (5) the integral; its reverse to the horizons -------------------------------------------
                for j in range(L):
                    hc0 = buf[_HC0 * _TL + j]
                    hc1 = buf[_HC1 * _TL + j]
                    h0 = -_facos(hc1, one, zero, fk, fhp, fpi, eps)
                    h1 = _facos(hc0, one, zero, fk, fhp, fpi, eps)
                    n_ang = buf[_NANG * _TL + j]
                    cos_n = buf[_COSN * _TL + j]
                    sin_n = buf[_SINN * _TL + j]
                    plen_f = buf[_PLF * _TL + j]
                    s0, c0 = _sincos(two * h0 - n_ang)
                    s1, c1 = _sincos(two * h1 - n_ang)
                    iarc0 = (cos_n + two * h0 * sin_n - _cast_like(c0, one)) / four
                    iarc1 = (cos_n + two * h1 * sin_n - _cast_like(c1, one)) / four
                    buf[_TOT * _TL + j] = buf[_TOT * _TL + j] + plen_f * (iarc0 + iarc1)
                    t0 = _cast_like(s0, one)
                    t1 = _cast_like(s1, one)
                    g_h0 = plen_f * (sin_n + t0) * half
                    g_h1 = plen_f * (sin_n + t1) * half
                    buf[_G40 * _TL + j] = g_h1 * _dfacos(hc0, one, zero, fk, fhp, eps, mhalf)
                    buf[_G41 * _TL + j] = -g_h0 * _dfacos(hc1, one, zero, fk, fhp, eps, mhalf)
                    buf[_GN * _TL + j] = plen_f * (two * (h0 + h1) * buf[_CN * _TL + j] - t0 - t1) * quarter
                    buf[_GP * _TL + j] = one_m_fudge * (iarc0 + iarc1)
                if not grad:
                    continue
                # ---- (6) the max's reverse: the low horizon's share and the samples' factor ------------------
                if relaxed:
                    for side in range(2):
                        for j in range(L):
                            low = buf[(_LOW0 + side) * _TL + j]
                            m = buf[(_SH0 + side) * _TL + j]
                            corr = buf[(_CR0 + side) * _TL + j]
                            g4w = buf[(_G40 + side) * _TL + j] * buf[(_DEN0 + side) * _TL + j]
                            e_low = _relax(low, m, itau, floor, efl, one, zero)
                            buf[(_GL0 + side) * _TL + j] = (((low - m) - corr) * itau + one) * e_low * g4w
                            buf[(_G40 + side) * _TL + j] = g4w
                else:
                    for side in range(2):
                        for j in range(L):
                            low = buf[(_LOW0 + side) * _TL + j]
                            dl = low - buf[(_MV0 + side) * _TL + j]
                            gl = ((one if dl > zero else (-one if dl < zero else zero)) + one) * half
                            g4 = buf[(_G40 + side) * _TL + j]
                            buf[(_GL0 + side) * _TL + j] = g4 * gl
                            buf[(_G40 + side) * _TL + j] = g4 * (one - gl) / buf[(_DEN0 + side) * _TL + j]
                for j in range(L):
                    buf[_SDX * _TL + j] = zero
                    buf[_SDY * _TL + j] = zero
                    buf[_SDZ * _TL + j] = zero
                # ---- (7) sample level, per step ----------------------------------------------------------------
                for t in range(T):
                    r0 = t
                    r1 = T + t
                    if relaxed:
                        for side in range(2):
                            for j in range(L):
                                m = buf[(_SH0 + side) * _TL + j]
                                sv = s_shc[r0 if side == 0 else r1, j]
                                e = _relax(sv, m, itau, floor, efl, one, zero)
                                corr = buf[(_CR0 + side) * _TL + j]
                                buf[(_GC0 + side) * _TL + j] = (((sv - m) - corr) * itau + one) * e * \
                                    buf[(_G40 + side) * _TL + j]
                    else:
                        for side in range(2):
                            for j in range(L):
                                sv = s_shc[r0 if side == 0 else r1, j]
                                hit = sv == buf[(_MV0 + side) * _TL + j]
                                buf[(_GC0 + side) * _TL + j] = buf[(_G40 + side) * _TL + j] if hit else zero
                    # the falloff and the settings (every case): the kept sample terms
                    for side in range(2):
                        for j in range(L):
                            rr = r0 if side == 0 else r1
                            g_c = buf[(_GC0 + side) * _TL + j]
                            low = buf[(_LOW0 + side) * _TL + j]
                            dz = s_sz[rr, j] - buf[_CZ * _TL + j]
                            dz2 = dz * dz
                            shc_raw = s_raw[rr, j]
                            fbase = s_fb[rr, j]
                            af_ok = s_ok[rr, j] >= two
                            wq, wcl, wgt = _falloff(fbase, R, inv_fr, den_fr, soft, pos, one, zero)
                            # d/dq of clamp passes where the clamp left q as it was (soft), 0 <= q <= 1 and
                            # fr > 0 (both branches)
                            gate = (one if wq == wcl else zero) if soft else \
                                (one if ((wq >= zero) & (wq <= one) & pos) else zero)
                            buf[(_GL0 + side) * _TL + j] = buf[(_GL0 + side) * _TL + j] + (g_c - g_c * wgt)
                            g_q = g_c * (shc_raw - low) * gate * ifr
                            gqq = g_q * wq
                            buf[_AR * _TL + j] = buf[_AR * _TL + j] + (g_q - fr * gqq)
                            buf[_AFR * _TL + j] = buf[_AFR * _TL + j] - gqq * R
                            g_fa = (g_q if af_ok else zero) / fbase
                            buf[_ATHIN * _TL + j] = buf[_ATHIN * _TL + j] + g_fa * dz2 * (-tk)
                            buf[(_FA0 + side) * _TL + j] = g_fa
                            buf[(_WG0 + side) * _TL + j] = wgt
                    if not need_pos:
                        continue
                    # the sample positions (a depth gradient, or the bilinear offsets' chain)
                    for side in range(2):
                        for j in range(L):
                            s = bpt[b, k, t, ir, j0 + j] + buf[_MINS * _TL + j]
                            s_ssr = s * buf[_SSR * _TL + j]
                            offx = s_ssr * cph[k, ir, j0 + j]
                            offy = s_ssr * (-sph[k, ir, j0 + j])
                            if not bil:
                                offx = np.rint(offx)
                                offy = np.rint(offy)
                            kx = buf[_KX * _TL + j]
                            cx = buf[_CX * _TL + j]
                            cy = buf[_CY * _TL + j]
                            cz = buf[_CZ * _TL + j]
                            vx = buf[_VX * _TL + j]
                            vy = buf[_VY * _TL + j]
                            vz = buf[_VZ * _TL + j]
                            dqx = offx * mxw
                            dqy = offy * myh
                            rr = r0 if side == 0 else r1
                            g_c = buf[(_GC0 + side) * _TL + j]
                            sz = s_sz[rr, j]
                            qx = kx + dqx if side == 0 else kx - dqx
                            qy = ky + dqy if side == 0 else ky - dqy
                            dx = qx * sz - cx
                            dy = qy * sz - cy
                            dz = sz - cz
                            dist = s_dist[rr, j]
                            shc_raw = s_raw[rr, j]
                            ad_ok = (s_ok[rr, j] == one) | (s_ok[rr, j] == three)
                            g_fa = buf[(_FA0 + side) * _TL + j]
                            g_nd = g_c * buf[(_WG0 + side) * _TL + j] / dist
                            g_da = (g_nd * shc_raw if ad_ok else zero) / dist
                            g_z2 = g_da + g_fa * tk2
                            g_xy2 = g_fa + g_da
                            g_dx = g_nd * vx - dx * g_xy2
                            g_dy = g_nd * vy - dy * g_xy2
                            g_dz = g_nd * vz - dz * g_z2
                            buf[(_CF0 + side) * _TL + j] = g_dz + g_dx * qx + g_dy * qy
                            buf[_SDX * _TL + j] = buf[_SDX * _TL + j] + g_dx
                            buf[_SDY * _TL + j] = buf[_SDY * _TL + j] + g_dy
                            buf[_SDZ * _TL + j] = buf[_SDZ * _TL + j] + g_dz
                            buf[(_GX0 + side) * _TL + j] = g_dx * sz * hx           # the positions' part of the
                            buf[(_GY0 + side) * _TL + j] = g_dy * sz * hy           # grid gradient
                    if n_tex:
                        for side in range(2):
                            rr = r0 if side == 0 else r1
                            for j in range(L):
                                coef[b, k, side, t, i, j0 + j] = buf[(_CF0 + side) * _TL + j]
                            if bil:
                                for j in range(L):
                                    u = (_cast_like(j0 + j, one) + half) * iw
                                    gx_c = two * u - one
                                    s = bpt[b, k, t, ir, j0 + j] + buf[_MINS * _TL + j]
                                    s_ssr = s * buf[_SSR * _TL + j]
                                    o2x = s_ssr * cph[k, ir, j0 + j] * w2
                                    o2y = s_ssr * (-sph[k, ir, j0 + j]) * h2
                                    look_g[b, k, side, t, i, j0 + j, 0] = gx_c + o2x if side == 0 else gx_c - o2x
                                    look_g[b, k, side, t, i, j0 + j, 1] = gy_c + o2y if side == 0 else gy_c - o2y
                            else:
                                base = np.int32(b * HW)
                                for j in range(L):
                                    look_i[b, k, side, t, i, j0 + j] = base + s_ix[rr, j]
                    if need_gg:
                        # the bilinear lookup's grid gradient (grid_sampler_2d_backward's, border padding,
                        # align_corners=False), the offsets' chain to ssr, R, z and the distribution power
                        for side in range(2):
                            rr = r0 if side == 0 else r1
                            for j in range(L):
                                p0 = tb + s_ix[rr, j]
                                s_v[0, j] = tex[p0]
                                s_v[1, j] = tex[p0 + 1]
                                s_v[2, j] = tex[p0 + W]
                                s_v[3, j] = tex[p0 + W + 1]
                            for j in range(L):
                                u = (_cast_like(j0 + j, one) + half) * iw
                                gx_c = two * u - one
                                s = bpt[b, k, t, ir, j0 + j] + buf[_MINS * _TL + j]
                                s_ssr = s * buf[_SSR * _TL + j]
                                o2x = s_ssr * cph[k, ir, j0 + j] * w2
                                o2y = s_ssr * (-sph[k, ir, j0 + j]) * h2
                                gx = gx_c + o2x if side == 0 else gx_c - o2x
                                gy = gy_c + o2y if side == 0 else gy_c - o2y
                                ix = _fma(gx + one, wh, -half)
                                iy = _fma(gy + one, hh, -half)
                                gmx = wh if ((ix > zero) & (ix < wm1)) else zero
                                gmy = hh if ((iy > zero) & (iy < hm1)) else zero
                                fx = s_fx[rr, j]
                                fy = s_fy[rr, j]
                                cf = buf[(_CF0 + side) * _TL + j]
                                v00 = s_v[0, j]
                                v01 = s_v[1, j]
                                v10 = s_v[2, j]
                                v11 = s_v[3, j]
                                gix = ((one - fy) * (v01 - v00) + fy * (v11 - v10)) * gmx * cf
                                giy = ((one - fx) * (v10 - v00) + fx * (v11 - v01)) * gmy * cf
                                buf[(_GX0 + side) * _TL + j] = buf[(_GX0 + side) * _TL + j] + gix
                                buf[(_GY0 + side) * _TL + j] = buf[(_GY0 + side) * _TL + j] + giy
                        for j in range(L):
                            ssr = buf[_SSR * _TL + j]
                            mins = buf[_MINS * _TL + j]
                            bp = bpt[b, k, t, ir, j0 + j]
                            s = bp + mins
                            g_offx = (buf[_GX0 * _TL + j] - buf[_GX1 * _TL + j]) * w2
                            g_offy = (buf[_GY0 * _TL + j] - buf[_GY1 * _TL + j]) * h2
                            g_sssr = g_offx * cph[k, ir, j0 + j] - g_offy * sph[k, ir, j0 + j]
                            g_s = g_sssr * ssr
                            buf[_ASDP * _TL + j] = buf[_ASDP * _TL + j] + g_s * bp * lgb[k, t, ir, j0 + j]
                            gssr = g_sssr * s - g_s * mins / ssr
                            buf[_AR * _TL + j] = buf[_AR * _TL + j] + gssr * ssr / R
                            buf[_AZ * _TL + j] = buf[_AZ * _TL + j] - gssr * ssr / buf[_Z * _TL + j]
                # ---- (8) pixel level of the slice: the centre depth and the normal -----------------------------
                if need_pos:
                    for j in range(L):
                        buf[_AZ * _TL + j] = buf[_AZ * _TL + j] - (buf[_KX * _TL + j] * buf[_SDX * _TL + j] +
                                                                   ky * buf[_SDY * _TL + j] + buf[_SDZ * _TL + j])
                if not n_n:
                    continue
                for j in range(L):
                    plen_f = buf[_PLF * _TL + j]
                    cos_n = buf[_COSN * _TL + j]
                    g_n = buf[_GN * _TL + j] - buf[_SA * _TL + j] * buf[_GL0 * _TL + j] - \
                        buf[_SB * _TL + j] * buf[_GL1 * _TL + j]
                    g_cos = plen_f * half + g_n * buf[_SGN * _TL + j] * _dfacos(cos_n, one, zero, fk, fhp, eps, mhalf)
                    plen = buf[_PLEN * _TL + j]
                    plen2 = buf[_PLEN2 * _TL + j]
                    cos_q = buf[_COSQ * _TL + j]
                    pc = plen if plen > lenf else lenf
                    g_r = g_cos if cos_q == cos_n else zero
                    g_pdv = g_r / pc
                    g_plen = buf[_GP * _TL + j] - (g_r * cos_q / pc if plen >= lenf else zero)
                    g_pl = g_plen / plen if plen2 >= eps else zero
                    gpx = g_pl * buf[_PX * _TL + j] + g_pdv * buf[_VX * _TL + j]
                    gpy = g_pl * buf[_PY * _TL + j] + g_pdv * buf[_VY * _TL + j]
                    gpz = g_pl * buf[_PZ * _TL + j] + g_pdv * buf[_VZ * _TL + j]
                    axx = buf[_AXX * _TL + j]
                    axy = buf[_AXY * _TL + j]
                    axz = buf[_AXZ * _TL + j]
                    dot = axx * gpx + axy * gpy + axz * gpz
                    buf[_AN0 * _TL + j] = buf[_AN0 * _TL + j] + (gpx - axx * dot)
                    buf[_AN1 * _TL + j] = buf[_AN1 * _TL + j] + (gpy - axy * dot)
                    buf[_AN2 * _TL + j] = buf[_AN2 * _TL + j] + (gpz - axz * dot)
            for j in range(L):
                out[b, i, j0 + j] = buf[_TOT * _TL + j]
            if grad:
                if n_z:
                    for j in range(L):
                        J[b, 0, i, j0 + j] = buf[_AZ * _TL + j]
                if n_n:
                    for j in range(L):
                        J[b, 1, i, j0 + j] = buf[_AN0 * _TL + j]
                        J[b, 2, i, j0 + j] = buf[_AN1 * _TL + j]
                        J[b, 3, i, j0 + j] = buf[_AN2 * _TL + j]
                if n_R:
                    for j in range(L):
                        J[b, 4, i, j0 + j] = buf[_AR * _TL + j]
                if n_fr:
                    for j in range(L):
                        J[b, 5, i, j0 + j] = buf[_AFR * _TL + j]
                if n_sdp:
                    for j in range(L):
                        J[b, 6, i, j0 + j] = buf[_ASDP * _TL + j]
                if n_thin:
                    for j in range(L):
                        J[b, 7, i, j0 + j] = buf[_ATHIN * _TL + j]


def _constants(dtype, H: int, W: int, tau: float) -> np.ndarray:
    """The kernel's constants in the compute dtype, rounded as the torch path's Python-float
    scalars are (see the index names ``_C_*``)."""
    from .gtao import (_CENTER_Z_SCALE, _EXP_FLOOR, _FAST_HALF_PI, _FAST_K, _FAST_PI, _LEN_FLOOR, _PI, _PI_HALF,
                       _PIXEL_TOO_CLOSE, _PROJ_NORMAL_FUDGE, _SQRT_EPS)
    vals = [_CENTER_Z_SCALE, _PI, _PI_HALF, _FAST_PI, _FAST_HALF_PI, _FAST_K, _PIXEL_TOO_CLOSE, _PROJ_NORMAL_FUDGE,
            _SQRT_EPS, _LEN_FLOOR, 1.0 / W, 1.0 / H, 2.0 / W, 2.0 / H, W / 2, H / 2, 0.5, 1.0, 0.0, W - 1.0, H - 1.0,
            2.0, 4.0, (1.0 / tau) if tau > 0 else 0.0, _EXP_FLOOR]
    return np.array(vals, dtype=np.float32 if dtype == torch.float32 else np.float64)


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
    noise's period in rows (:func:`ssao_torch.gtao._noise_period`; the slice and step tables are built for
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
        flg = np.array([H, W, slices, steps, int(lookup == "bilinear"), int(relaxed), int(floor), int(soft_edge), P]
                       + [0] * 8, dtype=np.int64)
        empty = lambda n, dt=dtype: _np(torch.empty((0,) * n, dtype=dt))   # the gradient outputs: unused
        args = (_np(texp.reshape(-1)), _np(d_c.detach().reshape(B, H, W)), _np(nrm.detach()),
                _constants(dtype, H, W, tau), _np(prm.detach().contiguous()), _np(cph), _np(sph), _np(bpt), empty(4),
                flg, _np(out), empty(4), empty(6), empty(6, torch.int32), empty(7))
        _blocks(lambda q0, q1, _b, *a: _kernel(q0, q1, *a), B * H, args)
    return out


def pass_jacobians(tex, d_c, nrm, noise, consts, effr, fr, sdp, thin, H: int, W: int, slices: int, steps: int,
                   lookup: str, tau: float, soft_edge: bool, period: int, needs: dict):
    """The values and the hand-derived per-pixel derivatives of :class:`ssao_torch._gtao_chunk._GTAOPass`'s
    forward in one pass (:func:`_kernel`; the formulas of ``_slice_reverse`` and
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
                       + [int(bool(needs[k])) for k in ("tex", "z", "n", "R", "fr", "sdp", "thin")] + [1],
                       dtype=np.int64)
        args = (_np(texp.reshape(-1)), _np(d_c.detach().reshape(B, H, W)), _np(nrm.detach()),
                _constants(dtype, H, W, tau), _np(prm.detach().contiguous()), _np(cph), _np(sph), _np(bpt), _np(lgb),
                flg, _np(out), _np(J), _np(coef), _np(look_i), _np(look_g))
        _blocks(lambda q0, q1, _b, *a: _kernel(q0, q1, *a), B * H, args)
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


@_numba.njit(error_model="numpy")
def _scatter_kernel(dtex, coef, look, g, r0):  # pragma: no cover - compiled
    """``dtex[look[n]] += coef[n] · g[pixel of n]`` over one chunk's samples, in the flat order of
    ``coef (B, C, h, W)`` / ``look (B, C, h, W)`` (the order of ``index_add_``); ``g (B, H, W)``,
    the chunk's rows from ``r0``. A zero ``g`` contributes exactly 0 even where ``coef`` is not
    finite (a background pixel's overflowing derivative: 0, not 0 · inf = NaN)."""
    B, C, h, W = coef.shape
    zero = dtex.dtype.type(0)
    for b in range(B):
        for c in range(C):
            for i in range(h):
                for j in range(W):
                    gv = g[b, r0 + i, j]
                    v = coef[b, c, i, j] * gv if gv != zero else zero
                    dtex[look[b, c, i, j]] += v


def scatter_texture(dtex: torch.Tensor, coef: torch.Tensor, look: torch.Tensor, g: torch.Tensor, r0: int) -> bool:
    """The nearest lookup's texture gradient of one chunk into ``dtex (B, 1, H, W)`` in place
    (:func:`_scatter_kernel`; ``coef, look (B, C, h, W)``, ``look`` int32 flat texel indices,
    ``g (B, H, W)``), where :func:`usable`; returns ``False`` (nothing done) elsewhere."""
    if not (usable(dtex, coef, g) and look.dtype == torch.int32 and dtex.is_contiguous()
            and dtex.dtype == coef.dtype == g.dtype):
        return False
    _scatter_kernel(np.from_dlpack(dtex.detach().view(-1)), np.from_dlpack(coef.detach()),
                    np.from_dlpack(look.detach()), np.from_dlpack(g.detach()), r0)
    return True
