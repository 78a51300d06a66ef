"""Small numeric helpers shared by the estimators and the fitter (one definition each)."""
from __future__ import annotations

import math

import torch

__all__ = ["inv_softplus", "SOFTPLUS_MIN"]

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
