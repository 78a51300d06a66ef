#!/usr/bin/env python
"""How much does the random draw of the SSAO kernel matter, and what do deterministic and learned
kernels give? (issue 12's measurement)

For each bundled scene (its ``configs/<scene>_long.toml`` split of train/test views) at the short
(``d = 0.02 × scale``) and long (``d = 0.1 × scale``) distance, and each S:

* ``random`` seeds 0 … N−1: LearnOpenGL's kernel (and noise tile) of that ``kernel_seed``, the
  three constants (radius, bias, power) tuned by the bundled configs' recipe (48-point hard grid
  start, Adam with the nearest lookup, L1 loss, tau annealed 0.005 → 0.0005);
* each deterministic pattern (``fibonacci``, ``fibonacci_cosine``, ``hammersley``; noise tile of
  seed 0), tuned the same way;
* ``learned`` (only for the S in ``--learn-samples``): the kernel and the per-sample weights fitted
  jointly with the three constants, starting from the tuned seed-0 (or ``--learn-from``) fit: Adam,
  200 steps, lr 0.05, bilinear lookup, tau 0.05 → 0.005 (the recipe that did best in a small
  probe on the interiors at long d; the 3-constant recipe — 30 steps, nearest, tau 0.005 → 0.0005
  — barely moves a kernel).

Every result is the hard (tau = 0), nearest-lookup MAE over covered pixels of the train and the
test views, appended as one JSON line to ``--out`` (a re-run skips what is there). ``--table``
prints the markdown summary of a results file::

    python experiments/kernel_variance.py --out runs/kernel_variance.jsonl             # all of it
    python experiments/kernel_variance.py --out r.jsonl --scenes cornell_box --samples 32 --seeds 8
    python experiments/kernel_variance.py --out r.jsonl --table
    python experiments/kernel_variance.py --out cost.json --cost sponza --width 256 --height 192 --steps 60

Small images (default 96×72), 128-spp references (cached under ``--cache-dir``) and few steps keep
it CPU-sized; the numbers are for that resolution.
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

import torch  # noqa: E402

from ssao_torch.fit.config import CONFIG_DIR, load_config  # noqa: E402
from ssao_torch.fit.dataset import build_dataset  # noqa: E402
from ssao_torch.fit.metrics import evaluate  # noqa: E402
from ssao_torch.fit.model import render  # noqa: E402
from ssao_torch.fit.optimizers import fit  # noqa: E402
from ssao_torch.fit.params import as_value_tensors  # noqa: E402
from ssao_torch.kernel import KERNEL_PATTERNS  # noqa: E402

log = logging.getLogger("kernel_variance")

SCENES = ("cornell_box", "living_room", "sponza", "bunny")
DISTANCES = {"short": 0.02, "long": 0.1}
PATTERNS = tuple(p for p in KERNEL_PATTERNS if p != "random")


def base_config(scene: str, distance: float, a) -> "ExperimentConfig":  # noqa: F821
    cfg = load_config(CONFIG_DIR / f"{scene}_long.toml")
    return cfg.replace(name=f"kv_{scene}", data={"width": a.width, "height": a.height},
                       reference={"distance": distance, "spp": a.spp, "cache_dir": a.cache_dir},
                       fit={"steps": a.steps})


def mae(values: dict, data, cfg) -> dict:
    vals = as_value_tensors(values)
    out = {}
    with torch.no_grad():
        for split, vs in (("train", data.train), ("test", data.test)):
            if vs is None:
                continue
            ao = render(vals, vs, cfg, tau=0.0, lookup=cfg.ssao.eval_lookup)
            out[split] = evaluate(ao, vs.reference.to(ao.dtype), vs.mask)["mae"]
    return out


def run_one(cfg, data, kind: str, key: dict) -> dict:
    t0 = time.perf_counter()
    o = fit(cfg, data.train, progress=False)
    wall = time.perf_counter() - t0
    m = mae(o.values, data, cfg)
    return {**key, "kind": kind, "mae_train": m["train"], "mae_test": m.get("test"), "wall_s": wall,
            "fit_wall_s": o.wall_time_s, "n_evals": o.n_evals,
            "values": {k: o.values[k] for k in ("radius", "bias", "power")},
            "kernel": o.values.get("kernel"), "weights": o.values.get("weights")}


def load_rows(path: Path) -> list[dict]:
    if not path.is_file():
        return []
    return [json.loads(x) for x in path.read_text().splitlines() if x.strip()]


def run(a) -> None:
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    rows = load_rows(out)
    done = {(r["scene"], r["distance"], r["S"], r["kind"], r.get("seed")) for r in rows}
    for S in a.samples:
        for scene in a.scenes:
            for dname in a.distances:
                cfg0 = base_config(scene, DISTANCES[dname], a)
                data = None
                # seed 0, the patterns and the learned kernel first (the targets), then the other seeds
                jobs = [("random", {"kernel_pattern": "random", "kernel_seed": 0}, 0)]
                jobs += [(p, {"kernel_pattern": p, "kernel_seed": 0}, None) for p in a.patterns]
                if S in a.learn_samples:
                    jobs.append(("learned", None, None))
                jobs += [("random", {"kernel_pattern": "random", "kernel_seed": s}, s) for s in range(1, a.seeds)]
                for kind, ssao, seed in jobs:
                    if (scene, dname, S, kind, seed) in done:
                        continue
                    key = {"scene": scene, "distance": dname, "S": S, "seed": seed}
                    if kind == "learned":
                        src = [r for r in rows if (r["scene"], r["distance"], r["S"], r["kind"]) ==
                               (scene, dname, S, a.learn_from) and r.get("seed") in (0, None)]
                        if not src:
                            continue
                        cfg = cfg0.replace(ssao={"samples": S, "kernel_pattern": a.learn_from, "kernel_seed": 0},
                                           fit={"params": ["radius", "bias", "power", "kernel", "weights"],
                                                "init": src[0]["values"], "init_grid": False, "lr": a.learn_lr,
                                                "steps": a.learn_steps, "lookup": a.learn_lookup,
                                                "tau_start": a.learn_tau[0], "tau_end": a.learn_tau[1]})
                    else:
                        cfg = cfg0.replace(ssao={"samples": S, **ssao})
                    data = data or build_dataset(cfg0)
                    row = run_one(cfg, data, kind, key)
                    if kind == "learned":
                        row["learned_from"] = a.learn_from
                    log.info("%s %s S=%d %s seed=%s: MAE train %.4f test %.4f (%.0f s)", scene, dname, S, kind, seed,
                             row["mae_train"], row["mae_test"] or math.nan, row["wall_s"])
                    with out.open("a") as f:
                        f.write(json.dumps(row) + "\n")
                    rows.append(row)
                    done.add((scene, dname, S, kind, seed))


def cost(a) -> dict:
    """Same-run wall time of the 3-constant fit (the bundled recipe: grid start + ``--steps`` Adam
    steps) and of the learned-kernel fit started from it, interleaved ``--repeats`` times on
    ``--cost`` (its long-d config, ``--width`` × ``--height``); plus the SSAO forward time with the
    seed kernel vs the learned kernel and weights (same S). Medians, and their ratios."""
    from ssao_torch.ssao import ssao

    cfg0 = base_config(a.cost, DISTANCES["long"], a).replace(ssao={"samples": 32})
    data = build_dataset(cfg0)
    t3, tl, fwd0, fwdl = [], [], [], []
    for rep in range(a.repeats):
        t0 = time.perf_counter()
        o3 = fit(cfg0, data.train, progress=False)
        t3.append(time.perf_counter() - t0)
        cfg = cfg0.replace(fit={"params": ["radius", "bias", "power", "kernel", "weights"],
                                "init": {k: o3.values[k] for k in ("radius", "bias", "power")}, "init_grid": False,
                                "lr": a.learn_lr, "steps": a.learn_steps, "lookup": a.learn_lookup,
                                "tau_start": a.learn_tau[0], "tau_end": a.learn_tau[1]})
        t0 = time.perf_counter()
        ol = fit(cfg, data.train, progress=False)
        tl.append(time.perf_counter() - t0)
        log.info("repeat %d: 3-constant fit %.1f s (%d evals), learned fit %.1f s (%d evals)", rep, t3[-1], o3.n_evals,
                 tl[-1], ol.n_evals)
        g = data.train.gbuffer
        s0 = cfg0.ssao.settings.replace(radius=1.0, bias=0.05)
        sl = s0.replace(kernel=torch.tensor(ol.values["kernel"], dtype=torch.float32),
                        weights=torch.tensor(ol.values["weights"], dtype=torch.float32))
        with torch.no_grad():
            for _ in range(3):
                for st, acc in ((s0, fwd0), (sl, fwdl)):
                    t0 = time.perf_counter()
                    ssao(g, st)
                    acc.append(time.perf_counter() - t0)
    med = statistics.median
    out = {"scene": a.cost, "width": a.width, "height": a.height, "views": data.train.batch_size,
           "three_constant_s": t3, "learned_s": tl, "ratio_of_medians": med(tl) / med(t3),
           "forward_seed_kernel_s": med(fwd0), "forward_learned_s": med(fwdl), "forward_ratio": med(fwdl) / med(fwd0)}
    print(json.dumps(out, indent=2))
    return out


def table(path: Path) -> str:
    """Markdown: per scene/distance/S, the random seeds' tuned test MAE (mean, min, max; train in
    brackets), each deterministic pattern, the learned kernel, and the targets' ratios."""
    rows = load_rows(path)
    groups: dict = {}
    for r in rows:
        groups.setdefault((r["scene"], r["distance"], r["S"]), []).append(r)
    lines = ["| scene | d | S | random seeds: test MAE mean [min, max] (n) | train mean | "
             + " | ".join(PATTERNS) + " | learned (train) | best pattern ÷ seed mean | ÷ best seed | learned ÷ seed 0 | learned cost ÷ seed-0 fit |",
             "|" + "---|" * (10 + len(PATTERNS))]
    for (scene, d, S), rs in sorted(groups.items(), key=lambda x: (x[0][2], x[0][0], x[0][1])):
        rnd = [r for r in rs if r["kind"] == "random"]
        te = [r["mae_test"] for r in rnd]
        tr = [r["mae_train"] for r in rnd]
        cells = [scene, d, str(S)]
        cells.append(f"{statistics.mean(te):.4f} [{min(te):.4f}, {max(te):.4f}] ({len(te)})" if te else "–")
        cells.append(f"{statistics.mean(tr):.4f}" if tr else "–")
        pat = {}
        for p in PATTERNS:
            x = [r for r in rs if r["kind"] == p]
            if x:
                pat[p] = x[0]
            cells.append(f"{x[0]['mae_test']:.4f} ({x[0]['mae_train']:.4f})" if x else "–")
        ln = [r for r in rs if r["kind"] == "learned"]
        cells.append(f"{ln[0]['mae_test']:.4f} ({ln[0]['mae_train']:.4f})" if ln else "–")
        if pat and te:
            # "best" deterministic pattern: the lowest TRAIN MAE (chosen without looking at test views)
            best = min(pat.values(), key=lambda r: r["mae_train"])
            cells.append(f"{best['mae_test'] / statistics.mean(te):.3f} ({best['kind']})")
            cells.append(f"{best['mae_test'] / min(te):.3f}")
        else:
            cells += ["–", "–"]
        s0 = [r for r in rnd if r.get("seed") == 0]
        if ln and s0:
            cells.append(f"{ln[0]['mae_test'] / s0[0]['mae_test']:.3f} (train {ln[0]['mae_train'] / s0[0]['mae_train']:.3f})")
            cells.append(f"{ln[0]['fit_wall_s'] / s0[0]['fit_wall_s']:.2f}")
        else:
            cells += ["–", "–"]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", required=True, help="results file (JSON lines; appended, re-runs skip what is done)")
    ap.add_argument("--table", action="store_true", help="print the markdown summary of --out and exit")
    ap.add_argument("--scenes", nargs="+", default=list(SCENES), choices=SCENES)
    ap.add_argument("--distances", nargs="+", default=list(DISTANCES), choices=list(DISTANCES))
    ap.add_argument("--samples", nargs="+", type=int, default=[32, 16, 64])
    ap.add_argument("--seeds", type=int, default=8)
    ap.add_argument("--patterns", nargs="*", default=list(PATTERNS), choices=PATTERNS)
    ap.add_argument("--learn-samples", nargs="*", type=int, default=[32])
    ap.add_argument("--learn-from", default="random", choices=KERNEL_PATTERNS,
                    help="start kernel of the learned fit (its tuned constants are the start too; random = seed 0)")
    ap.add_argument("--learn-lr", type=float, default=0.05)
    ap.add_argument("--learn-steps", type=int, default=200)
    ap.add_argument("--learn-lookup", default="bilinear", choices=("bilinear", "nearest"),
                    help="lookup while fitting the kernel (bilinear: gradients through the sample positions)")
    ap.add_argument("--learn-tau", nargs=2, type=float, default=[0.05, 0.005], metavar=("START", "END"),
                    help="tau schedule of the learned fit (wider than the 3-constant fit's 0.005 -> 0.0005)")
    ap.add_argument("--width", type=int, default=96)
    ap.add_argument("--height", type=int, default=72)
    ap.add_argument("--spp", type=int, default=128)
    ap.add_argument("--steps", type=int, default=30)
    ap.add_argument("--cache-dir", default=".cache/reference")
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    ap.add_argument("--cost", choices=SCENES, help="time the 3-constant vs the learned fit on this scene instead")
    ap.add_argument("--repeats", type=int, default=3, help="--cost: interleaved repeats (medians reported)")
    a = ap.parse_args(argv)
    if a.table:
        print(table(Path(a.out)))
        return 0
    if a.threads:
        torch.set_num_threads(a.threads)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    logging.getLogger("ssao_torch").setLevel(logging.WARNING)
    if a.cost:
        res = cost(a)
        Path(a.out).write_text(json.dumps(res, indent=2) + "\n")
        return 0
    run(a)
    print(table(Path(a.out)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
