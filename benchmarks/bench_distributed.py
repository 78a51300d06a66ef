"""Benchmark of distributed fitting / reference generation (torchrun, gloo) and of streaming.

1. **2 ranks × 1 thread vs 1 process × 2 threads** (and, as the per-core control, 1 process ×
   1 thread pinned to one core) on this machine, on a 16-view set (Sponza 5,
   bunny 5, Cornell box 3 and living room 3 training views; ``--width``×``--height``, ``--spp``):
   a reference-cache fill from an empty cache, then an Adam fit of ``--steps`` steps (data from
   the cache). Each rank is pinned to one core (``sched_setaffinity``) and runs 1 torch and 1
   Embree thread; the single process runs 2 of each. Per repeat both modes run (alternating
   which goes first); reported: medians, and the per-repeat wall-time ratio single / 2-ranks.
2. **Per-view costs for a scaling model**: rays/s per core of the fill, fit seconds per step
   per view, bytes on the wire per evaluation (:mod:`ssao_torch.fit.distributed`: one broadcast
   of ``6 + P`` float64, an all-gather of ``P + 2`` float64 per rank).
3. **Streaming**: peak RSS (``ru_maxrss``) of a fit of ``--stream-views`` views at
   ``--stream-width``×``--stream-height`` with ``batch_views = --stream-batch`` vs all views at
   once (each in a fresh process, cache filled beforehand; target ≤ 1/4).

    python benchmarks/bench_distributed.py [--repeats 3] [--width 128 --height 96 --spp 32 --steps 10]
        [--stream-views 64 --stream-width 512 --stream-height 384 --stream-batch 8] [--skip-stream]

Writes ``benchmarks/results/distributed.json`` and prints a table. The machine this ran on is
shared (other jobs on the same 2 cores): read the same-run ratios, not the absolute times.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import platform
import resource
import shutil
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

SCENES_16 = [("sponza", [0, 1, 2, 3, 4], []), ("bunny", [0, 1, 2, 3, 4], []), ("cornell_box", [0, 1, 2], [3]),
             ("living_room", [0, 1, 2], [3])]


def _toml_cfg(name, scenes, width, height, spp, steps, cache, batch=0, samples=16) -> str:
    lines = [f'name = "{name}"', "[data]", f"width = {width}", f"height = {height}", f"batch_views = {batch}"]
    for sc, tv, sv in scenes:
        lines += ["[[data.scenes]]", f"scene = {json.dumps(sc)}", f"train_views = {tv}"]
        if sv:
            lines.append(f"test_views = {sv}")
    lines += ["[reference]", "distance = 0.1", f"spp = {spp}", f"cache_dir = {json.dumps(str(cache))}",
              "[ssao]", f"samples = {samples}", "[fit]", 'optimizer = "adam"', f"steps = {steps}",
              f"checkpoint_every = {steps}"]
    return "\n".join(lines) + "\n"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# ------------------------------------------------------------------------------ worker (one process / rank)
def worker(args) -> None:
    import torch

    from ssao_torch.fit import load_config, run_fit
    from ssao_torch.fit.distributed import fill_reference_cache, init_distributed

    ctx = init_distributed()
    if ctx.enabled:
        local = int(os.environ.get("LOCAL_RANK", ctx.rank))
        cores = sorted(os.sched_getaffinity(0))
        os.sched_setaffinity(0, {cores[local % len(cores)]})  # one core per rank
        torch.set_num_threads(1)
    else:
        torch.set_num_threads(args.threads)
        if args.threads == 1:
            os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})  # Embree's default: 1 thread
    cfg = load_config(args.cfg)
    cpu = lambda: (lambda r: r.ru_utime + r.ru_stime)(resource.getrusage(resource.RUSAGE_SELF))
    ctx.barrier()
    t0, c0 = time.perf_counter(), cpu()
    fill_reference_cache(cfg, ctx, progress=False)
    ctx.barrier()
    t_fill, c_fill = time.perf_counter() - t0, cpu() - c0
    t1, c1 = time.perf_counter(), cpu()
    res = run_fit(cfg, args.out, dist=ctx, panels=False, progress=False, hard_trace_points=2, overwrite=True)
    ctx.barrier()
    t_fit_cmd, c_fit = time.perf_counter() - t1, cpu() - c1
    cpus = ctx.gather_objects((c_fill, c_fit))
    if ctx.is_main:
        rays = trace_s = 0
        for p in Path(cfg.reference.cache_dir).glob("*.json"):
            info = json.loads(p.read_text()).get("info", {})
            rays += int(info.get("rays", 0))
            trace_s += float(info.get("wall_s", 0.0))
        d = res.info["distributed"]
        out = {"world_size": ctx.world_size, "fill_s": t_fill, "fit_cmd_s": t_fit_cmd,
               "fill_cpu_s": sum(c[0] for c in cpus), "fit_cmd_cpu_s": sum(c[1] for c in cpus),
               "fit_opt_s": res.outcome.wall_time_s, "steps": res.outcome.steps, "n_evals": res.outcome.n_evals,
               "rays": rays, "views": len(res.info["views"]["train"]), "views_per_rank": [len(v) for v in d["views_per_rank"]],
               "n_params": len(res.outcome.theta), "theta": res.outcome.theta,
               "maxrss_rank0_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}
        Path(args.result).write_text(json.dumps(out))
    ctx.close()


def stream_worker(args) -> None:
    """One fit (fresh process): its peak RSS. ``--stream-eval-only``: the data set as the fit
    builds it and one loss + gradient evaluation (the fit's largest step) instead of a whole run."""
    import torch

    from ssao_torch.fit import load_config, run_fit

    torch.set_num_threads(2)
    cfg = load_config(args.cfg)
    t0 = time.perf_counter()
    if args.stream_eval_only:
        from ssao_torch.fit.dataset import InMemoryViews, StreamedViews, build_views, plan_views
        from ssao_torch.fit.distributed import ShardedObjective
        from ssao_torch.fit.params import ParamSpace

        plan = plan_views(cfg)
        if cfg.data.batch_views > 0:
            _, recs = build_views(plan.train, cfg, scenes=plan.scenes, keep=False, record=True)
            src = StreamedViews(recs, cfg.data.batch_views, cfg, scenes=plan.scenes)
        else:
            src = InMemoryViews(build_views(plan.train, cfg, scenes=plan.scenes)[0])
        space = ParamSpace.from_config(cfg)
        obj = ShardedObjective(cfg, space, src)
        th = space.theta0().requires_grad_(True)
        loss = obj(th, tau=cfg.fit.tau_start, grad=True)
        theta = [float(loss)] + th.grad.tolist()
    else:
        res = run_fit(cfg, args.out, panels=False, progress=False, hard_trace_points=2, overwrite=True)
        theta = res.outcome.theta
    out = {"maxrss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, "wall_s": time.perf_counter() - t0,
           "theta": theta, "batch_views": cfg.data.batch_views, "eval_only": bool(args.stream_eval_only)}
    Path(args.result).write_text(json.dumps(out))


# ------------------------------------------------------------------------------ driver
def _run(cmd, env, timeout=1800):
    p = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=timeout, cwd=ROOT)
    if p.returncode != 0:
        raise RuntimeError(f"{' '.join(map(str, cmd))} failed ({p.returncode}):\n{p.stderr[-3000:]}")
    return p


