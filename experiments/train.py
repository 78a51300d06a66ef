#!/usr/bin/env python
"""Fit SSAO parameters to the ray-traced reference: one or more experiment configs, one run each.

    python experiments/train.py --config configs/sponza_short.toml --out runs/sponza_short
    python experiments/train.py --config configs/sponza_short.toml configs/sponza_long.toml --out runs/
    python experiments/train.py --config demo --out runs/demo --optimizer adam --steps 100
    python experiments/train.py --config configs/joint_long.toml --out runs/joint_long --resume

With several configs, ``--out`` is a parent folder and each run goes to ``<out>/<config name>``.
Each run folder gets params.json, PNG panels, loss_curve.png, report.md, fit.log, checkpoint.pt
(see :func:`ssao_torch.fit.run_fit`). A summary table (baseline vs fitted MAE/RMSE, hard
algorithm, train/test) is printed and written to ``<out>/summary.json`` (several configs).
Ctrl-C stops the current fit and still writes its (partial) run folder.
"""
from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from ssao_torch.fit.config import OPTIMIZERS, load_config  # noqa: E402
from ssao_torch.fit import run_fit  # noqa: E402

log = logging.getLogger("ssao_torch.fit")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", nargs="+", required=True, help="config file(s) or bundled config name(s)")
    ap.add_argument("--out", required=True, help="run folder (one config) or parent folder (several)")
    ap.add_argument("--resume", action="store_true", help="continue from RUN_DIR/checkpoint.pt")
    ap.add_argument("--optimizer", choices=OPTIMIZERS, help="override fit.optimizer")
    ap.add_argument("--steps", type=int, help="override fit.steps")
    ap.add_argument("--loss", choices=("l2", "l1", "ssim"), help="override fit.loss")
    ap.add_argument("--lookup", choices=("bilinear", "nearest"), help="override fit.lookup")
    ap.add_argument("--no-progress", action="store_true")
    ap.add_argument("-v", "--verbose", action="store_true")
    a = ap.parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if a.verbose else logging.INFO,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    out = Path(a.out)
    rows = []
    for c in a.config:
        cfg = load_config(c)
        over = {k: v for k, v in (("optimizer", a.optimizer), ("steps", a.steps), ("loss", a.loss),
                                   ("lookup", a.lookup)) if v is not None}
        if over:
            cfg = cfg.replace(fit=over)
        run_dir = out if len(a.config) == 1 else out / cfg.name
        res = run_fit(cfg, run_dir, resume=a.resume, progress=not a.no_progress)
        m = res.metrics
        row = {"name": cfg.name, "status": res.status, "optimizer": cfg.fit.optimizer, "run_dir": str(run_dir),
               "fitted": res.info["fitted"], "n_evals": res.outcome.n_evals, "wall_time_s": res.outcome.wall_time_s}
        for who in ("baseline", "fitted"):
            for split, mm in m[who].items():
                row[f"{who}_{split}_mae"] = mm["mae"]
                row[f"{who}_{split}_rmse"] = mm["rmse"]
        rows.append(row)
        log.info("report: %s", res.report_path)
    print(f"\n{'config':<22}{'opt':<8}{'split':<7}{'MAE base':>10}{'MAE fit':>10}{'RMSE base':>11}{'RMSE fit':>10}"
          f"{'r/d':>7}{'b/d':>7}{'power':>7}{'evals':>7}{'time s':>8}")
    for r in rows:
        for split in ("train", "test"):
            if f"fitted_{split}_mae" not in r:
                continue
            f = r["fitted"]
            print(f"{r['name']:<22}{r['optimizer'][:7]:<8}{split:<7}{r[f'baseline_{split}_mae']:>10.4f}"
                  f"{r[f'fitted_{split}_mae']:>10.4f}{r[f'baseline_{split}_rmse']:>11.4f}{r[f'fitted_{split}_rmse']:>10.4f}"
                  f"{f['radius_over_d']:>7.2f}{f['bias_over_d']:>7.3f}{f['power']:>7.2f}{r['n_evals']:>7d}"
                  f"{r['wall_time_s']:>8.1f}")
    if len(a.config) > 1:
        out.mkdir(parents=True, exist_ok=True)
        (out / "summary.json").write_text(json.dumps(rows, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
