"""The fused CPU kernels of the SSAO chunk loop: its values and its derivatives (private; Numba).

:func:`_value_kernel` (:func:`view_values`) computes the sums of every graph-free forward on the CPU
(the no-grad forward, ``_ViewRecompute``'s forward, the compiled no-grad forward's opaque op):
passes (1)–(2) below and the value half of pass (3), the same bits as :func:`view_jacobians`'
``values``. One kernel, :func:`_grad_kernel`, serves both analytic backwards of
:mod:`ssao_torch._ssao_chunk` on the CPU when :func:`ssao_torch._numba.enabled` and no graph of the
backward is needed:

* :func:`view_backward` — the backward of ``_ViewRecompute`` (gradients to the G-buffer: the
  looked-up texture needs one). For every pixel and every one of the ``S`` samples it recomputes
  the projection and the lookup (the formulas of ``_ssao_chunk._project_and_lookup``: the four
  coefficient rows, the eye-plane clamp of clip w, ``grid_sample``'s bilinear lookup with border
  padding and ``align_corners=False`` or the GL nearest texel), the relaxed steps and the range
  check, and accumulates the gradients to the pixel's ``(4, 4)`` coefficients, its z, the radius,
  the kernel rows and the weights, and scatters the texture's gradient (bilinear: the four corners
  with grid_sample's weights, border padding, ``align_corners=False``; nearest: the one texel) —
  one kernel call per view (and block of pixels), nothing of size ``S·N`` kept (the torch path:
  ~40 elementwise passes per chunk, the lookup's backward and the scatter as separate kernels).
  :func:`view_backward_product` — the same for ``_ViewRecomputeProduct`` (``ssao()``'s G-buffer
  gradients: the coefficients as the product ``M · X``): the pixel's coefficient gradient is
  contracted with the factors at the end of each tile instead of written out.
* :func:`view_jacobians` — the forward of ``_ViewOcclusion``: the view's sums and the derivatives
  it keeps (the per-pixel Jacobian ``JA (4, 4, N)``, ``Jpz (N,)``, ``Jr (N,)`` and the per-sample
  rows of ``_SampleJacobian``): the same kernel with ``g ≡ 1`` and no texture gradient, the sums
  ``Σ_k w_k · c_k`` accumulated in the same pass (equal to the torch loop's to rounding: the sums
  in another order and the sigmoid's exponential below; bit for bit where every term is 0 or 1;
  for finite inputs — a non-finite pixel, possible with ``validate=False``, may differ).

The formulas are those of ``_ssao_chunk._chunk_backward_inplace`` (its regrouping around
``c = occ · rng``), computed in the tensors' dtype (float32 or float64: the kernel is compiled
once per dtype, its constants passed in an array of that dtype, so no float64 literal promotes
the arithmetic). The projection and the bilinear lookup round as the torch path's MKL GEMM and
``grid_sample`` kernel do (their fused multiply-adds, :func:`_fma`), so the looked-up depths are
the torch path's bit for bit and ties (``z_s = p.z`` on flat surfaces: the kink of ``|d|``, the
hard steps) fall on the same side — where MKL's small GEMMs contract to FMA in that order (the
AVX-512 Intel development machine). On an AMD EPYC with AVX2 (measured) MKL rounds some shapes
without FMA, so the torch path's own bits depend on its chunk shape and the kernel's lookups agree
with it to the last bit only mostly: at an exact tie the two may take different subgradients (the
tests compare them off ties, ``tests/test_ssao.py::untied``). The sigmoid's exponential is
arithmetic only (libm's ``exp`` would keep the loop scalar): in float64 :func:`_exp_neg_abs`
(relative error < 5e-13), in float32 :func:`_exp_neg_abs_f32` (Cephes' ``expf`` in float32
lanes, within one ulp; it replaced a float64
polynomial rounded to float32, which made the float32 kernel ~1.3× slower). Sums: per pixel in the
dtype (as the torch path's GEMMs), the radius per pixel then in float64, the kernel and weights
gradients in float64, the texture gradient in the dtype (one ``H·W`` buffer per block of pixels,
summed after: no two threads write the same memory). The results agree with the torch path to
rounding (sums reordered), not bit for bit.

Layout: tiles of :data:`_TILE` pixels, all ``S`` samples of a tile before the next; per tile and
sample loops over the tile's pixels on one flat scratch buffer with constant row offsets (so that
LLVM vectorises them without runtime alias checks): (1) projection and lookup coordinates
(vectorised; int32 texel indices, whose conversions vectorise on AVX2 too), (2) the texel reads
(scalar gathers), (3) the steps, the range check and every derivative (vectorised; two loops:
the derivatives, then the 16 coefficient-gradient sums, so that neither spills AVX2's 16 vector
registers), (4) the scatters (scalar; the bilinear texture gradient's corners in pairs, one
two-lane add each: :func:`_add2`). Measured at 512², S = 32, 1 thread, CPU time, on the AVX-512
machine (stop 22): the kernel about 0.086 s for the float32 G-buffer backward (0.11 s with the
earlier float64 exponential; the torch path's backward about 0.37 s) and 0.064 s for the values
and Jacobians of the parameter-only case (0.088 s before; the torch loop's values alone take
about 0.06 s, so taking them from the kernel's pass cut that fwd+bwd to 0.66× its time,
``benchmarks/bench_ssao.py --baseline-rev``, README "SSAO, stop 22"). On the AMD machine (AVX2,
stop 26) int32 indices made the values kernel ~1.5× and the G-buffer backward kernel ~1.2×
faster, the split pass (3) another ~10 % of the latter, the paired scatter ~3 % (interleaved A/B
runs of the kernels, the same outputs bit for bit; README "SSAO, stop 26").

Parallelism: ``nb`` contiguous blocks of pixels (``nb`` = torch's intra-op thread count), one
call of the serial kernel per block on a Python thread pool (the kernel releases the GIL). Not
``prange``: a parallel kernel took about three times
as long to compile (15-22 s per dtype on the development machine, against 4-7 s), and starting
Numba's thread pool (its OpenMP layer here) made every later torch
op of the process several times slower (measured: the 512² forward 0.18 s → 2.1 s of CPU time,
1 torch thread, 2 cores).
"""
from __future__ import annotations

import concurrent.futures
import functools
import math

import numpy as np
import torch

from . import _numba
from ._ssao_chunk import _FMA_CAPABILITIES, M_SUPPORT

__all__ = ["usable", "view_backward", "view_backward_product", "view_jacobians", "view_values"]

_RANGE = {"none": 0, "hard": 1, "smooth": 2}
#: the largest texel index + 1 of the kernels' int32 indices: a 4-D tensor (the texture) takes the
#: kernels only while its ``numel + W + 1`` (its padded size) stays within it
_MAX_INDEX = 2 ** 31 - 1


def usable(*tensors, in_transforms: bool = False) -> bool:
    """True if the Numba kernel may run on these tensors: Numba enabled, ATen's vectorised CPU
    kernels in use (:data:`_FMA_CAPABILITIES`: the kernel reproduces their FMA rounding), not under
    ``torch.compile`` (traced, or in a compiled function's eager frames:
    :func:`ssao_torch._numba.in_compiled_region`), outside ``torch.func`` transforms, plain CPU
    float32/float64 tensors (no subclass: fake / functional tensors of a trace have no data; no
    functorch wrapper: batched or dual tensors). ``in_transforms``: also inside ``torch.func``
    transforms when every tensor is plain — for a custom Function's forward, which functorch
    calls with unwrapped tensors and whose outputs it wraps (``torch.func.jacfwd`` of the
    parameter-gradient forward: the Levenberg–Marquardt Jacobians). A texture (any 4-D tensor)
    whose padded size ``numel + W + 1`` exceeds :data:`_MAX_INDEX` takes the torch path: the
    kernels' texel indices are int32 (so that their float → index conversions vectorise on AVX2,
    which has no packed float → int64 conversion)."""
    if not _numba.plain_cpu(*tensors, in_transforms=in_transforms):
        return False
    if torch.backends.cpu.get_cpu_capability() not in _FMA_CAPABILITIES:
        return False  # ATen's scalar kernels round without FMA: the kernel's ties would differ
    return all(t is None or (t.dtype in (torch.float32, torch.float64)
                             and (t.dim() != 4 or t.numel() + t.shape[-1] + 1 <= _MAX_INDEX))
               for t in tensors)


