"""Summarise fit run folders (``params.json``) as the README's markdown table.

    python experiments/summarize_runs.py runs/final/*/
"""
from __future__ import annotations

import json
import sys
from pathlib import Path


def row(run: Path) -> str:
    p = json.loads((run / "params.json").read_text())
    m = p["metrics"]
    b, f = m["baseline"], m["fitted"]
    fit = p["fitted"]

    def pair(split, key):
        if split not in b or not b[split].get("pixels"):
            return "–"
        return f"{b[split][key]:.4f} → {f[split][key]:.4f}"

    held = ""
    test_scenes = p["config"]["data"].get("test_scenes", [])
    if test_scenes:
        held = "; held-out " + ", ".join(
            f"{s}: {b['test']['per_scene'][s]['mae']:.4f} → {f['test']['per_scene'][s]['mae']:.4f}" for s in test_scenes)
    return (f"| {p['name']} | {p['distance_over_scale']:g} | {pair('train', 'mae')} | {pair('test', 'mae')}{held} | "
            f"{pair('train', 'rmse')} | {pair('test', 'rmse')} | {fit['radius_over_d']:.2f}, {fit['bias_over_d']:.2f}, "
            f"{fit['power']:.2f} | {p['optimizer']['name']}, {p['optimizer']['n_evals']} evals, "
            f"{p['optimizer']['wall_time_s']:.0f} s |")


def main(argv=None) -> int:
    runs = [Path(a) for a in (argv if argv is not None else sys.argv[1:])]
    runs = [r for r in runs if (r / "params.json").is_file()]
    if not runs:
        print("no run folders with params.json given", file=sys.stderr)
        return 2
    print("| run | d/scale | MAE train (baseline → fitted) | MAE test | RMSE train | RMSE test | r/d, b/d, power | optimiser |")
    print("|---|---:|---|---|---|---|---|---|")
    for r in runs:
        print(row(r))
    return 0


if __name__ == "__main__":
    sys.exit(main())
