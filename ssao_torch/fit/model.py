r"""The fitter's forward model: SSAO of the training views with given relative settings, the
configured blur, and the objective/residuals on the covered pixels.

The estimator is ``cfg.ssao.method``: ``"ssao"`` (:func:`ssao_torch.ssao.ssao` with
:class:`~ssao_torch.fit.params.ParamSpace` values) or ``"gtao"`` (:func:`ssao_torch.gtao.gtao`
with :class:`~ssao_torch.fit.gtao_params.GTAOParamSpace` values; its ``tau`` relaxes the per-side
horizon max, in cosine units). :func:`render` dispatches on it; everything after (blur, losses,
residuals) is shared.

**Objective.** For the training views (G-buffers + references, :mod:`ssao_torch.fit.dataset`) the
loss is the mean over covered pixels (all views pooled, :mod:`ssao_torch.fit.metrics`) of a loss
between SSAO — after the configured blur — and the reference: L2 (MSE, default), L1 (MAE) or SSIM
(``(1 − SSIM)/2``, kornia). The optimistix solvers minimise ``0.5·|r|²`` of the residuals::

    l2: r_i = e_i / sqrt(N)                                  (0.5·|r|² = 0.5·MSE)
    l1: r_i = e_i / sqrt(sqrt(e_i² + δ²) + δ) / sqrt(N)      (r_i² = pseudo-Huber(e_i) ≈ |e_i|, δ = 1e-3)

with ``e = ssao_blurred − reference`` on the N covered training pixels; ``"ssim"`` has no residual
form and is refused for these solvers.

The fixed settings (``cfg.ssao.settings``) are materialised once with their kernel and noise
tensors (:func:`fixed_settings`): pass them as ``fixed=`` wherever the model runs inside a
``torch.func`` transform (the optimistix bridge), where the random generation of the kernel may
not run. Without ``fixed`` each call builds them from ``cfg``.
"""
from __future__ import annotations

import math

import torch

from ..gtao import GTAOSettings
from ..settings import SSAOSettings
from .config import ExperimentConfig
from .dataset import ViewSet
from .gtao_params import GTAOParamSpace
from .metrics import image_loss
from .params import ParamSpace

__all__ = ["L1_DELTA", "apply_blur", "fixed_settings", "render", "render_bands", "band_rows_of", "objective",
           "residual"]

L1_DELTA = 1e-3


def apply_blur(ao: torch.Tensor, name: str, gbuffer) -> torch.Tensor:
    """The configured blur (:func:`ssao_torch.blur.apply_named_blur`: ``"none"``, ``"box4x4"``,
    ``"4tap"``, ``"bilateral"``). ``(B, 1, H, W)`` → same."""
    from ..blur import apply_named_blur

    return apply_named_blur(ao, name, gbuffer)


def fixed_settings(cfg: ExperimentConfig, *, dtype=torch.float32, device=None) -> SSAOSettings | GTAOSettings:
    """``cfg.ssao.settings`` with its kernel and noise tile as explicit tensors of ``dtype`` on
    ``device`` (generated in float64 as :func:`~ssao_torch.ssao.ssao` would, then cast); for
    ``method = "gtao"`` the ``[gtao]`` table's :class:`~ssao_torch.gtao.GTAOSettings` (no tensors)."""
    if getattr(cfg.ssao, "method", "ssao") == "gtao":
        return cfg.gtao.settings
    s = cfg.ssao.settings
    return s.replace(kernel=s.kernel_tensor(dtype=dtype, device=device),
                     noise=s.noise_tensor(dtype=dtype, device=device))


def render(values: dict[str, torch.Tensor], views: ViewSet, cfg: ExperimentConfig, *, tau: float,
           lookup: str, fixed: SSAOSettings | GTAOSettings | None = None) -> torch.Tensor:
    """SSAO (or GTAO, ``cfg.ssao.method``) of ``views`` with relative parameter ``values`` (see
    :class:`ParamSpace` / :class:`GTAOParamSpace`; strength applied by
    :func:`~ssao_torch.ssao.ssao`), then the configured blur.

    Args:
        values: ``{radius, bias, power, strength}`` 0-d tensors (radius/bias as multiples of d);
            for GTAO the six :data:`ssao_torch.gtao.PARAM_NAMES` (radius as a multiple of d).
        views: the views; ``views.distance`` ``(B,)`` converts to world units per view.
        cfg: the experiment (``cfg.ssao``: settings and blur).
        tau: relaxation temperature (0 = the exact algorithm).
        lookup: ``"nearest"`` or ``"bilinear"``.
        fixed: the fixed settings with explicit kernel/noise (:func:`fixed_settings`; default
            built here from ``cfg``).

    With a guard band (``views.guard_gbuffer``/``views.guard_band`` set by the dataset, see
    :mod:`ssao_torch.guard`) the estimator runs on the wide G-buffer and is cropped to the view
    before the blur.

    Returns:
        ``(B, 1, H, W)`` AO in the G-buffer's dtype (1 = unoccluded; background 1 before the blur).
    """
    from ..ssao import ssao

    g = views.gbuffer
    dt = g.position.dtype
    if fixed is None:
        fixed = fixed_settings(cfg, dtype=dt, device=g.position.device)
    # guard band (``[data] guard_band``): the estimator runs on the wide G-buffer, cropped before the blur
    wide, band = getattr(views, "guard_gbuffer", None), getattr(views, "guard_band", None)
    g_est = g if wide is None else wide
    if isinstance(fixed, GTAOSettings):
        from ..gtao import gtao

        settings = GTAOParamSpace.settings(values, views.distance.to(dt), fixed.replace(lookup=lookup, tau=float(tau)))
        ao = gtao(g_est, settings)
    else:
        settings = ParamSpace.settings(values, views.distance.to(dt), fixed.replace(lookup=lookup, tau=float(tau)))
        ao = ssao(g_est, settings)
    if wide is not None:
        from ..guard import crop

        ao = crop(ao, band)
    return apply_blur(ao, cfg.ssao.blur, g)