@_numba.njit(inline="always", error_model="numpy")
def _exp_neg_abs(x):  # pragma: no cover - compiled
    """``exp(−|x|)`` in float64 with arithmetic only (so that the loops around it vectorise; libm's
    ``exp`` is a scalar call): Taylor degree 16 of ``exp(−|x|/1024)``, squared 10 times (``|x|``
    clamped to 746, where the result underflows to exactly 0 as ``exp`` does: a clamp at 708 left
    a floor of 3e-308 that ``1/(τ·r)`` turned into a false gradient at τ ≤ 1e-290; relative error
    below 5e-13 where the result is normal). Written out on purpose: the same Horner steps and
    squarings as loops over a coefficient tuple gave the same bits but kept the pass around them
    from vectorising (float64 G-buffer fwd+bwd at 256², S = 32: 1.6–1.9× slower)."""
    u = -min(abs(np.float64(x)), 746.0) * (1.0 / 1024.0)
    p = 1.0 / 20922789888000.0
    p = p * u + 1.0 / 1307674368000.0
    p = p * u + 1.0 / 87178291200.0
    p = p * u + 1.0 / 6227020800.0
    p = p * u + 1.0 / 479001600.0
    p = p * u + 1.0 / 39916800.0
    p = p * u + 1.0 / 3628800.0
    p = p * u + 1.0 / 362880.0
    p = p * u + 1.0 / 40320.0
    p = p * u + 1.0 / 5040.0
    p = p * u + 1.0 / 720.0
    p = p * u + 1.0 / 120.0
    p = p * u + 1.0 / 24.0
    p = p * u + 1.0 / 6.0
    p = p * u + 0.5
    p = p * u + 1.0
    p = p * u + 1.0
    p = p * p
    p = p * p
    p = p * p
    p = p * p
    p = p * p
    p = p * p
    p = p * p
    p = p * p
    p = p * p
    p = p * p
    return p


def _bits_f32(i):
    """The float32 whose bits are the int32 ``i`` (compiled: an LLVM bitcast, see
    :func:`_register_fma`)."""
    return np.array([i], dtype=np.int32).view(np.float32)[0]


@_numba.njit(inline="always", error_model="numpy")
def _exp_neg_abs_f32(x):  # pragma: no cover - compiled
    """``exp(−|x|)`` of a float32 in float32 arithmetic only (so that the loops around it vectorise
    at the full float32 width; libm's ``expf`` is a scalar call): Cephes' ``expf`` — ``n =
    round(−|x| / ln 2)``, the remainder in two parts (Cody–Waite), a degree-7 minimax polynomial,
    the scale ``2^n`` from its bits — within one float32 ulp (measured 0.97) up to ``|x| = 87.33``.
    Past that it returns exactly 0 (the true values are below 1.19e-38: from 87.3365 on subnormal,
    in between the smallest normals), so it flushes less than 1.2e-38 and has no floor (a floor
    turns into false gradients through ``1/(τ·r)`` at τ → 0, see :func:`_exp_neg_abs`); NaN stays
    NaN."""
    ax = abs(np.float32(x))
    keep = np.float32(ax <= np.float32(87.33))                          # 1, or 0 past the cut (no branch)
    y = -min(ax, np.float32(87.33))
    n = np.floor(y * np.float32(1.44269504088896341) + np.float32(0.5))
    r = y - n * np.float32(0.693359375)
    r = r - n * np.float32(-2.12194440e-4)
    z = r * r
    p = np.float32(1.9875691500e-4)
    p = p * r + np.float32(1.3981999507e-3)
    p = p * r + np.float32(8.3334519073e-3)
    p = p * r + np.float32(4.1665795894e-2)
    p = p * r + np.float32(1.6666665459e-1)
    p = p * r + np.float32(5.0000001201e-1)
    p = p * z + r + np.float32(1.0)
    scale = _bits_f32((np.int32(n) + np.int32(127)) << np.int32(23))
    return (p * scale) * keep


def _exp_like(x, like):
    """``exp(−|x|)`` in the type of ``like`` (compiled: float32 by :func:`_exp_neg_abs_f32`,
    float64 by :func:`_exp_neg_abs`; see the overload below)."""
    return type(like)(math.exp(-abs(x)))


def _cast_like(x, like):
    """``x`` converted to the type of ``like`` (compiled: see the overload below)."""
    return type(like)(x)


def _register_cast():
    nb = _numba._numba()
    if nb is None:  # pragma: no cover - numba is a dependency
        return
    from numba.extending import overload
    from numba.np.numpy_support import as_dtype

    @overload(_exp_like, inline="always")
    def _exp_like_impl(x, like):
        to = as_dtype(like).type
        if to == np.float32:
            def impl32(x, like):
                return to(_exp_neg_abs_f32(x))
            return impl32

        def impl(x, like):
            return to(_exp_neg_abs(x))
        return impl

    @overload(_cast_like, inline="always")
    def _cast_like_impl(x, like):
        to = as_dtype(like).type

        def impl(x, like):
            return to(x)
        return impl


_register_cast()


def _fma(a, b, c):
    """``a · b + c`` rounded once (compiled: ``llvm.fma``, see :func:`_register_fma`). The torch
    path's GEMM (MKL) and ``grid_sample``'s CPU kernel round this way (their compiled code
    contracts to FMA); the kernel mirrors them so that its projections and looked-up depths are
    the torch path's bit for bit: ties (``z_s = p.z`` on flat surfaces, the kink of ``|d|``) then
    fall on the same side."""
    return a * b + c


def _register_fma():
    nb = _numba._numba()
    if nb is None:  # pragma: no cover - numba is a dependency
        return
    from numba.extending import intrinsic, overload

    @intrinsic
    def _fma_llvm(typingctx, a, b, c):
        sig = a(a, a, a)

        def codegen(context, builder, signature, args):
            t = args[0].type
            fn = builder.module.declare_intrinsic("llvm.fma", [t, t, t])
            return builder.call(fn, args)
        return sig, codegen

    @overload(_fma, inline="always")
    def _fma_impl(a, b, c):
        def impl(a, b, c):
            return _fma_llvm(a, b, c)
        return impl

    from llvmlite import ir
    from numba.core import types

    @intrinsic
    def _bitcast_f32(typingctx, i):
        sig = types.float32(types.int32)

        def codegen(context, builder, signature, args):
            return builder.bitcast(args[0], ir.FloatType())
        return sig, codegen

    @overload(_bits_f32, inline="always")
    def _bits_f32_impl(i):
        def impl(i):
            return _bitcast_f32(i)
        return impl


_register_fma()


def _add2(row, i, a, b):
    """``row[i] += a; row[i + 1] += b`` (compiled: one two-lane load, add and store, see
    :func:`_register_add2`: the same two IEEE additions, half the memory operations of the
    texture-gradient scatter's four corners)."""
    row[i] += a
    row[i + 1] += b


