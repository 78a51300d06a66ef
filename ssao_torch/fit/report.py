"""Run outputs of a fit: PNG panels, the loss-curve plot and the markdown report.

* :func:`save_panels` — one PNG per view: reference | SSAO with the baseline parameters | SSAO
  fitted | absolute error of the fitted SSAO (heatmap, 0 → dark, ``vmax`` → bright; background 0).
  All AO images are the hard (tau = 0) algorithm with the shipped lookup, as the metrics.
* :func:`plot_loss_curve` — the relaxed training loss of every objective evaluation against the
  evaluation count (log scale), the tau schedule, and the hard (tau = 0) training loss of sampled
  iterates when given.
* :func:`write_markdown` — a short ``report.md`` from the ``params.json`` contents.

Every file is written atomically (:func:`ssao_torch._io.atomic_write`: a temporary file beside
it, then a rename), so an interrupted run never leaves a half-written PNG or report; panel names
must be file-name stems (:func:`ssao_torch._io.check_stem`) and land inside ``out_dir``
(:func:`ssao_torch._io.path_under`).
"""
from __future__ import annotations

from pathlib import Path

import torch

from .._io import atomic_write, atomic_write_text, check_stem, path_under
from ..images import heatmap, hstack, save_png

__all__ = ["save_panels", "plot_loss_curve", "write_markdown"]


def save_panels(reference: torch.Tensor, baseline: torch.Tensor, fitted: torch.Tensor, mask: torch.Tensor, *,
                names: list[str], out_dir, vmax: float = 0.5) -> list[Path]:
    """Write ``<out_dir>/<names[b]>.png`` for each view b.

    Args:
        reference, baseline, fitted: ``(B, 1, H, W)`` AO in [0, 1].
        mask: ``(B, 1, H, W)`` bool covered pixels (the error panel is 0 elsewhere).
        names: B file stems (:func:`ssao_torch._io.check_stem`: no path separators, no leading
            ``.``; ``ValueError`` otherwise, before anything is written).
        out_dir: folder (created).
        vmax: error value shown at full brightness.

    Returns:
        The written paths.
    """
    if reference.shape != baseline.shape or reference.shape != fitted.shape or reference.dim() != 4:
        raise ValueError(f"reference/baseline/fitted: expected equal shapes (B, 1, H, W), got "
                         f"{tuple(reference.shape)}, {tuple(baseline.shape)}, {tuple(fitted.shape)}")
    if len(names) != reference.shape[0]:
        raise ValueError(f"names: expected {reference.shape[0]} names, got {len(names)}")
    out = Path(out_dir)
    targets = [path_under(out, f"{check_stem(nm, f'names[{b}]')}.png") for b, nm in enumerate(names)]
    paths = []
    for b, target in enumerate(targets):
        err = torch.where(mask[b], (fitted[b] - reference[b]).abs(), torch.zeros_like(fitted[b]))
        panel = hstack([reference[b].float(), baseline[b].float(), fitted[b].float(), heatmap(err.float(), vmax=vmax)])
        paths.append(atomic_write(target, lambda p, panel=panel: save_png(panel, p)))
    return paths


def plot_loss_curve(history: list[dict], path, *, hard_trace: list[dict] | None = None, title: str = "") -> Path:
    """Plot the loss curve to ``path`` (PNG).

    Args:
        history: :attr:`ssao_torch.fit.FitOutcome.history` (``eval``, ``loss``, ``tau`` per entry).
        hard_trace: optional :func:`ssao_torch.fit.hard_loss_trace` entries (``eval``, ``hard_loss``).
        title: figure title.
    """
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    path = Path(path)
    fig, ax = plt.subplots(figsize=(6.4, 3.6), dpi=110)
    if history:
        ev = [h["eval"] for h in history]
        ax.plot(ev, [max(h["loss"], 1e-12) for h in history], lw=1.0, label="training loss (relaxed, at tau)")
    if hard_trace:
        ax.plot([h["eval"] for h in hard_trace], [max(h["hard_loss"], 1e-12) for h in hard_trace], "o-", ms=3,
                lw=1.0, label="training loss, hard (tau = 0, shipped lookup)")
    ax.set_yscale("log")
    ax.set_xlabel("objective evaluations (SSAO passes)")
    ax.set_ylabel("loss")
    ax.grid(True, which="both", alpha=0.3)
    if history:
        ax2 = ax.twinx()
        ax2.plot(ev, [h["tau"] for h in history], color="grey", lw=0.8, ls="--", label="tau")
        ax2.set_ylabel("tau", color="grey")
    ax.legend(loc="upper right", fontsize=8)
    if title:
        ax.set_title(title, fontsize=9)
    fig.tight_layout()
    try:
        atomic_write(path, lambda p: fig.savefig(p, format="png"))
    finally:
        plt.close(fig)
    return path


