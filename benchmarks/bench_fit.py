#!/usr/bin/env python
"""Optimisers compared on the same fit: SSAO evaluations and wall time to get within 1 % of the
best loss found (by any optimiser), measured on the **hard** (tau = 0, shipped lookup) training
loss of every iterate (re-evaluated after the fit, not timed).

    python benchmarks/bench_fit.py                                  # demo config (Sponza 128x96)
    python benchmarks/bench_fit.py --config configs/cornell_box_long.toml --width 128 --height 96
    python benchmarks/bench_fit.py --repeats 3 --optimizers adam levenberg_marquardt
    python benchmarks/bench_fit.py --repeats 3 --jac-mode double_vjp     # the bridge's Jacobian strategy
    python benchmarks/bench_fit.py --check-jacobian                       # float32 vs float64 columns
    python benchmarks/bench_fit.py --repeats 3 --optimizers levenberg_marquardt lbfgs adam --lm-float64-row
    python benchmarks/bench_fit.py --repeats 3 --optimizers levenberg_marquardt lbfgs adam --lm-dampings scaled unit

Writes ``benchmarks/results/fit.json`` and prints a table. Wall times are medians over
``--repeats`` runs of each optimiser in this same process (the data set is built once; the first
run of a bridge solver includes JAX tracing/compilation, reported separately as ``first_wall_s``).
All optimisers start from the baseline (``init_grid`` off) so that they are compared on one start.
The machine may be shared: compare the ratios measured in one run (``lm_vs_adam_time_ratio``:
LM's time to within 1 % ÷ Adam's), not absolute times across runs.

``--jac-mode`` overrides, for this run only, how the bridge solvers get the residual's Jacobian
(:func:`ssao_torch.fit.optimizers.jac_mode` picks ``jacfwd`` for the nearest lookup,
``double_vjp`` for bilinear); ``auto`` keeps that choice. ``--residual-dtype`` sets
``fit.residual_dtype`` for the bridge solvers (``auto``: the data's float32); ``--lm-float64-row``
adds a ``levenberg_marquardt@float64`` row (the residual and Jacobian in float64, as before
``fit.residual_dtype`` existed) in the same run, not counted among the "other optimisers";
``--lm-dampings`` likewise adds a ``levenberg_marquardt@<damping>`` row per other ``fit.lm_damping``
(the default row uses the config's, ``trust_region``). ``--check-jacobian`` prints, at the
start (the baseline parameters, first tau stage), the Jacobian cost of each mode (CPU time of one evaluation, one
thread) and how far float32 columns are from float64 ones (relative error per column and the
angle between the Gauss–Newton steps they give), then exits.
"""
from __future__ import annotations

import argparse
import json
import logging
import math
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from ssao_torch import fit as F  # noqa: E402
from ssao_torch.fit.config import OPTIMIZERS, load_config  # noqa: E402
from ssao_torch.fit.dataset import build_dataset  # noqa: E402

SETTINGS = {  # per optimiser: fit overrides
    "adam": {"steps": 150, "lr": 0.1},
    "lbfgs": {"steps": 30, "lr": 1.0},
    "levenberg_marquardt": {"steps": 20},
    "gauss_newton": {"steps": 20},
    "bfgs": {"steps": 30},
}


def _lm_vs_others(results: dict) -> float | None:
    """LM's median time to within 1 % over the smallest such time of the others (an optimiser that
    never got there counts with its whole run); ``None`` without LM or if LM never got there."""
    lm = results.get("levenberg_marquardt")
    if lm is None or lm["time_to_1pct_s_median"] is None:
        return None
    others = [r["time_to_1pct_s_median"] if r["time_to_1pct_s_median"] is not None else r["wall_s_median"]
              for k, r in results.items() if not k.startswith("levenberg_marquardt")]
    return lm["time_to_1pct_s_median"] / min(others) if others else None


