"""Masked image metrics and losses between an AO estimate and the reference.

Every function takes ``pred`` and ``target`` of shape ``(B, 1, H, W)`` (AO in [0, 1], 1 =
unoccluded) and ``mask`` ``(B, 1, H, W)`` bool (the covered pixels, ``GBuffer.mask``), and
averages **over the covered pixels of all views pooled** (each covered pixel weighs the same; a
view with more coverage weighs more). Background pixels never count, whatever they hold, and a
NaN/inf on a covered pixel raises ``ValueError`` rather than leaking into the mean.

* :func:`mae`, :func:`rmse`, :func:`mse` — plain masked statistics of ``pred − target``.
* :func:`ssim_loss` — ``(1 − SSIM) / 2`` (kornia's SSIM map, window 7 by default) averaged over
  the covered pixels; windows straddling the background see the background values of both images.
* :func:`image_loss` — the fit objective by name (``"l2"`` = MSE, ``"l1"`` = MAE, ``"ssim"``).
* :func:`evaluate` — a dict of MAE, RMSE and bias (mean signed error) as Python floats.

>>> import torch
>>> p = torch.tensor([[[[0.5, 1.0], [0.2, 0.0]]]]); t = torch.tensor([[[[0.7, 1.0], [0.2, 9.0]]]])
>>> m = torch.tensor([[[[True, True], [True, False]]]])
>>> round(float(mae(p, t, m)), 6), round(float(rmse(p, t, m)), 6)
(0.066667, 0.11547)
"""
from __future__ import annotations

import math
from types import MappingProxyType

import torch

from .._checks import check_choice, check_mask, check_shape

__all__ = ["masked_mean", "mae", "mse", "rmse", "ssim_loss", "image_loss", "evaluate", "per_view_mae"]


def _check(pred, target, mask) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    check_shape(pred, "pred", ("B", 1, "H", "W"), floating=True)
    check_shape(target, "target", (pred.shape[0], 1, pred.shape[2], pred.shape[3]), floating=True)
    check_mask(mask, (pred.shape[0], pred.shape[2], pred.shape[3]), pred)
    if target.device != pred.device:
        raise ValueError(f"target: expected device {pred.device} (as pred), got {target.device}")
    if target.dtype != pred.dtype:
        target = target.to(pred.dtype)
    if not bool(mask.any()):
        raise ValueError("mask: expected at least one covered pixel, got none")
    for t, n in ((pred, "pred"), (target, "target")):
        bad = ~torch.isfinite(t.detach()) & mask
        if bool(bad.any()):
            raise ValueError(f"{n}: expected finite values on covered pixels, got {int(bad.sum())} non-finite")
    # background → 0 first, so that whatever it held (NaN included) reaches neither values nor gradients
    zero = torch.zeros((), dtype=pred.dtype, device=pred.device)
    return torch.where(mask, pred, zero), torch.where(mask, target, zero), mask


def _acc(dtype: torch.dtype) -> torch.dtype:
    """The accumulation dtype of the metrics: float64 (a loss is one reduction per step, cheap
    next to the SSAO that produced it; float16/float32 sums and squares overflow long before the
    values stop being meaningful)."""
    return torch.float64


def _fits(value: torch.Tensor, dtype: torch.dtype, names: str) -> torch.Tensor:
    """``value`` (0-d, accumulation dtype) cast back to ``dtype``; a value that is not finite or
    does not fit ``dtype`` raises ValueError naming ``names`` (one host sync)."""
    v = float(value.detach())
    if not abs(v) <= torch.finfo(dtype).max:
        raise ValueError(f"{names}: expected values whose metric is finite in {dtype} (|values| of order 1, AO in "
                         f"[0, 1]); got a metric of {v:.3g}: the inputs are too large (pass float64 tensors, or "
                         f"rescale)")
    return value.to(dtype)