def _register_add2():
    nb = _numba._numba()
    if nb is None:  # pragma: no cover - numba is a dependency
        return
    from llvmlite import ir
    from numba.core import types
    from numba.extending import intrinsic, overload

    @intrinsic
    def _add2_llvm(typingctx, row, i, a, b):
        # the raw pointer arithmetic below assumes a C-contiguous 1-D row and a non-negative index
        if not (isinstance(row, types.Array) and row.ndim == 1 and row.layout == "C"):
            raise TypeError(f"_add2: expected a C-contiguous 1-D array, got {row}")
        if not isinstance(i, types.Integer):
            raise TypeError(f"_add2: expected an integer index, got {i}")
        sig = types.void(row, i, row.dtype, row.dtype)

        def codegen(context, builder, signature, args):
            aryty = signature.args[0]
            ary = context.make_array(aryty)(context, builder, args[0])
            idx = args[1]
            if idx.type.width < 64:
                idx = builder.sext(idx, ir.IntType(64))
            el = context.get_data_type(aryty.dtype)
            vt = ir.VectorType(el, 2)
            ptr = builder.bitcast(builder.gep(ary.data, [idx]), vt.as_pointer())
            size = context.get_abi_sizeof(el)
            old = builder.load(ptr, align=size)
            two = [context.cast(builder, v, t, aryty.dtype) for v, t in zip(args[2:], signature.args[2:])]
            add = builder.insert_element(builder.insert_element(ir.Constant(vt, ir.Undefined), two[0],
                                                                 ir.Constant(ir.IntType(32), 0)),
                                         two[1], ir.Constant(ir.IntType(32), 1))
            builder.store(builder.fadd(old, add), ptr, align=size)
            return context.get_dummy_value()
        return sig, codegen

    @overload(_add2, inline="always")
    def _add2_impl(row, i, a, b):
        def impl(row, i, a, b):
            _add2_llvm(row, i, a, b)
        return impl


_register_add2()


@_numba.njit(inline="always", error_model="numpy")
def _step(zs, sz, pzv, gk, rmode, relaxed, inv, radius, one, zero, six_r, inv_r,
          hard_relaxed):  # pragma: no cover - compiled
    """Pass (3) of :func:`_grad_kernel` for one sample of one pixel: ``(c, dzr, dsr, de)`` —
    ``occluded · range``, the range check's d / d z_s, d / d radius and minus d / d (s.z + bias),
    against ``gk = g · wk``. Every mode's value is computed and the one of ``rmode`` / ``relaxed``
    selected (no branches, scalar arguments only: the loop around it vectorises);
    ``hard_relaxed`` is a constant at each call (the hard range's sigmoid only where it is used).
    The formulas of ``_ssao_chunk._chunk_backward_inplace``."""
    e = zs - sz
    u = e * inv
    tq = _exp_like(u, one)
    occ_r = (one if u >= zero else tq) / (one + tq)                     # sigmoid(u)
    occ = occ_r if relaxed else (one if zs >= sz else zero)
    d = zs - pzv
    sgn = one if d > zero else (-one if d < zero else zero)
    ad = abs(d)
    if hard_relaxed:
        v = (radius - ad) * inv
        tv = _exp_like(v, one)
        rng_h = (one if v >= zero else tv) / (one + tv)
    else:
        rng_h = one if ad < radius else zero
    m = ad if ad != ad else max(ad, radius)
    x = radius / m
    x2 = x * x
    tt = x2 - x2 * x                                                    # x² (1 − x)
    rng_s = x2 + (tt + tt)                                              # x² (3 − 2x)
    rng = one if rmode == 0 else (rng_h if rmode == 1 else rng_s)
    c = rng * occ
    a = (c - c * occ) if relaxed else zero                               # c (1 − occ)
    q = (c - c * rng) if relaxed else zero                               # c (1 − rng)
    to = tt * occ * gk
    ae = a * e * gk * inv_r
    dsr = -ae if rmode == 0 else ((q * ad - a * e) * gk * inv_r if rmode == 1 else to * six_r - ae)
    dzr = zero if rmode == 0 else (-(q * sgn) * gk * inv if rmode == 1 else -(to * x * sgn) * six_r)
    de = a * gk * inv
    return c, dzr, dsr, de


#: pixels per tile of :func:`_grad_kernel` (its scratch rows, ``_NROWS`` of them, stay in cache)
_TILE = 128
#: rows of the kernel's one flat scratch buffer (row ``r`` at ``r · _TILE``: constant offsets, so
#: that LLVM sees one object with fixed distances and vectorises without runtime alias checks):
#: the tile's 16 coefficient rows, per-sample values, pass (3)'s results, the per-pixel sums
_AT = 0
_W, _GX, _GY, _SZ, _VAL, _FX, _FY, _GMX, _GMY, _PZ, _G, _V00, _V01, _V10, _V11 = range(16, 31)
_C, _DX, _DY, _DWR, _DE, _T00, _T01, _T10, _T11 = range(31, 40)
_ACC = 40                                       # 18 rows: dA (16), dpz, dr
_OUT = 58                                       # the pixel's value Σ_k w_k · c_k (with flg[16])
_NROWS = 59                                     # the tile's rows (zeroed per tile)
_MACC = 59                                      # then the product's gM per-lane sums (M_SUPPORT's entries)
_NSUPPORT = len(M_SUPPORT)
_SUPPORT = np.array(M_SUPPORT, dtype=np.int64)  # (_NSUPPORT, 2): the (row, column) of each sum


@_numba.njit(inline="always", error_model="numpy")
def _texel_sum(buf, T, j, one):  # pragma: no cover - compiled
    """Pixel ``j``'s looked-up depth: ``grid_sample``'s bilinear sum of the four texels (its fused
    multiply-adds; nearest: the weights are 0 and 1, ``v00`` exactly)."""
    fx = buf[_FX * T + j]
    fy = buf[_FY * T + j]
    ex = one - fx
    sy = one - fy
    return _fma(buf[_V11 * T + j], fy * fx, _fma(buf[_V10 * T + j], fy * ex,
                _fma(buf[_V01 * T + j], sy * fx, buf[_V00 * T + j] * (sy * ex))))


