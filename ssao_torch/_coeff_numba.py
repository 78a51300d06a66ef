"""The backward of SSAO's view inputs — the folded projection (the per-pixel coefficients), the
lookup texture and the pixels' z — as one fused CPU kernel (private; Numba).

:func:`ssao_torch.ssao._coefficients` forms ``A (B, 4, 4, N) = M · X`` per view: ``X (14, N)`` =
the pixel's masked position ``p``, its masked frame ``t, b, n`` (each ``· cov``), ``cov`` and
``1 − cov``; ``M (16, 14)`` holds ``Q3`` (the projection's rows ``P0, −P1, P3, e_z``, three columns)
for ``p`` and ``radius · Q3`` for ``t``, ``b`` and ``n`` on its block diagonal (row ``r·4 + m``:
coefficient row ``r``, kernel coordinate ``m``), the projection's fourth column and the bias in
the ``cov`` column and the dummy's ``w = 1`` in the ``1 − cov`` column. Its autograd backward is
two dense GEMMs (``Mᵀ·dA`` and ``dA·Xᵀ``, 2 · 16 · 14 multiply-adds per pixel) and a dozen
whole-image passes (the masks, the stack, the slices); the block structure needs far less. With
``G = dA`` and ``u_{m,j} = Σ_r Q3[r, j] · G[r, m]`` per pixel (48 multiply-adds):

* ``d position_j = u_{0,j}`` on covered pixels (0 elsewhere: ``p`` is masked), plus, for ``z``, the
  gradients of the lookup texture and of the pixel z (both the position's z on covered pixels);
* ``d frame_{m,j} = cov · radius · u_{m,j}`` for ``m = 1, 2, 3`` (``t``, ``b``, ``n``);
* ``d radius = Σ_pixels cov · Σ_{m ≥ 1, j} frame_{m,j} · u_{m,j}`` (summed in float64);
* ``d bias = Σ_pixels cov · G[3, 0]`` (the bias sits on the ``s.z`` row's ``cov`` column).

:func:`view_inputs` runs the torch forward (:func:`ssao_torch.ssao._view_inputs_torch`: ``A``, the
lookup texture and the pixel z, bit for bit, no graph) and this backward in one tiled pass; the
gradients agree with autograd's to rounding (the sums in another order). It runs on the CPU with
Numba enabled, outside ``torch.compile`` and ``torch.func``, without forward-mode tangents, for
whole views (no ``pixels`` subset, no ``depth`` image) and a projection without gradient; under
``create_graph``, and for a batched backward (``jacobian(..., vectorize=True)``), the backward is
autograd's own of the recomputed torch forward, so double backward stays exact. Elsewhere
:func:`ssao_torch.ssao._view_inputs` takes the torch function itself.
"""
from __future__ import annotations

import numpy as np
import torch

from . import _numba

__all__ = ["usable", "view_inputs"]


#: pixels per tile of :func:`_coeff_backward_view` (its scratch rows stay in the L1 cache)
_TILE = 256
#: rows of the view kernel's flat scratch (row ``r`` at ``r · _TILE``: constant offsets, so that LLVM
#: vectorises each loop without runtime alias checks): the tile's 16 rows of ``G``, ``cov``, the
#: twelve ``u`` rows, the radius terms
_G, _COV, _U, _RT = 0, 16, 17, 29
_NROWS = 30


@_numba.njit(inline="always", error_model="numpy")
def _u_row(buf, q3, m, j, L):  # pragma: no cover - compiled
    """Scratch row ``u_{m,j} = Σ_r Q3[r, j] · G[r·4 + m]`` over the tile."""
    a0 = q3[0, j]
    a1 = q3[1, j]
    a2 = q3[2, j]
    a3 = q3[3, j]
    T = _TILE
    o = (_U + 3 * m + j) * T
    for i in range(L):
        buf[o + i] = a0 * buf[(_G + m) * T + i] + a1 * buf[(_G + 4 + m) * T + i] + a2 * buf[(_G + 8 + m) * T + i] \
            + a3 * buf[(_G + 12 + m) * T + i]


@_numba.njit(inline="always", error_model="numpy")
def _out_row(dst, buf, row, scale, t0, L, zero):  # pragma: no cover - compiled
    """``dst[t0 + i] = scale · u_row[i]`` on covered pixels, 0 elsewhere (a select: a non-finite
    gradient of a background pixel stays out)."""
    T = _TILE
    for i in range(L):
        dst[t0 + i] = scale * buf[(_U + row) * T + i] if buf[_COV * T + i] != zero else zero


