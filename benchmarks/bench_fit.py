#!/usr/bin/env python
"""Optimisers compared on the same fit: SSAO evaluations and wall time to get within 1 % of the
best loss found (by any optimiser), measured on the **hard** (tau = 0, shipped lookup) training
loss of every iterate (re-evaluated after the fit, not timed).

    python benchmarks/bench_fit.py                                  # demo config (Sponza 128x96)
    python benchmarks/bench_fit.py --config configs/cornell_box_long.toml --width 128 --height 96
    python benchmarks/bench_fit.py --repeats 3 --optimizers adam levenberg_marquardt

Writes ``benchmarks/results/fit.json`` and prints a table. Wall times are medians over
``--repeats`` runs of each optimiser in this same process (the data set is built once; the first
run of a bridge solver includes JAX tracing/compilation, reported separately as ``first_wall_s``).
All optimisers start from the baseline (``init_grid`` off) so that they are compared on one start.
The machine may be shared: compare the ratios measured in one run (``lm_vs_adam_time_ratio``:
LM's time to within 1 % ÷ Adam's), not absolute times across runs.
"""
from __future__ import annotations

import argparse
import json
import logging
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
    a = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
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
    runs = {}
    bridges = F.BridgeCache()  # repeats of an optimistix solver reuse its compiled solver (as before)
    for opt in a.optimizers:
        c = cfg.replace(fit={"optimizer": opt, "init_grid": False, **SETTINGS[opt]})
        reps = []
        for r in range(a.repeats):
            out = F.fit(c, train, progress=False, bridges=bridges)
            trace = F.hard_loss_trace(out, train, c, max_points=a.trace_points)
            reps.append({"outcome": out, "trace": trace})
            print(f"  {opt} run {r}: {out.n_evals} evals, {out.wall_time_s:.1f} s, final hard loss "
                  f"{trace[-1]['hard_loss']:.6g}", flush=True)
        runs[opt] = (c, reps)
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
            "settings": SETTINGS[opt],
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
              "lm_vs_adam_note": "LM time to within 1 % / Adam's (Adam's full wall time if it never got there)"}
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps(report, indent=2))
    print(f"\n{cfg.name}: {train.batch_size} views {cfg.data.width}x{cfg.data.height}, loss {cfg.fit.loss}; baseline hard "
          f"loss {base_loss:.6g}, best {best:.6g}")
    print(f"{'optimizer':<22}{'evals':>7}{'wall s':>9}{'best loss':>12}{'evals to 1%':>13}{'time to 1%':>12}"
          f"{'evals to 5%':>13}{'time to 5%':>12}")
    fmt = lambda v, f: "-" if v is None else format(v, f)
    for opt, r in results.items():
        print(f"{opt:<22}{statistics.median(r['n_evals']):>7.0f}{r['wall_s_median']:>9.1f}{r['best_hard_loss']:>12.6g}"
              f"{fmt(r['evals_to_1pct_median'], '.0f'):>13}{fmt(r['time_to_1pct_s_median'], '.1f'):>12}"
              f"{fmt(r['evals_to_5pct_median'], '.0f'):>13}{fmt(r['time_to_5pct_s_median'], '.1f'):>12}")
    if ratio is not None:
        print(f"LM / Adam time to within 1 %: {ratio:.2f}")
    if ratio5 is not None:
        print(f"LM / Adam time to within 5 %: {ratio5:.2f}")
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
