"""Benchmark of deferred shading (128 Blinn–Phong point lights) and of each AO blur at 1024×768.

Times are medians of ``--repeats`` runs after one warm-up; ratios are measured in the same run.
Peak memory is measured in a fresh subprocess per case: on CPU the peak RSS (``VmHWM``, reset
through ``/proc/self/clear_refs`` once the inputs exist) minus the RSS at that point, with glibc's
``MALLOC_MMAP_THRESHOLD_`` fixed at 1 MiB so that freed tensors leave the RSS, on CUDA ``torch.cuda.max_memory_allocated`` above the inputs.

    python benchmarks/bench_shading.py [--width 1024] [--height 768] [--lights 128] [--repeats 5]
                                       [--device cpu|cuda] [--threads N]

Writes ``benchmarks/results/shading.json`` and prints a table.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks._common import median_time as _median_time, synthetic_gbuffer  # noqa: E402
from ssao_torch.blur import bilateral_blur, blur_4tap, box_blur_4x4, temporal_accumulate  # noqa: E402
from ssao_torch.shading import random_lights, shade  # noqa: E402


def view_lights(n: int, device, dtype):
    """``n`` seeded lights in the box in front of the synthetic wall (view space = world here)."""
    return random_lights(n, [[-2.0, -1.5, -3.2], [2.0, 1.5, -0.5]], seed=0, radius=(0.8, 2.5),
                         dtype=dtype, device=device)


def median_time(fn, repeats: int, device) -> float:
    return _median_time(fn, repeats, device=device)


_CHILD = r"""
import json, resource, sys, torch
sys.path.insert(0, {root!r})
from benchmarks._common import synthetic_gbuffer
from benchmarks.bench_shading import view_lights
from ssao_torch.shading import PointLights, shade
dev = {device!r}
gb = synthetic_gbuffer({H}, {W}, device=dev)
lights = view_lights({L}, dev, torch.float32)
ao = torch.rand(1, 1, {H}, {W}, device=dev)
grad = {grad}
if grad:
    inten = lights.intensity.clone().requires_grad_(True)
    lights = PointLights(lights.position, lights.color, inten, lights.radius)
    ao.requires_grad_(True)
cuda = torch.device(dev).type == "cuda"
def _status(key):
    for line in open("/proc/self/status"):
        if line.startswith(key):
            return int(line.split()[1]) * 1024
def rss_reset():
    # Linux: writing 5 to clear_refs resets the peak RSS (VmHWM) to the current RSS
    try:
        open("/proc/self/clear_refs", "w").write("5")
        return _status("VmRSS:")
    except OSError:
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
def rss_peak():
    try:
        return _status("VmHWM:")
    except OSError:
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
if cuda:
    torch.cuda.synchronize(); torch.cuda.reset_peak_memory_stats(); base = torch.cuda.memory_allocated()
else:
    import gc; gc.collect(); base = rss_reset()
with torch.set_grad_enabled(grad):
    out = shade(gb.position, gb.normal, ao, lights, albedo=gb.albedo, mask=gb.mask, chunk_size={chunk})
    if grad:
        out.mean().backward()
if cuda:
    torch.cuda.synchronize(); peak = torch.cuda.max_memory_allocated()
else:
    peak = rss_peak()
