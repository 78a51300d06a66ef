"""Compare AO estimators against the ray-traced reference: classic SSAO (baseline, tuned), XeGTAO
(defaults, XeGTAO-style grid search over 2 settings, tuned by gradient), each with and without a
guard band, and the brute-force ray-marched yardstick.

Per scene and distance (``d = rel · scene.scale``): the scene's cameras, the last one held out
(test), the others the training views; reference = Embree AO with ``max_distance = d``
(:func:`ssao_torch.cache.cached_reference_ao`, cached in ``.cache/reference``). Every estimator's
output goes through LearnOpenGL's 4×4 box blur (the SSAO pipeline's; XeGTAO's own denoiser is not
part of the port). Metrics over covered pixels: MAE, RMSE, PSNR (peak 1), evaluated with the exact
shaders (SSAO: hard range check, nearest; GTAO: nearest, τ = 0).

* ``ssao_baseline``: ``SSAOSettings.scaled(d)``, S = 32, hard, nearest (LearnOpenGL's defaults at d);
* ``ssao_tuned``: radius/d, bias/d, power fitted as the repository's fitter does (48-point start
  grid on the hard training L1, then ``--iters`` Adam steps, L1 loss, τ = 0.005, bilinear);
* ``gtao_default``: ``GTAOSettings.scaled(d)`` (XeGTAO's defaults, Radius = d), High;
* ``gtao_grid``: XeGTAO's AutoTuneTool: RadiusMultiplier ∈ [0.9, 2], FalloffRange ∈ [0, 0.95],
  ``--grid-steps`` per setting, ``--grid-passes`` narrowing passes, on training MSE;
* ``gtao_tuned``: the six GTAO settings fitted with Adam from XeGTAO's defaults (``--iters`` steps,
  L1, τ = 0.05 cosine units, bilinear lookup while fitting);
* ``*_guard``: the same settings on a guard-band G-buffer (``--guard`` per side, fraction);
  ``gtao_tuned_guard`` is fitted on guard-band G-buffers;
* ``raymarch``: the yardstick, ``RaymarchSettings.scaled(d)`` (thickness 0.2 d), not fitted.

    python experiments/compare_estimators.py --out runs/compare [--scenes sponza living_room cornell_box bunny]
        [--rel 0.1 0.02] [--size 128 96] [--spp 128] [--iters 60]

Writes ``results.json``, ``table.md`` and per scene/distance a side-by-side PNG of the test view
(reference | SSAO tuned | GTAO default | GTAO tuned | GTAO tuned + guard | ray-marched).
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import ssao_torch as st  # noqa: E402
from ssao_torch.blur import box_blur_4x4  # noqa: E402
from ssao_torch.cache import cached_reference_ao  # noqa: E402
from ssao_torch.fit.gtao_params import GTAO_PARAMS, GTAO_SEARCH, GTAOParamSpace, gtao_baseline_params  # noqa: E402
from ssao_torch.gtao import GTAOSettings, gtao  # noqa: E402
from ssao_torch.guard import crop, guard_band  # noqa: E402
from ssao_torch.raymarch import RaymarchSettings, raymarch_ao  # noqa: E402
from ssao_torch.settings import SSAOSettings  # noqa: E402

COUNTS = {"evals": 0}


def metrics(ao, ref, mask) -> dict:
    e = (ao - ref)[mask].double()
    mse = float((e * e).mean())
    return {"mae": float(e.abs().mean()), "rmse": math.sqrt(mse), "psnr": 10 * math.log10(1.0 / max(mse, 1e-12))}


class Data:
    """G-buffers (plain and guard band), references and masks of a set of views."""

    def __init__(self, scene, views, W, H, d, spp, guard):
        self.cam = scene.camera(W, H, views=views)
        self.gb = st.rasterize(scene.mesh, self.cam)
        wide, self.band = guard_band(self.cam, guard)
        self.gbw = st.rasterize(scene.mesh, wide)
        self.ref = cached_reference_ao(scene.mesh, self.gb, d, spp=spp, cache_dir=ROOT / ".cache" / "reference")
        self.mask = self.gb.mask
        self.d = d

    def run(self, fn, guard=False):
        COUNTS["evals"] += 1
        if guard:
            return box_blur_4x4(crop(fn(self.gbw), self.band))
        return box_blur_4x4(fn(self.gb))


def ssao_settings(v, d, **kw):
    base = dict(samples=32, range_check="hard", lookup="nearest")
    base.update(kw)
    return SSAOSettings(radius=d * v["radius"], bias=d * v["bias"], power=v["power"], **base)


def fit_ssao(data: Data, iters: int):
    """As the repository's fitter does it (``fit.init_grid`` + Adam): the best of the 48-point
    start grid (radius/d × bias/d × power, hard training L1), then Adam (τ = 0.005, bilinear)."""
    best = None
    for r in (0.5, 1.0, 2.0):
        for b in (0.02, 0.1, 0.25):
            for pw in (0.5, 1.0, 2.0, 4.0):
                s = ssao_settings({"radius": r, "bias": b, "power": pw}, data.d)
                with torch.no_grad():
                    e = float((data.run(lambda g: st.ssao(g, s)) - data.ref)[data.mask].abs().mean())
                if best is None or e < best[0]:
                    best = (e, r, b, pw)
    _, r, b, pw = best
    th = torch.tensor([math.log(r), math.log(math.expm1(b)), math.log(pw)], requires_grad=True)
    opt = torch.optim.Adam([th], lr=0.1)
    for _ in range(iters):
        v = {"radius": th[0].exp(), "bias": torch.nn.functional.softplus(th[1]), "power": th[2].exp()}
        s = ssao_settings(v, data.d, lookup="bilinear", tau=0.005)
        loss = (data.run(lambda g: st.ssao(g, s)) - data.ref)[data.mask].abs().mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    th = th.detach()
    return {"radius": float(th[0].exp()), "bias": float(torch.nn.functional.softplus(th[1])), "power": float(th[2].exp())}


def fit_gtao(data: Data, iters: int, guard=False):
    space = GTAOParamSpace(GTAO_PARAMS, gtao_baseline_params())
    th = space.theta0(torch.float32).requires_grad_(True)
    opt = torch.optim.Adam([th], lr=0.05)
    dist = torch.tensor([data.d])
    for _ in range(iters):
        s = GTAOParamSpace.settings(space.values(th), dist, GTAOSettings(lookup="bilinear", tau=0.05))
        s = s.replace(radius=s.radius[0])
        loss = (data.run(lambda g: gtao(g, s), guard) - data.ref)[data.mask].abs().mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    return space.values_float(th.detach())


def grid_search_gtao(data: Data, steps: int, passes: int):
    """XeGTAO's AutoTuneTool: a grid over RadiusMultiplier × FalloffRange on mean MSE, each pass
    narrowed around the best point (to 2 grid cells in each setting)."""
    lo = {k: v[0] for k, v in GTAO_SEARCH.items()}
    hi = {k: v[1] for k, v in GTAO_SEARCH.items()}
    best, best_v = None, gtao_baseline_params()
    for _ in range(passes):
        axes = {k: [lo[k] + (hi[k] - lo[k]) * i / (steps - 1) for i in range(steps)] for k in GTAO_SEARCH}
        for m in axes["radius_multiplier"]:
            for f in axes["falloff_range"]:
                s = GTAOSettings.scaled(data.d, radius_multiplier=m, falloff_range=f)
                with torch.no_grad():
                    e = float(((data.run(lambda g: gtao(g, s)) - data.ref)[data.mask] ** 2).mean())
                if best is None or e < best:
                    best, best_v = e, {**gtao_baseline_params(), "radius_multiplier": m, "falloff_range": f}
        for k in GTAO_SEARCH:
            w = (hi[k] - lo[k]) / (steps - 1)
            c = best_v[k]
            lo[k], hi[k] = max(GTAO_SEARCH[k][0] * 0.5, c - w), c + w
            if k == "falloff_range":
                lo[k], hi[k] = max(0.0, lo[k]), min(1.0, hi[k])
    return best_v


def gtao_from(v, d):
    return GTAOSettings.scaled(d, **{k: v[k] for k in GTAO_PARAMS if k != "radius"}).replace(radius=d * v["radius"])


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True)
    ap.add_argument("--scenes", nargs="+", default=["sponza", "living_room", "cornell_box"])
    ap.add_argument("--rel", nargs="+", type=float, default=[0.1, 0.02], help="d / scene.scale (long, short)")
    ap.add_argument("--size", nargs=2, type=int, default=[128, 96], metavar=("W", "H"))
    ap.add_argument("--spp", type=int, default=128)
    ap.add_argument("--iters", type=int, default=60)
    ap.add_argument("--grid-steps", type=int, default=10)
    ap.add_argument("--grid-passes", type=int, default=6)
    ap.add_argument("--guard", type=float, default=0.25)
    ap.add_argument("--rays", type=int, default=64)
    a = ap.parse_args(argv)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    W, H = a.size
    results = []
    for name in a.scenes:
        sc = st.load_scene(name)
        n = len(sc.cameras)
        for rel in a.rel:
            d = rel * float(sc.scale)
            train = Data(sc, list(range(n - 1)), W, H, d, a.spp, a.guard)
            test = Data(sc, [n - 1], W, H, d, a.spp, a.guard)
            row = {"scene": name, "rel": rel, "d": d, "estimators": {}}
            imgs = {}

            def record(key, make, guard=False, t_fit=0.0, evals=0, extra=None):
                fn = make()
                t0 = time.perf_counter()
                with torch.no_grad():
                    tr = train.run(fn, guard)
                    te = test.run(fn, guard)
                t_eval = time.perf_counter() - t0
                row["estimators"][key] = {"train": metrics(tr, train.ref, train.mask),
                                          "test": metrics(te, test.ref, test.mask),
                                          "fit_s": t_fit, "fit_evals": evals, "eval_s": t_eval, **(extra or {})}
                imgs[key] = te
                m = row["estimators"][key]
                print(f"{name:12s} d/scale={rel:<5} {key:22s} MAE train {m['train']['mae']:.4f} test "
                      f"{m['test']['mae']:.4f}  ({t_fit:.0f} s fit, {evals} evals)", flush=True)

            b = SSAOSettings.scaled(d, samples=32, range_check="hard", lookup="nearest")
            record("ssao_baseline", lambda: (lambda g: st.ssao(g, b)))
            t0, c0 = time.perf_counter(), COUNTS["evals"]
            sv = fit_ssao(train, a.iters)
            t_s, e_s = time.perf_counter() - t0, COUNTS["evals"] - c0
            s_t = ssao_settings(sv, d)
            record("ssao_tuned", lambda: (lambda g: st.ssao(g, s_t)), t_fit=t_s, evals=e_s, extra={"values": sv})
            record("ssao_tuned_guard", lambda: (lambda g: st.ssao(g, s_t)), guard=True, extra={"values": sv})
            g_d = GTAOSettings.scaled(d)
            record("gtao_default", lambda: (lambda g: gtao(g, g_d)))
            record("gtao_default_guard", lambda: (lambda g: gtao(g, g_d)), guard=True)
            t0, c0 = time.perf_counter(), COUNTS["evals"]
            gv_grid = grid_search_gtao(train, a.grid_steps, a.grid_passes)
            t_g, e_g = time.perf_counter() - t0, COUNTS["evals"] - c0
            g_g = gtao_from(gv_grid, d)
            record("gtao_grid", lambda: (lambda g: gtao(g, g_g)), t_fit=t_g, evals=e_g, extra={"values": gv_grid})
            t0, c0 = time.perf_counter(), COUNTS["evals"]
            gv = fit_gtao(train, a.iters)
            t_t, e_t = time.perf_counter() - t0, COUNTS["evals"] - c0
            g_t = gtao_from(gv, d)
            record("gtao_tuned", lambda: (lambda g: gtao(g, g_t)), t_fit=t_t, evals=e_t, extra={"values": gv})
            record("gtao_tuned_guard", lambda: (lambda g: gtao(g, g_t)), guard=True, extra={"values": gv})
            t0, c0 = time.perf_counter(), COUNTS["evals"]
            gvg = fit_gtao(train, a.iters, guard=True)
            t_tg, e_tg = time.perf_counter() - t0, COUNTS["evals"] - c0
            g_tg = gtao_from(gvg, d)
            record("gtao_tuned_guard_fit", lambda: (lambda g: gtao(g, g_tg)), guard=True, t_fit=t_tg, evals=e_tg,
                   extra={"values": gvg})
            rm = RaymarchSettings.scaled(d, rays=a.rays, steps=12)
            record("raymarch", lambda: (lambda g: raymarch_ao(g, rm)))
            record("raymarch_guard", lambda: (lambda g: raymarch_ao(g, rm)), guard=True)
            results.append(row)
            panel = [test.ref] + [imgs[k] for k in ("ssao_tuned", "gtao_default", "gtao_tuned", "gtao_tuned_guard_fit",
                                                    "raymarch_guard")]
            pm = test.mask
            panel = [torch.where(pm, p.clamp(0, 1), torch.ones_like(p))[0] for p in panel]
            st.images.save_png(st.images.hstack(panel), out / f"{name}_{rel}.png")
            (out / "results.json").write_text(json.dumps({"args": vars(a), "results": results}, indent=2))
    keys = list(results[0]["estimators"]) if results else []
    lines = ["| scene | d/scale | " + " | ".join(keys) + " |", "|---|---:|" + "---:|" * len(keys)]
    for r in results:
        lines.append(f"| {r['scene']} | {r['rel']} | " + " | ".join(
            f"{r['estimators'][k]['test']['mae']:.4f}" for k in keys) + " |")
    (out / "table.md").write_text("Test MAE (held-out view; 4×4 box blur after every estimator)\n\n"
                                  + "\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
