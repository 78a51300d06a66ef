"""Benchmark of :func:`ssao_torch.gtao.gtao` (XeGTAO's main pass) against classic SSAO, same run.

Measured, medians of ``--repeats`` after a warm-up; the rows of the targets' ratios (SSAO, GTAO
High forward at τ = 0 and 0.05, both fwd+bwd) are timed interleaved, one call of each per round
(:func:`benchmarks._common.interleaved_times`: the machine's drift slows numerator and denominator
alike; the per-round ratios' medians are reported too):

* classic SSAO, ``S = 32`` (the shipped shader: hard range check, nearest lookup), forward;
* GTAO High (3×3) forward (nearest, τ = 0: XeGTAO's) and bilinear;
* GTAO High fwd+bwd (τ = 0.05, gradients to the 6 settings and to depth + normal) against the
  forward of the same call without a graph; also gradients to the settings only (the fitting case);
  both with the hand-derived backward (the default, :mod:`ssao_torch._gtao_chunk`) and with the
  autograd reference (``backward="autograd"``: the path before it), nearest and bilinear;
* the forwards and fwd+bwd rows again on the torch path (``SSAO_TORCH_NUMBA=0``: the chunked
  torch pass, what runs without Numba and on CUDA) against the CPU kernel
  (:mod:`ssao_torch._gtao_numba`, the default on the CPU), same run (these rows sequential, so
  their ratios are as exposed to the machine's drift as before);
* peak resident memory of GTAO High fwd+bwd at ``--memory-size`` (1024²) in a fresh subprocess;
* with ``--compile``: GTAO High forward under ``torch.compile`` (inductor, ``fullgraph=True``,
  ``validate=False``: the chunks in one opaque op, eager) against the eager forward of the same
  run, and the first call's wall time (tracing + compiling; shorter with a warm inductor cache:
  set ``TORCHINDUCTOR_CACHE_DIR`` to a new folder to measure it cold); ``--compiled-chunk`` also the opaque
  op through the separately compiled chunk (``_COMPILED_CHUNK``; its compile takes minutes).

The scene is the synthetic wavy wall with a box (:func:`benchmarks._common.synthetic_gbuffer`),
radius 0.3 world units at depth ~3. The machine may be shared: prefer ``--threads 1 --clock cpu``
there (process CPU time), and read the ratios, not the absolute times.

    python benchmarks/bench_gtao.py [--size 512] [--repeats 7] [--threads 1 --clock cpu]

Writes ``benchmarks/results/gtao.json`` and prints a table.
"""
from __future__ import annotations

import argparse
import contextlib
import json
import os
import platform
import statistics
import subprocess
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks._common import interleaved_times, median_time, synthetic_gbuffer  # noqa: E402
from ssao_torch.gtao import PARAM_NAMES, GTAOSettings, gtao  # noqa: E402

_G = sys.modules["ssao_torch.gtao"]      # the module (ssao_torch.gtao is the function, the package's export)
from ssao_torch.settings import SSAOSettings  # noqa: E402
from ssao_torch.ssao import ssao  # noqa: E402

TARGETS = {"gtao_high_forward / ssao_s32_forward": 1.5, "gtao_fwd_bwd / gtao_forward (tau=0.05)": 3.0,
           "gtao_fwd_bwd settings only / gtao_forward (tau=0.05)": 2.0, "peak_memory_gb_1024_high": 1.5}


@contextlib.contextmanager
def _torch_path():
    """``SSAO_TORCH_NUMBA=0`` inside (read on each call): GTAO's torch path instead of the CPU kernel."""
    old = os.environ.get("SSAO_TORCH_NUMBA")
    os.environ["SSAO_TORCH_NUMBA"] = "0"
    try:
        yield
    finally:
        if old is None:
            del os.environ["SSAO_TORCH_NUMBA"]
        else:
            os.environ["SSAO_TORCH_NUMBA"] = old