def _masked_mean(x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean over ``mask`` (broadcast to ``x``), accumulated in float64, no checks."""
    m = mask.expand_as(x)
    xa = torch.where(m, x.to(_acc(x.dtype)), torch.zeros((), dtype=_acc(x.dtype), device=x.device))
    return xa.sum() / m.sum()


def masked_mean(x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean of ``x`` ``(B, C, H, W)`` over the pixels where ``mask`` ``(B, 1, H, W)`` is True.

    Non-covered entries are zeroed with ``torch.where`` first, so a NaN there cannot leak into
    the value or the gradient; a NaN/inf on a covered entry raises ``ValueError``. Accumulated in
    float64, returned as a 0-d tensor of ``x``'s dtype (differentiable).
    """
    check_shape(x, "x", ("B", "C", "H", "W"), floating=True)
    check_mask(mask, (x.shape[0], x.shape[2], x.shape[3]), x)
    m = mask.expand_as(x)
    n, bad = (int(v) for v in torch.stack((m.sum(), (~torch.isfinite(x.detach()) & m).sum())).tolist())
    if n == 0:
        raise ValueError("mask: expected at least one covered pixel, got none")
    if bad:
        raise ValueError(f"x: expected finite values on covered pixels, got {bad} non-finite")
    return _fits(_masked_mean(x, mask), x.dtype, "x")


def mse(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean squared error over covered pixels. Shapes ``(B, 1, H, W)``; returns a 0-d tensor."""
    pred, target, mask = _check(pred, target, mask)
    a = _acc(pred.dtype)
    return _fits(_masked_mean((pred.to(a) - target.to(a)) ** 2, mask), pred.dtype, "pred/target")


def mae(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean absolute error over covered pixels. Shapes ``(B, 1, H, W)``; returns a 0-d tensor."""
    pred, target, mask = _check(pred, target, mask)
    a = _acc(pred.dtype)
    return _fits(_masked_mean((pred.to(a) - target.to(a)).abs(), mask), pred.dtype, "pred/target")


def rmse(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Root mean squared error over covered pixels (``sqrt(mse)``); returns a 0-d tensor.
    ``pred``, ``target``: ``(B, 1, H, W)`` float; ``mask``: ``(B, 1, H, W)`` bool. At ``pred ==
    target`` (rmse 0, where ``sqrt`` has no derivative) the gradient is 0, not NaN."""
    pred, target, mask = _check(pred, target, mask)
    a = _acc(pred.dtype)
    m = _masked_mean((pred.to(a) - target.to(a)) ** 2, mask)
    r = torch.where(m > 0, m.clamp_min(torch.finfo(a).tiny).sqrt(), m * 0)
    return _fits(r, pred.dtype, "pred/target")


def ssim_loss(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor, *, window_size: int = 7) -> torch.Tensor:
    """``(1 − SSIM(pred, target)) / 2`` averaged over covered pixels (kornia's SSIM map,
    Gaussian window ``window_size`` (odd), ``max_val = 1``). In [0, 1]; 0 for identical images.
    ``pred``, ``target``: ``(B, 1, H, W)`` float; ``mask``: ``(B, 1, H, W)`` bool. Returns a 0-d tensor."""
    import kornia

    pred, target, mask = _check(pred, target, mask)
    if isinstance(window_size, bool) or not isinstance(window_size, int) or window_size < 3 or window_size % 2 == 0:
        raise ValueError(f"window_size: expected an odd int >= 3, got {window_size!r}")
    # background is made identical in both images so that it adds no structure of its own
    one = torch.ones((), dtype=pred.dtype, device=pred.device)
    p = torch.where(mask, pred, one)
    t = torch.where(mask, target, one)
    s = kornia.metrics.ssim(p.to(_acc(p.dtype)), t.to(_acc(p.dtype)), window_size, max_val=1.0)
    return _fits(_masked_mean((1.0 - s) * 0.5, mask), pred.dtype, "pred/target")


_LOSSES = MappingProxyType({"l2": mse, "l1": mae, "ssim": ssim_loss})


def image_loss(name: str, pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """The fit objective ``name`` ∈ {"l2" (MSE), "l1" (MAE), "ssim"} over covered pixels (0-d tensor).
    ``pred``, ``target``: ``(B, 1, H, W)`` float; ``mask``: ``(B, 1, H, W)`` bool."""
    check_choice(name, "loss", list(_LOSSES))
    return _LOSSES[name](pred, target, mask)


@torch.no_grad()
def evaluate(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> dict[str, float]:
    """``{"mae", "rmse", "mean_error"}`` (floats) over covered pixels of all views pooled, and
    ``"pixels"`` (int, their count); ``mean_error = mean(pred − target)`` (positive: the estimate is
    too bright, i.e. under-occludes). ``pred``, ``target``: ``(B, 1, H, W)`` float; ``mask``: ``(B, 1, H, W)`` bool."""
    pred, target, mask = _check(pred, target, mask)
    e = pred.double() - target.double()
    out = {"mae": float(_masked_mean(e.abs(), mask)), "rmse": float(_masked_mean(e * e, mask).sqrt()),
           "mean_error": float(_masked_mean(e, mask)), "pixels": int(mask.sum())}
    bad = [k for k in ("mae", "rmse", "mean_error") if not math.isfinite(out[k])]
    if bad:
        raise ValueError(f"pred/target: expected values whose metrics are finite, got {bad} overflowing float64")
    return out


@torch.no_grad()
def per_view_mae(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> list[float]:
    """MAE of each view separately (``B`` floats; NaN-free: a view with no coverage gives 0.0).
    ``pred``, ``target``: ``(B, 1, H, W)`` float; ``mask``: ``(B, 1, H, W)`` bool."""
    pred, target, mask = _check(pred, target, mask)
    e = torch.where(mask, (pred.double() - target.double()).abs(), torch.zeros((), dtype=torch.float64,
                                                                                 device=pred.device))
    n = mask.flatten(1).sum(1).clamp_min(1)
    out = (e.flatten(1).sum(1) / n).tolist()
    if not all(math.isfinite(v) for v in out):
        raise ValueError("pred/target: expected values whose per-view MAE is finite, got an overflow in float64")
    return out