def check_jacobian(cfg, train) -> int:
    """Jacobian cost per mode and the accuracy of float32 columns (see the module docstring)."""
    import torch

    from ssao_torch.fit.bridge import jacobian_double_vjp
    from ssao_torch.fit.model import fixed_settings, residual

    torch.set_num_threads(1)
    space = F.ParamSpace.from_config(cfg)
    tau = F.tau_stages(cfg)[0] if hasattr(F, "tau_stages") else cfg.fit.tau_start
    views = {dt: train.to(dtype=dt) for dt in (torch.float64, torch.float32)}
    fixed = {dt: fixed_settings(cfg, dtype=dt) for dt in views}

    def res(dt):
        return lambda x: residual(x, space, views[dt], cfg, tau=tau, fixed=fixed[dt])

    def cpu(fn, n=3):
        fn()
        ts = []
        for _ in range(n):
            t0 = time.process_time()
            out = fn()
            ts.append(time.process_time() - t0)
        return min(ts), out

    th64 = space.theta0(dtype=torch.float64)
    modes = {"jacfwd": lambda f, x: torch.func.jacfwd(f)(x), "double_vjp": lambda f, x: jacobian_double_vjp(f, x)[1]}
    print(f"{cfg.name}: tau {tau:g}, N = {train.n_covered} residuals, P = {space.size}; CPU seconds of one call, 1 thread")
    with torch.no_grad():
        t_primal = {dt: cpu(lambda dt=dt: res(dt)(th64.to(dt)))[0] for dt in views}
    print(f"  primal: float64 {t_primal[torch.float64]:.3f} s, float32 {t_primal[torch.float32]:.3f} s")
    J = {}
    for name, fn in modes.items():
        for dt in views:
            t, J[name, dt] = cpu(lambda fn=fn, dt=dt: fn(res(dt), th64.to(dt)))
            print(f"  {name:<11} {str(dt):<14} {t:.3f} s  ({t / t_primal[torch.float64]:.1f}x the float64 primal)")
    r64 = res(torch.float64)(th64).detach()
    ref = J["jacfwd", torch.float64]
    for key, Jk in J.items():
        Jk = Jk.double()
        col = ((Jk - ref).norm(dim=0) / ref.norm(dim=0).clamp_min(1e-300)).tolist()
        s_ref = torch.linalg.lstsq(ref, -r64[:, None]).solution[:, 0]
        s_k = torch.linalg.lstsq(Jk, -r64[:, None]).solution[:, 0]
        cos = float(s_ref @ s_k / (s_ref.norm() * s_k.norm()).clamp_min(1e-300))
        print(f"  {key[0]:<11} {str(key[1]):<14} column rel. error vs jacfwd float64 "
              f"{', '.join(f'{c:.1e}' for c in col)}; Gauss-Newton step angle {math.degrees(math.acos(min(1.0, cos))):.2e} deg, "
              f"length ratio {float(s_k.norm() / s_ref.norm()):.6f}")
    return 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", default="demo")
    ap.add_argument("--width", type=int)
    ap.add_argument("--height", type=int)
    ap.add_argument("--spp", type=int)
    ap.add_argument("--loss", choices=("l2", "l1"))
    ap.add_argument("--optimizers", nargs="+", default=list(OPTIMIZERS), choices=OPTIMIZERS)
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--trace-points", type=int, default=80, help="iterates re-evaluated per run (hard loss)")
    ap.add_argument("--out", default=str(Path(__file__).resolve().parent / "results" / "fit.json"))
    ap.add_argument("--jac-mode", default="auto", choices=("auto", "jacfwd", "double_vjp"),
                    help="the bridge's Jacobian strategy for this run (auto: optimizers.jac_mode)")
    ap.add_argument("--check-jacobian", action="store_true", help="compare Jacobian modes/dtypes and exit")
    ap.add_argument("--residual-dtype", default="auto", choices=("auto", "float32", "float64"),
                    help="fit.residual_dtype of the bridge solvers for this run")
    ap.add_argument("--lm-float64-row", action="store_true",
                    help="also run levenberg_marquardt with residual_dtype float64 (row levenberg_marquardt@float64)")
    ap.add_argument("--lm-dampings", nargs="*", default=[], choices=("trust_region", "scaled", "unit"),
                    help="also run levenberg_marquardt with these fit.lm_damping values (rows levenberg_marquardt@<damping>)")
    a = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
    if a.jac_mode != "auto":
        from ssao_torch.fit import optimizers as _opt

        _opt.jac_mode = lambda cfg, _m=a.jac_mode: _m  # FitRun.bridge looks it up at call time
    cfg = load_config(a.config)
    data_over = {k: v for k, v in (("width", a.width), ("height", a.height)) if v is not None}
    if data_over:
        cfg = cfg.replace(data=data_over)
    if a.spp:
        cfg = cfg.replace(reference={"spp": a.spp})
    if a.loss:
        cfg = cfg.replace(fit={"loss": a.loss})
    t0 = time.perf_counter()
    data = build_dataset(cfg)
    t_data = time.perf_counter() - t0
    train = data.train
    base_loss = float(F.objective(F.ParamSpace.from_config(cfg).theta0(), F.ParamSpace.from_config(cfg), train, cfg,
                                  tau=0.0, lookup=cfg.ssao.eval_lookup))
    if a.check_jacobian:
        return check_jacobian(cfg, train)
    runs = {}
    bridges = F.BridgeCache()  # repeats of an optimistix solver reuse its compiled solver (as before)
    plan = [(opt, opt, {"residual_dtype": a.residual_dtype}) for opt in a.optimizers]
    if a.lm_float64_row:
        plan.append(("levenberg_marquardt@float64", "levenberg_marquardt", {"residual_dtype": "float64"}))
    for damping in a.lm_dampings:
        plan.append((f"levenberg_marquardt@{damping}", "levenberg_marquardt",
                     {"residual_dtype": a.residual_dtype, "lm_damping": damping}))
    for label, opt, over in plan:
        c = cfg.replace(fit={"optimizer": opt, "init_grid": False, **over, **SETTINGS[opt]})
        reps = []
        for r in range(a.repeats):
            out = F.fit(c, train, progress=False, bridges=bridges)
            trace = F.hard_loss_trace(out, train, c, max_points=a.trace_points)
            reps.append({"outcome": out, "trace": trace})
            print(f"  {label} run {r}: {out.n_evals} evals, {out.wall_time_s:.1f} s, final hard loss "
                  f"{trace[-1]['hard_loss']:.6g}", flush=True)
        runs[label] = (c, reps)
    best = min(min(t["hard_loss"] for t in rep["trace"]) for _, reps in runs.values() for rep in reps)
    best = min(best, base_loss)
    target = 1.01 * best
    results = {}
    for opt, (c, reps) in runs.items():
        within = [F.time_to_within(rep["trace"], target) for rep in reps]
        within5 = [F.time_to_within(rep["trace"], 1.05 * best) for rep in reps]
        ok5 = [w for w in within5 if w is not None]
        walls = [rep["outcome"].wall_time_s for rep in reps]
        ok = [w for w in within if w is not None]
        results[opt] = {
            "settings": SETTINGS[c.fit.optimizer], "residual_dtype": c.fit.residual_dtype,
            "lm_damping": c.fit.lm_damping if c.fit.optimizer == "levenberg_marquardt" else None,
            "n_evals": [rep["outcome"].n_evals for rep in reps],
            "steps": [rep["outcome"].steps for rep in reps],
            "wall_s_median": statistics.median(walls),
            "first_wall_s": walls[0],
            "best_hard_loss": min(min(t["hard_loss"] for t in rep["trace"]) for rep in reps),
            "selected": reps[-1]["outcome"].values,
            "reached_1pct": len(ok) == len(reps),
            "evals_to_1pct_median": statistics.median(w["eval"] for w in ok) if ok else None,
            "time_to_1pct_s_median": statistics.median(w["time_s"] for w in ok) if ok else None,
            "evals_to_5pct_median": statistics.median(w["eval"] for w in ok5) if ok5 else None,
            "time_to_5pct_s_median": statistics.median(w["time_s"] for w in ok5) if ok5 else None,
            "final_hard_loss": [rep["trace"][-1]["hard_loss"] for rep in reps],
            "messages": [m["result"] for m in reps[-1]["outcome"].messages],
        }
    ratio = ratio5 = None
    if "adam" in results and "levenberg_marquardt" in results:
        a5, l5 = results["adam"]["time_to_5pct_s_median"], results["levenberg_marquardt"]["time_to_5pct_s_median"]
        if l5 is not None:
            ratio5 = l5 / (a5 if a5 is not None else results["adam"]["wall_s_median"])
        ta, tl = results["adam"]["time_to_1pct_s_median"], results["levenberg_marquardt"]["time_to_1pct_s_median"]
        ta_eff = ta if ta is not None else results["adam"]["wall_s_median"]
        if tl is not None:
            ratio = tl / ta_eff
    report = {"config": cfg.name, "width": cfg.data.width, "height": cfg.data.height, "spp": cfg.reference.spp,
              "samples": cfg.ssao.samples, "loss": cfg.fit.loss, "train_views": train.batch_size,
              "covered_pixels": train.n_covered, "dataset_s": t_data, "baseline_hard_loss": base_loss,
              "best_hard_loss": best, "target_1pct": target, "repeats": a.repeats, "optimizers": results,
              "lm_vs_adam_time_ratio": ratio, "lm_vs_adam_time_ratio_5pct": ratio5,
              "lm_vs_adam_note": "LM time to within 1 % / Adam's (Adam's full wall time if it never got there)",
              "jac_mode": a.jac_mode, "residual_dtype": a.residual_dtype,
              "lm_vs_best_other_1pct": _lm_vs_others(results)}
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps(report, indent=2))
    print(f"\n{cfg.name}: {train.batch_size} views {cfg.data.width}x{cfg.data.height}, loss {cfg.fit.loss}; baseline hard "
          f"loss {base_loss:.6g}, best {best:.6g}")
    print(f"{'optimizer':<28}{'evals':>7}{'wall s':>9}{'best loss':>12}{'evals to 1%':>13}{'time to 1%':>12}"
          f"{'evals to 5%':>13}{'time to 5%':>12}")
    fmt = lambda v, f: "-" if v is None else format(v, f)
    for opt, r in results.items():
        print(f"{opt:<28}{statistics.median(r['n_evals']):>7.0f}{r['wall_s_median']:>9.1f}{r['best_hard_loss']:>12.6g}"
              f"{fmt(r['evals_to_1pct_median'], '.0f'):>13}{fmt(r['time_to_1pct_s_median'], '.1f'):>12}"
              f"{fmt(r['evals_to_5pct_median'], '.0f'):>13}{fmt(r['time_to_5pct_s_median'], '.1f'):>12}")
    if ratio is not None:
        print(f"LM / Adam time to within 1 %: {ratio:.2f}")
    if report["lm_vs_best_other_1pct"] is not None:
        print(f"LM time to within 1 % / the fastest other optimiser's (its whole run if it never got there): "
              f"{report['lm_vs_best_other_1pct']:.2f} (jac_mode {a.jac_mode})")
    if ratio5 is not None:
        print(f"LM / Adam time to within 5 %: {ratio5:.2f}")
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