def _fmt(x, nd=4):
    return "—" if x is None else f"{x:.{nd}f}"


def write_markdown(info: dict, path, *, images: list[str] = (), loss_plot: str | None = None) -> Path:
    """Write a short markdown report from the ``params.json`` dict ``info``."""
    path = Path(path)
    m = info["metrics"]
    fitted, base = info["fitted"], info["baseline"]
    s = info["ssao"]
    lines = [f"# SSAO fit: {info['name']}", "",
             f"Status: **{info['status']}** · optimiser **{info['optimizer']['name']}** · "
             f"{info['optimizer']['n_evals']} SSAO evaluations · {info['optimizer']['wall_time_s']:.1f} s",
             "",
             f"Settings: S = {s['samples']}, kernel seed {s['kernel_seed']} ({s['kernel_shape']}), range check "
             f"{s['range_check']}, blur {s['blur']}; fitted with tau {info['fit']['tau_start']} → "
             f"{info['fit']['tau_end']} and {s['fit_lookup']} lookup; **metrics below are the hard algorithm "
             f"(tau = 0) with {s['eval_lookup']} lookup**, over covered pixels.",
             "", "## Parameters (multiples of the reference distance d)", "",
             "| | radius/d | bias/d | power | strength |", "|---|---:|---:|---:|---:|",
             f"| baseline | {base['radius_over_d']:.3f} | {base['bias_over_d']:.3f} | {base['power']:.3f} | {base['strength']:.3f} |",
             f"| fitted | {fitted['radius_over_d']:.3f} | {fitted['bias_over_d']:.3f} | {fitted['power']:.3f} | {fitted['strength']:.3f} |",
             "", "Absolute values per scene:", "", "| scene | d | radius | bias |", "|---|---:|---:|---:|"]
    for sc, v in info["fitted_absolute"].items():
        lines.append(f"| {sc} | {v['d']:.4g} | {v['radius']:.4g} | {v['bias']:.4g} |")
    lines += ["", "## Error (MAE / RMSE over covered pixels)", "",
              "| split | scene | baseline MAE | fitted MAE | baseline RMSE | fitted RMSE |",
              "|---|---|---:|---:|---:|---:|"]
    for split in ("train", "test"):
        b, f = m["baseline"].get(split), m["fitted"].get(split)
        if not b:
            continue
        lines.append(f"| {split} | all | {_fmt(b['mae'])} | {_fmt(f['mae'])} | {_fmt(b['rmse'])} | {_fmt(f['rmse'])} |")
        for sc in b.get("per_scene", {}):
            bs, fs = b["per_scene"][sc], f["per_scene"][sc]
            lines.append(f"| {split} | {sc} | {_fmt(bs['mae'])} | {_fmt(fs['mae'])} | {_fmt(bs['rmse'])} | {_fmt(fs['rmse'])} |")
    if "reference_noise_mae" in info:
        lines += ["", f"Reference noise (mean per-pixel standard error, train): {info['reference_noise_mae']:.4f}"]
    if loss_plot:
        lines += ["", "## Loss curve", "", f"![loss curve]({loss_plot})"]
    if images:
        lines += ["", "## Views", "", "Each image: reference | SSAO baseline | SSAO fitted | |fitted − reference| "
                  "(heatmap, full scale = 0.5)", ""]
        lines += [f"![{Path(p).stem}]({p})" for p in images]
    atomic_write_text(path, "\n".join(lines) + "\n")
    return path