@_numba.njit(inline="always", error_model="numpy")
def _radius_add(buf, f, row, t0, L):  # pragma: no cover - compiled
    """The radius terms ``+= f[t0 + i] · u_row[i]`` (one frame component)."""
    T = _TILE
    for i in range(L):
        buf[_RT * T + i] += f[t0 + i] * buf[(_U + row) * T + i]


@_numba.njit(error_model="numpy")
def _coeff_backward_view(G, cov, fr, q3, r, gz, has_z, need_x, cst, dpos, dfr, rterm):  # pragma: no cover - compiled
    """One view: ``G (16, N)``, ``cov (N,)``, ``fr`` nine ``(N,)`` arrays, ``q3 (4, 3)``, ``r`` the
    radius, ``gz (N,)`` (read with ``has_z``), ``need_x``: write ``dpos`` and ``dfr`` (else only the
    radius terms: the parameter-gradient case), ``cst = [0, 1]`` in the dtype (not formed from the
    radius: a non-finite one, possible with ``validate=False``, must not turn the selects' zero into
    NaN); writes ``dpos (3, N)``, ``dfr`` (nine ``(N,)``) and
    ``rterm (N,)`` (see :func:`_coeff_backward_kernel`). Tiles of :data:`_TILE` pixels on one flat
    scratch buffer, every loop over the tile touching one or two arrays besides it (the input rows
    are ``N`` elements apart, at 512² multiples of 4 KiB — one cache set —, so no loop reads many
    of them at once)."""
    N = G.shape[1]
    T = _TILE
    zero = cst[0]
    one = cst[1]
    buf = np.zeros(_NROWS * T, dtype=G.dtype)
    for t0 in range(0, N, T):
        L = min(T, N - t0)
        for row in range(16):
            for i in range(L):
                buf[(_G + row) * T + i] = G[row, t0 + i]
        for i in range(L):
            buf[_COV * T + i] = cov[t0 + i]
        for m in range(4):
            for j in range(3):
                _u_row(buf, q3, m, j, L)
        if need_x:
            _out_row(dpos[0], buf, 0, one, t0, L, zero)
            _out_row(dpos[1], buf, 1, one, t0, L, zero)
            if has_z:  # z also reaches the lookup texture and the pixel z (their gradients summed in gz)
                for i in range(L):
                    dpos[2, t0 + i] = (buf[(_U + 2) * T + i] + gz[t0 + i]) if buf[_COV * T + i] != zero else zero
            else:
                _out_row(dpos[2], buf, 2, one, t0, L, zero)
            # the nine frame rows (the tuples indexed by constants: one loop each)
            _out_row(dfr[0], buf, 3, r, t0, L, zero)
            _out_row(dfr[1], buf, 4, r, t0, L, zero)
            _out_row(dfr[2], buf, 5, r, t0, L, zero)
            _out_row(dfr[3], buf, 6, r, t0, L, zero)
            _out_row(dfr[4], buf, 7, r, t0, L, zero)
            _out_row(dfr[5], buf, 8, r, t0, L, zero)
            _out_row(dfr[6], buf, 9, r, t0, L, zero)
            _out_row(dfr[7], buf, 10, r, t0, L, zero)
            _out_row(dfr[8], buf, 11, r, t0, L, zero)
        for i in range(L):
            buf[_RT * T + i] = zero
        _radius_add(buf, fr[0], 3, t0, L)
        _radius_add(buf, fr[1], 4, t0, L)
        _radius_add(buf, fr[2], 5, t0, L)
        _radius_add(buf, fr[3], 6, t0, L)
        _radius_add(buf, fr[4], 7, t0, L)
        _radius_add(buf, fr[5], 8, t0, L)
        _radius_add(buf, fr[6], 9, t0, L)
        _radius_add(buf, fr[7], 10, t0, L)
        _radius_add(buf, fr[8], 11, t0, L)
        for i in range(L):
            rterm[t0 + i] = buf[_RT * T + i] if buf[_COV * T + i] != zero else zero


