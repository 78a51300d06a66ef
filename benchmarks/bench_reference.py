"""Benchmark of :func:`ssao_torch.reference.reference_ao` against raw Embree on the same rays.

Scene: Sponza, view 0, 512×384, 256 spp (≈ 49 M AO rays), d = 1.5 and d = inf. The G-buffer's
first hits come from an Embree camera-ray cast through the pixel centres
(:func:`~ssao_torch.reference.embree_gbuffer`; ``--gbuffer raster`` uses ``ssao_torch.raster``).

Per repeat, interleaved so that the ratios see the same machine load:

* ``raw1``: ``embreex`` OCCLUDED on the *same* rays (pre-generated, chunk by chunk), 1 thread;
* ``raw2``: the same with 2 threads (does embreex release the GIL?);
* ``full``: the whole ``reference_ao`` call (hit points, frames, direction generation, tracing,
  counting), with its own breakdown (direction generation vs Embree time, summed over threads).

Reported: medians over repeats of wall times and M rays/s, and the per-repeat ratios
``full_per_core / raw1`` (target ≥ 0.8) and ``full / raw2``. On a shared machine wall times are
noisy; ``cpu ratio`` (raw-1-thread CPU seconds / whole-pass CPU seconds, i.e. the per-core
throughput ratio) and ``cores`` (whole-pass CPU / wall seconds) are the load-robust figures.

    python benchmarks/bench_reference.py [--width 512] [--height 384] [--spp 256] [--repeats 3]

Writes ``benchmarks/results/reference.json`` and prints a table.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import platform
import statistics
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import ssao_torch.reference as R  # noqa: E402
from ssao_torch import load_scene  # noqa: E402


def make_rays(tracer, gb, spp, seed, chunk_rays):
    """The reference's own rays (:meth:`Tracer.pixel_rays`), as a list of ``(origins (n,3),
    directions (n,3), P)`` chunks of ``P`` pixels, and the 1-thread generation time."""
    rays = tracer.pixel_rays(gb, spp, seed)
    N = len(rays)
    P = max(1, chunk_rays // spp)
    chunks = []
    gen_1thread = 0.0
    for lo in range(0, N, P):
        hi = min(N, lo + P)
        t0 = time.perf_counter()
        o, dd = rays.chunk(lo, hi)
        gen_1thread += time.perf_counter() - t0
        chunks.append((o.copy(), dd.copy(), hi - lo))  # contiguous copies, outside the timing
    return chunks, gen_1thread


def raw_pass(tracer, chunks, d, threads, spp):
    def one(c):
        o, dd, P = c
        return int(tracer.occluded(o, dd, d).sum())  # the embreex OCCLUDED call on the same rays

    t0, c0 = time.perf_counter(), time.process_time()
    if threads == 1:
        occ = sum(one(c) for c in chunks)
    else:
        with ThreadPoolExecutor(threads) as ex:
            occ = sum(ex.map(one, chunks))
    return time.perf_counter() - t0, time.process_time() - c0, int(occ)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--width", type=int, default=512)
    ap.add_argument("--height", type=int, default=384)
    ap.add_argument("--spp", type=int, default=256)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--distances", type=str, default="1.5,inf")
    ap.add_argument("--gbuffer", choices=["embree", "raster"], default="embree")
    ap.add_argument("--chunk-rays", type=int, default=1 << 16)
    ap.add_argument("--out", type=str, default=str(ROOT / "benchmarks" / "results" / "reference.json"))
    args = ap.parse_args(argv)

    sc = load_scene("sponza")
    cam = sc.camera(args.width, args.height, views=[0])
    t0 = time.perf_counter()
    if args.gbuffer == "raster":
        from ssao_torch.raster import rasterize

        gb = rasterize(sc.mesh, cam)
    else:
        gb = R.embree_gbuffer(sc.mesh, cam)
    gbuffer_s = time.perf_counter() - t0
    tracer = R.make_tracer(sc.mesh)
    tracer.scene  # build the Embree scene outside the timings
    covered = int(gb.mask.sum())
    threads = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    results = {"scene": "sponza", "view": 0, "width": args.width, "height": args.height, "spp": args.spp,
               "covered_pixels": covered, "rays": covered * args.spp, "threads": threads,
               "gbuffer": args.gbuffer, "gbuffer_s": gbuffer_s, "chunk_rays": args.chunk_rays,
               "machine": {"cpu_count": os.cpu_count(), "platform": platform.platform(),
                           "python": platform.python_version(), "numpy": np.__version__},
               "distances": {}}
    rows = []
    for ds in args.distances.split(","):
        d = math.inf if ds.strip() == "inf" else float(ds)
        chunks, gen1 = make_rays(tracer, gb, args.spp, 0, args.chunk_rays)
        nrays = sum(c[2] for c in chunks) * args.spp
        reps = []
        for r in range(args.repeats):
            t_raw1, c_raw1, occ1 = raw_pass(tracer, chunks, d, 1, args.spp)
            t_raw2, c_raw2, occ2 = raw_pass(tracer, chunks, d, 2, args.spp)
            st = {}
            t1, c1 = time.perf_counter(), time.process_time()
            ao = R.reference_ao(sc.mesh, gb, d, spp=args.spp, seed=0, stats=st, progress=False,
                                chunk_rays=args.chunk_rays)
            t_full, c_full = time.perf_counter() - t1, time.process_time() - c1
            occ_full = int(round(float((1.0 - ao.double()).sum()) * args.spp))
            if st["threads"] != threads:
                raise RuntimeError(f"reference_ao used {st['threads']} threads, expected {threads}")
            if not (occ1 == occ2 == occ_full):
                raise RuntimeError(f"occluded counts differ: raw1 {occ1}, raw2 {occ2}, reference {occ_full}")
            reps.append({"raw1_s": t_raw1, "raw2_s": t_raw2, "full_s": t_full, "raw1_cpu_s": c_raw1,
                         "raw2_cpu_s": c_raw2, "full_cpu_s": c_full, "full_gen_s": st["gen_s"],
                         # load-robust variants: CPU seconds instead of wall seconds
                         "cpu_ratio": c_raw1 / c_full, "full_cores_used": c_full / t_full,
                         "full_trace_s": st["trace_s"],
                         "per_core_ratio": (nrays / t_full / threads) / (nrays / t_raw1),
                         "full_vs_raw2": t_raw2 / t_full, "gil_speedup": t_raw1 / t_raw2})
            print(f"  d={ds} repeat {r}: raw1 {t_raw1:.2f}s raw2 {t_raw2:.2f}s full {t_full:.2f}s", flush=True)
        med = lambda k: statistics.median(x[k] for x in reps)
        summary = {
            "rays": nrays, "occluded_fraction": occ1 / nrays, "gen_1thread_s": gen1,
            "gen_ns_per_ray_1thread": gen1 / nrays * 1e9,
            "raw1_s": med("raw1_s"), "raw2_s": med("raw2_s"), "full_s": med("full_s"),
            "raw1_Mrays_per_s": nrays / med("raw1_s") / 1e6, "raw2_Mrays_per_s": nrays / med("raw2_s") / 1e6,
            "full_Mrays_per_s": nrays / med("full_s") / 1e6,
            "per_core_ratio_median": med("per_core_ratio"), "full_vs_raw2_median": med("full_vs_raw2"),
            "gil_speedup_median": med("gil_speedup"), "cpu_ratio_median": med("cpu_ratio"),
            "full_cores_used_median": med("full_cores_used"),
            "gen_over_trace_median": statistics.median(x["full_gen_s"] / x["full_trace_s"] for x in reps),
            "repeats": reps,
        }
        results["distances"][ds] = summary
        rows.append((ds, summary))
        del chunks
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(results, indent=1))
    print(f"\nSponza {args.width}x{args.height}, {args.spp} spp, {covered} covered px, {threads} threads "
          f"(medians of {args.repeats}; ratios per repeat)")
    print(f"{'d':>5} {'Mrays':>6} {'raw1 M/s':>9} {'raw2 M/s':>9} {'GIL x':>6} {'full s':>7} {'full M/s':>9} "
          f"{'per-core':>9} {'full/raw2':>9} {'gen/trace':>9} {'cpu ratio':>9} {'cores':>6}")
    for ds, s in rows:
        print(f"{ds:>5} {s['rays'] / 1e6:6.1f} {s['raw1_Mrays_per_s']:9.2f} {s['raw2_Mrays_per_s']:9.2f} "
              f"{s['gil_speedup_median']:6.2f} {s['full_s']:7.2f} {s['full_Mrays_per_s']:9.2f} "
              f"{s['per_core_ratio_median']:9.2f} {s['full_vs_raw2_median']:9.2f} {s['gen_over_trace_median']:9.3f} "
              f"{s['cpu_ratio_median']:9.2f} {s['full_cores_used_median']:6.2f}")
    print(f"wrote {out}")
    return results


if __name__ == "__main__":
    main()