@_numba.njit(inline="always", error_model="numpy")
def _derivative_pass(buf, T, L, k0, k1, k2, k3, wkk, rmode, relaxed, inv, radius, one, zero, six_r, inv_r,
                     hard_relaxed):  # pragma: no cover - compiled
    """Pass (3) of :func:`_grad_kernel` over the ``L`` pixels of a tile for one sample ``k``
    (offsets ``k0..k3``, weight ``wkk``): steps, range check and every derivative into the
    tile's rows of ``buf``. Inlined at its three calls with a constant ``hard_relaxed`` (the relaxed
    hard range's second exponential or not), so each copy is a straight-line loop body that
    vectorises; two of them also with constant ``rmode`` / ``relaxed`` (relaxed hard and relaxed
    smooth: the other modes' selects folded away). Two loops: the steps and derivatives per
    pixel, then the 16 coefficient-gradient sums from the rows the first wrote (one loop held too
    many values for AVX2's 16 vector registers and spilled: the split made the G-buffer backward
    kernel ~10 % faster on the AMD machine, the same bits)."""
    for j in range(L):
        fx = buf[_FX * T + j]
        fy = buf[_FY * T + j]
        ex = one - fx
        sy = one - fy
        v00 = buf[_V00 * T + j]
        v01 = buf[_V01 * T + j]
        v10 = buf[_V10 * T + j]
        v11 = buf[_V11 * T + j]
        zs = _texel_sum(buf, T, j, one)               # the same loads: LLVM keeps one copy
        c, dzr, dsr, de = _step(zs, buf[_SZ * T + j], buf[_PZ * T + j], buf[_G * T + j] * wkk,
                                rmode, relaxed, inv, radius, one, zero, six_r, inv_r, hard_relaxed)
        dzs = dzr + de
        iw = one / buf[_W * T + j]
        dX = ((v01 - v00) * sy + (v11 - v10) * fy) * dzs * buf[_GMX * T + j] * iw
        dY = ((v10 - v00) * ex + (v11 - v01) * fx) * dzs * buf[_GMY * T + j] * iw
        dWr = (dX * buf[_GX * T + j] + dY * buf[_GY * T + j]) * buf[_VAL * T + j]    # minus d / d w
        buf[(_ACC + 16) * T + j] -= dzr
        buf[(_ACC + 17) * T + j] += dsr
        buf[_OUT * T + j] += c * wkk
        buf[_T00 * T + j] = (sy * ex) * dzs
        buf[_T01 * T + j] = (sy * fx) * dzs
        buf[_T10 * T + j] = (fy * ex) * dzs
        buf[_T11 * T + j] = (fy * fx) * dzs
        buf[_C * T + j] = c
        buf[_DX * T + j] = dX
        buf[_DY * T + j] = dY
        buf[_DWR * T + j] = dWr
        buf[_DE * T + j] = de
    for j in range(L):
        dX = buf[_DX * T + j]
        dY = buf[_DY * T + j]
        dWr = buf[_DWR * T + j]
        de = buf[_DE * T + j]
        buf[(_ACC + 0) * T + j] += k0 * dX
        buf[(_ACC + 1) * T + j] += k1 * dX
        buf[(_ACC + 2) * T + j] += k2 * dX
        buf[(_ACC + 3) * T + j] += k3 * dX
        buf[(_ACC + 4) * T + j] += k0 * dY
        buf[(_ACC + 5) * T + j] += k1 * dY
        buf[(_ACC + 6) * T + j] += k2 * dY
        buf[(_ACC + 7) * T + j] += k3 * dY
        buf[(_ACC + 8) * T + j] -= k0 * dWr
        buf[(_ACC + 9) * T + j] -= k1 * dWr
        buf[(_ACC + 10) * T + j] -= k2 * dWr
        buf[(_ACC + 11) * T + j] -= k3 * dWr
        buf[(_ACC + 12) * T + j] -= k0 * de
        buf[(_ACC + 13) * T + j] -= k1 * de
        buf[(_ACC + 14) * T + j] -= k2 * de
        buf[(_ACC + 15) * T + j] -= k3 * de


@_numba.njit(inline="always", error_model="numpy")
def _view_flags(flg):  # pragma: no cover - compiled
    """The switches both kernels read from :func:`_flags`' array: ``(H, W, bilinear, range mode,
    relaxed, weights, float64 nearest index)``."""
    return flg[0], flg[1], flg[2] == 1, flg[3], flg[4] == 1, flg[5] == 1, flg[12] == 1


@_numba.njit(inline="always", error_model="numpy")
def _scratch(A0):  # pragma: no cover - compiled
    """A kernel call's scratch: the flat ``((_NROWS + _NSUPPORT) · _TILE,)`` buffer in the dtype (the
    tile's rows, then the block's ``gM`` sums) and the tile's ``(_TILE,)`` texel indices."""
    return np.zeros((_NROWS + _NSUPPORT) * _TILE, dtype=A0.dtype), np.zeros(_TILE, dtype=np.int32)


@_numba.njit(inline="always", error_model="numpy")
def _sample(kh, wk, k, has_wk, one):  # pragma: no cover - compiled
    """Sample ``k``'s homogeneous offsets ``kh[k] (4,)`` and weight (1 without weights)."""
    return kh[k, 0], kh[k, 1], kh[k, 2], kh[k, 3], (wk[k] if has_wk else one)


@_numba.njit(inline="always", error_model="numpy")
def _step_constants(cst):  # pragma: no cover - compiled
    """The constants of the step passes from :func:`_constants`' array: ``(inv, radius, 1, 0,
    6/radius, inv/radius)`` in the compute dtype."""
    return cst[6], cst[7], cst[8], cst[9], cst[12], cst[13]


@_numba.njit(inline="always", error_model="numpy")
def _load_tile(buf, A0, A1, A2, A3, pz, t0, T, L, zero):  # pragma: no cover - compiled
    """The scratch buffer zeroed and the tile's 16 coefficient rows and pixel z loaded (pixels
    ``[t0, t0 + L)``); shared by :func:`_grad_kernel` and :func:`_value_kernel`."""
    buf[:_NROWS * T] = zero
    for m in range(4):
        for j in range(L):
            buf[(_AT + m) * T + j] = A0[m, t0 + j]
            buf[(_AT + 4 + m) * T + j] = A1[m, t0 + j]
            buf[(_AT + 8 + m) * T + j] = A2[m, t0 + j]
            buf[(_AT + 12 + m) * T + j] = A3[m, t0 + j]
    for j in range(L):
        buf[_PZ * T + j] = pz[t0 + j]


@_numba.njit(inline="always", error_model="numpy")
def _lookup_pass(buf, idx, tex, T, L, k0, k1, k2, k3, bil, idx64, H, W, cst):  # pragma: no cover - compiled
    """Passes (1) and (2) of :func:`_grad_kernel` (and :func:`_value_kernel`) for one sample
    ``k`` (offsets ``k0..k3``) over the ``L`` pixels of a tile: the projection, the lookup
    coordinates and weights, and the texel reads, into the tile's rows of ``buf`` (texel
    indices in ``idx``; ``cst``: :func:`_constants`)."""
    eps = cst[0]
    half = cst[1]
    Wf = cst[2]
    Hf = cst[3]
    Wh = cst[4]
    Hh = cst[5]
    one = cst[8]
    zero = cst[9]
    Wm1 = cst[10]
    Hm1 = cst[11]
    W32 = np.int32(W)                       # texel indices in int32 (usable(): _MAX_INDEX), so that
    H32 = np.int32(H - 1)                   # the float → index conversions vectorise on AVX2 (measured: no
    # packed float → int64 conversion there, the bilinear loop ran 4 lanes wide with 8 scalar
    # conversions per 4 pixels; int32 made the values kernel ~1.5× faster on an AMD EPYC)
    # (1) projection and lookup coordinates (one loop per lookup, straight-line bodies)
    if bil:
        for j in range(L):
            cx = _fma(k3, buf[3 * T + j], _fma(k2, buf[2 * T + j], _fma(k1, buf[1 * T + j], k0 * buf[0 * T + j])))
            cy = _fma(k3, buf[7 * T + j], _fma(k2, buf[6 * T + j], _fma(k1, buf[5 * T + j], k0 * buf[4 * T + j])))
            wr = _fma(k3, buf[11 * T + j], _fma(k2, buf[10 * T + j], _fma(k1, buf[9 * T + j], k0 * buf[8 * T + j])))
            sz = _fma(k3, buf[15 * T + j], _fma(k2, buf[14 * T + j], _fma(k1, buf[13 * T + j], k0 * buf[12 * T + j])))
            valid = wr > eps
            w = wr if (valid | (wr != wr)) else eps           # clamp_min (NaN stays NaN)
            gx = cx / w
            gy = cy / w
            buf[_W * T + j] = w
            buf[_GX * T + j] = gx
            buf[_GY * T + j] = gy
            buf[_SZ * T + j] = sz
            buf[_VAL * T + j] = one if valid else zero
            ix = _fma(gx + one, Wh, -half)                     # grid_sample's unnormalize
            iy = _fma(gy + one, Hh, -half)
            buf[_GMX * T + j] = Wh if ((ix > zero) & (ix < Wm1)) else zero
            buf[_GMY * T + j] = Hh if ((iy > zero) & (iy < Hm1)) else zero
            # clamp_min / clamp_max written so that NaN goes to 0 (a NaN index would read and write out
            # of bounds; non-finite input only reaches here with validate=False)
            ixc = ix if ix > zero else zero
            ixc = ixc if ixc < Wm1 else Wm1
            iyc = iy if iy > zero else zero
            iyc = iyc if iyc < Hm1 else Hm1
            x0 = np.floor(ixc)
            y0 = np.floor(iyc)
            buf[_FX * T + j] = ixc - x0
            buf[_FY * T + j] = iyc - y0
            idx[j] = np.int32(y0) * W32 + np.int32(x0)
    else:
        for j in range(L):
            cx = _fma(k3, buf[3 * T + j], _fma(k2, buf[2 * T + j], _fma(k1, buf[1 * T + j], k0 * buf[0 * T + j])))
            cy = _fma(k3, buf[7 * T + j], _fma(k2, buf[6 * T + j], _fma(k1, buf[5 * T + j], k0 * buf[4 * T + j])))
            wr = _fma(k3, buf[11 * T + j], _fma(k2, buf[10 * T + j], _fma(k1, buf[9 * T + j], k0 * buf[8 * T + j])))
            sz = _fma(k3, buf[15 * T + j], _fma(k2, buf[14 * T + j], _fma(k1, buf[13 * T + j], k0 * buf[12 * T + j])))
            w = wr if ((wr > eps) | (wr != wr)) else eps
            gx = cx / w
            gy = cy / w
            buf[_W * T + j] = w
            buf[_SZ * T + j] = sz
            tx = np.floor((gx * half + half) * Wf)
            ty = np.floor((gy * -half + half) * Hf)
            tx = tx if tx > zero else zero                          # NaN → 0 (see above)
            tx = tx if tx < Wm1 else Wm1
            ty = ty if ty > zero else zero
            ty = ty if ty < Hm1 else Hm1
            tx64 = np.floor((np.float64(gx) * 0.5 + 0.5) * W)
            ty64 = np.floor((np.float64(gy) * -0.5 + 0.5) * H)
            tx64 = tx64 if tx64 > 0.0 else 0.0
            tx64 = tx64 if tx64 < W - 1.0 else W - 1.0
            ty64 = ty64 if ty64 > 0.0 else 0.0
            ty64 = ty64 if ty64 < H - 1.0 else H - 1.0
            ix_ = np.int32(tx64) if idx64 else np.int32(tx)
            iy_ = np.int32(ty64) if idx64 else np.int32(ty)
            idx[j] = (H32 - iy_) * W32 + ix_
    # (2) texel reads (the four corners; past the right or bottom edge a corner's weight is 0 and
    # its gradient mask too, so it may read the padding or the next row: tex has W + 1 texels more)
    if bil:
        for j in range(L):
            i = idx[j]
            buf[_V00 * T + j] = tex[i]
            buf[_V01 * T + j] = tex[i + 1]
            buf[_V10 * T + j] = tex[i + W]
            buf[_V11 * T + j] = tex[i + W + 1]
    else:
        for j in range(L):
            buf[_V00 * T + j] = tex[idx[j]]


