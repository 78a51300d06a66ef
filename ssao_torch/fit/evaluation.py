"""Evaluation of fitted settings with the hard algorithm (tau = 0) and the shipped lookup
``ssao.eval_lookup``: metrics per split and scene, the hard loss of a fit's iterates, and the
time to reach a target loss (what ``benchmarks/bench_fit.py`` measures)."""
from __future__ import annotations

import torch

from ..settings import SSAOSettings
from .config import ExperimentConfig
from .dataset import ViewSet
from .metrics import evaluate, image_loss
from .model import objective, render
from .gtao_params import GTAO_PARAMS, space_from_config
from .params import ParamSpace, as_value_tensors

__all__ = ["evaluate_params", "hard_loss_trace", "loss_trace", "time_to_within"]


@torch.no_grad()
def evaluate_params(values: dict[str, float], views: ViewSet, cfg: ExperimentConfig, *,
                    fixed: SSAOSettings | None = None) -> tuple[dict, torch.Tensor]:
    """Hard (tau = 0) metrics with the shipped lookup ``cfg.ssao.eval_lookup``.

    Args:
        values: relative parameter values ``{radius, bias, power, strength}`` (floats; a learned
            ``kernel`` ``(S, 3)`` / ``weights`` ``(S,)`` passed through); with ``[ssao] method =
            "gtao"`` the six GTAO settings (:data:`ssao_torch.gtao.PARAM_NAMES`, radius ÷ d).
        views: the views to evaluate (a guard band, ``views.guard_gbuffer``, is used when set).
        cfg: the experiment.

    Returns:
        ``(metrics, ao)``: ``metrics`` = :func:`ssao_torch.fit.metrics.evaluate` over all views pooled
        plus ``"per_scene"`` (the same per scene) and ``"loss"`` (the configured loss);
        ``ao`` the ``(B, 1, H, W)`` rendered AO.
    """
    dt = views.reference.dtype
    dev = views.reference.device
    if getattr(cfg.ssao, "method", "ssao") == "gtao":
        missing = [k for k in GTAO_PARAMS if k not in values]
        if missing:
            raise ValueError(f"values: expected the GTAO settings {list(GTAO_PARAMS)} ([ssao] method = 'gtao'), "
                             f"missing {missing}")
        vals = {k: torch.as_tensor(float(values[k]), dtype=dt, device=dev) for k in GTAO_PARAMS}
    else:
        vals = as_value_tensors(values, dtype=dt, device=dev)  # + a learned kernel/weights
    ao = render(vals, views, cfg, tau=0.0, lookup=cfg.ssao.eval_lookup, fixed=fixed)
    ref, m = views.reference.to(ao.dtype), views.mask
    out = evaluate(ao, ref, m)
    out["loss"] = float(image_loss(cfg.fit.loss, ao, ref, m))
    out["per_scene"] = {}
    for sc in dict.fromkeys(views.scenes):
        idx = torch.tensor([i for i, s in enumerate(views.scenes) if s == sc], device=ao.device)
        out["per_scene"][sc] = evaluate(ao[idx], ref[idx], m[idx])
    return out, ao


@torch.no_grad()
def hard_loss_trace(outcome, views: ViewSet, cfg: ExperimentConfig, *, max_points: int | None = None,
                    space: ParamSpace | None = None, fixed: SSAOSettings | None = None) -> list[dict]:
    """The hard (tau = 0, shipped lookup) loss of the iterates in ``outcome.history``.

    Args:
        outcome: a :class:`~ssao_torch.fit.optimizers.FitOutcome`.
        views: the views (normally the training views).
        cfg: the experiment (its ``fit.params`` must be those of the fit).
        max_points: evaluate at most this many iterates (evenly spaced, the last always
            included); ``None``: all distinct iterates.

    Returns:
        One dict per evaluated iterate: ``eval``, ``time_s``, ``hard_loss``, ``theta``.
    """
    space = space or space_from_config(cfg)
    dt = views.reference.dtype

    def hard_loss(theta: list) -> float:
        th = torch.tensor(theta, dtype=dt, device=views.reference.device)
        return float(objective(th, space, views, cfg, tau=0.0, lookup=cfg.ssao.eval_lookup, fixed=fixed))

    return loss_trace(outcome, hard_loss, max_points=max_points)


@torch.no_grad()
def loss_trace(outcome, hard_loss, *, max_points: int | None = None) -> list[dict]:
    """``hard_loss(theta as a list) -> float`` of the iterates in ``outcome.history``: at most
    ``max_points`` of them (evenly spaced, the last always included; ``None``: all), each distinct
    θ evaluated once. One dict per iterate: ``eval``, ``time_s``, ``hard_loss``, ``theta``."""
    hist = outcome.history
    if not hist:
        return []
    idx = list(range(len(hist)))
    if max_points is not None and len(idx) > max_points:
        step = (len(idx) - 1) / max(max_points - 1, 1)
        idx = sorted({round(i * step) for i in range(max_points)} | {len(hist) - 1})
    out, seen = [], {}
    for i in idx:
        h = hist[i]
        key = tuple(h["theta"])
        if key not in seen:
            seen[key] = hard_loss(h["theta"])
        out.append({"eval": h["eval"], "time_s": h["time_s"], "hard_loss": seen[key], "theta": h["theta"]})
    return out


def time_to_within(trace: list[dict], target: float) -> dict | None:
    """First entry of a :func:`hard_loss_trace` with ``hard_loss <= target`` (``None`` if never)."""
    for t in trace:
        if t["hard_loss"] <= target:
            return t
    return None
