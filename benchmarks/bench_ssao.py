"""Benchmark of :func:`ssao_torch.ssao` against the bare depth lookups it cannot avoid.

Baseline: one ``grid_sample`` of the same ``S·H·W`` points (batch layout: ``(S, 1, H, W)`` input
expanded from the depth image, grid = every pixel centre plus a sample-sized random offset).
Reported as ratios measured in the same run (medians of several repeats; the baseline is timed
three times, interleaved, and its median is used), plus the peak memory of forward+backward at
1024×1024, S = 64 in a fresh subprocess (peak RSS above the inputs). The scene is a synthetic
wavy wall with a box in front (B = 1), radius 0.3 world units at depth ~3.

    python benchmarks/bench_ssao.py [--size 512] [--samples 32] [--repeats 7] [--no-compile]

Writes ``benchmarks/results/ssao.json`` and prints a table.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import time
from pathlib import Path

import torch
import torch.nn.functional as F

ROOT = Path(os.path.abspath(__file__)).parents[1]   # not resolve(): a symlinked copy benchmarks its own tree
sys.path.insert(0, str(ROOT))

from benchmarks._common import median_time as _median_time, synthetic_gbuffer  # noqa: E402
from ssao_torch.conventions import pixel_centers_ndc  # noqa: E402
from ssao_torch.ssao import ssao  # noqa: E402


CLOCK = time.perf_counter  # --clock cpu switches to process CPU time (robust on a shared machine)


def median_time(fn, repeats: int) -> float:
    return _median_time(fn, repeats, clock=CLOCK)


def baseline_lookup(pos, S: int, radius_ndc: float = 0.05, seed: int = 0):
    _, _, H, W = pos.shape
    g = torch.Generator().manual_seed(seed)
    grid = pixel_centers_ndc(H, W, dtype=pos.dtype)
    grid = torch.stack((grid[..., 0], -grid[..., 1]), dim=-1)[None]
    grid = (grid + radius_ndc * (2 * torch.rand(S, H, W, 2, generator=g, dtype=pos.dtype) - 1)).contiguous()
    tex = pos[:, 2:3]

    def run():
        return F.grid_sample(tex.expand(S, 1, H, W), grid, mode="bilinear", padding_mode="border",
                             align_corners=False)
    return run


def peak_memory_child(size: int, samples: int) -> dict:
    """Forward+backward in a fresh process; peak resident memory above the inputs (bytes).

    Linux: writing 5 to ``/proc/self/clear_refs`` resets the peak RSS (``VmHWM``) to the current RSS
    after the inputs are built, so the peak counts only what SSAO allocates (on CUDA the same
    figure comes from ``torch.cuda.max_memory_allocated``).
    """
    code = f"""
import gc, json, sys, torch
sys.path.insert(0, {str(ROOT)!r})
from benchmarks._common import synthetic_gbuffer
from ssao_torch.ssao import ssao
def status(key):
    for line in open("/proc/self/status"):
        if line.startswith(key):
            return int(line.split()[1]) * 1024
gb = synthetic_gbuffer({size}, {size})
pos, nrm, P = gb.position, gb.normal, gb.camera.proj
pos.requires_grad_(True); nrm.requires_grad_(True)
r = torch.tensor(0.3, requires_grad=True)
gc.collect()
try:
    open("/proc/self/clear_refs", "w").write("5"); method = "VmHWM after clear_refs"
except OSError:
    method = "VmHWM (not reset)"