@_numba.njit(inline="always", error_model="numpy")
def _dx_col(buf, T, L, M, gX, t0, c, m):  # pragma: no cover - compiled
    """Column ``c`` of ``gX = Mᵀ · dA`` on the tile: the four coefficient rows ``4 r + m`` of its block
    ``m`` (inlined with constant ``c`` / ``m``: constant row offsets, so the loop vectorises; a loop
    over a table of entries with offsets read at run time did not, ~30× slower)."""
    a0 = M[m, c]
    a1 = M[4 + m, c]
    a2 = M[8 + m, c]
    a3 = M[12 + m, c]
    for j in range(L):
        gX[c, t0 + j] = ((a0 * buf[(_ACC + m) * T + j] + a1 * buf[(_ACC + 4 + m) * T + j])
                         + a2 * buf[(_ACC + 8 + m) * T + j]) + a3 * buf[(_ACC + 12 + m) * T + j]


@_numba.njit(inline="always", error_model="numpy")
def _dm3(buf, T, L, X, t0, p, i, c):  # pragma: no cover - compiled
    """``gM``'s per-lane sums ``p … p + 2`` (rows ``_MACC + p …`` of ``buf``): row ``i`` of ``dA``
    times ``X``'s rows ``c … c + 2`` (three sums per loop: one sum per loop was ~5× slower in a
    micro-benchmark)."""
    for j in range(L):
        a = buf[(_ACC + i) * T + j]
        buf[(_MACC + p) * T + j] += a * X[c, t0 + j]
        buf[(_MACC + p + 1) * T + j] += a * X[c + 1, t0 + j]
        buf[(_MACC + p + 2) * T + j] += a * X[c + 2, t0 + j]


@_numba.njit(inline="always", error_model="numpy")
def _dm_rows(buf, T, L, X, t0, r):  # pragma: no cover - compiled
    """``gM``'s per-lane sums of coefficient row ``r``: its 14 entries of ``M_SUPPORT``, in that
    order (inlined with a constant ``r``)."""
    p = 14 * r
    i = 4 * r
    for j in range(L):                                                # m = 0: position, shift, background w
        a = buf[(_ACC + i) * T + j]
        buf[(_MACC + p) * T + j] += a * X[0, t0 + j]
        buf[(_MACC + p + 1) * T + j] += a * X[1, t0 + j]
        buf[(_MACC + p + 2) * T + j] += a * X[2, t0 + j]
        buf[(_MACC + p + 3) * T + j] += a * X[12, t0 + j]
        buf[(_MACC + p + 4) * T + j] += a * X[13, t0 + j]
    _dm3(buf, T, L, X, t0, p + 5, i + 1, 3)                             # m = 1..3: t, b, n
    _dm3(buf, T, L, X, t0, p + 8, i + 2, 6)
    _dm3(buf, T, L, X, t0, p + 11, i + 3, 9)


