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
  jointly with the three constants, starting from the tuned ``--learn-from`` fit (its kernel and
  its constants). Default recipe (chosen on the TRAIN MAE of the three interiors at long d, S = 32,
  among six tried, see the README): start from ``fibonacci_cosine``; Adam, 200 steps, lr 0.05,
  bilinear lookup, tau 0.05 → 0.005; then ``--learn-polish 100`` steps with the nearest lookup.
  (The 3-constant recipe alone — 30 steps, nearest, tau 0.005 → 0.0005 — barely moves a kernel.)

  Each learned row records its ``recipe`` (``<start>/<steps>/<lr>/<lookup>/<tau start>-<tau end>``,
  ``+polish<N>`` with ``--learn-polish N``: N more steps of all five parameters with the shipped
  nearest lookup and the 3-constant tau schedule 0.005 → 0.0005, started from the learned result),
  so several recipes live in one results file; ``--table`` shows the recipe of the command line's
  ``--learn-*`` options and ``--recipes`` lists every recipe's train and test MAE ÷ seed 0.
  ``--learn-reg λ`` (> 0) sets ``[fit] kernel_reg = λ`` in both stages (the penalty pulling the
  kernel/weights towards each stage's start: the pattern in the first, the first stage's result in
  the polish; :func:`ssao_torch.fit.optimizers.kernel_penalty`), recipe suffix ``~reg<λ>``;
  ``--learn-no-weights`` fits the kernel without the per-sample weights (suffix ``-weights``);
  ``--learn-seed N`` another draw of the row bands (suffix ``#s<N>``: the recipe's own noise);
  ``--learn-noise`` also fits the ``(4, 4, 3)`` rotation-noise tile in both stages (16 angles, noise
  = ``(cos φ, sin φ, 0)``, from the configured tile's angles; the prototype of
  ``experiments/noise_fit.py``, no ``[fit] params`` entry), suffix ``+noise``, rows with ``"noise"``;
* ``--validate``: the same jobs with each training scene's LAST training view held out as the
  "test" view (train = the other training views; the joint fit drops its held-out scene), i.e. a
  split of the TRAIN views only, for choosing a recipe (``--learn-reg``) without the test views:
  ``--select`` prints each recipe's validation MAE ÷ the seed-0 3-constant fit on the same split,
  per case and averaged (rows carry ``"split": "validate"``; keep them in their own ``--out``);
* ``--joint``: the same jobs on ``configs/joint_long.toml``'s split instead of one scene — one
  parameter set (and one kernel) fitted on the three interiors' training views together, tested on
  their test views and on the held-out bunny (rows with ``scene = "joint"`` and ``mae_test_by_scene``;
  the table shows "joint → bunny" and "joint (interiors' test views)").

Every result is the hard (tau = 0), nearest-lookup MAE over covered pixels of the train and the
test views, appended as one JSON line to ``--out`` (a re-run skips what is there; ``--reuse F…``:
the rows of other results files count as done and as start rows, and enter ``--table``, but are
not copied into ``--out``). ``--table`` prints the markdown summary of a results file::

    python experiments/kernel_variance.py --out runs/kernel_variance.jsonl             # all of it
    python experiments/kernel_variance.py --out r.jsonl --scenes cornell_box --samples 32 --seeds 8
    python experiments/kernel_variance.py --out r.jsonl --table
    python experiments/kernel_variance.py --out r.jsonl --joint --samples 32 --seeds 8
    python experiments/kernel_variance.py --out r.jsonl --learn-from random --learn-polish 0 --table  # another recipe
    python experiments/kernel_variance.py --out r.jsonl --recipes
    python experiments/kernel_variance.py --out cost.json --cost sponza --width 256 --height 192 --steps 60
    python experiments/kernel_variance.py --out sel.jsonl --validate --scenes sponza --distances long --samples 32 \
        --seeds 1 --patterns fibonacci_cosine --learn-fraction 0.25 --learn-reg 1      # then: --select
    python experiments/kernel_variance.py --out reg.jsonl --reuse r.jsonl --learn-fraction 0.25 --learn-reg 1 --table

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

sys.path.insert(0, str(Path(__file__).resolve().parent))  # experiments/noise_fit.py (also when loaded by path)
from noise_fit import fitting_noise, with_noise  # noqa: E402

log = logging.getLogger("kernel_variance")

SCENES = ("cornell_box", "living_room", "sponza", "bunny")
DISTANCES = {"short": 0.02, "long": 0.1}
PATTERNS = tuple(p for p in KERNEL_PATTERNS if p != "random")


#: the ``scene`` of the rows of a joint fit (``configs/joint_long.toml``'s split)
JOINT = "joint"
#: the scene the joint fit is tested on (``test_scenes`` of ``configs/joint_long.toml``)
JOINT_HELD_OUT = "bunny"
#: a learned row without a ``recipe`` field (written before it existed): the recipe then in use
LEGACY_RECIPE = {"steps": 200, "lr": 0.05, "lookup": "bilinear", "tau": (0.05, 0.005), "polish": 0}


def recipe_name(start: str, steps: int, lr: float, lookup: str, tau, polish: int = 0, fraction: float = 1.0,
                reg: float = 0.0, weights: bool = True, seed: int = 0, noise: bool = False) -> str:
    """``"<start>/<steps>/<lr>/<lookup>/<tau start>-<tau end>[+polish<N>][@rows<f>][~reg<λ>][-weights][+noise][#s<n>]"``:
    the learned fit's recipe (``@rows<f>``: both stages on ``fit.pixel_fraction = f`` row bands;
    ``~reg<λ>``: both with ``fit.kernel_reg = λ``; ``-weights``: the kernel without weights;
    ``+noise``: the noise tile fitted too (``--learn-noise``);
    ``#s<n>``: the config ``seed = n``, i.e. another draw of the row bands — the recipe's own noise)."""
    name = f"{start}/{steps}/{lr:g}/{lookup}/{tau[0]:g}-{tau[1]:g}"
    return (name + (f"+polish{polish}" if polish else "") + (f"@rows{fraction:g}" if fraction < 1 else "")
            + (f"~reg{reg:g}" if reg > 0 else "") + ("" if weights else "-weights") + ("+noise" if noise else "")
            + (f"#s{seed}" if seed else ""))


def learn_params(a) -> list[str]:
    """``fit.params`` of the learned fit: the three constants, the kernel and (unless
    ``--learn-no-weights``) the weights."""
    return ["radius", "bias", "power", "kernel"] + ([] if getattr(a, "learn_no_weights", False) else ["weights"])


def row_recipe(r: dict) -> str | None:
    """The recipe of a results row (``None`` for the 3-constant rows)."""
    if r["kind"] != "learned":
        return None
    if "recipe" in r:
        return r["recipe"]
    return recipe_name(r.get("learned_from", "random"), **LEGACY_RECIPE)


def arg_recipe(a) -> str:
    return recipe_name(a.learn_from, a.learn_steps, a.learn_lr, a.learn_lookup, a.learn_tau, a.learn_polish,
                       a.learn_fraction, getattr(a, "learn_reg", 0.0), not getattr(a, "learn_no_weights", False),
                       getattr(a, "learn_seed", 0), getattr(a, "learn_noise", False))


def validation_split(cfg):
    """``cfg`` with each training scene's last training view as its only test view (train: the
    others; a scene with one training view is refused) and no held-out scenes: a split of the TRAIN
    views, for choosing a recipe without looking at the test views."""
    scenes = []
    for sc in cfg.data.scenes:
        tv = sc.train_views
        if tv is None or len(tv) < 2:
            raise ValueError(f"--validate: scene {sc.scene!r} needs >= 2 explicit train_views, got {tv}")
        scenes.append({"scene": sc.scene, "train_views": list(tv[:-1]), "test_views": [tv[-1]]})
    return cfg.replace(data={"scenes": scenes, "test_scenes": []})


def base_config(scene: str, distance: float, a) -> "ExperimentConfig":  # noqa: F821
    """``configs/<scene>_long.toml`` (``scene = "joint"``: ``configs/joint_long.toml``, its scenes
    and splits kept) at ``--width`` × ``--height``, ``--spp``, ``--cache-dir``, ``--steps`` and the
    reference distance ``distance`` (a multiple of each scene's scale)."""
    cfg = load_config(CONFIG_DIR / f"{scene}_long.toml")
    cfg = cfg.replace(name=f"kv_{scene}", data={"width": a.width, "height": a.height},
                      reference={"distance": distance, "spp": a.spp, "cache_dir": a.cache_dir},
                      fit={"steps": a.steps})
    return validation_split(cfg) if getattr(a, "validate", False) else cfg


def mae(values: dict, data, cfg) -> dict:
    """Hard, shipped-lookup MAE of ``values`` (a fitted ``"noise"`` tile: rendered with it) on the
    train and test views."""
    cfg = with_noise(cfg, values.get("noise"))
    vals = as_value_tensors(values)
    out = {}
    with torch.no_grad():
        for split, vs in (("train", data.train), ("test", data.test)):
            if vs is None:
                continue
            ao = render(vals, vs, cfg, tau=0.0, lookup=cfg.ssao.eval_lookup)
            out[split] = evaluate(ao, vs.reference.to(ao.dtype), vs.mask)["mae"]
            if len(set(vs.scenes)) > 1:
                out[split + "_by_scene"] = {}
                for sc in dict.fromkeys(vs.scenes):
                    idx = [i for i, x in enumerate(vs.scenes) if x == sc]
                    out[split + "_by_scene"][sc] = evaluate(ao[idx], vs.reference[idx].to(ao.dtype), vs.mask[idx])["mae"]
                if split == "test":
                    # pooled over the test views of the training scenes (the held-out scenes left out)
                    idx = [i for i, x in enumerate(vs.scenes) if x in set(data.train.scenes)]
                    if idx:
                        out["test_seen"] = evaluate(ao[idx], vs.reference[idx].to(ao.dtype), vs.mask[idx])["mae"]
    return out


def run_one(cfg, data, kind: str, key: dict) -> dict:
    t0 = time.perf_counter()
    o = fit(cfg, data.train, progress=False)
    wall = time.perf_counter() - t0
    m = mae(o.values, data, cfg)
    row = {**key, "kind": kind, "mae_train": m["train"], "mae_test": m.get("test"), "wall_s": wall,
           "fit_wall_s": o.wall_time_s, "n_evals": o.n_evals,
           "values": {k: o.values[k] for k in ("radius", "bias", "power")},
           "kernel": o.values.get("kernel"), "weights": o.values.get("weights")}
    if o.values.get("noise") is not None:
        row["noise"] = o.values["noise"]
    for k in ("train_by_scene", "test_by_scene", "test_seen"):
        if k in m:
            row["mae_" + k] = m[k]
    return row, o


def polish(cfg, data, o, steps: int):
    """``steps`` more Adam steps of the three constants, the kernel and the weights, started from
    the learned fit ``o``, with the shipped nearest lookup and the 3-constant tau schedule
    (0.005 → 0.0005). The learned kernel/weights (and a fitted noise tile) become the start through
    explicit ``SSAOSettings.kernel``/``weights``/``noise`` (the config file cannot hold them)."""
    import dataclasses

    s = cfg.ssao.settings.replace(kernel=torch.tensor(o.values["kernel"], dtype=torch.float64),
                                  weights=None if o.values.get("weights") is None else
                                  torch.tensor(o.values["weights"], dtype=torch.float64))
    cfg2 = cfg.replace(fit={"init": {k: o.values[k] for k in ("radius", "bias", "power")}, "steps": steps,
                            "lookup": "nearest", "tau_start": 0.005, "tau_end": 0.0005, "lr": cfg.fit.lr})
    cfg2 = dataclasses.replace(cfg2, ssao=dataclasses.replace(cfg2.ssao, settings=s))
    return with_noise(cfg2, o.values.get("noise"))


def load_rows(path: Path) -> list[dict]:
    if not path.is_file():
        return []
    return [json.loads(x) for x in path.read_text().splitlines() if x.strip()]


def load_all(path: Path, reuse=()) -> list[dict]:
    """The rows of ``path`` and of the ``reuse`` files (those tagged ``"reused_from"``)."""
    rows = load_rows(path)
    for f in reuse or ():
        rows += [{**r, "reused_from": str(f)} for r in load_rows(Path(f))]
    return rows


def run(a) -> None:
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    rows = load_all(out, a.reuse)
    split = "validate" if a.validate else None
    # a validation row and a test row of the same case never stand for each other
    rows = [r for r in rows if r.get("split") == split]
    recipe = arg_recipe(a)
    done = {(r["scene"], r["distance"], r["S"], r["kind"], r.get("seed"), row_recipe(r)) for r in rows}
    scenes = [JOINT] if a.joint else a.scenes
    for S in a.samples:
        for scene in scenes:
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
                    rec = recipe if kind == "learned" else None
                    if (scene, dname, S, kind, seed, rec) in done:
                        continue
                    key = {"scene": scene, "distance": dname, "S": S, "seed": seed}
                    if kind == "learned":
                        src = [r for r in rows if (r["scene"], r["distance"], r["S"], r["kind"]) ==
                               (scene, dname, S, a.learn_from) and r.get("seed") in (0, None)]
                        if not src:
                            log.warning("%s %s S=%d: no tuned %s row to start the learned fit from: skipped",
                                        scene, dname, S, a.learn_from)
                            continue
                        cfg = cfg0.replace(ssao={"samples": S, "kernel_pattern": a.learn_from, "kernel_seed": 0},
                                           fit={"params": learn_params(a),
                                                "init": src[0]["values"], "init_grid": False, "lr": a.learn_lr,
                                                "steps": a.learn_steps, "lookup": a.learn_lookup,
                                                "tau_start": a.learn_tau[0], "tau_end": a.learn_tau[1],
                                                "pixel_fraction": a.learn_fraction, "kernel_reg": a.learn_reg},
                                           seed=a.learn_seed)
                    else:
                        cfg = cfg0.replace(ssao={"samples": S, **ssao})
                    data = data or build_dataset(cfg0)
                    with fitting_noise(kind == "learned" and a.learn_noise):
                        row, o = run_one(cfg, data, kind, key)
                    if kind == "learned":
                        row["learned_from"] = a.learn_from
                        row["recipe"] = recipe
                        if a.learn_polish:
                            first = {k: row[k] for k in ("mae_train", "mae_test", "wall_s", "fit_wall_s")}
                            with fitting_noise(a.learn_noise):
                                row2, _ = run_one(polish(cfg, data, o, a.learn_polish), data, kind, key)
                            row = {**row2, "learned_from": a.learn_from, "recipe": recipe,
                                   "before_polish": first, "wall_s": row["wall_s"] + row2["wall_s"],
                                   "fit_wall_s": row["fit_wall_s"] + row2["fit_wall_s"],
                                   "n_evals": row["n_evals"] + row2["n_evals"]}
                    row["width"], row["height"] = a.width, a.height
                    if split:
                        row["split"] = split
                    if kind == "learned" and a.learn_reg > 0:
                        row["kernel_reg"] = a.learn_reg
                    log.info("%s %s S=%d %s seed=%s%s: MAE train %.4f test %.4f (%.0f s)", scene, dname, S, kind, seed,
                             f" [{rec}]" if rec else "", row["mae_train"], row["mae_test"] or math.nan, row["wall_s"])
                    with out.open("a") as f:
                        f.write(json.dumps(row) + "\n")
                    rows.append(row)
                    done.add((scene, dname, S, kind, seed, rec))


def cost(a) -> dict:
    """Same-run wall time of the 3-constant fit (the bundled recipe: grid start + ``--steps`` Adam
    steps, kernel ``--learn-from``) and of the learned-kernel fit started from it (with its
    ``--learn-polish`` stage), interleaved ``--repeats`` times on
    ``--cost`` (its long-d config, ``--width`` × ``--height``); plus the SSAO forward time with the
    seed kernel vs the learned kernel and weights (same S). Medians, and their ratios; each fit's
    evaluations (the learned fit's: both stages) and its train/test MAE (shipped lookup, τ = 0).
    ``--learn-fraction`` < 1: both learned stages on row bands. ``--clock cpu``: process CPU time
    (with ``--threads 1`` robust to other jobs on the machine) instead of wall time."""
    from ssao_torch.ssao import ssao

    clock = time.process_time if a.clock == "cpu" else time.perf_counter

    cfg0 = base_config(a.cost, DISTANCES["long"], a).replace(
        ssao={"samples": 32, "kernel_pattern": a.learn_from, "kernel_seed": 0})
    data = build_dataset(cfg0)
    t3, tl, fwd0, fwdl, n3, nl, m3, ml = [], [], [], [], [], [], [], []
    for rep in range(a.repeats):
        t0 = clock()
        o3 = fit(cfg0, data.train, progress=False)
        t3.append(clock() - t0)
        cfg = cfg0.replace(fit={"params": learn_params(a),
                                "init": {k: o3.values[k] for k in ("radius", "bias", "power")}, "init_grid": False,
                                "lr": a.learn_lr, "steps": a.learn_steps, "lookup": a.learn_lookup,
                                "tau_start": a.learn_tau[0], "tau_end": a.learn_tau[1],
                                "pixel_fraction": a.learn_fraction, "kernel_reg": a.learn_reg})
        t0 = clock()
        ol = fit(cfg, data.train, progress=False)
        n = ol.n_evals
        if a.learn_polish:
            ol = fit(polish(cfg, data, ol, a.learn_polish), data.train, progress=False)
            n += ol.n_evals
        tl.append(clock() - t0)
        n3.append(o3.n_evals)
        nl.append(n)
        m3.append(mae(o3.values, data, cfg0))
        ml.append(mae(ol.values, data, cfg0))
        log.info("repeat %d: 3-constant fit %.1f s (%d evals, test MAE %.4f), learned fit %.1f s (%d evals, "
                 "test MAE %.4f)", rep, t3[-1], o3.n_evals, m3[-1]["test"], tl[-1], n, ml[-1]["test"])
        g = data.train.gbuffer
        s0 = cfg0.ssao.settings.replace(radius=1.0, bias=0.05)
        sl = s0.replace(kernel=torch.tensor(ol.values["kernel"], dtype=torch.float32),
                        weights=None if ol.values.get("weights") is None else
                        torch.tensor(ol.values["weights"], dtype=torch.float32))
        with torch.no_grad():
            for _ in range(3):
                for st, acc in ((s0, fwd0), (sl, fwdl)):
                    t0 = clock()
                    ssao(g, st)
                    acc.append(clock() - t0)
    med = statistics.median
    out = {"scene": a.cost, "width": a.width, "height": a.height, "views": data.train.batch_size,
           "clock": a.clock, "recipe": arg_recipe(a), "three_constant_steps": a.steps,
           "three_constant_s": t3, "learned_s": tl, "ratio_of_medians": med(tl) / med(t3),
           "three_constant_evals": n3, "learned_evals": nl,
           "three_constant_mae": [{k: m[k] for k in ("train", "test")} for m in m3],
           "learned_mae": [{k: m[k] for k in ("train", "test")} for m in ml],
           "forward_seed_kernel_s": med(fwd0), "forward_learned_s": med(fwdl), "forward_ratio": med(fwdl) / med(fwd0)}
    print(json.dumps(out, indent=2))
    return out


def _expand_joint(rows: list[dict]) -> list[dict]:
    """Joint-fit rows as two table rows each: ``"joint → bunny"`` (test MAE of the held-out scene)
    and ``"joint (interiors' test views)"`` (test MAE pooled over the training scenes' test views)."""
    out = []
    for r in rows:
        if r["scene"] != JOINT:
            out.append(r)
            continue
        held = (r.get("mae_test_by_scene") or {}).get(JOINT_HELD_OUT)
        if held is not None:
            out.append({**r, "scene": f"{JOINT} → {JOINT_HELD_OUT}", "mae_test": held})
        if r.get("mae_test_seen") is not None:
            out.append({**r, "scene": f"{JOINT} (interiors' test views)", "mae_test": r["mae_test_seen"]})
    return out


def table(path: Path, recipe: str | None = None, reuse=()) -> str:
    """Markdown: per scene/distance/S, the random seeds' tuned test MAE (mean, min, max; train in
    brackets), each deterministic pattern, the learned kernel of ``recipe`` (see
    :func:`recipe_name`; ``None``: any, the lowest train MAE), and the targets' ratios (rows of
    ``path`` and of the ``reuse`` files; validation rows, ``"split"``, left out)."""
    rows = _expand_joint([r for r in load_all(path, reuse) if r.get("split") is None])
    groups: dict = {}
    for r in rows:
        groups.setdefault((r["scene"], r["distance"], r["S"]), []).append(r)
    lines = ["| scene | d | S | random seeds: test MAE mean [min, max] (n) | train mean | "
             + " | ".join(PATTERNS) + " | learned (train) | best pattern ÷ seed mean | ÷ best seed | learned ÷ seed 0 | learned cost ÷ seed-0 fit |",
             "|" + "---|" * (10 + len(PATTERNS))]
    for (scene, d, S), rs in sorted(groups.items(), key=lambda x: (x[0][2], x[0][1], x[0][0])):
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
        ln = [r for r in rs if r["kind"] == "learned" and (recipe is None or row_recipe(r) == recipe)]
        ln = sorted(ln, key=lambda r: r["mae_train"])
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


def recipes(path: Path, reuse=()) -> str:
    """Markdown: every learned-kernel recipe in ``path`` (and the ``reuse`` files) per
    scene/distance/S — train and test MAE and their ratios to the tuned 3-constant seed-0 fit, and
    the fit's wall time (for choosing a recipe on the TRAIN ratio; the test ratio is the held-out
    check). Validation rows (``--validate``) are left out: see :func:`select`."""
    rows = _expand_joint([r for r in load_all(path, reuse) if r.get("split") is None])
    lines = ["| scene | d | S | recipe | train MAE | test MAE | train ÷ seed 0 | test ÷ seed 0 | wall s |",
             "|---|---|---|---|---|---|---|---|---|"]
    key = lambda r: (r["S"], r["distance"], r["scene"])
    for r in sorted((r for r in rows if r["kind"] == "learned"), key=lambda r: (*key(r), row_recipe(r))):
        s0 = [x for x in rows if key(x) == key(r) and x["kind"] == "random" and x.get("seed") == 0]
        rt = f"{r['mae_train'] / s0[0]['mae_train']:.3f}" if s0 else "–"
        rv = f"{r['mae_test'] / s0[0]['mae_test']:.3f}" if s0 else "–"
        lines.append(f"| {r['scene']} | {r['distance']} | {r['S']} | `{row_recipe(r)}` | {r['mae_train']:.4f} | "
                     f"{r['mae_test']:.4f} | {rt} | {rv} | {r['wall_s']:.0f} |")
    return "\n".join(lines)


def select(path: Path, reuse=()) -> str:
    """Markdown: the ``--validate`` rows of ``path`` — per case (scene, d, S) each learned recipe's
    validation MAE (the held-out last training view) ÷ the seed-0 3-constant fit's on the same split,
    then per recipe the mean of those ratios over the cases it ran on (all recipes on the same
    cases only) and the chosen one (the lowest mean; train views only went into it)."""
    rows = [r for r in load_all(path, reuse) if r.get("split") == "validate"]
    key = lambda r: (r["scene"], r["distance"], r["S"])
    base = {key(r): r for r in rows if r["kind"] == "random" and r.get("seed") == 0}
    ratio: dict = {}
    for r in rows:
        if r["kind"] == "learned" and key(r) in base:
            b = base[key(r)]
            ratio.setdefault(row_recipe(r), {})[key(r)] = (r["mae_test"] / b["mae_test"], r["mae_train"] / b["mae_train"])
    cases = sorted({c for v in ratio.values() for c in v}, key=lambda c: (c[2], c[1], c[0]))
    lines = ["| recipe | " + " | ".join(f"{c[0]} {c[1]}" for c in cases) + " | mean val ÷ seed 0 | mean fit-views ÷ seed 0 |",
             "|---|" + "---|" * (len(cases) + 2)]
    means = {}
    for rec, v in sorted(ratio.items()):
        cells = [f"{v[c][0]:.3f}" if c in v else "–" for c in cases]
        full = all(c in v for c in cases)
        mv = sum(v[c][0] for c in v) / len(v)
        mt = sum(v[c][1] for c in v) / len(v)
        if full:
            means[rec] = mv
        lines.append(f"| `{rec}` | " + " | ".join(cells) + f" | {mv:.3f}{'' if full else ' (partial)'} | {mt:.3f} |")
    if means:
        best = min(means, key=means.get)
        lines.append(f"\nchosen (lowest mean validation ratio over all {len(cases)} cases): `{best}` ({means[best]:.3f})")
    # the same recipe over several row-band draws (#s<n>, --learn-seed): its ratios averaged over the draws
    groups: dict = {}
    for rec in means:
        groups.setdefault(rec.split("#s")[0], []).append(rec)
    if any(len(g) > 1 for g in groups.values()):
        n = max(len(g) for g in groups.values())
        lines += ["", f"| recipe (mean over its row-band draws) | draws | " + " | ".join(f"{c[0]} {c[1]}" for c in cases)
                  + " | mean val ÷ seed 0 | spread of the draws' means |", "|---|---|" + "---|" * (len(cases) + 2)]
        gm = {}
        for base, recs in sorted(groups.items()):
            per = [sum(ratio[r][c][0] for r in recs) / len(recs) for c in cases]
            gm[base] = sum(per) / len(per)
            ms = [means[r] for r in recs]
            lines.append(f"| `{base}` | {len(recs)} | " + " | ".join(f"{x:.3f}" for x in per)
                         + f" | {gm[base]:.3f} | {min(ms):.3f} … {max(ms):.3f} |")
        full = {b: gm[b] for b in gm if len(groups[b]) == n}
        best = min(full, key=full.get)
        lines.append(f"\nchosen over {n} draws (lowest mean): `{best}` ({full[best]:.3f})")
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
    ap.add_argument("--learn-from", default="fibonacci_cosine", choices=KERNEL_PATTERNS,
                    help="start kernel of the learned fit (its tuned constants are the start too; random = seed 0)")
    ap.add_argument("--learn-lr", type=float, default=0.05)
    ap.add_argument("--learn-steps", type=int, default=200)
    ap.add_argument("--learn-lookup", default="bilinear", choices=("bilinear", "nearest"),
                    help="lookup while fitting the kernel (bilinear: gradients through the sample positions)")
    ap.add_argument("--learn-tau", nargs=2, type=float, default=[0.05, 0.005], metavar=("START", "END"),
                    help="tau schedule of the learned fit (wider than the 3-constant fit's 0.005 -> 0.0005)")
    ap.add_argument("--learn-polish", type=int, default=100, metavar="N",
                    help="then N more steps of all five parameters with the nearest lookup, tau 0.005 -> 0.0005 (0: none)")
    ap.add_argument("--learn-fraction", type=float, default=1.0, metavar="F",
                    help="fit.pixel_fraction of both learned stages: each Adam step on random row bands "
                         "covering ~F of each view (1: whole images)")
    ap.add_argument("--learn-reg", type=float, default=0.0, metavar="LAMBDA",
                    help="[fit] kernel_reg of both learned stages (penalty towards each stage's start kernel/"
                         "weights; 0: none); part of the recipe name (~reg<LAMBDA>)")
    ap.add_argument("--learn-no-weights", action="store_true",
                    help="fit the kernel without the per-sample weights (fewer free parameters; recipe suffix -weights)")
    ap.add_argument("--learn-noise", action="store_true",
                    help="also fit the 4x4 rotation-noise tile (16 angles, from the configured tile) in both learned "
                         "stages (experiments/noise_fit.py; recipe suffix +noise)")
    ap.add_argument("--learn-seed", type=int, default=0, metavar="N",
                    help="config seed of the learned stages (the row-band draws; recipe suffix #s<N>): the "
                         "recipe's run-to-run noise")
    ap.add_argument("--validate", action="store_true",
                    help="hold out each training scene's last training view as the test view (a split of the "
                         "TRAIN views, for choosing a recipe; the joint fit drops its held-out scene)")
    ap.add_argument("--select", action="store_true",
                    help="print the --validate rows' recipes (validation MAE ÷ seed 0) of --out and exit")
    ap.add_argument("--reuse", nargs="*", default=[], metavar="FILE",
                    help="results files whose rows count as done / start rows and enter --table (not copied)")
    ap.add_argument("--joint", action="store_true",
                    help="fit on configs/joint_long.toml's split (the three interiors) instead of --scenes; "
                         "tested on their test views and the held-out bunny")
    ap.add_argument("--recipes", action="store_true",
                    help="print every learned-kernel recipe's train/test MAE ÷ seed 0 of --out and exit")
    ap.add_argument("--width", type=int, default=96)
    ap.add_argument("--height", type=int, default=72)
    ap.add_argument("--spp", type=int, default=128)
    ap.add_argument("--steps", type=int, default=30)
    ap.add_argument("--cache-dir", default=".cache/reference")
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    ap.add_argument("--cost", choices=SCENES, help="time the 3-constant vs the learned fit on this scene instead")
    ap.add_argument("--repeats", type=int, default=3, help="--cost: interleaved repeats (medians reported)")
    ap.add_argument("--clock", choices=("wall", "cpu"), default="wall",
                    help="--cost: wall time, or process CPU time (use with --threads 1 on a shared machine)")
    a = ap.parse_args(argv)
    if a.learn_reg < 0 or not math.isfinite(a.learn_reg):
        ap.error(f"--learn-reg: expected a finite value >= 0, got {a.learn_reg}")
    if a.table:
        print(table(Path(a.out), arg_recipe(a), a.reuse))
        return 0
    if a.recipes:
        print(recipes(Path(a.out), a.reuse))
        return 0
    if a.select:
        print(select(Path(a.out), a.reuse))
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
    print(select(Path(a.out), a.reuse) if a.validate else table(Path(a.out), arg_recipe(a), a.reuse))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