def _coeff_backward_kernel(G, cov, fr, q3, rad, gz, has_z, need_x, cst, dpos, dfr, rterm):
    """``G (B, 16, N)`` = d loss / d A (row ``r·4 + m``), ``cov (B, N)`` 0/1 in the dtype, ``fr`` the
    nine ``(B, N)`` frame components as the forward took them (``t0 t1 t2 b0 b1 b2 n0 n1 n2``, before
    the ``cov`` mask), ``q3 (B, 4, 3)``, ``rad (B,)`` (NumPy arrays); writes ``dpos (B, 3, N)``,
    ``dfr`` (nine ``(B, N)``) and the per-pixel radius terms ``rterm (B, N)`` (``Σ_{m ≥ 1, j}
    frame_{m,j} · u_{m,j}``, summed by the caller), all 0 on background pixels (selects, not
    products with ``cov``: a non-finite gradient of a background pixel stays out). Separate
    arrays, not stacked ones: no copy in, and nine ``H·W`` buffers instead of one nine times as
    large (which the allocator may map fresh, page by page, on every call)."""
    for bi in range(G.shape[0]):
        _coeff_backward_view(G[bi], cov[bi], tuple(f[bi] for f in fr), q3[bi], rad[bi], gz[bi], has_z, need_x, cst,
                             dpos[bi], tuple(d[bi] for d in dfr), rterm[bi])


_np = _numba.as_array


class _ViewInputs(torch.autograd.Function):
    """``inputs_fn(position, frame, covered, proj, radius, bias, z_bg)`` → ``(A, tex, pz)`` with the
    fused backward (see the module docstring); the frame's nine components are separate inputs."""

    @staticmethod
    def forward(ctx, inputs_fn, position, covered, proj, radius, bias, z_bg, *frame):
        with torch.no_grad():
            A, tex, pz = inputs_fn(position, _triples(frame), covered, proj, radius, bias, z_bg)
        ctx.save_for_backward(position, covered, proj, radius, bias, z_bg, *frame)
        ctx.inputs_fn = inputs_fn
        if not ctx.needs_input_grad[1]:  # tex and pz depend on the position only: no graph through them
            ctx.mark_non_differentiable(tex, pz)
        return A, tex, pz

    @staticmethod
    def backward(ctx, gA, gtex, gpz):
        position, covered, proj, radius, bias, z_bg, *frame = ctx.saved_tensors
        needs = ctx.needs_input_grad
        wanted = (needs[1],) + needs[3:6] + needs[7:]         # position, proj, radius, bias, the frame
        if torch.is_grad_enabled() or not _numba.plain_cpu(gA, gtex, gpz):
            # create_graph, or a batched backward (jacobian(vectorize=True), is_grads_batched): autograd's
            # own backward of the recomputed torch forward
            return (None,) + _recomputed(ctx, (gA, gtex, gpz), position, proj, radius, bias, z_bg, covered, frame,
                                         wanted)
        B, _, H, W = position.shape
        N = H * W
        dtype = position.dtype
        G = gA.reshape(B, 16, N).contiguous()       # (autograd materialises unused outputs' gradients as zeros)
        cov = covered.reshape(B, N).to(dtype)
        fr = [_np(f.reshape(B, N)) for f in frame]
        Q = torch.cat((proj[:, 0:1], -proj[:, 1:2], proj[:, 3:4],
                       proj.new_tensor([0.0, 0.0, 1.0, 0.0]).expand(B, 1, 4)), dim=1)
        q3 = Q[:, :, :3].detach().contiguous()
        rad = radius.detach().reshape(B).contiguous()
        # the lookup texture's and the pixel z's gradients, both of position z on covered pixels (tex and
        # pz are non-differentiable without a position gradient)
        has_z = bool(needs[1])
        gz = _np((gtex.reshape(B, N) + gpz.reshape(B, N)).contiguous() if has_z else cov)
        cst = np.array([0.0, 1.0], dtype=_np(G).dtype)
        need_x = bool(needs[1]) or any(needs[7:])          # the position or the frame: else radius / bias only
        nx = (H, W) if need_x else (0, 0)
        dpos = torch.empty(B, 3, *nx, dtype=dtype)
        dfr = [torch.empty(B, *nx, dtype=dtype) for _ in range(9)]
        rterm = torch.empty(B, N, dtype=dtype)
        _coeff_backward_kernel(_np(G), _np(cov), fr, _np(q3), _np(rad), gz, has_z, need_x, cst, _np(dpos.view(B, 3, -1)),
                               [_np(d.view(B, -1)) for d in dfr], _np(rterm))
        gpos = dpos if needs[1] else None
        grad_r = rterm.sum(1, dtype=torch.float64).to(radius.dtype).reshape(radius.shape) if needs[4] else None
        gbias = None
        if needs[5]:
            gbias = torch.where(cov != 0, G[:, 12], 0.0).sum(1, dtype=torch.float64).to(bias.dtype).reshape(bias.shape)
        gfr = [dfr[k] if needs[7 + k] else None for k in range(9)]
        return (None, gpos, None, None, grad_r, gbias, None, *gfr)