@_numba.njit(error_model="numpy")
def _grad_kernel(n0, n1, b, g, A0, A1, A2, A3, tex, pz, kh, wk, cst, flg,
                 dA, dpz, dr, dtex, dkh, dwk, sjx, sjy, sjw, sje, sjc, vout,
                 M, X, pairs, gX, gM):  # pragma: no cover - compiled
    """The pixels ``[n0, n1)`` of a view (columns of the coefficient rows ``A0..A3 (4, N)``:
    ``A_r[m]`` = row ``r``, kernel coordinate ``m``), every sample ``k`` of ``kh (S, 4)``: see the module
    docstring. ``g (N,)`` (ignored with ``flg[14]``: ``g ≡ 1``), ``tex (H·W,)``, ``pz (N,)``, ``wk
    (S,)`` (read with ``flg[5]``), ``cst``: constants in the dtype (:func:`_constants`), ``flg``:
    int64 switches (:func:`_run`). Outputs (zero-filled by the caller, written only where their
    switch is on): ``dA (16, N)``, ``dpz (N,)``, ``dr (N,)``, and per block ``b``: ``dtex (nb,
    H·W + W + 1)`` in the tensors' dtype (the texture's padding included), ``dkh (nb, S, 4)`` and
    ``dwk (nb, S)`` in float64; the per-sample rows ``sjx, sjy, sjw,
    sje, sjc (S, N)``. With the coefficients given as a product ``A = M · X`` (``M (16, 14)``,
    ``X (14, N)``, ``A.view(16, N)``'s row ``4 r + m`` = ``A_r[m]``, ``M`` zero off
    ``_ssao_chunk.M_SUPPORT``; ``pairs`` = :data:`_SUPPORT`): ``gX (14, N) = Mᵀ · dA`` (``flg[17]``)
    and ``gM (nb, 16, 14)`` float64, ``dA · Xᵀ`` on the support and 0 elsewhere (``flg[18]``;
    summed per lane over the block's tiles in the dtype, as the torch path's GEMM sums, the lanes
    then in float64),
    contracted per tile while the tile's ``dA`` is in cache (the support's layout unrolled:
    :func:`_dx_col`, :func:`_dm_rows`), so ``dA`` itself is never written (neither its ``(16, N)``
    buffer nor the two products of its backward).

    Tiles of :data:`_TILE` pixels; per tile and sample four passes over the tile's pixels: (1)
    the projection and the lookup coordinates (vectorised), (2) the texel reads (scalar:
    gathers), (3) the relaxed steps, the range check and every derivative, summed per pixel
    (vectorised, in two loops; the sigmoid's exponential by :func:`_exp_neg_abs`), (4) the scatters (scalar,
    the bilinear corners in pairs by :func:`_add2`:
    the texture gradient, the kernel and weights gradients, the kept rows)."""
    H, W, bil, rmode, relaxed, has_wk, idx64 = _view_flags(flg)
    need_tex = flg[6] == 1
    need_kh = flg[7] == 1
    need_wk = flg[8] == 1
    keep_xyw = flg[9] == 1
    keep_e = flg[10] == 1
    keep_c = flg[11] == 1
    ones = flg[14] == 1
    need_A = flg[15] == 1
    need_val = flg[16] == 1
    need_X = flg[17] == 1
    need_M = flg[18] == 1
    inv, radius, one, zero, six_r, inv_r = _step_constants(cst)
    S = kh.shape[0]
    T = _TILE
    buf, idx = _scratch(A0)
    for t0 in range(n0, n1, T):
        L = min(T, n1 - t0)
        _load_tile(buf, A0, A1, A2, A3, pz, t0, T, L, zero)
        for j in range(L):
            buf[_G * T + j] = one if ones else g[t0 + j]
        for k in range(S):
            k0, k1, k2, k3, wkk = _sample(kh, wk, k, has_wk, one)
            _lookup_pass(buf, idx, tex, T, L, k0, k1, k2, k3, bil, idx64, H, W, cst)
            # (3) steps, range check, derivatives (one inlined pass: straight-line bodies that vectorise),
            # specialised on the relaxed hard range (its second exponential) and, with the range mode and
            # tau > 0 as constants, the relaxed smooth range (the default with gradients: the other
            # modes' selects folded away)
            if relaxed and rmode == 1:
                _derivative_pass(buf, T, L, k0, k1, k2, k3, wkk, 1, True, inv, radius, one, zero, six_r,
                                 inv_r, True)
            elif relaxed and rmode == 2:
                _derivative_pass(buf, T, L, k0, k1, k2, k3, wkk, 2, True, inv, radius, one, zero, six_r,
                                 inv_r, False)
            else:
                _derivative_pass(buf, T, L, k0, k1, k2, k3, wkk, rmode, relaxed, inv, radius, one, zero, six_r,
                                 inv_r, False)
            # (4) scatters
            if need_tex and bil:
                row = dtex[b]
                for j in range(L):  # the corners in pairs (i, i + 1), (i + W, i + W + 1)
                    i = idx[j]
                    _add2(row, i, buf[_T00 * T + j], buf[_T01 * T + j])
                    _add2(row, i + W, buf[_T10 * T + j], buf[_T11 * T + j])
            elif need_tex:
                for j in range(L):
                    dtex[b, idx[j]] += buf[_T00 * T + j]
            if need_kh:
                s0 = 0.0
                s1 = 0.0
                s2 = 0.0
                s3 = 0.0
                for j in range(L):
                    dX = buf[_DX * T + j]
                    dY = buf[_DY * T + j]
                    dWr = buf[_DWR * T + j]
                    de = buf[_DE * T + j]
                    s0 += dX * buf[0 * T + j] + dY * buf[4 * T + j] - dWr * buf[8 * T + j] - de * buf[12 * T + j]
                    s1 += dX * buf[1 * T + j] + dY * buf[5 * T + j] - dWr * buf[9 * T + j] - de * buf[13 * T + j]
                    s2 += dX * buf[2 * T + j] + dY * buf[6 * T + j] - dWr * buf[10 * T + j] - de * buf[14 * T + j]
                    s3 += dX * buf[3 * T + j] + dY * buf[7 * T + j] - dWr * buf[11 * T + j] - de * buf[15 * T + j]
                dkh[b, k, 0] += s0
                dkh[b, k, 1] += s1
                dkh[b, k, 2] += s2
                dkh[b, k, 3] += s3
            if need_wk:
                sw = 0.0
                for j in range(L):
                    sw += buf[_C * T + j] * buf[_G * T + j]
                dwk[b, k] += sw
            if keep_xyw:
                for j in range(L):
                    sjx[k, t0 + j] = buf[_DX * T + j]
                    sjy[k, t0 + j] = buf[_DY * T + j]
                    sjw[k, t0 + j] = buf[_DWR * T + j]
            if keep_e:
                for j in range(L):
                    sje[k, t0 + j] = buf[_DE * T + j]
            if keep_c:
                for j in range(L):
                    sjc[k, t0 + j] = buf[_C * T + j]
        if need_A:
            for r in range(16):
                for j in range(L):
                    dA[r, t0 + j] = buf[(_ACC + r) * T + j]
        if need_X:  # gX = Mᵀ · dA on the tile (per column the four rows 4 r + m of its block m)
            _dx_col(buf, T, L, M, gX, t0, 0, 0)
            _dx_col(buf, T, L, M, gX, t0, 1, 0)
            _dx_col(buf, T, L, M, gX, t0, 2, 0)
            _dx_col(buf, T, L, M, gX, t0, 3, 1)
            _dx_col(buf, T, L, M, gX, t0, 4, 1)
            _dx_col(buf, T, L, M, gX, t0, 5, 1)
            _dx_col(buf, T, L, M, gX, t0, 6, 2)
            _dx_col(buf, T, L, M, gX, t0, 7, 2)
            _dx_col(buf, T, L, M, gX, t0, 8, 2)
            _dx_col(buf, T, L, M, gX, t0, 9, 3)
            _dx_col(buf, T, L, M, gX, t0, 10, 3)
            _dx_col(buf, T, L, M, gX, t0, 11, 3)
            _dx_col(buf, T, L, M, gX, t0, 12, 0)
            _dx_col(buf, T, L, M, gX, t0, 13, 0)
        if need_M:  # gM = dA · Xᵀ on the support (the order of M_SUPPORT): per-lane sums over the tiles
            _dm_rows(buf, T, L, X, t0, 0)
            _dm_rows(buf, T, L, X, t0, 1)
            _dm_rows(buf, T, L, X, t0, 2)
            _dm_rows(buf, T, L, X, t0, 3)
        for j in range(L):
            dpz[t0 + j] = buf[(_ACC + 16) * T + j]
            dr[t0 + j] = buf[(_ACC + 17) * T + j]
        if need_val:
            for j in range(L):
                vout[t0 + j] = buf[_OUT * T + j]
    if need_M:
        for p in range(_NSUPPORT):
            s = 0.0
            for j in range(T):
                s += buf[(_MACC + p) * T + j]
            gM[b, pairs[p, 0], pairs[p, 1]] = s


@_numba.njit(inline="always", error_model="numpy")
def _value_pass(buf, T, L, wkk, rmode, relaxed, inv, radius, one, zero, six_r, inv_r,
                hard_relaxed):  # pragma: no cover - compiled
    """Pass (3) of :func:`_value_kernel`: the value half of :func:`_derivative_pass` (the same
    lookup sum and :func:`_step`, whose derivative outputs LLVM drops), ``Σ_k w_k · c_k``
    accumulated in the same order, so the values are those of the Jacobian pass bit for bit."""
    for j in range(L):
        zs = _texel_sum(buf, T, j, one)
        c, _dzr, _dsr, _de = _step(zs, buf[_SZ * T + j], buf[_PZ * T + j], one, rmode, relaxed, inv, radius, one,
                                   zero, six_r, inv_r, hard_relaxed)
        buf[_OUT * T + j] += c * wkk


