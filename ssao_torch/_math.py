"""Small numeric helpers shared by the estimators and the fitter (one definition each)."""
from __future__ import annotations

import math

import torch

__all__ = ["finite_grid", "inv_softplus", "SOFTPLUS_MIN", "to_compute"]

#: the smallest value :func:`inv_softplus` inverts (smaller inputs are raised to it: softplus⁻¹
#: of 0 is −∞)
SOFTPLUS_MIN = 1e-6


def inv_softplus(y):
    """``softplus⁻¹(y) = y + log(−expm1(−y)) = log(eʸ − 1)``, stable for small and large ``y``.

    ``y``: a float or a tensor, ``> 0`` (values below :data:`SOFTPLUS_MIN` are raised to it).
    Returns the same kind (float → float, tensor → tensor of the same shape and dtype).

    >>> round(inv_softplus(math.log(2.0)), 12)
    0.0
    """
    if isinstance(y, torch.Tensor):
        y = y.clamp_min(SOFTPLUS_MIN)
        return y + torch.log(-torch.expm1(-y))
    y = max(float(y), SOFTPLUS_MIN)
    return y + math.log(-math.expm1(-y))


class _SaturatingCast(torch.autograd.Function):
    """``x.to(dtype)`` whose backward casts the gradient back to ``x``'s dtype saturating at
    ``±finfo(x.dtype).max`` (NaN stays NaN) instead of overflowing to ±inf."""

    @staticmethod
    def forward(ctx, x, dtype):
        ctx.src = x.dtype
        return x.to(dtype)

    @staticmethod
    def backward(ctx, g):
        big = torch.finfo(ctx.src).max
        return g.clamp(-big, big).to(ctx.src), None


def to_compute(t, dtype: torch.dtype):
    """``t`` (a tensor or ``None``) in the compute ``dtype`` (see ``_checks.compute_dtype``):
    float16/bfloat16 inputs are computed in float32 and their gradients come back through this
    cast. A float32 gradient beyond the half's range (a light exactly on a surface has a derivative
    of ~1e6) would overflow to ±inf in float16; it saturates at ±65504 instead, the nearest value
    the input's dtype can hold. Same dtype: ``t`` itself."""
    if t is None or t.dtype == dtype:
        return t
    if t.requires_grad and torch.is_grad_enabled() and t.is_floating_point() and \
            torch.finfo(t.dtype).max < torch.finfo(dtype).max:
        return _SaturatingCast.apply(t, dtype)
    return t.to(dtype)


def finite_grid(grid: torch.Tensor) -> torch.Tensor:
    """``grid`` (``grid_sample`` coordinates, any shape) with NaN coordinates replaced by 0 (the
    texture's centre) and ±inf by the largest finite values (clamped to the border as before).

    ATen's bilinear ``grid_sampler_2d_backward`` (border padding, torch 2.13, CPU) reads and
    writes out of bounds at a NaN coordinate and crashes the process; NaN coordinates arise only
    from non-finite G-buffers, which the value checks refuse (``validate=False`` lets them
    through). Applied where a lookup's backward runs (the hand-written backwards and the
    autograd-recorded lookups); the no-grad forwards, which do not crash, skip it. Differentiable
    (gradient 1 at finite coordinates, 0 at NaN)."""
    return torch.nan_to_num(grid, nan=0.0)
