"""The backward of SSAO's per-pixel tangent frame as one fused CPU kernel (private; Numba).

:func:`ssao_torch.ssao._tbn` builds each pixel's frame ``(t, b, n)`` from its normal and the
noise tile: ``n̂ = n / |n|``; ``t = normalize(r − n̂ (r · n̂))`` (Gram–Schmidt of the pixel's noise
vector ``r``), or where that is degenerate (``|t|² <= _GS_EPS2``) ``normalize(a − n̂ (a · n̂))``
with ``a = e_x`` if ``|n̂_x| < 0.9`` else ``e_y``; ``b = n̂ × t``. Written as whole-image torch ops
its autograd backward is ~70 elementwise passes over the image (at 512², 1 thread, about 28 ms
of the G-buffer fwd+bwd's ~260 ms). :func:`tbn` runs the torch forward unchanged (its values
bit for bit, no graph) and a hand-derived backward in one pass per pixel:

* ``b = n̂ × t``: ``ḡ_n̂ = g_n + t × g_b``, ``ḡ_t = g_t + g_b × n̂``;
* ``t = u / |u|``: ``g_u = (ḡ_t − t (t · ḡ_t)) / |u|``;
* ``u = r − n̂ d``, ``d = r · n̂`` (Gram–Schmidt): ``ḡ_n̂ −= d g_u + (g_u · n̂) r``; the fallback
  ``u = a − n̂ (a · n̂)`` alike with ``a`` for ``r`` (the branch as the forward took it);
* ``n̂ = n / |n|``: ``g_n = (ḡ_n̂ − n̂ (n̂ · ḡ_n̂)) / |n|``; 0 on background pixels.

The kernel computes in float64 from the normal, the normalised noise tile and the forward's
``t`` and ``n̂`` (saved outputs); the branch (Gram–Schmidt or fallback, and which fallback axis)
and ``1/|u|`` are taken from the forward's own quantities in its dtype, so the gradients agree
with autograd's of the same float32/float64 forward to rounding — except where the frame itself
is ill-conditioned (a normal within ~0.3° of its pixel's noise vector, float32: both then differ
from the float64 truth alike, measured up to ~2e-5 apart). It runs on the CPU with Numba enabled,
outside ``torch.compile`` and ``torch.func``, for a noise tile without gradient (plain IEEE
arithmetic: no ATen rounding to reproduce, so no CPU-capability gate); under ``create_graph``
the backward is autograd's own of the torch forward (recomputed), so double backward stays
exact. Elsewhere :func:`tbn` is ``_tbn`` itself.
"""
from __future__ import annotations

import numpy as np
import torch

from . import _numba

__all__ = ["tbn"]


@_numba.njit(error_model="numpy")
def _frame_backward_kernel(nrm, cov, rh, t0a, t1a, t2a, n0a, n1a, n2a, gt0, gt1, gt2, gb0a, gb1a, gb2a,
                           gn0a, gn1a, gn2a, cst, out):  # pragma: no cover - compiled
    """``nrm (B, 3, H, W)`` normals, ``cov (B, H, W)`` uint8, ``rh (4, 4, 3)`` normalised noise, the
    forward's ``t`` and ``n̂`` components ``t0a … n2a (B, H, W)``, the incoming gradients ``gt0 …
    gn2a (B, H, W)``, ``cst`` = ``[eps2, 0.9]`` in the tensors' dtype (the forward's thresholds,
    compared in its dtype as torch compares with a Python scalar); writes ``out (B, 3, H, W)`` =
    d loss / d normal (see the module docstring)."""
    B, _, H, W = nrm.shape
    eps2 = cst[0]
    thr = cst[1]
    one = cst[2]
    zero = cst[3]
    for bi in range(B):
        for i in range(H):
            for j in range(W):
                if cov[bi, i, j] == 0:
                    out[bi, 0, i, j] = 0.0
                    out[bi, 1, i, j] = 0.0
                    out[bi, 2, i, j] = 0.0
                    continue
                m0 = np.float64(nrm[bi, 0, i, j])
                m1 = np.float64(nrm[bi, 1, i, j])
                m2 = np.float64(nrm[bi, 2, i, j])
                il = 1.0 / np.sqrt(m0 * m0 + m1 * m1 + m2 * m2)
                # the branch the forward took, decided in its dtype as it did
                q0 = rh[i % 4, j % 4, 0]
                q1 = rh[i % 4, j % 4, 1]
                q2 = rh[i % 4, j % 4, 2]
                f0 = n0a[bi, i, j]
                f1 = n1a[bi, i, j]
                f2 = n2a[bi, i, j]
                rdn = q0 * f0 + q1 * f1 + q2 * f2
                u0f = q0 - f0 * rdn
                u1f = q1 - f1 * rdn
                u2f = q2 - f2 * rdn
                ul2 = u0f * u0f + u1f * u1f + u2f * u2f
                if ul2 > eps2:
                    a0, a1, a2 = np.float64(q0), np.float64(q1), np.float64(q2)
                else:  # the fallback a − n̂ (a · n̂); its squared length formed as the forward did
                    if abs(f0) < thr:
                        a0, a1, a2 = 1.0, 0.0, 0.0
                        v0 = one - f0 * f0
                        v1 = zero - f1 * f0
                        v2 = -(f2 * f0)
                    else:
                        a0, a1, a2 = 0.0, 1.0, 0.0
                        v0 = zero - f0 * f1
                        v1 = one - f1 * f1
                        v2 = -(f2 * f1)
                    ul2 = v0 * v0 + v1 * v1 + v2 * v2
                # 1/|u| from the forward's own squared length, in its dtype (as its rsqrt saw it)
                iu = np.float64(one / np.sqrt(ul2))
                n0 = np.float64(f0)
                n1 = np.float64(f1)
                n2 = np.float64(f2)
                t0 = np.float64(t0a[bi, i, j])
                t1 = np.float64(t1a[bi, i, j])
                t2 = np.float64(t2a[bi, i, j])
                d = a0 * n0 + a1 * n1 + a2 * n2
                gb0 = np.float64(gb0a[bi, i, j])
                gb1 = np.float64(gb1a[bi, i, j])
                gb2 = np.float64(gb2a[bi, i, j])
                # b = n̂ × t
                gn0 = np.float64(gn0a[bi, i, j]) + (t1 * gb2 - t2 * gb1)
                gn1 = np.float64(gn1a[bi, i, j]) + (t2 * gb0 - t0 * gb2)
                gn2 = np.float64(gn2a[bi, i, j]) + (t0 * gb1 - t1 * gb0)
                h0 = np.float64(gt0[bi, i, j]) + (gb1 * n2 - gb2 * n1)
                h1 = np.float64(gt1[bi, i, j]) + (gb2 * n0 - gb0 * n2)
                h2 = np.float64(gt2[bi, i, j]) + (gb0 * n1 - gb1 * n0)
                # t = u / |u|
                th = t0 * h0 + t1 * h1 + t2 * h2
                g0 = (h0 - t0 * th) * iu
                g1 = (h1 - t1 * th) * iu
                g2 = (h2 - t2 * th) * iu
                # u = a − n̂ (a · n̂)
                gdn = g0 * n0 + g1 * n1 + g2 * n2
                gn0 -= d * g0 + gdn * a0
                gn1 -= d * g1 + gdn * a1
                gn2 -= d * g2 + gdn * a2
                # n̂ = n / |n|
                s = n0 * gn0 + n1 * gn1 + n2 * gn2
                out[bi, 0, i, j] = (gn0 - n0 * s) * il
                out[bi, 1, i, j] = (gn1 - n1 * s) * il
                out[bi, 2, i, j] = (gn2 - n2 * s) * il


