"""The backward of SSAO's last step, the AO from the occlusion sums, as one fused CPU pass
(private; Numba).

:func:`ssao_torch.ssao._ao_from_sums` forms, per pixel, ``base = 1 − occ / S``, ``ao = bc ^ power``
with ``bc = max(base, eps²)`` where ``base > 0`` (``ssao._safe_pow``: 0 or 1 where ``base <= 0``),
and 1 on background pixels: about ten whole-image passes whose autograd backward is as many
again. On covered pixels with ``base > 0`` (``live``) the gradients are

* ``d occ = −g · power · bc^(power − 1) / S`` where ``base >= eps²`` (the clamp passes it there),
  ``bc^(power − 1)`` taken as ``ao / bc`` from the forward's own ``ao``; 0 elsewhere;
* ``d power = Σ_live g · ao · log(bc)`` per view (torch ops, only when the power needs it).

:func:`ao` runs the torch forward unchanged (bit for bit, no graph) and ``d occ`` in one Numba
pass over the pixels; the gradients agree with autograd's to rounding. It runs on the CPU with
Numba enabled, outside ``torch.compile`` and ``torch.func``, without forward-mode tangents; under
``create_graph``, and for a batched backward, the backward is autograd's own of the recomputed torch
forward (double backward stays exact). The caller routes only the plain case (no per-sample weights, no strength, no
occlusion output, whole views) here.
"""
from __future__ import annotations

import torch

from . import _numba

__all__ = ["ao", "usable"]


@_numba.njit(error_model="numpy")
def _occ_backward_kernel(base, ao, cov, g, power, cst, docc):  # pragma: no cover - compiled
    """``base``, ``ao``, ``g`` ``(B, N)`` in the dtype, ``cov (B, N)`` uint8, ``power (B,)``, ``cst =
    [eps², −1/S, 0]`` in the dtype; writes ``docc (B, N)`` (see the module docstring). A
    straight-line body per pixel (selects: whatever a dead pixel's arithmetic gives stays out)."""
    B, N = base.shape
    eps2 = cst[0]
    m_inv_s = cst[1]
    zero = cst[2]
    for b in range(B):
        p = power[b]
        for n in range(N):
            x = base[b, n]
            bc = x if x > eps2 else eps2
            d = g[b, n] * p * (ao[b, n] / bc) * m_inv_s
            docc[b, n] = d if ((cov[b, n] != 0) & (x >= eps2)) else zero


class _AO(torch.autograd.Function):
    """``ao_fn(occ, power, cov, S)`` with the fused backward (see the module docstring)."""

    @staticmethod
    def forward(ctx, ao_fn, occ, power, cov, S):
        with torch.no_grad():
            out = ao_fn(occ, power, cov, S)
        ctx.save_for_backward(occ, power, cov, out)
        ctx.ao_fn, ctx.S = ao_fn, S
        return out

    @staticmethod
    def backward(ctx, g):
        occ, power, cov, out = ctx.saved_tensors
        need_occ, need_power = ctx.needs_input_grad[1], ctx.needs_input_grad[2]
        if torch.is_grad_enabled() or not _numba.plain_cpu(g):
            # create_graph, or a batched backward (jacobian(vectorize=True), is_grads_batched): autograd's
            # own backward of the torch forward, recomputed from aliases of the inputs (so that it stops
            # at each: the power may be an ancestor of the sums in the caller's graph, e.g. a bias tied
            # to it, and a gradient with respect to the power itself would also collect the sums' share)
            create_graph = torch.is_grad_enabled()
            with torch.enable_grad():
                o, p = occ.view_as(occ), power.view_as(power)
                live = [x for x, nd in ((o, need_occ), (p, need_power)) if nd]
                gs = torch.autograd.grad(ctx.ao_fn(o, p, cov, ctx.S), live, g, create_graph=create_graph,
                                         allow_unused=True)
            it = iter(gs)
            go = next(it) if need_occ else None
            gp = next(it) if need_power else None
            return None, go, gp, None, None
        B = occ.shape[0]
        dtype = occ.dtype
        base = 1.0 - occ / ctx.S                                          # as the forward formed it
        eps2 = torch.finfo(dtype).eps ** 2
        gf = g.reshape(B, -1).contiguous()
        go = None
        if need_occ:
            docc = torch.empty_like(occ, memory_format=torch.contiguous_format)
            cst = torch.tensor([eps2, -1.0 / ctx.S, 0.0], dtype=dtype)
            _occ_backward_kernel(_np(base.reshape(B, -1)), _np(out.reshape(B, -1)),
                                 _np(cov.reshape(B, -1).to(torch.uint8)), _np(gf), _np(power.detach().reshape(B)),
                                 _np(cst), _np(docc.view(B, -1)))
            go = docc
        gp = None
        if need_power:
            live = cov & (base > 0)
            bc = base.clamp_min(eps2)
            gp = torch.where(live, g * out * torch.log(bc), 0.0).reshape(B, -1).sum(1).reshape(power.shape)
        return None, go, gp, None, None


_np = _numba.as_array


def usable(occ: torch.Tensor, power: torch.Tensor, cov: torch.Tensor) -> bool:
    """True if :func:`ao` takes the fused backward: a graph to record, plain CPU float32/float64
    tensors of one dtype, no forward-mode tangent (see the module docstring)."""
    if not torch.is_grad_enabled() or not (occ.requires_grad or power.requires_grad):
        return False
    if not _numba.plain_cpu(occ, power, cov):
        return False
    if any(torch.autograd.forward_ad.unpack_dual(t).tangent is not None for t in (occ, power)):
        return False
    return occ.dtype in (torch.float32, torch.float64) and power.dtype == occ.dtype


def ao(ao_fn, occ: torch.Tensor, power: torch.Tensor, cov: torch.Tensor, S: int) -> torch.Tensor:
    """``ao_fn(occ, power, cov, S)`` (:func:`ssao_torch.ssao._ao_from_sums`: ``occ (B, H, W)`` the
    occlusion sums, ``power (B,)``, ``cov (B, H, W)`` bool, ``S`` the sample count; returns ``(B, H,
    W)``) with the fused CPU backward (callers check :func:`usable` first)."""
    return _AO.apply(ao_fn, occ, power, cov, S)