def peak_memory_child(size: int) -> dict:
    """GTAO High fwd+bwd (τ = 0.05, grads to settings, depth, normal) in a fresh process: peak RSS
    above the inputs (Linux ``/proc/self/clear_refs`` resets ``VmHWM`` after the inputs are built
    and after a 16×16 warm-up call, so that the imports — Numba — and the compiled kernel are not
    counted as the op's memory)."""
    code = f"""
import gc, json, sys, torch
sys.path.insert(0, {str(ROOT)!r})
from benchmarks._common import synthetic_gbuffer
from ssao_torch.gtao import GTAOSettings, gtao
def status(key):
    for line in open("/proc/self/status"):
        if line.startswith(key):
            return int(line.split()[1]) * 1024
small = synthetic_gbuffer(16, 16)   # a warm-up call: imports (Numba) and the compiled kernel loaded before the reset
d0, n0 = small.depth.clone().requires_grad_(True), small.normal.clone().requires_grad_(True)
r0 = torch.tensor(0.3, requires_grad=True)
gtao(d0, GTAOSettings(radius=r0, tau=0.05), n0, small.camera.proj, mask=small.mask).mean().backward()
gb = synthetic_gbuffer({size}, {size})
dep = gb.depth.clone().requires_grad_(True); nrm = gb.normal.clone().requires_grad_(True)
r = torch.tensor(0.3, requires_grad=True)
gc.collect()
try:
    open("/proc/self/clear_refs", "w").write("5"); method = "VmHWM after clear_refs"
except OSError:
    method = "VmHWM (not reset)"
base = status("VmRSS:")
ao = gtao(dep, GTAOSettings(radius=r, tau=0.05), nrm, gb.camera.proj, mask=gb.mask)
ao.mean().backward()
peak = status("VmHWM:")
print(json.dumps({{"input_bytes": (dep.numel() + nrm.numel()) * 4, "rss_before": base, "rss_peak": peak,
                  "method": method}}))
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    d = json.loads(out.stdout.strip().splitlines()[-1])
    d["peak_above_inputs_bytes"] = d["rss_peak"] - d["rss_before"]
    d["size"] = size
    return d


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=512)
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--threads", type=int, default=None, help="torch.set_num_threads (default: torch's)")
    ap.add_argument("--clock", choices=["wall", "cpu"], default="wall")
    ap.add_argument("--no-memory", action="store_true")
    ap.add_argument("--memory-size", type=int, default=1024)
    ap.add_argument("--compile", action="store_true", help="also time the forward under torch.compile (inductor)")
    ap.add_argument("--compiled-chunk", action="store_true", help="with --compile: also the compiled chunk")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "gtao.json"))
    a = ap.parse_args(argv)
    clock = time.process_time if a.clock == "cpu" else time.perf_counter
    if a.threads:
        torch.set_num_threads(a.threads)
    t = lambda fn: median_time(fn, a.repeats, clock=clock)

    gb = synthetic_gbuffer(a.size, a.size)
    dep, nrm, P, mask = gb.depth, gb.normal, gb.camera.proj, gb.mask
    ss = SSAOSettings(radius=0.3, samples=32, range_check="hard", lookup="nearest")
    gs = GTAOSettings(radius=0.3)
    rows = {}
    dg, ng = dep.clone().requires_grad_(True), nrm.clone().requires_grad_(True)

    def fwd_bwd(full: bool, backward: str = "analytic", lookup: str = "nearest"):
        ps = {k: torch.tensor(float(getattr(gs, k)), requires_grad=True) for k in PARAM_NAMES}
        s = gs.replace(tau=0.05, lookup=lookup, **ps)
        ao = _G._gtao(s, dg if full else dep, ng if full else nrm, P, mask=mask, backward=backward)
        ao.mean().backward()

    def no_grad(fn):
        def run():
            with torch.no_grad():
                fn()
        return run
    # the rows of the targets' ratios, interleaved (one call of each per round): the machine's drift
    # slows numerator and denominator alike
    inter = interleaved_times({
        "ssao_s32_forward": no_grad(lambda: ssao(gb, ss)),
        "gtao_high_forward": no_grad(lambda: gtao(gb, gs)),
        "gtao_forward_tau": no_grad(lambda: gtao(gb, gs.replace(tau=0.05))),
        "gtao_fwd_bwd": lambda: fwd_bwd(True),
        "gtao_fwd_bwd_settings_only": lambda: fwd_bwd(False),
    }, a.repeats, clock=clock)
    rows.update({k: statistics.median(v) for k, v in inter.items()})
    with torch.no_grad():
        rows["gtao_high_forward_bilinear"] = t(lambda: gtao(gb, gs.replace(lookup="bilinear")))
        rows["gtao_forward_tau_bilinear"] = t(lambda: gtao(gb, gs.replace(tau=0.05, lookup="bilinear")))
    rows["gtao_fwd_bwd_autograd"] = t(lambda: fwd_bwd(True, "autograd"))
    rows["gtao_fwd_bwd_settings_only_autograd"] = t(lambda: fwd_bwd(False, "autograd"))
    rows["gtao_fwd_bwd_bilinear"] = t(lambda: fwd_bwd(True, lookup="bilinear"))
    rows["gtao_fwd_bwd_settings_only_bilinear"] = t(lambda: fwd_bwd(False, lookup="bilinear"))
    rows["gtao_fwd_bwd_bilinear_autograd"] = t(lambda: fwd_bwd(True, "autograd", "bilinear"))
    rows["gtao_fwd_bwd_settings_only_bilinear_autograd"] = t(lambda: fwd_bwd(False, "autograd", "bilinear"))
    # the same GTAO rows on the torch path (SSAO_TORCH_NUMBA=0: the chunked torch pass and its hand
    # reverse, what runs without Numba or on CUDA), in the same run (sequential rows, not interleaved)
    with _torch_path():
        with torch.no_grad():
            rows["gtao_high_forward_torch_path"] = t(lambda: gtao(gb, gs))
            rows["gtao_forward_tau_torch_path"] = t(lambda: gtao(gb, gs.replace(tau=0.05)))
        rows["gtao_fwd_bwd_torch_path"] = t(lambda: fwd_bwd(True))
        rows["gtao_fwd_bwd_settings_only_torch_path"] = t(lambda: fwd_bwd(False))
    compile_s = {}
    if a.compile:
        variants = [("gtao_high_forward_compiled", False)] + ([("gtao_high_forward_compiled_chunk", True)]
                                                              if a.compiled_chunk else [])
        with torch.no_grad():
            for name, chunked in variants:
                _G._COMPILED_CHUNK = chunked
                _G._compiled_chunk.cache_clear()
                torch._dynamo.reset()
                cf = torch.compile(lambda d, n: gtao(d, gs, n, P, mask=mask, validate=False), fullgraph=True)
                w0 = time.perf_counter()
                cf(dep, nrm)
                compile_s[name] = time.perf_counter() - w0
                rows[name] = t(lambda: cf(dep, nrm))
                rows[name + "_eager"] = t(lambda: gtao(dep, gs, nrm, P, mask=mask))
            _G._COMPILED_CHUNK = False
    base = statistics.median([rows[k] for k in rows if k.startswith("ssao_s32_forward")])
    ratios = {
        "gtao_high_forward / ssao_s32_forward": rows["gtao_high_forward"] / base,
        "gtao_high_forward_bilinear / ssao_s32_forward": rows["gtao_high_forward_bilinear"] / base,
        "gtao_fwd_bwd / gtao_forward (tau=0.05)": rows["gtao_fwd_bwd"] / rows["gtao_forward_tau"],
        "gtao_fwd_bwd settings only / gtao_forward (tau=0.05)": rows["gtao_fwd_bwd_settings_only"]
        / rows["gtao_forward_tau"],
        "autograd reference: gtao_fwd_bwd / gtao_forward (tau=0.05)": rows["gtao_fwd_bwd_autograd"]
        / rows["gtao_forward_tau"],
        "autograd reference: gtao_fwd_bwd settings only / gtao_forward (tau=0.05)":
            rows["gtao_fwd_bwd_settings_only_autograd"] / rows["gtao_forward_tau"],
        "bilinear: gtao_fwd_bwd / gtao_forward (tau=0.05)": rows["gtao_fwd_bwd_bilinear"]
        / rows["gtao_forward_tau_bilinear"],
        "bilinear: gtao_fwd_bwd settings only / gtao_forward (tau=0.05)": rows["gtao_fwd_bwd_settings_only_bilinear"]
        / rows["gtao_forward_tau_bilinear"],
        "bilinear, autograd reference: gtao_fwd_bwd / gtao_forward (tau=0.05)": rows["gtao_fwd_bwd_bilinear_autograd"]
        / rows["gtao_forward_tau_bilinear"],
        "bilinear, autograd reference: gtao_fwd_bwd settings only / gtao_forward (tau=0.05)":
            rows["gtao_fwd_bwd_settings_only_bilinear_autograd"] / rows["gtao_forward_tau_bilinear"],
        "gtao_forward (tau=0.05) / gtao_high_forward (tau=0)": rows["gtao_forward_tau"] / rows["gtao_high_forward"],
    }
    per_round = lambda num, den: statistics.median(x / y for x, y in zip(inter[num], inter[den]))
    ratios["per-round median: gtao_high_forward / ssao_s32_forward"] = per_round("gtao_high_forward",
                                                                                 "ssao_s32_forward")
    ratios["per-round median: gtao_fwd_bwd / gtao_forward (tau=0.05)"] = per_round("gtao_fwd_bwd", "gtao_forward_tau")
    ratios["per-round median: gtao_fwd_bwd settings only / gtao_forward (tau=0.05)"] = per_round(
        "gtao_fwd_bwd_settings_only", "gtao_forward_tau")
    for name in ("gtao_high_forward", "gtao_forward_tau", "gtao_fwd_bwd", "gtao_fwd_bwd_settings_only"):
        ratios[f"{name}: CPU kernel / torch path (same run)"] = rows[name] / rows[name + "_torch_path"]
    for name in compile_s:
        ratios[f"{name} / eager (same run)"] = rows[name] / rows[name + "_eager"]
    mem = None if a.no_memory else peak_memory_child(a.memory_size)
    result = {
        "size": [a.size, a.size], "repeats": a.repeats, "threads": torch.get_num_threads(), "clock": a.clock,
        "load_average": os.getloadavg(), "torch": torch.__version__,
        "machine": platform.processor() or platform.machine(), "cpu_count": os.cpu_count(),
        "times_s": rows, "ssao_baseline_s": base, "ratios": ratios,
        "first_compiled_call_wall_s": compile_s, "targets": TARGETS, "memory": mem,
    }
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps(result, indent=2))
    print(f"gtao benchmark {a.size}x{a.size}, {torch.get_num_threads()} threads, {a.clock} clock "
          f"(medians of {a.repeats}; load average {os.getloadavg()[0]:.1f})")
    for k, v in rows.items():
        print(f"  {k:46s} {v * 1e3:10.2f} ms")
    for k, v in ratios.items():
        print(f"  {k:78s} {v:6.2f}x  (target <= {TARGETS.get(k, '-')})")
    for k, v in compile_s.items():
        print(f"  {k}: first call (trace + compile) {v:.1f} s wall")
    if mem:
        print(f"  peak memory above inputs, GTAO High fwd+bwd {a.memory_size}^2: "
              f"{mem['peak_above_inputs_bytes'] / 2 ** 30:.3f} GiB (target <= 1.5)")
    print(f"wrote {a.out}")
    return result


if __name__ == "__main__":
    main()