def render_bands(values: dict[str, torch.Tensor], views: ViewSet, cfg: ExperimentConfig, bands, *, tau: float,
                 lookup: str, fixed: SSAOSettings | None = None) -> torch.Tensor:
    """:func:`render` restricted to row bands (:mod:`ssao_torch.fit.bands`; classic SSAO only):
    the estimator runs on the bands' windows only (``ssao(..., pixels=)``), each window is blurred
    on its own, and the bands' output rows are returned stacked top to bottom: ``(B, 1, R, W)``,
    ``R`` = the bands' rows — equal to ``render(...)`` on those rows (values and gradients)."""
    from ..ssao import ssao
    from .bands import band_pixels

    g = views.gbuffer
    dt = g.position.dtype
    B, _, H, W = g.position.shape
    if fixed is None:
        fixed = fixed_settings(cfg, dtype=dt, device=g.position.device)
    if isinstance(fixed, GTAOSettings):
        raise ValueError("fit.pixel_fraction: row bands need the classic estimator (ssao.method = 'ssao')")
    wide, band = getattr(views, "guard_gbuffer", None), getattr(views, "guard_band", None)
    g_est = g if wide is None else wide
    off = {} if band is None else dict(row_offset=band.top, col_offset=band.left, full_width=band.full_width)
    px = band_pixels(bands, W, device=g.position.device, **off)
    settings = ParamSpace.settings(values, views.distance.to(dt), fixed.replace(lookup=lookup, tau=float(tau)))
    ao = ssao(g_est, settings, pixels=px.expand(B, px.shape[0]))                        # (B, 1, M)
    out, start = [], 0
    for b in bands:
        (a, e), (w0, w1) = b.rows, b.window
        win = ao[:, :, start:start + (w1 - w0) * W].reshape(B, 1, w1 - w0, W)
        start += (w1 - w0) * W
        gwin = None if cfg.ssao.blur != "bilateral" else _rows_gbuffer(g, w0, w1)
        out.append(apply_blur(win, cfg.ssao.blur, gwin)[:, :, a - w0:e - w0])
    return out[0] if len(out) == 1 else torch.cat(out, dim=2)


def _rows_gbuffer(g, w0: int, w1: int):
    """The rows ``w0 … w1−1`` of what the bilateral blur reads from a G-buffer (depth, normal, mask)."""
    from types import SimpleNamespace

    return SimpleNamespace(depth=g.depth[:, :, w0:w1], normal=g.normal[:, :, w0:w1], mask=g.mask[:, :, w0:w1])


def band_rows_of(image: torch.Tensor, bands) -> torch.Tensor:
    """``(B, C, H, W)`` → its bands' output rows stacked: ``(B, C, R, W)``."""
    parts = [image[:, :, b.rows[0]:b.rows[1]] for b in bands]
    return parts[0] if len(parts) == 1 else torch.cat(parts, dim=2)


def objective(theta: torch.Tensor, space: ParamSpace, views: ViewSet, cfg: ExperimentConfig, *, tau: float,
              lookup: str | None = None, loss: str | None = None, fixed: SSAOSettings | None = None,
              bands=None) -> torch.Tensor:
    """The fit loss (0-d tensor, differentiable in ``theta (P,)``) over covered pixels (with
    ``bands``, a list of :class:`~ssao_torch.fit.bands.Band`: over the covered pixels of those
    row bands, :func:`render_bands`)."""
    if bands is not None:
        ao = render_bands(space.values(theta), views, cfg, bands, tau=tau, lookup=lookup or cfg.fit.lookup,
                          fixed=fixed)
        return image_loss(loss or cfg.fit.loss, ao, band_rows_of(views.reference, bands).to(ao.dtype),
                          band_rows_of(views.mask, bands))
    ao = render(space.values(theta), views, cfg, tau=tau, lookup=lookup or cfg.fit.lookup, fixed=fixed)
    return image_loss(loss or cfg.fit.loss, ao, views.reference.to(ao.dtype), views.mask)


def residual(theta: torch.Tensor, space: ParamSpace, views: ViewSet, cfg: ExperimentConfig, *, tau: float,
             lookup: str | None = None, fixed: SSAOSettings | None = None) -> torch.Tensor:
    """``(N,)`` residuals over the N covered pixels (see the module docstring: l2 or pseudo-Huber
    l1), such that ``0.5·|r|²`` is half the (l2) loss or ≈ half the (l1) loss."""
    loss = cfg.fit.loss
    if loss not in ("l2", "l1"):
        raise ValueError(f"loss: expected 'l2' or 'l1' for a residual, got {loss!r}")
    ao = render(space.values(theta), views, cfg, tau=tau, lookup=lookup or cfg.fit.lookup, fixed=fixed)
    m = views.mask
    e = (ao - views.reference.to(ao.dtype))[m]
    n = e.shape[0]
    if loss == "l1":
        e = e / torch.sqrt(torch.sqrt(e * e + L1_DELTA ** 2) + L1_DELTA)
    return e / math.sqrt(n)