def _one(mode: str, cfg_path: Path, out: Path, result: Path) -> dict:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    me = [sys.executable, str(Path(__file__).resolve()), "--worker", "--cfg", str(cfg_path), "--out", str(out),
          "--result", str(result)]
    if mode == "2x1":
        env["OMP_NUM_THREADS"] = "1"
        _run([sys.executable, "-m", "torch.distributed.run", "--nnodes", "1", "--nproc_per_node", "2",
              "--master_addr", "127.0.0.1", "--master_port", str(_free_port()), *me[1:]], env)
    else:  # "1xT": one process, T torch + Embree threads (1x1 pinned to one core: the per-core control)
        t = mode.split("x")[1]
        env["OMP_NUM_THREADS"] = t
        _run([*me, "--threads", t], env)
    return json.loads(result.read_text())


def _stream_scene(tmp: Path, n: int) -> Path:
    """A scene file with ``n`` cameras orbiting the bundled Cornell box mesh."""
    from ssao_torch.scenes import load_scene

    base = load_scene("cornell_box")
    mesh = (ROOT / "ssao_torch" / "data" / "scenes" / "cornell_box_original.ply").resolve()
    lines = ['name = "cornell_orbit"', f"mesh = {json.dumps(str(mesh))}", 'kind = "interior"',
             f"scale = {base.scale}", "near = 0.01", "far = 20.0"]
    for i in range(n):
        a = (i / n - 0.5) * 0.8
        lines += ["[[cameras]]", f"eye = [{3.6 * math.sin(a):.6f}, {0.8 + 0.6 * (i % 4) / 3:.6f}, {3.6 * math.cos(a):.6f}]",
                  "target = [0.0, 1.0, 0.0]", "up = [0.0, 1.0, 0.0]", "fov_y = 39.3"]
    p = tmp / "cornell_orbit.toml"
    p.write_text("\n".join(lines) + "\n")
    return p


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--stream-worker", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--cfg"), ap.add_argument("--out"), ap.add_argument("--result")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--width", type=int, default=128)
    ap.add_argument("--height", type=int, default=96)
    ap.add_argument("--spp", type=int, default=32)
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--stream-views", type=int, default=64)
    ap.add_argument("--stream-width", type=int, default=512)
    ap.add_argument("--stream-height", type=int, default=384)
    ap.add_argument("--stream-batch", type=int, default=8)
    ap.add_argument("--stream-spp", type=int, default=4)
    ap.add_argument("--skip-stream", action="store_true")
    ap.add_argument("--stream-eval-only", action="store_true",
                    help="streaming: one loss+gradient evaluation per mode (the fit's peak) instead of whole fits")
    ap.add_argument("--skip-scaling", action="store_true")
    ap.add_argument("--result-name", help="file name under benchmarks/results/ (default distributed.json)")
    args = ap.parse_args()
    if args.worker:
        return worker(args)
    if args.stream_worker:
        return stream_worker(args)

    tmp = Path(tempfile.mkdtemp(prefix="bench_dist_"))
    result: dict = {"machine": {"platform": platform.platform(), "cpus": os.cpu_count(),
                                "note": "shared machine (other jobs on the same cores): same-run ratios only"},
                    "args": {k: v for k, v in vars(args).items() if k not in ("worker", "stream_worker", "cfg", "out",
                                                                              "result")}}
    try:
        if not args.skip_scaling:
            runs = {"2x1": [], "1x2": [], "1x1": []}
            for rep in range(args.repeats):
                order = ["2x1", "1x2", "1x1"] if rep % 2 == 0 else ["1x1", "1x2", "2x1"]
                for mode in order:
                    cache = tmp / f"cache_{rep}_{mode}"
                    cfg = tmp / f"cfg_{rep}_{mode}.toml"
                    cfg.write_text(_toml_cfg("bench16", SCENES_16, args.width, args.height, args.spp, args.steps, cache))
                    r = _one(mode, cfg, tmp / f"run_{rep}_{mode}", tmp / f"res_{rep}_{mode}.json")
                    runs[mode].append(r)
                    print(f"rep {rep} {mode}: fill {r['fill_s']:.2f} s, fit command {r['fit_cmd_s']:.2f} s "
                          f"(optimisation {r['fit_opt_s']:.2f} s, {r['n_evals']} evaluations)", flush=True)
            med = lambda mode, k: statistics.median(r[k] for r in runs[mode])
            ratio = lambda k, m="1x2": statistics.median(a[k] / b[k] for a, b in zip(runs[m], runs["2x1"]))
            r0 = runs["1x2"][0]
            P = r0["n_params"]
            scal = {
                "fill_s": {m: med(m, "fill_s") for m in runs}, "fit_cmd_s": {m: med(m, "fit_cmd_s") for m in runs},
                "fit_opt_s": {m: med(m, "fit_opt_s") for m in runs},
                "fill_cpu_s": {m: med(m, "fill_cpu_s") for m in runs},
                "fit_cmd_cpu_s": {m: med(m, "fit_cmd_cpu_s") for m in runs},
                "ratio_single_over_2ranks": {k: ratio(k) for k in ("fill_s", "fit_cmd_s", "fit_opt_s", "fill_cpu_s",
                                                                    "fit_cmd_cpu_s")},
                "ratio_1x1_over_2ranks": {k: ratio(k, "1x1") for k in ("fill_s", "fit_cmd_s", "fit_opt_s", "fill_cpu_s",
                                                                      "fit_cmd_cpu_s")},
                "rays": r0["rays"], "views": r0["views"], "steps": r0["steps"], "n_evals": r0["n_evals"],
                "views_per_rank": runs["2x1"][0]["views_per_rank"],
                "rays_per_s_per_core_wall": {m: r0["rays"] / (med(m, "fill_s") * 2) for m in runs},
                "rays_per_cpu_s": {m: r0["rays"] / med(m, "fill_cpu_s") for m in runs},
                "fit_cpu_s_per_eval_per_view": {m: med(m, "fit_cmd_cpu_s") / r0["n_evals"] / r0["views"] for m in runs},
                "fit_s_per_step_per_view": {m: med(m, "fit_opt_s") / r0["n_evals"] / r0["views"] for m in runs},
                "bytes_per_evaluation": {"broadcast_float64": 6 + P, "allgather_float64_per_rank": P + 2,
                                         "bytes_2_ranks": 8 * (6 + P) + 8 * (P + 2) * 2},
                "theta_max_abs_diff_2ranks_vs_1": max(abs(a - b) for a, b in zip(runs["2x1"][0]["theta"], r0["theta"])),
                "runs": runs,
            }
            result["scaling"] = scal
            print(f"\n16 views {args.width}x{args.height}, spp {args.spp}, {args.steps} Adam steps; medians of "
                  f"{args.repeats}:")
            print(f"{'':24} {'2 ranks x 1':>12} {'1 proc x 2':>12} {'1 proc x 1':>12} {'1x2/2ranks':>11} "
                  f"{'1x1/2ranks':>11}")
            for k, lab in (("fill_s", "reference fill (s)"), ("fill_cpu_s", "  its CPU (s)"),
                           ("fit_opt_s", "fit optimisation (s)"), ("fit_cmd_s", "fit command (s)"),
                           ("fit_cmd_cpu_s", "  its CPU (s)")):
                print(f"{lab:24} {scal[k]['2x1']:12.2f} {scal[k]['1x2']:12.2f} {scal[k]['1x1']:12.2f} "
                      f"{scal['ratio_single_over_2ranks'][k]:11.2f} {scal['ratio_1x1_over_2ranks'][k]:11.2f}")
            print(f"rays per CPU s: {scal['rays_per_cpu_s']}; fit s/step/view: {scal['fit_s_per_step_per_view']}; "
                  f"bytes/evaluation (2 ranks): {scal['bytes_per_evaluation']['bytes_2_ranks']}")
        if not args.skip_stream:
            scene = _stream_scene(tmp, args.stream_views)
            cache = tmp / "stream_cache"
            sc = [(str(scene), list(range(args.stream_views)), [])]
            env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "2"}
            fill_cfg = tmp / "stream_fill.toml"
            fill_cfg.write_text(_toml_cfg("stream", sc, args.stream_width, args.stream_height, args.stream_spp, 2, cache))
            t0 = time.perf_counter()
            _run([sys.executable, "-m", "ssao_torch.cli", "reference", "--config", str(fill_cfg), "--fill-cache"], env)
            t_fill = time.perf_counter() - t0
            st = {"views": args.stream_views, "width": args.stream_width, "height": args.stream_height,
                  "batch": args.stream_batch, "fill_s": t_fill}
            for b in (0, args.stream_batch):
                c = tmp / f"stream_{b}.toml"
                c.write_text(_toml_cfg("stream", sc, args.stream_width, args.stream_height, args.stream_spp, 2, cache,
                                       batch=b))
                res = tmp / f"stream_{b}.json"
                _run([sys.executable, str(Path(__file__).resolve()), "--stream-worker", "--cfg", str(c), "--out",
                      str(tmp / f"stream_run_{b}"), "--result", str(res),
                      *(["--stream-eval-only"] if args.stream_eval_only else [])], env)
                st[f"batch_{b}"] = json.loads(res.read_text())
                print(f"streaming: batch_views {b}: peak RSS {st[f'batch_{b}']['maxrss_mib']:.0f} MiB, "
                      f"{st[f'batch_{b}']['wall_s']:.1f} s", flush=True)
            st["rss_ratio"] = st[f"batch_{args.stream_batch}"]["maxrss_mib"] / st["batch_0"]["maxrss_mib"]
            st["eval_only"] = bool(args.stream_eval_only)
            st["theta_max_abs_diff"] = max(abs(a - b) for a, b in zip(st["batch_0"]["theta"],
                                                                      st[f"batch_{args.stream_batch}"]["theta"]))
            result["streaming"] = st
            print(f"streaming {args.stream_views} views {args.stream_width}x{args.stream_height}: peak RSS ratio "
                  f"batch {args.stream_batch} / all = {st['rss_ratio']:.3f} (target <= 0.25)")
        out = ROOT / "benchmarks" / "results" / (args.result_name or "distributed.json")
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(result, indent=2))
        print(f"wrote {out}")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