_np = _numba.as_array


def _zeros_or(g, like):
    return torch.zeros_like(like) if g is None else g


class _Frame(torch.autograd.Function):
    """``_tbn``'s nine components with the fused backward (see the module docstring)."""

    @staticmethod
    def forward(ctx, normal, covered, noise, tbn_fn, unit_noise, eps2):
        with torch.no_grad():
            t, b, n = tbn_fn(normal, covered, noise)
        outs = (*t, *b, *n)
        ctx.save_for_backward(normal, covered, noise, *t, *n)
        ctx.tbn_fn, ctx.unit_noise, ctx.eps2 = tbn_fn, unit_noise, eps2
        return outs

    @staticmethod
    def backward(ctx, *g):
        normal, covered, noise, *tn = ctx.saved_tensors
        if torch.is_grad_enabled():  # create_graph: autograd's own backward of the torch forward
            with torch.enable_grad():  # the saved input itself, so that the result stays connected to it
                t, b, n = ctx.tbn_fn(normal, covered, noise)
                outs = [o for o, gi in zip((*t, *b, *n), g) if gi is not None]
                gs = [gi for gi in g if gi is not None]
                gx, = torch.autograd.grad(outs, normal, gs, create_graph=True, allow_unused=True)
            return (torch.zeros_like(normal) if gx is None else gx), None, None, None, None, None
        like = tn[0]
        gs = [_np(_zeros_or(gi, like)) for gi in g]
        rh = ctx.unit_noise(noise)                                                      # as _tbn
        out = torch.empty_like(normal, memory_format=torch.contiguous_format)
        cov = covered[:, 0].to(torch.uint8)
        cst = np.array([ctx.eps2, 0.9, 1.0, 0.0], dtype=_np(like).dtype)
        _frame_backward_kernel(_np(normal), _np(cov), _np(rh), *(_np(t) for t in tn), *gs, cst, _np(out))
        return out, None, None, None, None, None


def _usable(normal, covered, noise) -> bool:
    if not (torch.is_grad_enabled() and normal.requires_grad) or noise.requires_grad:
        return False
    if not _numba.plain_cpu(normal, covered, noise):
        return False
    return normal.dtype in (torch.float32, torch.float64) and noise.dtype == normal.dtype \
        and normal.dim() == 4 and normal.shape[1] == 3 and covered.shape == (normal.shape[0], 1, *normal.shape[2:])


def tbn(tbn_fn, unit_noise, normal: torch.Tensor, covered: torch.Tensor, noise: torch.Tensor, eps2: float):
    """``tbn_fn(normal, covered, noise)`` (:func:`ssao_torch.ssao._tbn`: ``normal (B, 3, H, W)``,
    ``covered (B, 1, H, W)`` bool, ``noise (4, 4, 3)``; returns ``(t, b, n)``, three tuples of
    three ``(B, H, W)`` components), with the fused CPU backward where it can run (a normal that
    needs a gradient, see the module docstring); ``unit_noise``: ``_tbn``'s normalisation of the
    noise tile (:func:`ssao_torch.ssao._unit_noise`), ``eps2``: its Gram–Schmidt threshold."""
    if not _usable(normal, covered, noise):
        return tbn_fn(normal, covered, noise)
    o = _Frame.apply(normal, covered, noise, tbn_fn, unit_noise, eps2)
    return o[0:3], o[3:6], o[6:9]
