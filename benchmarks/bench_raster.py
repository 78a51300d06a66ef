"""Benchmark of the torch rasterizer (:func:`ssao_torch.raster.rasterize_fragments` / ``rasterize``).

Cases: Sponza (66k triangles, ``load_scene("sponza")`` camera 0) and the staircase (262k
triangles, ``/work/shared/scenes/staircase_wig42.ply`` with its source camera) at 512×512 and
1024×768. Each case runs in a fresh subprocess so that its peak RSS (``resource.getrusage``
``ru_maxrss``) growth over the loaded-mesh baseline is the rasterizer's own peak memory.

Reported per case: the first-call time, the median (and min/max) of ``--repeats`` warm calls of
``rasterize_fragments`` (visibility) and of ``rasterize`` (the full G-buffer), the peak RSS delta,
and, measured in the same process, the ratio of the warm median to a fixed calibration workload
(20 passes of a 16M-element float64 multiply-add) so that runs on busy machines can be compared.

    python benchmarks/bench_raster.py [--repeats 5] [--cases sponza_1024x768,...] [--threads N]

Writes ``benchmarks/results/raster.json`` and prints a table. Targets (from the issue): Sponza
1024×768 ≤ 0.5 s warm, staircase 1024×768 ≤ 2 s, peak memory ≤ 3 GB.

On a shared, oversubscribed machine, torch's intra-op threads stall each other (every one of the
few thousand small ops ends in a barrier): compare ``--threads 1`` with the default there.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

STAIRCASE = Path("/work/shared/scenes/staircase_wig42.ply")
STAIRCASE_CAM = dict(eye=(0.03242, 1.5267, 4.8820), target=(0.02477, 1.5718, 3.8830),
                     up=(0.000345, 0.99898, 0.04505), fov_y=58.54)
SIZES = {"512x512": (512, 512), "1024x768": (1024, 768)}
SCENES = ("sponza", "staircase")


def _scene(name: str, W: int, H: int):
    from ssao_torch.camera import Camera
    from ssao_torch.mesh import load_mesh
    from ssao_torch.scenes import load_scene

    if name == "sponza":
        sc = load_scene("sponza")
        return sc.mesh, sc.camera(W, H, views=[0])
    if name == "staircase":
        if not STAIRCASE.is_file():
            raise FileNotFoundError(f"staircase mesh not found at {STAIRCASE}")
        return load_mesh(STAIRCASE), Camera.look_at(width=W, height=H, **STAIRCASE_CAM)
    raise ValueError(f"scene: expected one of {SCENES}, got {name!r}")


def _maxrss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux: KiB


def _calibration() -> float:
    import torch

    a = torch.rand(1 << 24, dtype=torch.float64)
    b = torch.rand(1 << 24, dtype=torch.float64)

    def run():
        c = a
        for _ in range(20):
            c = c * b + a
        return c

    run()
    ts = []
    for _ in range(3):
        t0 = time.perf_counter()
        run()
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts)


def child(case: str, repeats: int, threads: int | None) -> dict:
    import torch

    if threads:
        torch.set_num_threads(threads)
    from ssao_torch.raster import rasterize, rasterize_fragments

    scene, size = case.split("_")
    W, H = SIZES[size]
    mesh, cam = _scene(scene, W, H)
    base = _maxrss_mb()
    t0 = time.perf_counter()
    frag = rasterize_fragments(mesh, cam)
    first = time.perf_counter() - t0
    peak_vis = _maxrss_mb()
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        rasterize_fragments(mesh, cam)
        ts.append(time.perf_counter() - t0)
    tg = []
    for _ in range(max(1, repeats // 2 + 1)):
        t0 = time.perf_counter()
        g = rasterize(mesh, cam)
        tg.append(time.perf_counter() - t0)
    peak = _maxrss_mb()
    calib = _calibration()
    med = statistics.median(ts)
    return {
        "case": case, "scene": scene, "width": W, "height": H, "faces": mesh.num_faces,
        "threads": torch.get_num_threads(), "coverage": float(frag.mask.float().mean()),
        "first_call_s": first, "fragments_median_s": med, "fragments_min_s": min(ts),
        "fragments_max_s": max(ts), "fragments_runs_s": ts,
        "gbuffer_median_s": statistics.median(tg), "gbuffer_runs_s": tg,
        "baseline_rss_mb": base, "peak_rss_delta_fragments_mb": peak_vis - base,
        "peak_rss_delta_mb": peak - base, "calibration_s": calib,
        "fragments_over_calibration": med / calib,
        "finite": bool(torch.isfinite(g.position).all() and torch.isfinite(g.normal).all()),
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=5, help="warm runs per case (median reported), >= 5")
    ap.add_argument("--cases", default=",".join(f"{s}_{z}" for s in SCENES for z in SIZES),
                    help="comma-separated scene_size cases")
    ap.add_argument("--threads", type=int, default=None, help="torch.set_num_threads in each case")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "raster.json"))
    ap.add_argument("--child", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child:
        print(json.dumps(child(args.child, args.repeats, args.threads)))
        return 0
    if args.repeats < 5:
        ap.error(f"--repeats: expected >= 5, got {args.repeats}")
    rows = []
    for case in args.cases.split(","):
        cmd = [sys.executable, __file__, "--child", case, "--repeats", str(args.repeats)]
        if args.threads:
            cmd += ["--threads", str(args.threads)]
        r = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT)
        if r.returncode != 0:
            print(f"{case}: FAILED\n{r.stderr[-2000:]}", file=sys.stderr)
            rows.append({"case": case, "error": r.stderr[-2000:]})
            continue
        rows.append(json.loads(r.stdout.strip().splitlines()[-1]))
    import torch

    out = {"benchmark": "raster", "torch": torch.__version__, "python": platform.python_version(),
           "machine": platform.machine(), "cpu_count": os.cpu_count(),
           "load_average": os.getloadavg(), "repeats": args.repeats,
           "targets": {"sponza_1024x768_s": 0.5, "staircase_1024x768_s": 2.0, "peak_rss_gb": 3.0},
           "results": rows}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(out, indent=2))
    hdr = (f"{'case':<20}{'faces':>8}{'first s':>9}{'vis med s':>11}{'vis min s':>11}{'gbuf med s':>12}"
           f"{'peak MB':>9}{'/calib':>8}")
    print(hdr)
    print("-" * len(hdr))
    for r in rows:
        if "error" in r:
            print(f"{r['case']:<20} FAILED")
            continue
        print(f"{r['case']:<20}{r['faces']:>8}{r['first_call_s']:>9.3f}{r['fragments_median_s']:>11.3f}"
              f"{r['fragments_min_s']:>11.3f}{r['gbuffer_median_s']:>12.3f}{r['peak_rss_delta_mb']:>9.0f}"
              f"{r['fragments_over_calibration']:>8.2f}")
    print(f"load average during the run: {out['load_average']}; wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