print(json.dumps({{"peak_above_inputs_bytes": peak - base}}))
"""


def peak_memory_child(H, W, L, chunk, grad, device) -> int:
    code = _CHILD.format(root=str(ROOT), device=device, H=H, W=W, L=L, chunk=chunk, grad=grad)
    code = f"import torch; torch.set_num_threads({torch.get_num_threads()})\n" + code
    # A fixed mmap threshold makes glibc return every freed block >= 1 MiB to the OS, so the peak RSS
    # follows the live tensors instead of the heap's fragmentation.
    env = dict(os.environ, MALLOC_MMAP_THRESHOLD_=str(1 << 20))
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, env=env)
    return json.loads(out.stdout.strip().splitlines()[-1])["peak_above_inputs_bytes"]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--width", type=int, default=1024)
    ap.add_argument("--height", type=int, default=768)
    ap.add_argument("--lights", type=int, default=128)
    ap.add_argument("--chunk", type=int, default=None, help="lights per chunk (default: shade's automatic choice)")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--threads", type=int, default=None, help="torch.set_num_threads (default: torch's choice)")
    ap.add_argument("--no-memory", action="store_true")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "shading.json"))
    a = ap.parse_args(argv)
    if a.threads:
        torch.set_num_threads(a.threads)
    H, W, L, dev, R = a.height, a.width, a.lights, a.device, a.repeats
    gb = synthetic_gbuffer(H, W, device=dev)
    gb_prev = synthetic_gbuffer(H, W, device=dev, eye_x=-0.05)
    ao = torch.rand(1, 1, H, W, generator=torch.Generator().manual_seed(0)).to(dev)
    lights = view_lights(L, dev, torch.float32)
    few = lights.slice(0, max(1, L // 8))
    times = {}
    with torch.no_grad():
        sh = lambda lt, c=a.chunk: shade(gb.position, gb.normal, ao, lt, albedo=gb.albedo, mask=gb.mask, chunk_size=c)
        times[f"shade_{L}_lights"] = median_time(lambda: sh(lights), R, dev)
        times[f"shade_{len(few)}_lights"] = median_time(lambda: sh(few), R, dev)
        for c in (4, 16):
            times[f"shade_{L}_lights_chunk{c}"] = median_time(lambda: sh(lights, c), R, dev)
        times["shade_fused_4tap"] = median_time(
            lambda: shade(gb.position, gb.normal, ao, lights, albedo=gb.albedo, mask=gb.mask, ao_blur="4tap",
                          chunk_size=a.chunk), R, dev)
        times["blur_4tap"] = median_time(lambda: blur_4tap(ao), R, dev)
        times["box_blur_4x4"] = median_time(lambda: box_blur_4x4(ao), R, dev)
        times["bilateral_depth_k7"] = median_time(lambda: bilateral_blur(ao, gb.depth, kernel_size=7), R, dev)
        times["bilateral_depth_normal_k7"] = median_time(
            lambda: bilateral_blur(ao, gb.depth, gb.normal, kernel_size=7), R, dev)
        times["bilateral_depth_normal_k5"] = median_time(
            lambda: bilateral_blur(ao, gb.depth, gb.normal, kernel_size=5), R, dev)
        times["temporal_accumulate"] = median_time(
            lambda: temporal_accumulate(ao, ao, gb, gb_prev.camera, gb_prev.depth, alpha=0.1), R, dev)
        times["box_blur_4x4_again"] = median_time(lambda: box_blur_4x4(ao), R, dev)  # drift check
    inten = lights.intensity.clone().requires_grad_(True)
    from ssao_torch.shading import PointLights
    lg = PointLights(lights.position, lights.color, inten, lights.radius)
    aog = ao.clone().requires_grad_(True)

    def fwd_bwd():
        shade(gb.position, gb.normal, aog, lg, albedo=gb.albedo, mask=gb.mask, chunk_size=a.chunk).mean().backward()
    times[f"shade_{L}_lights_fwd_bwd"] = median_time(fwd_bwd, max(1, R // 2), dev)

    box = statistics.median([times["box_blur_4x4"], times["box_blur_4x4_again"]])
    ratios = {
        f"shade {L} / {len(few)} lights": times[f"shade_{L}_lights"] / times[f"shade_{len(few)}_lights"],
        "shade fwd+bwd / fwd": times[f"shade_{L}_lights_fwd_bwd"] / times[f"shade_{L}_lights"],
        "shade fused 4tap / plain": times["shade_fused_4tap"] / times[f"shade_{L}_lights"],
        "blur_4tap / box": times["blur_4tap"] / box,
        "bilateral_depth_normal_k7 / box": times["bilateral_depth_normal_k7"] / box,
        "temporal / box": times["temporal_accumulate"] / box,
    }
    per_light_ms = (times[f"shade_{L}_lights"] - times[f"shade_{len(few)}_lights"]) / (L - len(few)) * 1e3
    memory = None
    if not a.no_memory:
        memory = {f"forward_{L}_lights": peak_memory_child(H, W, L, a.chunk, False, dev),
                  f"forward_{len(few)}_lights": peak_memory_child(H, W, len(few), a.chunk, False, dev),
                  f"forward_backward_{L}_lights": peak_memory_child(H, W, L, a.chunk, True, dev)}
    result = {
        "size": [H, W], "lights": L, "chunk_size": a.chunk or "auto", "repeats": R, "device": dev,
        "device_name": torch.cuda.get_device_name() if torch.device(dev).type == "cuda" else (platform.processor() or platform.machine()),
        "threads": torch.get_num_threads(), "cpu_count": os.cpu_count(), "torch": torch.__version__,
        "times_s": times, "ratios": ratios, "per_light_ms": per_light_ms, "peak_memory_bytes": memory,
    }
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps(result, indent=2))
    print(f"shading/blur benchmark {W}x{H} on {dev} ({result['device_name']}), {torch.get_num_threads()} threads, "
          f"medians of {R}")
    for k, v in times.items():
        print(f"  {k:34s} {v * 1e3:10.2f} ms")
    for k, v in ratios.items():
        print(f"  {k:34s} {v:10.2f}x")
    print(f"  {'marginal cost per light':34s} {per_light_ms:10.2f} ms")
    if memory:
        for k, v in memory.items():
            print(f"  peak memory {k:22s} {v / 2**20:10.1f} MiB")
    print(f"wrote {a.out}")
    return result


if __name__ == "__main__":
    main()
