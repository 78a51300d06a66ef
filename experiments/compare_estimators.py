#!/usr/bin/env python
"""Compare AO estimators against the ray-traced reference (issue 13's comparison): classic SSAO
(baseline, tuned, learned kernel), XeGTAO (defaults, XeGTAO-style grid search over 2 settings,
tuned by gradient), each with and without a guard band, and the brute-force ray-marched yardstick.

**Data.** Per case the bundled config ``configs/<scene>_long.toml`` (``--rel 0.1``) or
``configs/<scene>_short.toml`` (``--rel 0.02``; another ``--rel`` takes the long config with
``reference.distance`` replaced): its train/test split of the scene's cameras, ``d = rel ·
scene.scale``, S = 32, LearnOpenGL's kernel of seed 0, the 4×4 box blur after every estimator, at
``--size`` with ``--spp`` reference rays (G-buffers and references built and cached per view by
:func:`ssao_torch.fit.dataset.build_dataset`, under ``--cache-dir``). ``--joint``: the cases
``joint_long`` / ``joint_short`` (configs/joint_*.toml): one parameter set fitted on the training
views of the three interiors together, tested on every view of the held-out bunny (``test``) and
on the interiors' held-out views (``test_interiors``).

**Metrics** over covered pixels, all views of a split pooled: MAE, RMSE, PSNR (peak 1), mean error
(positive: too bright), evaluated with the shipped shaders (τ = 0, the config's ``eval_lookup``,
nearest). ``train`` = the training views (what the fits see), ``test`` = the held-out views (never
seen by any fit, any start grid or any selection).

**Estimators** (every fit is :func:`ssao_torch.fit.optimizers.fit`, the repository's fitter, which
selects its result by the hard training loss among candidates that include its start — so a tuned
estimator is never worse than its own start on the training views):

* ``no_ao``: AO = 1 everywhere (no occlusion): the score of an estimator switched off — an L1 fit
  on views that are mostly unoccluded (short d) can get close to it;
* ``ssao_baseline``: LearnOpenGL's settings scaled to d (radius d, bias 0.05 d, power 1);
* ``ssao_tuned``: radius/d, bias/d, power fitted with the config's own recipe (48-point start grid
  on the hard training L1, then ``--ssao-steps`` Adam steps, lr 0.1, L1, nearest, τ 0.005 → 0.0005);
* ``ssao_tuned_guard``: those values evaluated on guard-band G-buffers; ``ssao_tuned_guard_fit``:
  the recipe run on guard-band G-buffers;
* ``ssao_learned``: the kernel and per-sample weights fitted with the three constants from the
  ``ssao_tuned`` fit (issue 12's recipe: Adam ``--learn-steps``, lr 0.05, bilinear, τ 0.05 → 0.005);
* ``gtao_default``: XeGTAO's defaults with Radius = d, High (3×3), and ``gtao_default_guard``;
* ``gtao_grid``: XeGTAO's AutoTuneTool over RadiusMultiplier ∈ [0.9, 2] × FalloffRange ∈ [0, 0.95],
  ``--grid-steps`` per setting, ``--grid-passes`` narrowing passes, on the training MSE;
* ``gtao_tuned``: the six GTAO settings fitted from XeGTAO's defaults (``--gtao-steps`` Adam steps,
  ``--gtao-lr`` (default 0.2, chosen on the training MAE: lower than lr 0.05 or 0.1 in 8 of the 10
  cases — at short d the fit has a long way to go toward "AO off"), L1, ``--gtao-lookup`` while fitting, τ ``--gtao-tau`` START END in cosine units,
  geometric; ``--gtao-grid``: start from the best of the 729-point ``GTAO_INIT_GRID`` instead);
* ``gtao_tuned_guard``: those values on guard-band G-buffers; ``gtao_tuned_guard_fit``: fitted on
  guard-band G-buffers (``--guard`` per side, a fraction of each dimension);
* ``--guard-fit-from``: where the two ``*_tuned_guard_fit`` fits start. ``defaults`` (the default;
  how the committed results were made) runs the same recipe as ``*_tuned``: GTAO from XeGTAO's
  defaults (or ``--gtao-grid``), SSAO from its 48-point start grid. ``tuned`` starts them at the
  plain ``*_tuned`` fit's values (``fit.init`` = those values, no start grid; the same steps, lr and
  τ otherwise). The fitter keeps its start among its candidates (by its hard training loss), so
  the refit is then never worse on the guard-band training views than ``*_tuned_guard``, up to
  float rounding (the start's encode/decode; the fitter's pseudo-Huber L1 vs the MAE). The
  guard-fit rows record it (``guard_fit_from``);
* ``raymarch`` / ``raymarch_guard``: the yardstick, ``RaymarchSettings.scaled(d)`` (thickness
  0.2 d, ``--rays`` rays, 12 steps), not fitted.

Each estimator's row is appended to ``--out``/results.json as soon as it is measured (and to
``--result`` when given), so an interrupted run keeps its data; ``--resume`` skips the finished
cases of an existing results.json. Wall and process-CPU times are recorded per fit (``fit_s``,
``fit_cpu_s``, ``fit_evals``) and per test-view forward (``test_forward_s``)::

    python experiments/compare_estimators.py --out runs/compare --threads 1 --size 128 96 --spp 512 \\
        --scenes sponza living_room cornell_box bunny --rel 0.1 0.02 --joint \\
        --result experiments/results/compare_estimators_128x96.json
    python experiments/compare_estimators.py --table experiments/results/compare_estimators_128x96.json

Writes ``results.json``, ``table.md`` and per case a side-by-side PNG of the first test view
(reference | SSAO tuned | GTAO default | GTAO tuned | GTAO tuned on guard band | ray-marched + guard).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import math
import platform
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from ssao_torch import images  # noqa: E402
from ssao_torch.fit.config import CONFIG_DIR, load_config  # noqa: E402
from ssao_torch.fit.dataset import ViewSet, build_dataset  # noqa: E402
from ssao_torch.fit.gtao_params import GTAO_PARAMS, GTAO_SEARCH, gtao_baseline_params  # noqa: E402
from ssao_torch.fit.metrics import evaluate  # noqa: E402
from ssao_torch.fit.model import apply_blur, render  # noqa: E402
from ssao_torch.fit.optimizers import fit  # noqa: E402
from ssao_torch.fit.params import as_value_tensors, baseline_params  # noqa: E402
from ssao_torch.guard import crop  # noqa: E402
from ssao_torch.raymarch import RaymarchSettings, raymarch_ao  # noqa: E402

SCENES = ("sponza", "living_room", "cornell_box", "bunny")
INTERIORS = ("sponza", "living_room", "cornell_box")
NAMED_REL = {0.1: "long", 0.02: "short"}
ESTIMATORS = ("no_ao", "ssao_baseline", "ssao_tuned", "ssao_tuned_guard", "ssao_tuned_guard_fit", "ssao_learned",
              "gtao_default", "gtao_default_guard", "gtao_grid", "gtao_tuned", "gtao_tuned_guard",
              "gtao_tuned_guard_fit", "raymarch", "raymarch_guard")
PANEL = ("ssao_tuned", "gtao_default", "gtao_tuned", "gtao_tuned_guard_fit", "raymarch_guard")


class UserError(Exception):
    """A bad command line: printed as one line, exit status 2."""


# ------------------------------------------------------------------------------------------ data
def plain(vs: ViewSet | None) -> ViewSet | None:
    """The views without their guard-band G-buffer (the estimator runs on the view itself)."""
    return None if vs is None else dataclasses.replace(vs, guard_gbuffer=None, guard_band=None)


def metrics(pred: torch.Tensor, vs: ViewSet) -> dict:
    """MAE, RMSE, PSNR (peak 1), mean error and pixel count over the covered pixels of ``vs``
    (``pred``: ``(B, 1, H, W)``, its views pooled)."""
    m = evaluate(pred, vs.reference.to(pred.dtype), vs.mask)
    m["psnr"] = 10.0 * math.log10(1.0 / max(m["rmse"] ** 2, 1e-12))
    return m


def case_configs(case: str, rel: float, a) -> tuple[object, object]:
    """``(ssao_cfg, gtao_cfg)`` of a case (a scene name or ``"joint"``) at ``d = rel · scale``."""
    kind = NAMED_REL.get(rel)
    stem = f"{case}_{kind or 'long'}"
    path = CONFIG_DIR / f"{stem}.toml"
    if not path.is_file():
        raise UserError(f"--scenes: no bundled config {path.name} for scene {case!r}")
    cfg = load_config(path).replace(
        name=f"cmp_{case}_{kind or rel}", data={"width": a.size[0], "height": a.size[1], "guard_band": a.guard},
        reference={"distance": rel, "spp": a.spp, "cache_dir": a.cache_dir}, fit={"steps": a.ssao_steps})
    t0, t1 = a.gtao_tau
    gcfg = cfg.replace(ssao={"method": "gtao"}, gtao={"quality": a.gtao_quality, "noise": a.gtao_noise},
                       fit={"params": list(GTAO_PARAMS), "init": gtao_init(a), "init_grid": bool(a.gtao_grid),
                            "lr": a.gtao_lr,
                            "steps": a.gtao_steps, "lookup": a.gtao_lookup, "tau_start": t0, "tau_end": t1,
                            "tau_schedule": "constant" if t0 == t1 else "geometric"})
    return cfg, gcfg


def gtao_init(a) -> dict:
    """The GTAO fits' start over XeGTAO's defaults: ``--gtao-toc0`` > 0 starts
    thin_occluder_compensation there (at XeGTAO's 0 its θ = softplus⁻¹(0) lies beyond the
    parametrisation's clamp, so its gradient is 0 and the fit never moves it)."""
    return {"thin_occluder_compensation": a.gtao_toc0} if a.gtao_toc0 > 0 else {}


# ------------------------------------------------------------------------------------- estimators
def shaded(values: dict, vs: ViewSet, cfg) -> torch.Tensor:
    """The shipped estimator (τ = 0, ``eval_lookup``) of ``cfg`` with relative ``values``, blurred;
    on the guard-band G-buffer when ``vs`` carries one."""
    if cfg.ssao.method == "gtao":
        vals = {k: torch.tensor(float(values[k])) for k in GTAO_PARAMS}
    else:
        vals = as_value_tensors(values)
    with torch.no_grad():
        return render(vals, vs, cfg, tau=0.0, lookup=cfg.ssao.eval_lookup)


def raymarched(vs: ViewSet, cfg, rays: int) -> torch.Tensor:
    """The yardstick on ``vs`` (guard band when it carries one), per-view radius ``d``, blurred."""
    d = vs.distance
    s = RaymarchSettings(radius=d, thickness=0.2 * d, bias=0.01 * d, rays=rays, steps=12)  # = scaled(d), per view
    g = vs.gbuffer if vs.guard_gbuffer is None else vs.guard_gbuffer
    with torch.no_grad():
        ao = raymarch_ao(g, s)
        if vs.guard_gbuffer is not None:
            ao = crop(ao, vs.guard_band)
        return apply_blur(ao, cfg.ssao.blur, vs.gbuffer)


def timed_fit(cfg, train: ViewSet) -> tuple[dict, dict]:
    """The repository's fitter on ``train``: its values and ``{fit_s, fit_cpu_s, fit_evals, status}``."""
    w0, c0 = time.perf_counter(), time.process_time()
    o = fit(cfg, train, progress=False)
    return o.values, {"fit_s": time.perf_counter() - w0, "fit_cpu_s": time.process_time() - c0,
                      "fit_evals": o.n_evals, "fit_status": o.status}


def grid_search_gtao(gcfg, train: ViewSet, steps: int, passes: int) -> tuple[dict, dict]:
    """XeGTAO's AutoTuneTool: a ``steps × steps`` grid over RadiusMultiplier × FalloffRange (the
    other settings at XeGTAO's defaults, Radius = d) on the mean training MSE, each pass narrowed
    to ±1 grid cell around the best point."""
    w0, c0 = time.perf_counter(), time.process_time()
    lo = {k: v[0] for k, v in GTAO_SEARCH.items()}
    hi = {k: v[1] for k, v in GTAO_SEARCH.items()}
    best, best_v, n = math.inf, gtao_baseline_params(), 0
    for _ in range(passes):
        axes = {k: [lo[k] + (hi[k] - lo[k]) * i / max(steps - 1, 1) for i in range(steps)] for k in GTAO_SEARCH}
        for m in axes["radius_multiplier"]:
            for f in axes["falloff_range"]:
                v = {**gtao_baseline_params(), "radius_multiplier": m, "falloff_range": f}
                e = metrics(shaded(v, train, gcfg), train)["rmse"] ** 2
                n += 1
                if e < best:
                    best, best_v = e, v
        for k in GTAO_SEARCH:
            w = (hi[k] - lo[k]) / max(steps - 1, 1)
            c = best_v[k]
            lo[k], hi[k] = max(GTAO_SEARCH[k][0] * 0.5, c - w), c + w
            if k == "falloff_range":
                lo[k], hi[k] = max(0.0, lo[k]), min(1.0, hi[k])
    return best_v, {"fit_s": time.perf_counter() - w0, "fit_cpu_s": time.process_time() - c0, "fit_evals": n}


# ------------------------------------------------------------------------------------------ runs
def run_case(case: str, rel: float, a, row: dict, save) -> dict:
    """Every estimator of one case into ``row["estimators"]`` (``save()`` after each); returns the
    test-view images of the panel."""
    cfg, gcfg = case_configs(case, rel, a)
    w0 = time.perf_counter()
    ds = build_dataset(cfg)
    row["data_s"] = time.perf_counter() - w0
    train_g, test_g = ds.train, ds.test
    if case == "joint":
        if test_g is None or "bunny" not in test_g.scenes:
            raise UserError("--joint: the joint config holds no bunny test views")
        others = [s for s in dict.fromkeys(test_g.scenes) if s != "bunny"]
        tests = {"test": test_g.select("bunny")}
        if others:
            tests["test_interiors"] = ViewSet.cat([test_g.select(s) for s in others])
    else:
        tests = {"test": test_g}
    splits_g = {"train": train_g, **tests}
    splits = {k: plain(v) for k, v in splits_g.items()}
    row.update({"train_views": list(zip(train_g.scenes, train_g.views)),
                "test_views": {k: list(zip(v.scenes, v.views)) for k, v in tests.items()},
                "d": {s: float(ds.distances[s]) for s in ds.distances},
                "reference_stderr_test": float(tests["test"].stderr[tests["test"].mask].double().mean())})
    imgs = {"reference": tests["test"].reference}

    def record(key, image_fn, guard=False, extra=None):
        src = splits_g if guard else splits
        out = {}
        for split, vs in src.items():
            w = time.perf_counter()
            pred = image_fn(vs)
            if split == "test":
                out["test_forward_s"] = time.perf_counter() - w
                imgs[key] = pred
            out[split] = metrics(pred, vs)
        out.update(extra or {})
        if key.startswith("gtao"):
            out["gtao_fixed"] = {"quality": a.gtao_quality, "noise": a.gtao_noise}
        row["estimators"][key] = out
        t = out["test"]
        print(f"{case:12s} rel={rel:<5} {key:22s} MAE train {out['train']['mae']:.4f} test {t['mae']:.4f} "
              f"RMSE {t['rmse']:.4f} PSNR {t['psnr']:.2f}"
              + (f"  fit {out['fit_s']:.0f} s ({out['fit_evals']} evals)" if "fit_s" in out else ""), flush=True)
        save()

    sel = set(a.estimators)

    def want(k):
        return k in sel

    base = baseline_params()
    if want("no_ao"):  # the trivial estimator (AO = 1 everywhere): what an estimator switched off scores
        record("no_ao", lambda vs: torch.ones_like(vs.reference))
    if want("ssao_baseline"):
        record("ssao_baseline", lambda vs: shaded(base, vs, cfg), extra={"values": base})
    def tuned_rows(prefix: str, c, extra: dict, also_needed: bool = False):
        """``<prefix>_tuned`` (fitted on the train views), ``_tuned_guard`` (the same values on
        guard-band G-buffers) and ``_tuned_guard_fit`` (fitted on those); the tuned values."""
        vals = None
        warm = a.guard_fit_from == "tuned" and want(f"{prefix}_tuned_guard_fit")
        if also_needed or warm or sel & {f"{prefix}_tuned", f"{prefix}_tuned_guard"}:
            vals, info = timed_fit(c, splits["train"])
            info.update(extra)
            if want(f"{prefix}_tuned"):
                record(f"{prefix}_tuned", lambda vs: shaded(vals, vs, c), extra={"values": vals, **info})
            if want(f"{prefix}_tuned_guard"):
                record(f"{prefix}_tuned_guard", lambda vs: shaded(vals, vs, c), guard=True, extra={"values": vals})
        if want(f"{prefix}_tuned_guard_fit"):
            # --guard-fit-from tuned: the refit starts at the plain fit's values (no start grid)
            cg = c.replace(fit={"init": {k: float(vals[k]) for k in c.fit.params}, "init_grid": False}) if warm else c
            vg, info = timed_fit(cg, splits_g["train"])
            info.update(extra)
            info["guard_fit_from"] = a.guard_fit_from
            record(f"{prefix}_tuned_guard_fit", lambda vs: shaded(vg, vs, c), guard=True, extra={"values": vg, **info})
        return vals

    sv = tuned_rows("ssao", cfg, {}, also_needed="ssao_learned" in sel)
    if want("ssao_learned"):
        lcfg = cfg.replace(fit={"params": ["radius", "bias", "power", "kernel", "weights"],
                                "init": {k: sv[k] for k in ("radius", "bias", "power")}, "init_grid": False,
                                "lr": 0.05, "steps": a.learn_steps, "lookup": "bilinear", "tau_start": 0.05,
                                "tau_end": 0.005, "tau_schedule": "geometric"})
        lv, info = timed_fit(lcfg, splits["train"])
        record("ssao_learned", lambda vs: shaded(lv, vs, lcfg),
               extra={"values": {k: lv[k] for k in ("radius", "bias", "power")}, **info})
    gd = gtao_baseline_params()
    if want("gtao_default"):
        record("gtao_default", lambda vs: shaded(gd, vs, gcfg), extra={"values": gd})
    if want("gtao_default_guard"):
        record("gtao_default_guard", lambda vs: shaded(gd, vs, gcfg), guard=True, extra={"values": gd})
    if want("gtao_grid"):
        gv_grid, info = grid_search_gtao(gcfg, splits["train"], a.grid_steps, a.grid_passes)
        record("gtao_grid", lambda vs: shaded(gv_grid, vs, gcfg), extra={"values": gv_grid, **info})
    info_r = {"recipe": {"steps": a.gtao_steps, "lr": a.gtao_lr, "tau": list(a.gtao_tau), "lookup": a.gtao_lookup,
                         "init_grid": bool(a.gtao_grid), "toc0": a.gtao_toc0, "quality": a.gtao_quality,
                         "noise": a.gtao_noise}}
    tuned_rows("gtao", gcfg, info_r)
    if want("raymarch"):
        record("raymarch", lambda vs: raymarched(vs, cfg, a.rays))
    if want("raymarch_guard"):
        record("raymarch_guard", lambda vs: raymarched(vs, cfg, a.rays), guard=True)
    return imgs, tests["test"].mask


def save_panel(imgs: dict, mask: torch.Tensor, path: Path) -> None:
    keys = ["reference"] + [k for k in PANEL if k in imgs]
    panel = [torch.where(mask[:1], imgs[k][:1].clamp(0, 1), torch.ones_like(imgs[k][:1]))[0] for k in keys]
    images.save_png(images.hstack(panel), path)


# ------------------------------------------------------------------------------------------ table
def _label(row) -> str:
    name = "joint → bunny" if row["case"] == "joint" else row["case"].replace("_", " ")
    return name if row.get("complete", True) else name + " (partial)"


def table(doc: dict) -> str:
    """Markdown: per distance, test MAE (train in brackets) of every estimator × case; test RMSE /
    PSNR; and the issue's targets with their ratios."""
    rows = doc["results"]
    out = []
    for rel in dict.fromkeys(r["rel"] for r in rows):
        rs = [r for r in rows if r["rel"] == rel]
        keys = [k for k in ESTIMATORS if any(k in r["estimators"] for r in rs)]
        name = NAMED_REL.get(rel, str(rel))
        def block(title, cell):
            out.append(f"\n**d = {rel} × scale ({name})**: {title}\n")
            out.append("| estimator | " + " | ".join(_label(r) for r in rs) + " |")
            out.append("|---|" + "---:|" * len(rs))
            for k in keys:
                es = [r["estimators"].get(k) for r in rs]
                out.append(f"| {k} | " + " | ".join("–" if e is None else cell(e) for e in es) + " |")

        block("test MAE (train MAE)", lambda e: f"{e['test']['mae']:.4f} ({e['train']['mae']:.4f})")
        block("test RMSE / PSNR (dB)", lambda e: f"{e['test']['rmse']:.4f} / {e['test']['psnr']:.2f}")
        out.append(f"\n**d = {rel} × scale ({name})**: fit wall time s (process CPU s, evaluations)\n")
        fk = [k for k in keys if any("fit_s" in r["estimators"].get(k, {}) for r in rs)]
        out.append("| fit | " + " | ".join(_label(r) for r in rs) + " |")
        out.append("|---|" + "---:|" * len(rs))
        for k in fk:
            cells = []
            for r in rs:
                e = r["estimators"].get(k, {})
                cells.append("–" if "fit_s" not in e else f"{e['fit_s']:.1f} ({e['fit_cpu_s']:.1f}, {e['fit_evals']})")
            out.append(f"| {k} | " + " | ".join(cells) + " |")
    out.append("\n**Targets** (test MAE ratios; ✓/✗ against the issue's target)\n")
    out.append("| case | d | GTAO tuned ÷ SSAO tuned | GTAO tuned on guard band ÷ SSAO tuned | guard-band gain "
               "(GTAO tuned on guard ÷ GTAO tuned − 1, ≤ −5 %) | GTAO tuned ÷ XeGTAO default | GTAO tuned ÷ grid search "
               "| yardstick + guard ÷ SSAO tuned | SSAO tuned ÷ no AO | SSAO tuned ÷ baseline, train |")
    out.append("|---|---|---:|---:|---:|---:|---:|---:|---:|---:|")
    for r in rows:
        e = r["estimators"]
        tgt = 0.8 if r["rel"] >= 0.05 else 1.0

        def ratio(a, b, split="test"):
            return e[a][split]["mae"] / e[b][split]["mae"] if a in e and b in e else None

        def fmt(x, t=None):
            if x is None:
                return "–"
            return f"{x:.3f}" + ("" if t is None else (" ✓" if x <= t else " ✗"))

        g = ratio("gtao_tuned_guard_fit", "gtao_tuned")
        gain = "–" if g is None else f"{(g - 1) * 100:+.1f} %" + (" ✓" if g <= 0.95 else " ✗")
        out.append(f"| {_label(r)} | {r['rel']} | {fmt(ratio('gtao_tuned', 'ssao_tuned'), tgt)} (≤ {tgt}) | "
                   f"{fmt(ratio('gtao_tuned_guard_fit', 'ssao_tuned'))} | {gain} | "
                   f"{fmt(ratio('gtao_tuned', 'gtao_default'), 1.0)} | {fmt(ratio('gtao_tuned', 'gtao_grid'), 1.0)} | "
                   f"{fmt(ratio('raymarch_guard', 'ssao_tuned'))} | {fmt(ratio('ssao_tuned', 'no_ao'))} | "
                   f"{fmt(ratio('ssao_tuned', 'ssao_baseline', 'train'), 1.0)} |")
    return "\n".join(out) + "\n"


# ------------------------------------------------------------------------------------------ CLI
class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, exit 2
        self.exit(2, f"compare_estimators: error: {message}\n")


def parse(argv):
    ap = _Parser(description=__doc__.splitlines()[0], formatter_class=argparse.RawDescriptionHelpFormatter,
                 epilog="\n".join(__doc__.splitlines()[1:]))
    ap.add_argument("--out", help="run folder (results.json, table.md, PNGs)")
    ap.add_argument("--table", metavar="RESULTS_JSON", help="print the markdown tables of a results file and exit")
    ap.add_argument("--result", help="also write the results JSON here (after every estimator)")
    ap.add_argument("--resume", action="store_true", help="skip the cases already complete in --out/results.json")
    ap.add_argument("--update", action="store_true",
                    help="recompute --estimators in the complete cases of --out/results.json (the other rows kept)")
    ap.add_argument("--scenes", nargs="*", default=list(SCENES), choices=SCENES)
    ap.add_argument("--joint", action="store_true", help="also the joint fit on the interiors, tested on the bunny")
    ap.add_argument("--rel", nargs="+", type=float, default=[0.1, 0.02], help="d / scene.scale (0.1 long, 0.02 short)")
    ap.add_argument("--size", nargs=2, type=int, default=[128, 96], metavar=("W", "H"))
    ap.add_argument("--spp", type=int, default=512)
    ap.add_argument("--cache-dir", default=".cache/reference")
    ap.add_argument("--ssao-steps", type=int, default=60, help="Adam steps of the SSAO recipe (the configs': 60)")
    ap.add_argument("--learn-steps", type=int, default=200)
    ap.add_argument("--gtao-steps", type=int, default=60)
    ap.add_argument("--gtao-lr", type=float, default=0.2)
    ap.add_argument("--gtao-tau", nargs=2, type=float, default=[0.05, 0.05], metavar=("START", "END"))
    ap.add_argument("--gtao-lookup", default="bilinear", choices=("bilinear", "nearest"))
    ap.add_argument("--gtao-grid", action="store_true", help="GTAO fits start from the best of GTAO_INIT_GRID")
    ap.add_argument("--gtao-quality", default="high", choices=("low", "medium", "high", "ultra"),
                    help="GTAO's quality preset (slices x steps: 1x2, 2x2, 3x3, 9x3) of every GTAO row")
    ap.add_argument("--gtao-noise", default="hilbert", choices=("hilbert", "tile4", "none"),
                    help="GTAO's noise: XeGTAO's hilbert, or a 4x4 tile (what the 4x4 box blur averages out)")
    ap.add_argument("--gtao-toc0", type=float, default=0.0,
                    help="start of thin_occluder_compensation in the GTAO fits (XeGTAO's 0: never moved by a fit)")
    ap.add_argument("--grid-steps", type=int, default=10)
    ap.add_argument("--grid-passes", type=int, default=2)
    ap.add_argument("--guard", type=float, default=0.25, help="guard band per side, a fraction of each dimension")
    ap.add_argument("--guard-fit-from", default="defaults", choices=("defaults", "tuned"),
                    help="start of the *_tuned_guard_fit fits: the recipe's own start (defaults) or the plain "
                         "*_tuned fit's values (tuned)")
    ap.add_argument("--rays", type=int, default=64)
    ap.add_argument("--estimators", nargs="+", default=list(ESTIMATORS), choices=ESTIMATORS)
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    a = ap.parse_args(argv)
    if a.table is None and a.out is None:
        ap.error("one of --out or --table is required")
    for k in ("spp", "ssao_steps", "learn_steps", "gtao_steps", "grid_steps", "grid_passes", "rays"):
        if getattr(a, k) < 1:
            ap.error(f"--{k.replace('_', '-')}: expected an integer >= 1, got {getattr(a, k)}")
    if min(a.size) < 4:
        ap.error(f"--size: expected W H >= 4, got {a.size}")
    if not all(math.isfinite(r) and 0 < r <= 100 for r in a.rel):
        ap.error(f"--rel: expected values in (0, 100], got {a.rel}")
    if not (math.isfinite(a.guard) and 0 <= a.guard <= 4):
        ap.error(f"--guard: expected a fraction in [0, 4], got {a.guard}")
    if not a.scenes and not a.joint:
        ap.error("--scenes: expected at least one scene (or --joint)")
    return a


def main(argv=None) -> int:
    a = parse(argv)
    if a.table:
        p = Path(a.table)
        try:
            doc = json.loads(p.read_text())
        except (OSError, ValueError) as e:
            print(f"compare_estimators: error: --table: cannot read {p}: {e}", file=sys.stderr)
            return 2
        print(table(doc))
        return 0
    if a.threads:
        torch.set_num_threads(a.threads)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    res_path = out / "results.json"
    doc = {"args": vars(a), "torch": torch.__version__, "threads": torch.get_num_threads(),
           "machine": platform.machine(), "results": []}
    if (a.resume or a.update) and res_path.is_file():
        old = json.loads(res_path.read_text())
        # --resume reruns an unfinished case; --update keeps it as it is, adding the named rows
        doc["results"] = [r for r in old.get("results", []) if r.get("complete") or a.update]
        if a.update:
            doc["updates"] = old.get("updates", []) + [vars(a)]
            doc["args"] = old.get("args", doc["args"])

    def save():
        text = json.dumps(doc, indent=1)
        res_path.write_text(text)
        if a.result:
            Path(a.result).parent.mkdir(parents=True, exist_ok=True)
            Path(a.result).write_text(text)

    cases = [(rel, s) for rel in a.rel for s in a.scenes]
    # the order of the priorities: interiors at every distance, then the bunny, then the joint
    cases = sorted(cases, key=lambda c: (c[1] == "bunny", a.rel.index(c[0])))
    if a.joint:
        cases += [(rel, "joint") for rel in a.rel]
    done = {(r["case"], r["rel"]): r for r in doc["results"]}
    try:
        for rel, case in cases:
            if (case, rel) in done and not a.update:
                continue
            if (case, rel) in done:
                row = done[(case, rel)]
                if row["size"] != list(a.size) or row["spp"] != a.spp:
                    raise UserError(f"--update: the case {case} rel={rel} in {res_path} is at {row['size']}, spp "
                                    f"{row['spp']}, not {list(a.size)}, spp {a.spp}")
                was_complete, row["complete"] = row["complete"], False
            else:
                row = {"case": case, "rel": rel, "size": list(a.size), "spp": a.spp, "estimators": {},
                       "complete": False}
                doc["results"].append(row)
            w0 = time.perf_counter()
            imgs, mask = run_case(case, rel, a, row, save)
            if (case, rel) in done:
                row["complete"] = was_complete
            else:
                row["case_s"] = time.perf_counter() - w0
                row["complete"] = True
            save()
            if any(k in imgs for k in PANEL):  # an --update of other rows keeps the case's panel
                save_panel(imgs, mask, out / f"{case}_{NAMED_REL.get(rel, rel)}.png")
    except UserError as e:
        print(f"compare_estimators: error: {e}", file=sys.stderr)
        return 2
    text = table(doc)
    (out / "table.md").write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
