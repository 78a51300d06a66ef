"""Run outputs of a fit: PNG panels, the loss-curve plot and the markdown report.

* :func:`save_panels` — one PNG per view: reference | SSAO with the baseline parameters | SSAO
  fitted | absolute error of the fitted SSAO (heatmap, 0 → dark, ``vmax`` → bright; background 0).
  All AO images are the hard (tau = 0) algorithm with the shipped lookup, as the metrics.
* :func:`plot_loss_curve` — the relaxed training loss of every objective evaluation against the
  evaluation count (log scale), the tau schedule, and the hard (tau = 0) training loss of sampled
  iterates when given.
* :func:`plot_kernel` — a learned sample kernel next to its start pattern: the xy projection
  (top view along the normal, arrows from each start sample to its learned position, colour =
  ``z``, marker area ∝ the sample's weight) and the side view (``√(x² + y²)`` against ``z``, the unit
  hemisphere drawn).
* :func:`write_markdown` — a short ``report.md`` from the ``params.json`` contents; a run that
  fitted the kernel also gets ``kernel.png`` (:func:`plot_kernel`) beside the report.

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

__all__ = ["save_panels", "plot_loss_curve", "plot_kernel", "start_kernel", "write_markdown", "KERNEL_PLOT"]

#: file name of the kernel plot beside ``report.md`` (runs that fitted ``"kernel"``)
KERNEL_PLOT = "kernel.png"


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
    return _save_figure(fig, path)


def plot_kernel(kernel, path, *, start=None, weights=None, title: str = "") -> Path:
    """Plot a tangent-space kernel (and its start) to ``path`` (PNG).

    Args:
        kernel: ``(S, 3)`` offsets in radii (tensor or nested lists), ``z`` along the normal.
        start: optional ``(S, 3)`` start kernel (drawn hollow grey, with an arrow to each learned
            sample of the same index).
        weights: optional ``(S,)`` per-sample weights (marker area ∝ weight / mean weight).
        title: figure title.

    Raises:
        ValueError: ``kernel``/``start`` not ``(S, 3)`` (the same S), ``weights`` not ``(S,)``.
    """
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    k = torch.as_tensor(kernel, dtype=torch.float64)
    if k.dim() != 2 or k.shape[1] != 3 or k.shape[0] < 1:
        raise ValueError(f"kernel: expected shape (S, 3), got {tuple(k.shape)}")
    S = k.shape[0]
    st = None if start is None else torch.as_tensor(start, dtype=torch.float64)
    if st is not None and tuple(st.shape) != (S, 3):
        raise ValueError(f"start: expected shape ({S}, 3) as the kernel, got {tuple(st.shape)}")
    w = torch.ones(S, dtype=torch.float64) if weights is None else torch.as_tensor(weights, dtype=torch.float64)
    if tuple(w.shape) != (S,):
        raise ValueError(f"weights: expected shape ({S},), got {tuple(w.shape)}")
    area = 30.0 * (w / w.mean().clamp_min(1e-12)).clamp(0.0, 10.0)
    path = Path(path)
    fig, (ax, bx) = plt.subplots(1, 2, figsize=(9.0, 4.2), dpi=110)
    t = torch.linspace(0, 2 * torch.pi, 200)
    ax.plot(torch.cos(t), torch.sin(t), color="0.7", lw=0.8)
    ax.plot(torch.cos(t) * 0.1, torch.sin(t) * 0.1, color="0.85", lw=0.6)
    bx.plot(torch.cos(t[:101] / 2 * 2), torch.sin(t[:101] / 2 * 2), color="0.7", lw=0.8)
    rho = k[:, :2].norm(dim=1)
    if st is not None:
        ax.scatter(st[:, 0], st[:, 1], s=18, facecolors="none", edgecolors="0.5", lw=0.8, label="start")
        bx.scatter(st[:, :2].norm(dim=1), st[:, 2], s=18, facecolors="none", edgecolors="0.5", lw=0.8, label="start")
        for a0, a1 in zip(st.tolist(), k.tolist()):
            ax.annotate("", xy=(a1[0], a1[1]), xytext=(a0[0], a0[1]),
                        arrowprops={"arrowstyle": "-", "color": "0.75", "lw": 0.5})
    sc = ax.scatter(k[:, 0], k[:, 1], s=area, c=k[:, 2], cmap="viridis", vmin=min(0.0, float(k[:, 2].min())),
                    vmax=1.0, edgecolors="k", linewidths=0.3, label="learned" if st is not None else "kernel")
    bx.scatter(rho, k[:, 2], s=area, c=k[:, 2], cmap="viridis", vmin=min(0.0, float(k[:, 2].min())), vmax=1.0,
               edgecolors="k", linewidths=0.3, label="learned" if st is not None else "kernel")
    fig.colorbar(sc, ax=ax, label="z (along the normal)", shrink=0.8)
    ax.set_aspect("equal")
    ax.set_xlim(-1.05, 1.05)
    ax.set_ylim(-1.05, 1.05)
    ax.set_xlabel("x (radii)")
    ax.set_ylabel("y (radii)")
    ax.set_title("top view (xy projection)", fontsize=9)
    bx.set_aspect("equal")
    bx.set_xlim(0, 1.05)
    bx.set_ylim(min(-0.05, float(k[:, 2].min()) - 0.05), 1.05)
    bx.set_xlabel("sqrt(x² + y²) (radii)")
    bx.set_ylabel("z (radii)")
    bx.set_title("side view" + (" · marker area ∝ weight" if weights is not None else ""), fontsize=9)
    bx.legend(loc="upper right", fontsize=8)
    if title:
        fig.suptitle(title, fontsize=10)
    return _save_figure(fig, path)


def start_kernel(info: dict):
    """The start kernel of a run (``params.json`` dict): the configured pattern regenerated from
    ``ssao.samples``/``kernel_seed``/``kernel_shape`` and ``kernel_pattern`` (``ssao`` or
    ``config.ssao``, default ``"random"``), ``(S, 3)`` float64; ``None`` if that cannot be read."""
    from ..kernel import make_kernel

    s = info.get("ssao", {})
    cs = info.get("config", {}).get("ssao", {}) if isinstance(info.get("config"), dict) else {}
    pattern = s.get("kernel_pattern", cs.get("kernel_pattern", "random") if isinstance(cs, dict) else "random")
    try:
        return make_kernel(s["samples"], s["kernel_seed"], s["kernel_shape"], pattern=pattern, dtype=torch.float64)
    except (KeyError, TypeError, ValueError):
        return None


def _save_figure(fig, path) -> Path:
    """``fig`` laid out and written atomically as a PNG at ``path``; the figure is closed."""
    import matplotlib.pyplot as plt

    fig.tight_layout()
    try:
        atomic_write(path, lambda p: fig.savefig(p, format="png"))
    finally:
        plt.close(fig)
    return path


def _fmt(x, nd=4):
    return "—" if x is None else f"{x:.{nd}f}"


def _error_table(m: dict) -> list[str]:
    """The report's "Error" section: baseline vs fitted MAE / RMSE per split, all views and per
    scene, from ``params.json``'s ``metrics`` block (the same for every estimator)."""
    lines = ["", "## Error (MAE / RMSE over covered pixels)", "",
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
    return lines


def write_markdown(info: dict, path, *, images: list[str] = (), loss_plot: str | None = None) -> Path:
    """Write a short markdown report from the ``params.json`` dict ``info`` (SSAO or GTAO runs)."""
    path = Path(path)
    if info.get("estimator") == "gtao":
        return _write_gtao_markdown(info, path, images=list(images), loss_plot=loss_plot)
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
    lines += _error_table(m)
    if "reference_noise_mae" in info:
        lines += ["", f"Reference noise (mean per-pixel standard error, train): {info['reference_noise_mae']:.4f}"]
    if loss_plot:
        lines += ["", "## Loss curve", "", f"![loss curve]({loss_plot})"]
    if fitted.get("kernel") is not None:
        start = start_kernel(info)
        w = fitted.get("weights")
        pattern = info.get("config", {}).get("ssao", {}).get("kernel_pattern", "random")
        plot_kernel(fitted["kernel"], path_under(path.parent, KERNEL_PLOT), start=start, weights=w,
                    title=f"{info['name']}: learned kernel (S = {len(fitted['kernel'])}) vs start ({pattern})")
        kt = torch.as_tensor(fitted["kernel"], dtype=torch.float64)
        lines += ["", "## Learned kernel", "",
                  f"S = {kt.shape[0]} offsets, fitted from the {pattern} pattern (grey); mean length "
                  f"{float(kt.norm(dim=1).mean()):.3f} radii" +
                  (f" (start {float(start.norm(dim=1).mean()):.3f})" if start is not None else "") +
                  f", mean z {float(kt[:, 2].mean()):.3f}" +
                  (f" (start {float(start[:, 2].mean()):.3f})" if start is not None else "") + ".", "",
                  f"![learned kernel]({KERNEL_PLOT})"]
    if fitted.get("weights") is not None:
        wt = torch.as_tensor(fitted["weights"], dtype=torch.float64)
        wn = wt / wt.sum()
        ess = float(1.0 / (wn * wn).sum())
        lines += ["", f"Per-sample weights (S = {wt.shape[0]}): min {float(wt.min()):.3g}, max {float(wt.max()):.3g} "
                  f"(relative to the mean); effective sample count (Σw)²/Σw² = {ess:.1f}."]
    if images:
        lines += ["", "## Views", "", "Each image: reference | SSAO baseline | SSAO fitted | |fitted − reference| "
                  "(heatmap, full scale = 0.5)", ""]
        lines += [f"![{Path(p).stem}]({p})" for p in images]
    atomic_write_text(path, "\n".join(lines) + "\n")
    return path


def _write_gtao_markdown(info: dict, path: Path, *, images: list, loss_plot: str | None) -> Path:
    """``report.md`` of a GTAO run: the settings (relative and absolute), MAE/RMSE per split and scene,
    the loss curve and the view panels (the same sections as the SSAO report)."""
    m, fitted, base, g = info["metrics"], info["fitted"], info["baseline"], info["gtao"]
    from .gtao_params import GTAO_PARAMS

    names = list(GTAO_PARAMS)
    keys = ["radius_over_d" if k == "radius" else k for k in names]
    lines = [f"# GTAO fit: {info['name']}", "",
             f"Status: **{info['status']}** · optimiser **{info['optimizer']['name']}** · "
             f"{info['optimizer']['n_evals']} GTAO evaluations · {info['optimizer']['wall_time_s']:.1f} s", "",
             f"Estimator: XeGTAO's main pass, quality {g.get('quality')} (slices × steps "
             f"{g.get('slice_count') or '-'} × {g.get('steps_per_slice') or '-'}), noise {g.get('noise')}; blur "
             f"{info['ssao']['blur']}, guard band {info['ssao'].get('guard_band', 0)}; fitted with tau "
             f"{info['fit']['tau_start']} → {info['fit']['tau_end']} and {info['ssao']['fit_lookup']} lookup; "
             f"**metrics below are the hard algorithm (tau = 0) with {info['ssao']['eval_lookup']} lookup**.", "",
             "## Parameters (radius as a multiple of the reference distance d)", "",
             "| | " + " | ".join(keys) + " |", "|---|" + "---:|" * len(keys),
             "| baseline | " + " | ".join(f"{base[k]:.3f}" for k in keys) + " |",
             "| fitted | " + " | ".join(f"{fitted[k]:.3f}" for k in keys) + " |",
             "", "| scene | d | radius |", "|---|---:|---:|"]
    for sc, v in info["fitted_absolute"].items():
        lines.append(f"| {sc} | {v['d']:.4g} | {v['radius']:.4g} |")
    lines += _error_table(m)
    if loss_plot:
        lines += ["", "## Loss curve", "", f"![loss curve]({loss_plot})"]
    if images:
        lines += ["", "## Views", "", "Each image: reference | GTAO baseline | GTAO fitted | |fitted − reference| "
                  "(heatmap, full scale = 0.5)", ""]
        lines += [f"![{Path(p).stem}]({p})" for p in images]
    return atomic_write_text(path, "\n".join(lines) + "\n")