@_numba.njit(error_model="numpy")
def _value_kernel(n0, n1, A0, A1, A2, A3, tex, pz, kh, wk, cst, flg, vout):  # pragma: no cover - compiled
    """The values only: ``vout[n] = Σ_k w_k · occluded · range`` for the pixels ``[n0, n1)`` of a
    view, arguments as :func:`_grad_kernel`'s (``flg[0..5]``, ``flg[12]``; no gradient outputs).
    Passes (1) and (2) of that kernel (:func:`_lookup_pass`) and the value half of its pass (3)
    (:func:`_value_pass`); a separate kernel, so the forward does not carry the derivative
    passes' registers and compiles on its own (a forward-only process does not compile
    :func:`_grad_kernel`)."""
    H, W, bil, rmode, relaxed, has_wk, idx64 = _view_flags(flg)
    inv, radius, one, zero, six_r, inv_r = _step_constants(cst)
    S = kh.shape[0]
    T = _TILE
    buf, idx = _scratch(A0)
    for t0 in range(n0, n1, T):
        L = min(T, n1 - t0)
        _load_tile(buf, A0, A1, A2, A3, pz, t0, T, L, zero)
        for k in range(S):
            k0, k1, k2, k3, wkk = _sample(kh, wk, k, has_wk, one)
            _lookup_pass(buf, idx, tex, T, L, k0, k1, k2, k3, bil, idx64, H, W, cst)
            if relaxed and rmode == 1:
                _value_pass(buf, T, L, wkk, rmode, relaxed, inv, radius, one, zero, six_r, inv_r, True)
            else:
                _value_pass(buf, T, L, wkk, rmode, relaxed, inv, radius, one, zero, six_r, inv_r, False)
        for j in range(L):
            vout[t0 + j] = buf[_OUT * T + j]


@functools.cache
def _pool(n: int) -> concurrent.futures.ThreadPoolExecutor:
    """A pool of ``n`` threads for the blocks of :func:`_run` (kept for the process)."""
    return concurrent.futures.ThreadPoolExecutor(n, thread_name_prefix="ssao_numba")


_np = _numba.as_array


def _constants(dtype, radius: torch.Tensor, tau: float, H: int, W: int) -> np.ndarray:
    """The kernel's constants in the compute dtype (so that no float64 literal promotes the
    per-sample arithmetic): ``[eps_w, 0.5, W, H, W/2, H/2, inv, radius, 1, 0, W−1, H−1, 6/radius,
    inv/radius]`` with ``inv = 1 / (tau · radius)`` computed as the torch path does (0 for tau = 0)."""
    from ._ssao_chunk import _W_EPS

    r = radius.detach().reshape(())
    inv = (1.0 / (tau * r)) if tau > 0.0 else torch.zeros_like(r)
    vals = [torch.tensor(v, dtype=dtype) for v in (_W_EPS, 0.5, float(W), float(H), W / 2, H / 2)]
    vals += [inv, r, torch.tensor(1.0, dtype=dtype), torch.tensor(0.0, dtype=dtype),
             torch.tensor(float(W - 1), dtype=dtype), torch.tensor(float(H - 1), dtype=dtype),
             6.0 / r, inv / r]
    return _np(torch.stack([v.to(dtype).reshape(()) for v in vals]))


def _flags(H: int, W: int, lookup: str, range_check: str, tau: float, wk, dtype) -> np.ndarray:
    """The kernels' int64 switches (``flg``) with every output switch off: ``[H, W, bilinear, range
    mode, relaxed, weights, need_tex, need_kh, need_wk, keep dX/dY/dWr, keep de, keep c, float64
    nearest index, 0, g ≡ 1, need_A, need_val, need_X, need_M]``."""
    return np.array([H, W, int(lookup == "bilinear"), _RANGE[range_check], int(tau > 0.0), int(wk is not None),
                     0, 0, 0, 0, 0, 0, int(H * W >= 2 ** 24 or dtype == torch.float64), 0, 0, 0, 0, 0, 0],
                    dtype=np.int64)


def _padded(tex: torch.Tensor, W: int) -> torch.Tensor:
    """The view's ``(H·W + W + 1,)`` texture: ``W + 1`` texels of padding that the bilinear reads
    past the right or bottom edge may touch (their weight is 0)."""
    return torch.cat((tex.detach().reshape(-1), tex.new_zeros(W + 1)))


def _n_blocks(N: int) -> int:
    """The blocks of pixels of a kernel call: torch's intra-op thread count (at most ``N``)."""
    return max(1, min(torch.get_num_threads(), N))