def _recomputed(ctx, grads, position, proj, radius, bias, z_bg, covered, frame, wanted):
    """The gradients of ``(position, covered, proj, radius, bias, z_bg, *frame)`` by autograd through the
    recomputed torch forward (``create_graph`` when grad mode is on). The forward is recomputed from
    aliases of the saved inputs: differentiated with respect to those, autograd stops at each input
    (the saved tensors themselves may be one another's ancestors in the caller's graph — the frame's
    ``b = n × t`` when the noise has a gradient, a bias tied to the radius —, and the gradient with
    respect to an ancestor would also collect its descendants' share, which the caller's backward
    then adds a second time)."""
    create_graph = torch.is_grad_enabled()
    with torch.enable_grad():
        inputs = [x.view_as(x) for x in (position, proj, radius, bias, *frame)]
        live = [x for x, nd in zip(inputs, wanted) if nd]
        p, q, r, b, *fr = inputs
        outs = ctx.inputs_fn(p, _triples(tuple(fr)), covered, q, r, b, z_bg)
        pairs = [(o, g) for o, g in zip(outs, grads) if g is not None and o.requires_grad]
        gs = torch.autograd.grad([o for o, _ in pairs], live, [g for _, g in pairs], create_graph=create_graph,
                                 allow_unused=True)
    it = iter(gs)
    out = [next(it) if nd else None for nd in wanted]
    out = [torch.zeros_like(x) if (nd and o is None) else o for o, x, nd in zip(out, inputs, wanted)]
    gpos, gproj, grad_r, gbias, *gfr = out
    return (gpos, None, gproj, grad_r, gbias, None, *gfr)


def _triples(frame):
    return frame[0:3], frame[3:6], frame[6:9]


def usable(position, frame, covered, proj, radius, bias) -> bool:
    """True if :func:`view_inputs` takes the fused backward: a graph to record through the position
    or the frame (the G-buffer gradients), a projection without gradient, plain CPU float32/float64
    tensors of one dtype (see the module docstring;
    the caller routes only whole views without a ``depth`` image here)."""
    ts = (position, proj, radius, bias, *frame)
    # gradients to the parameters only: autograd's one GEMM (dA · Xᵀ) for radius / bias is as fast as the
    # kernel's radius terms, and its graph is that of the no-grad path
    if not torch.is_grad_enabled() or proj.requires_grad or not any(t.requires_grad for t in (position, *frame)):
        return False
    if not _numba.plain_cpu(*ts, covered):
        return False
    # a forward-mode tangent (torch.autograd.forward_ad dual tensors): the Function has no jvp rule
    if any(torch.autograd.forward_ad.unpack_dual(t).tangent is not None for t in ts):
        return False
    return position.dtype in (torch.float32, torch.float64) and all(t.dtype == position.dtype for t in ts)


def view_inputs(inputs_fn, position, frame, covered, proj, radius, bias, z_bg):
    """``inputs_fn(position, frame, covered, proj, radius, bias, z_bg)`` (the torch path of
    :func:`ssao_torch.ssao._view_inputs` for whole views without a ``depth`` image:
    ``position (B, 3, H, W)``, ``frame`` the ``(t, b, n)`` triples of ``(B, H, W)`` components,
    ``covered (B, 1, H, W)`` bool, ``proj (B, 4, 4)``, ``radius``, ``bias (B,)``, ``z_bg (B, 1, 1,
    1)`` detached; returns ``A (B, 4, 4, H·W)``, ``tex (B, 1, H, W)``, ``pz (B, H·W)``) with the fused
    CPU backward (callers check :func:`usable` first)."""
    flat = tuple(c for v in frame for c in v)
    return _ViewInputs.apply(inputs_fn, position, covered, proj, radius, bias, z_bg, *flat)