base = status("VmRSS:")
ao = ssao(pos, nrm, P, radius=r, samples={samples}, tau=0.05)
ao.mean().backward()
peak = status("VmHWM:")
print(json.dumps({{"input_bytes": (pos.numel() + nrm.numel()) * 4, "rss_before": base, "rss_peak": peak,
                  "method": method}}))
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    d = json.loads(out.stdout.strip().splitlines()[-1])
    d["peak_above_inputs_bytes"] = d["rss_peak"] - d["rss_before"]
    d["size"], d["samples"] = size, samples
    return d


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=512)
    ap.add_argument("--samples", type=int, default=32)
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--no-compile", action="store_true")
    ap.add_argument("--no-memory", action="store_true")
    ap.add_argument("--memory-size", type=int, default=1024)
    ap.add_argument("--memory-samples", type=int, default=64)
    ap.add_argument("--threads", type=int, default=None, help="torch.set_num_threads (default: torch's)")
    ap.add_argument("--clock", choices=["wall", "cpu"], default="wall",
                    help="wall: perf_counter; cpu: process CPU time (sums threads; use with --threads 1 on a "
                         "busy machine, where OpenMP barriers make wall-clock ratios of many small ops unfair)")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "ssao.json"))
    a = ap.parse_args(argv)
    global CLOCK
    CLOCK = time.process_time if a.clock == "cpu" else time.perf_counter
    if a.threads:
        torch.set_num_threads(a.threads)

    H = W = a.size
    S = a.samples
    gb = synthetic_gbuffer(H, W)
    pos, nrm, P = gb.position, gb.normal, gb.camera.proj
    kw = dict(radius=0.3, samples=S)
    rows = {}

    base = baseline_lookup(pos, S)
    rows["baseline_grid_sample"] = median_time(base, a.repeats)

    with torch.no_grad():
        rows["forward_eager"] = median_time(lambda: ssao(pos, nrm, P, **kw), a.repeats)
        rows["forward_eager_nearest"] = median_time(lambda: ssao(pos, nrm, P, lookup="nearest", **kw), a.repeats)
    # interleave the baseline again to catch drift of a noisy machine
    rows["baseline_grid_sample_2"] = median_time(base, a.repeats)

    pg = pos.clone().requires_grad_(True)
    ng = nrm.clone().requires_grad_(True)
    r = torch.tensor(0.3, requires_grad=True)

    def fwd_bwd():
        ao = ssao(pg, ng, P, radius=r, samples=S, tau=0.05)
        ao.mean().backward()
    rows["forward_backward_eager"] = median_time(fwd_bwd, a.repeats)

    rb = torch.tensor(0.3, requires_grad=True)

    def fwd_bwd_params():  # the fitting case: gradients to the parameters only, not to the G-buffer
        ao = ssao(pos, nrm, P, radius=rb, samples=S, tau=0.05)
        ao.mean().backward()
    rows["forward_backward_params_only"] = median_time(fwd_bwd_params, a.repeats)
    with torch.no_grad():
        rows["forward_eager_tau"] = median_time(lambda: ssao(pos, nrm, P, radius=0.3, samples=S, tau=0.05), a.repeats)

    if not a.no_compile:
        t0 = time.perf_counter()
        cfn = torch.compile(ssao)
        with torch.no_grad():
            cfn(pos, nrm, P, **kw)
        rows["compile_time_s"] = time.perf_counter() - t0
        with torch.no_grad():
            rows["forward_compiled"] = median_time(lambda: cfn(pos, nrm, P, **kw), a.repeats)
        rows["baseline_grid_sample_3"] = median_time(base, a.repeats)

    b = statistics.median([rows[k] for k in rows if k.startswith("baseline_grid_sample")])
    ratios = {
        "forward_eager / baseline": rows["forward_eager"] / b,
        "forward_eager_nearest / baseline": rows["forward_eager_nearest"] / b,
        "forward_backward / forward (tau=0.05)": rows["forward_backward_eager"] / rows["forward_eager_tau"],
        "forward_backward params only / forward (tau=0.05)":
            rows["forward_backward_params_only"] / rows["forward_eager_tau"],
    }
    if "forward_compiled" in rows:
        ratios["forward_compiled / baseline"] = rows["forward_compiled"] / b
    mem = None
    if not a.no_memory:
        mem = peak_memory_child(a.memory_size, a.memory_samples)

    result = {
        "size": [H, W], "samples": S, "repeats": a.repeats, "threads": torch.get_num_threads(), "clock": a.clock,
        "load_average": os.getloadavg(),
        "torch": torch.__version__, "machine": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(), "times_s": rows, "baseline_s": b, "ratios": ratios,
        "targets": {"forward_eager / baseline": 5.0, "forward_compiled / baseline": 3.0,
                    "forward_backward / forward (tau=0.05)": 3.0, "peak_memory_gb_1024_S64": 1.5},
        "memory": mem,
    }
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps(result, indent=2))
    print(f"ssao benchmark {H}x{W}, S={S}, {torch.get_num_threads()} threads, {a.clock} clock "
          f"(medians of {a.repeats}; load average {os.getloadavg()[0]:.1f})")
    for k, v in rows.items():
        print(f"  {k:32s} {v * 1e3:10.2f} ms" if not k.endswith("_s") else f"  {k:32s} {v:10.2f} s")
    for k, v in ratios.items():
        print(f"  {k:40s} {v:6.2f}x  (target <= {result['targets'].get(k, float('nan'))})")
    if mem:
        print(f"  peak memory above inputs, fwd+bwd {a.memory_size}^2 S={a.memory_samples}: "
              f"{mem['peak_above_inputs_bytes'] / 2**30:.2f} GiB")
    print(f"wrote {a.out}")
    return result


if __name__ == "__main__":
    main()