def _blocks(kernel, N: int, args) -> None:
    """``kernel(n0, n1, b, *args)`` over ``nb`` contiguous blocks of the ``N`` pixels (``nb`` =
    torch's intra-op thread count), on :func:`_pool` (the kernels release the GIL)."""
    nb = _n_blocks(N)
    if nb == 1:
        kernel(0, N, 0, *args)
    else:
        list(_pool(nb).map(lambda b: kernel(b * N // nb, (b + 1) * N // nb, b, *args), range(nb)))


def _run(g, A0, A1, A2, A3, tex, pz, radius, kh, wk, H, W, range_check, lookup, tau, *, need_A, need_tex,
         need_kh, need_wk, keep=(), ones=False, need_val=False, factors=None, need_X=False, need_M=False):
    """Allocate the outputs, run :func:`_grad_kernel`, return ``(dA (4, 4, N), dpz (N,), dr (N,),
    dtex (nb, H·W + W + 1) in the tensors' dtype or None, dkh (nb, S, 4) f64 or None, dwk (nb, S)
    f64 or None, rows, val (N,) or None, dX (14, N) or None, dM (nb, 16, 14) f64 or None)``
    (``rows``: the kept per-sample rows by name; ``val``: the pixels' sums ``Σ_k w_k · c_k`` with
    ``need_val``; ``factors``: ``(M (16, 14), X (14, N))`` of ``A = M · X``, for ``need_X`` /
    ``need_M``, see :func:`_grad_kernel`). The per-pixel outputs are written whole by
    the blocks (no zero fill)."""
    dtype = A0.dtype
    N, S = A0.shape[-1], kh.shape[0]
    nb = _n_blocks(N)
    f64 = torch.float64
    empty1, empty2 = (torch.empty((0,) * d, dtype=dtype) for d in (1, 2))
    e2_64, e3_64 = torch.empty(0, 0, dtype=f64), torch.empty(0, 0, 0, dtype=f64)
    dA = torch.empty(4, 4, N if need_A else 0, dtype=dtype)
    dpz = torch.empty(N, dtype=dtype)
    dr = torch.empty(N, dtype=dtype)
    val = torch.empty(N if need_val else 0, dtype=dtype)
    dtex = torch.zeros(nb, H * W + W + 1, dtype=dtype) if need_tex else empty2   # + the padding of tex
    dkh = torch.zeros(nb, S, 4, dtype=f64) if need_kh else e3_64
    dwk = torch.zeros(nb, S, dtype=f64) if need_wk else e2_64
    rows = {f: torch.empty(S, N, dtype=dtype) for f in keep}
    sj = [rows.get(f, empty2) for f in ("dX", "dY", "dWr", "de", "c")]
    flg = _flags(H, W, lookup, range_check, tau, wk, dtype)
    flg[6:12] = (int(need_tex), int(need_kh), int(need_wk), int("dX" in rows), int("de" in rows), int("c" in rows))
    flg[14:17] = (int(ones), int(need_A), int(need_val))
    M, X = (empty2, empty2) if factors is None else factors
    dX = torch.empty(14 if need_X else 0, N if need_X else 0, dtype=dtype)
    dM = torch.zeros(nb if need_M else 0, 16, 14, dtype=f64)
    flg[17:19] = (int(need_X), int(need_M))
    gg = empty1 if ones else g
    texp = _padded(tex, W)
    args = (_np(gg), _np(A0), _np(A1), _np(A2), _np(A3), _np(texp), _np(pz), _np(kh),
            _np(wk) if wk is not None else _np(empty1), _constants(dtype, radius, tau, H, W), flg,
            _np(dA.view(16, -1)), _np(dpz), _np(dr), _np(dtex), _np(dkh), _np(dwk), *(_np(t) for t in sj),
            _np(val), _np(M), _np(X), _SUPPORT, _np(dX), _np(dM))
    _blocks(_grad_kernel, N, args)  # one block of pixels per thread, each block its own buffers
    return (dA, dpz, dr, dtex if need_tex else None, dkh if need_kh else None, dwk if need_wk else None, rows,
            val if need_val else None, dX if need_X else None, dM if need_M else None)


def view_backward(g, A0, A1, A2, A3, tex, pz, radius, kh, wk, H: int, W: int, range_check: str, lookup: str,
                  tau: float, needs):
    """The plain backward of one view of ``_ViewRecompute`` (all tiles and chunks in one kernel):
    ``g (N,)`` against the view's ``(N,)`` sums; the gradients of ``(A0, A1, A2, A3, tex, pz,
    radius, kh, wk)`` (``needs``: which; ``None`` where not needed or identically zero, as the
    torch path returns them). Shapes: ``A_r (4, N)``, ``tex (1, 1, H, W)``, ``pz (N,)``,
    ``radius`` 0-d, ``kh (S, 4)``, ``wk (S,)`` or ``None``."""
    relaxed = tau > 0.0
    smooth = range_check == "smooth"
    bilinear = lookup == "bilinear"
    has_dzs = relaxed or smooth                       # the looked-up depth has a derivative
    need_A = any(needs[:4]) and has_dzs
    need_tex = bool(needs[4]) and has_dzs
    need_kh = bool(needs[7]) and ((bilinear and has_dzs) or relaxed)
    need_wk = bool(needs[8]) and wk is not None
    dA, dpz, dr, dtex, dkh, dwk, _, _, _, _ = _run(g, A0, A1, A2, A3, tex, pz, radius, kh, wk, H, W, range_check,
                                                lookup, tau, need_A=need_A, need_tex=need_tex, need_kh=need_kh,
                                                need_wk=need_wk)
    rows_live = (bilinear and has_dzs,) * 3 + (relaxed,)
    gA = [dA[r] if (need_A and needs[r] and rows_live[r]) else None for r in range(4)]
    return (*gA, *_rest(tex, dtex, dpz, dr, dkh, dwk, radius, kh, wk, H, W, range_check, needs[4:]))


def _rest(tex, dtex, dpz, dr, dkh, dwk, radius, kh, wk, H, W, range_check, needs):
    """The gradients of ``(tex, pz, radius, kh, wk)`` from the kernel's outputs (``needs``: which)."""
    gtex = None if dtex is None else (dtex[0] if dtex.shape[0] == 1 else dtex.sum(0))[:H * W].view_as(tex)
    gpz = dpz if (needs[1] and range_check != "none") else None
    gr = dr.sum(dtype=torch.float64).to(radius.dtype).reshape(radius.shape) if needs[2] else None
    gkh = (dkh.sum(0).to(kh.dtype) if dkh is not None else torch.zeros_like(kh)) if needs[3] else None
    gwk = dwk.sum(0).to(wk.dtype) if dwk is not None else None
    return gtex, gpz, gr, gkh, gwk


def view_backward_product(g, M, X, A0, A1, A2, A3, tex, pz, radius, kh, wk, H: int, W: int, range_check: str,
                          lookup: str, tau: float, needs):
    """:func:`view_backward` for coefficients given as the product ``A = M · X`` (the rows
    ``A_r = A.view(4, 4, N)[r]``; ``M (16, 14)`` zero off ``_ssao_chunk.M_SUPPORT``, ``X (14,
    N)``): the gradients of ``(M, X, tex, pz, radius, kh, wk)`` (``needs``: which), ``M``'s and
    ``X``'s contracted in the kernel per tile (``dX = Mᵀ · dA``, ``dM = dA · Xᵀ`` on the support,
    0 elsewhere), so the ``(16, N)`` coefficient gradient is never formed. ``None`` where not
    needed or identically zero."""
    has_dzs = tau > 0.0 or range_check == "smooth"
    need_M = bool(needs[0]) and has_dzs
    need_X = bool(needs[1]) and has_dzs
    need_tex = bool(needs[2]) and has_dzs
    need_kh = bool(needs[5]) and ((lookup == "bilinear" and has_dzs) or tau > 0.0)
    need_wk = bool(needs[6]) and wk is not None
    _, dpz, dr, dtex, dkh, dwk, _, _, dX, dM = _run(
        g, A0, A1, A2, A3, tex, pz, radius, kh, wk, H, W, range_check, lookup, tau, need_A=False, need_tex=need_tex,
        need_kh=need_kh, need_wk=need_wk, factors=(M, X), need_X=need_X, need_M=need_M)
    gM = None if dM is None else dM.sum(0).to(M.dtype)
    return (gM, dX, *_rest(tex, dtex, dpz, dr, dkh, dwk, radius, kh, wk, H, W, range_check, needs[2:]))


def view_jacobians(A0, A1, A2, A3, tex, pz, radius, kh, wk, H: int, W: int, range_check: str, lookup: str,
                   tau: float, need_pz: bool, sample_rows=(), values: bool = False):
    """The derivatives kept by the forward of ``_ViewOcclusion`` for one view (the texture needs no
    gradient): ``(JA (4, 4, N), Jpz (N,) or None, Jr (N,), rows)`` — d out / d the coefficients,
    pixel z and radius per pixel, and ``rows`` the per-sample ``(S, N)`` rows named by
    ``sample_rows`` (``dX, dY, dWr, de`` with the weights folded in, ``c`` without), as
    ``_ssao_chunk._chunk_forward_jacobian`` computes them. With ``values``: ``(out (N,), JA, Jpz,
    Jr, rows)``, ``out`` the view's sums ``Σ_k w_k · occluded · range`` from the same pass (equal to
    the torch loop's to rounding for finite inputs: the sums in another order, the sigmoid's
    exponential; the steps' ties fall the same way, the lookups being bit-identical)."""
    dA, dpz, dr, _, _, _, rows, val, _, _ = _run(None, A0, A1, A2, A3, tex, pz, radius, kh, wk, H, W, range_check,
                                                 lookup, tau, need_A=True, need_tex=False, need_kh=False,
                                                 need_wk=False, keep=tuple(sample_rows), ones=True, need_val=values)
    if values:
        return val, dA, (dpz if need_pz else None), dr, rows
    return dA, (dpz if need_pz else None), dr, rows


def _value_block(n0, n1, b, *args):
    _value_kernel(n0, n1, *args)


def view_values(A0, A1, A2, A3, tex, pz, radius, kh, wk, H: int, W: int, range_check: str, lookup: str,
                tau: float) -> torch.Tensor:
    """``(N,)`` the view's sums ``Σ_k w_k · occluded · range`` without a graph (shapes as
    :func:`view_backward`'s), from :func:`_value_kernel`: equal to :func:`view_jacobians`'
    ``values`` bit for bit, and to the torch loop's to rounding (the sums in sample order, the
    sigmoid's exponential; bit for bit where every term is 0 or 1)."""
    dtype = A0.dtype
    N = A0.shape[-1]
    out = torch.empty(N, dtype=dtype)
    empty1 = torch.empty(0, dtype=dtype)
    args = (_np(A0), _np(A1), _np(A2), _np(A3), _np(_padded(tex, W)), _np(pz), _np(kh),
            _np(wk) if wk is not None else _np(empty1), _constants(dtype, radius, tau, H, W),
            _flags(H, W, lookup, range_check, tau, wk, dtype), _np(out))
    _blocks(_value_block, N, args)
    return out
