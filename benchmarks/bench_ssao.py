"""Benchmark of :func:`ssao_torch.ssao` against the bare depth lookups it cannot avoid.

Baseline: one ``grid_sample`` of the same ``S·H·W`` points (batch layout: ``(S, 1, H, W)`` input
expanded from the depth image, grid = every pixel centre plus a sample-sized random offset).
Reported as ratios measured in the same run (medians of several repeats; the baseline is timed
three times, interleaved, and its median is used), plus the peak memory of forward+backward at
1024×1024, S = 64 in a fresh subprocess (peak RSS above the inputs). The scene is a synthetic
wavy wall with a box in front (B = 1), radius 0.3 world units at depth ~3.

The SSAO loop works in tiles of pixels (all samples of a tile per step, ``ssao._tile_pixels``);
the same points looked up in those tiles (``lookups_tiled``) are faster than the one-call
baseline (cache locality), so that ratio is reported too, for information: the targets refer to
the one-call baseline.

Rows: the forward with and without the value checks (``validate=False``: no host sync), eager
and compiled (``torch.compile``, and ``fullgraph=True`` with ``validate=False``); fwd+bwd with
gradients to position, normal and radius (the G-buffer case: the backward recomputes each chunk)
and to the radius only (the fitting case: the forward keeps per-pixel Jacobians, the backward is
one product per pixel). ``--rounds R`` repeats the whole set R times and reports the median of
each ratio over the rounds (each round's ratios are same-run), for a machine shared with other
jobs (the load average is recorded; ``--clock cpu --threads 1`` is the most robust there).

    python benchmarks/bench_ssao.py [--size 512] [--samples 32] [--repeats 7] [--rounds 1] [--no-compile]

``--mode kernel`` times the learned-kernel case instead (issue 12's cost): fwd+bwd with gradients
to radius, bias, power, the kernel offsets and the per-sample weights vs to radius, bias, power
only (the 3-constant fit), on ``--kernel-views`` views of ``--kernel-size`` (default 4 × 256×192,
the cost measurement's shape), bilinear lookup, tau 0.05 (the learned fit's recipe), plus the same
kernel fwd+bwd with the per-sample Jacobian disabled (``_SAMPLE_JACOBIAN_MAX_BYTES = 0``: every
chunk recomputed in backward, the path before it) and the nearest / tau 0.005 3-constant step of
the bundled recipe — all in the same run, so the ratios compare like with like::

    python benchmarks/bench_ssao.py --mode kernel --repeats 5 --rounds 3 --threads 1 --clock cpu

``--baseline-rev REV`` also times the SSAO of an older git revision (its ``ssao_torch/ssao.py``,
``ssao_torch/_ssao_chunk.py`` and, where it has them, its Numba kernels ``_ssao_numba.py``,
loaded beside the working tree's; every other module is the tree's; before stop 26 the kernels
were the tree's too) in the same rounds, interleaved with the current rows, and reports ``current / REV`` per
row (a same-run comparison on a shared machine)::

    python benchmarks/bench_ssao.py --repeats 5 --rounds 3 --threads 1 --clock cpu --baseline-rev HEAD~3

Also reported (``--no-numba-compile`` skips it): the first-call compile time of the fused Numba
kernel of the CPU backward (``ssao_torch._ssao_numba``) in a fresh process with an empty Numba
cache, per dtype.

Writes ``benchmarks/results/ssao.json`` (``--mode kernel``: its ``kernel_grads`` entry only, the
rest of the file kept) and prints a table.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import re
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


def _baseline_grid(pos, S: int, radius_ndc: float, seed: int) -> torch.Tensor:
    """``(S, H, W, 2)``: every pixel centre (grid_sample coordinates) plus a sample-sized random offset."""
    _, _, H, W = pos.shape
    g = torch.Generator().manual_seed(seed)
    grid = pixel_centers_ndc(H, W, dtype=pos.dtype)
    grid = torch.stack((grid[..., 0], -grid[..., 1]), dim=-1)[None]
    return (grid + radius_ndc * (2 * torch.rand(S, H, W, 2, generator=g, dtype=pos.dtype) - 1)).contiguous()


def baseline_lookup(pos, S: int, radius_ndc: float = 0.05, seed: int = 0):
    _, _, H, W = pos.shape
    grid = _baseline_grid(pos, S, radius_ndc, seed)
    tex = pos[:, 2:3]

    def run():
        return F.grid_sample(tex.expand(S, 1, H, W), grid, mode="bilinear", padding_mode="border",
                             align_corners=False)
    return run


def tiled_lookup(pos, S: int, radius_ndc: float = 0.05, seed: int = 0):
    """The baseline's points looked up as the SSAO loop does (``ssao._tile_pixels``: all samples of
    a tile of pixels per ``grid_sample``): informational, to show how much of the speed-up is the
    lookups' own cache locality (no target refers to it)."""
    import importlib

    _, _, H, W = pos.shape
    T = importlib.import_module("ssao_torch.ssao")._tile_pixels(S, H * W, pos.device)
    grid = _baseline_grid(pos, S, radius_ndc, seed).view(S, H * W, 2)
    tiles = [grid[:, n0:n0 + T].contiguous().view(S, 1, -1, 2) for n0 in range(0, H * W, T)]
    tex = pos[:, 2:3]

    def run():
        return [F.grid_sample(tex.expand(S, 1, H, W), t, mode="bilinear", padding_mode="border",
                              align_corners=False) for t in tiles]
    return run


def numba_compile_child() -> dict:
    """Seconds of the first fwd+bwd calls that compile the fused Numba kernel
    (``ssao_torch._ssao_numba``, one compile per dtype) in a fresh process with an empty
    ``NUMBA_CACHE_DIR`` (a cold cache: what a machine pays once), minus the same call once compiled;
    wall and process CPU seconds, float32 then float64, 32² with gradients to position and radius (the G-buffer backward) and to
    the radius only (the Jacobian forward: the same kernel, no second compile)."""
    import tempfile

    code = f"""
import json, sys, time, torch
sys.path.insert(0, {str(ROOT)!r})
torch.set_num_threads(1)
from benchmarks._common import synthetic_gbuffer
from ssao_torch.ssao import ssao
out = {{}}
for dt in (torch.float32, torch.float64):
    gb = synthetic_gbuffer(32, 32, dtype=dt)
    def step():
        p = gb.position.clone().requires_grad_(True)
        r = torch.tensor(0.3, dtype=dt, requires_grad=True)
        ssao(p, gb.normal, gb.camera.proj, radius=r, samples=8, tau=0.05).sum().backward()
        ssao(gb.position, gb.normal, gb.camera.proj, radius=r, samples=8, tau=0.05).sum().backward()
    c0, t0 = time.process_time(), time.perf_counter(); step()
    c1, t1 = time.process_time(), time.perf_counter(); step()
    c2, t2 = time.process_time(), time.perf_counter()
    name = str(dt).split(".")[-1]
    out[name + " wall"] = (t1 - t0) - (t2 - t1)
    out[name + " cpu"] = (c1 - c0) - (c2 - c1)
print(json.dumps(out))
"""
    with tempfile.TemporaryDirectory(prefix="bench_ssao_numba_") as cache:
        env = dict(os.environ, NUMBA_CACHE_DIR=cache)
        res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, env=env)
    return json.loads(res.stdout.strip().splitlines()[-1])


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


def _has_kernels(rev: str) -> bool:
    return subprocess.run(["git", "cat-file", "-e", f"{rev}:ssao_torch/_ssao_numba.py"], cwd=ROOT,
                          capture_output=True).returncode == 0


def _load_baseline_kernels(rev: str) -> None:
    """The revision's Numba kernels (``ssao_torch/_ssao_numba.py``, which it has:
    :func:`_has_kernels`) as ``ssao_torch._ssao_numba_baseline``, from a copy of its source under
    ``.cache/baseline/<commit>/`` (a real file, so that Numba caches its compiled kernels there
    between runs)."""
    from benchmarks._common import load_module_copy

    src = subprocess.run(["git", "show", f"{rev}:ssao_torch/_ssao_numba.py"], cwd=ROOT, capture_output=True,
                         text=True, check=True)
    sha = subprocess.run(["git", "rev-parse", f"{rev}^{{commit}}"], cwd=ROOT, capture_output=True, text=True,
                         check=True).stdout.strip()
    text = src.stdout.replace("from ._ssao_chunk import", "from ._ssao_chunk_baseline import")
    load_module_copy(text, "ssao_torch._ssao_numba_baseline", ROOT / ".cache" / "baseline" / sha / "_ssao_numba_baseline.py")


def load_baseline_ssao(rev: str):
    """:func:`ssao_torch.ssao.ssao` of git revision ``rev``: its ``ssao.py``, ``_ssao_chunk.py``
    and ``_ssao_numba.py`` loaded as ``ssao_torch._ssao_baseline`` /
    ``ssao_torch._ssao_chunk_baseline`` / ``ssao_torch._ssao_numba_baseline`` (the project's own
    source at that revision, its fused kernels included; its custom ops renamed to the
    ``ssao_torch_baseline::`` namespace so that they do not clash with the current ones). Raises
    ``ValueError`` naming ``--baseline-rev``."""
    import types

    for name, path in (("_ssao_chunk_baseline", "ssao_torch/_ssao_chunk.py"), ("_ssao_baseline", "ssao_torch/ssao.py")):
        src = subprocess.run(["git", "show", f"{rev}:{path}"], cwd=ROOT, capture_output=True, text=True)
        if src.returncode:
            raise ValueError(f"--baseline-rev: expected a git revision with {path}, got {rev!r} "
                             f"({' '.join(src.stderr.split())[:200]})")
        text = src.stdout.replace("from ._ssao_chunk import", "from ._ssao_chunk_baseline import")
        text = text.replace('"ssao_torch::', '"ssao_torch_baseline::')
        kernels = name == "_ssao_chunk_baseline" and _has_kernels(rev)
        if kernels:  # its import of the kernels (lazy or at the top, by revision) gets the revision's
            text, n = re.subn(r"from \. import _ssao_numba\b(?! *as mod)", "from . import _ssao_numba_baseline as _ssao_numba",
                              text)
            text, m = re.subn(r"from \. import _ssao_numba as mod\b", "from . import _ssao_numba_baseline as mod", text)
            if n + m == 0:
                raise ValueError(f"--baseline-rev: {rev!r} has ssao_torch/_ssao_numba.py but its _ssao_chunk.py "
                                 "imports it in a way this script does not recognise")
        mod = types.ModuleType(f"ssao_torch.{name}")
        mod.__package__ = "ssao_torch"
        mod.__file__ = str(ROOT / path)
        sys.modules[mod.__name__] = mod
        exec(compile(text, f"{rev}:{path}", "exec"), mod.__dict__)
        if kernels:
            _load_baseline_kernels(rev)   # after the chunk module: the kernels import from it
    return sys.modules["ssao_torch._ssao_baseline"].ssao


#: the rows also timed for ``--baseline-rev`` (name → the ratio key "<row> / baseline rev")
BASELINE_ROWS = ("forward_eager", "forward_eager_tau", "forward_backward_eager", "forward_backward_params_only",
                 "forward_compiled")


def _round(pos, nrm, P, S: int, repeats: int, compiled, old=None):
    """One round: every row timed (median of ``repeats``), the ratios of this round. ``old``:
    ``(ssao, compiled ssao or None)`` of ``--baseline-rev``, timed right after each row of
    :data:`BASELINE_ROWS` (same round)."""
    rows = {}
    run = _rows_with(pos, nrm, P, S, ssao, compiled[0] if compiled is not None else None)
    run_old = None if old is None else _rows_with(pos, nrm, P, S, old[0], old[1])

    def timed(name, *, grad=False):
        with torch.set_grad_enabled(grad):
            rows[name] = median_time(run[name], repeats)
            if run_old is not None and name in BASELINE_ROWS and name in run_old:
                rows["baseline_rev:" + name] = median_time(run_old[name], repeats)
    base = baseline_lookup(pos, S)
    rows["baseline_grid_sample"] = median_time(base, repeats)
    timed("forward_eager")
    timed("forward_eager_no_validate")
    timed("forward_eager_nearest")
    # interleave the baseline again to catch drift of a noisy machine
    rows["baseline_grid_sample_2"] = median_time(base, repeats)
    rows["lookups_tiled"] = median_time(tiled_lookup(pos, S), repeats)
    timed("forward_backward_eager", grad=True)
    timed("forward_backward_params_only", grad=True)
    timed("forward_eager_tau")

    if compiled is not None:
        _, cfg, t_compile, t_compile_fg = compiled
        rows["compile_time_s"] = t_compile
        rows["compile_time_fullgraph_s"] = t_compile_fg
        timed("forward_compiled")
        with torch.no_grad():
            rows["forward_compiled_fullgraph_no_validate"] = median_time(lambda: cfg(pos, nrm, P), repeats)
        rows["baseline_grid_sample_3"] = median_time(base, repeats)

    b = statistics.median([rows[k] for k in rows if k.startswith("baseline_grid_sample")])
    ratios = {
        "forward_eager / baseline": rows["forward_eager"] / b,
        "forward_eager validate=False / baseline": rows["forward_eager_no_validate"] / b,
        "forward_eager_nearest / baseline": rows["forward_eager_nearest"] / b,
        "lookups in the loop's tiles / baseline (informational)": rows["lookups_tiled"] / b,
        "forward_eager / lookups in the loop's tiles (informational)": rows["forward_eager"] / rows["lookups_tiled"],
        "forward_backward / forward (tau=0.05)": rows["forward_backward_eager"] / rows["forward_eager_tau"],
        "forward_backward params only / forward (tau=0.05)":
            rows["forward_backward_params_only"] / rows["forward_eager_tau"],
    }
    if compiled is not None:
        ratios["forward_compiled / baseline"] = rows["forward_compiled"] / b
        ratios["forward_compiled fullgraph validate=False / baseline"] = \
            rows["forward_compiled_fullgraph_no_validate"] / b
    if old is not None:
        for name in BASELINE_ROWS:
            if "baseline_rev:" + name in rows:
                ratios[f"{name} / baseline rev"] = rows[name] / rows["baseline_rev:" + name]
        bo = rows["baseline_rev:forward_eager_tau"]
        ratios["baseline rev: forward_eager / baseline"] = rows["baseline_rev:forward_eager"] / b
        ratios["baseline rev: forward_backward / forward (tau=0.05)"] = \
            rows["baseline_rev:forward_backward_eager"] / bo
        ratios["baseline rev: forward_backward params only / forward (tau=0.05)"] = \
            rows["baseline_rev:forward_backward_params_only"] / bo
        if "baseline_rev:forward_compiled" in rows:
            ratios["baseline rev: forward_compiled / baseline"] = rows["baseline_rev:forward_compiled"] / b
    return rows, ratios, b


def _rows_with(pos, nrm, P, S: int, fn, compiled_fn) -> dict:
    """The timed callables of one SSAO implementation ``fn`` (``compiled_fn``: its
    ``torch.compile``, or ``None``), by row name."""
    kw = dict(radius=0.3, samples=S)
    pg = pos.clone().requires_grad_(True)
    ng = nrm.clone().requires_grad_(True)
    r = torch.tensor(0.3, requires_grad=True)
    rb = torch.tensor(0.3, requires_grad=True)

    def fwd_bwd():  # the G-buffer case: gradients to position, normal and radius
        fn(pg, ng, P, radius=r, samples=S, tau=0.05).mean().backward()

    def fwd_bwd_params():  # the fitting case: gradients to the parameters only, not to the G-buffer
        fn(pos, nrm, P, radius=rb, samples=S, tau=0.05).mean().backward()

    rows = {
        "forward_eager": lambda: fn(pos, nrm, P, **kw),
        "forward_eager_no_validate": lambda: fn(pos, nrm, P, **kw, validate=False),
        "forward_eager_nearest": lambda: fn(pos, nrm, P, lookup="nearest", **kw),
        "forward_backward_eager": fwd_bwd,
        "forward_backward_params_only": fwd_bwd_params,
        "forward_eager_tau": lambda: fn(pos, nrm, P, radius=0.3, samples=S, tau=0.05),
    }
    if compiled_fn is not None:
        rows["forward_compiled"] = lambda: compiled_fn(pos, nrm, P, **kw)
    return rows


def _kernel_round(pos, nrm, P, S: int, repeats: int) -> tuple[dict, dict]:
    """One round of ``--mode kernel``: fwd+bwd times (median of ``repeats``) and their ratios."""
    from ssao_torch import _ssao_chunk
    from ssao_torch.settings import SSAOSettings

    B = pos.shape[0]
    base = SSAOSettings(samples=S, range_check="hard", lookup="bilinear", tau=0.05)
    k0 = base.kernel_tensor(dtype=pos.dtype)
    w0 = torch.linspace(0.5, 1.5, S, dtype=pos.dtype)

    def step(kernel: bool, lookup="bilinear", tau=0.05):
        def run():
            r = torch.full((B,), 0.3, requires_grad=True)
            b = torch.full((B,), 0.02, requires_grad=True)
            pw = torch.tensor(1.5, requires_grad=True)
            k = k0.clone().requires_grad_(kernel)
            w = w0.clone().requires_grad_(kernel)
            s = base.replace(radius=r, bias=b, power=pw, kernel=k, weights=w, lookup=lookup, tau=tau)
            ssao(pos, nrm, P, settings=s).mean().backward()
        return run

    rows = {}
    with torch.no_grad():
        s0 = base.replace(radius=0.3, bias=0.02, power=1.5, kernel=k0, weights=w0)
        rows["forward"] = median_time(lambda: ssao(pos, nrm, P, settings=s0), repeats)
    rows["fwd_bwd_3_constants"] = median_time(step(False), repeats)
    rows["fwd_bwd_kernel_weights"] = median_time(step(True), repeats)
    # the recomputing backward (the path before the per-sample Jacobian; a tree without it: the same path)
    budget = getattr(_ssao_chunk, "_SAMPLE_JACOBIAN_MAX_BYTES", None)
    if budget is not None:
        _ssao_chunk._SAMPLE_JACOBIAN_MAX_BYTES = 0
    try:
        rows["fwd_bwd_kernel_weights_recompute"] = median_time(step(True), repeats)
    finally:
        if budget is not None:
            _ssao_chunk._SAMPLE_JACOBIAN_MAX_BYTES = budget
    rows["fwd_bwd_3_constants_nearest_tau0.005"] = median_time(step(False, "nearest", 0.005), repeats)
    ratios = {
        "kernel+weights fwd+bwd / 3-constant fwd+bwd": rows["fwd_bwd_kernel_weights"] / rows["fwd_bwd_3_constants"],
        "kernel+weights recompute / 3-constant fwd+bwd":
            rows["fwd_bwd_kernel_weights_recompute"] / rows["fwd_bwd_3_constants"],
        "kernel+weights recompute / kernel+weights": rows["fwd_bwd_kernel_weights_recompute"]
        / rows["fwd_bwd_kernel_weights"],
        "kernel+weights fwd+bwd / forward": rows["fwd_bwd_kernel_weights"] / rows["forward"],
        "3-constant fwd+bwd / forward": rows["fwd_bwd_3_constants"] / rows["forward"],
        "kernel+weights fwd+bwd / 3-constant nearest tau=0.005 fwd+bwd":
            rows["fwd_bwd_kernel_weights"] / rows["fwd_bwd_3_constants_nearest_tau0.005"],
    }
    return rows, ratios


def _kernel_main(a) -> dict:
    """``--mode kernel``: the learned-kernel rows, merged into ``--out`` as ``kernel_grads``."""
    W, H = a.kernel_size
    gb = synthetic_gbuffer(H, W)
    B = a.kernel_views
    pos, nrm, P = (gb.position.expand(B, -1, -1, -1).contiguous(), gb.normal.expand(B, -1, -1, -1).contiguous(),
                   gb.camera.proj.expand(B, 4, 4))
    rounds = [_kernel_round(pos, nrm, P, a.samples, a.repeats) for _ in range(a.rounds)]
    rows = {k: statistics.median(r[0][k] for r in rounds) for k in rounds[0][0]}
    ratios = {k: statistics.median(r[1][k] for r in rounds) for k in rounds[0][1]}
    entry = {"size": [H, W], "views": B, "samples": a.samples, "repeats": a.repeats, "rounds": a.rounds,
             "threads": torch.get_num_threads(), "clock": a.clock, "load_average": os.getloadavg(), "note": a.note,
             "settings": "range_check hard, bilinear, tau 0.05 (nearest/tau 0.005 row: the 3-constant recipe)",
             "times_s": rows, "ratios": ratios, "ratios_per_round": [r[1] for r in rounds]}
    out = Path(a.out)
    result = json.loads(out.read_text()) if out.is_file() else {}
    result["kernel_grads"] = entry
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2))
    print(f"ssao kernel-gradient benchmark {B} x {W}x{H}, S={a.samples}, {torch.get_num_threads()} threads, "
          f"{a.clock} clock (medians of {a.repeats}, {a.rounds} round(s); load average {os.getloadavg()[0]:.1f}"
          f"{'; ' + a.note if a.note else ''})")
    for k, v in rows.items():
        print(f"  {k:40s} {v * 1e3:10.2f} ms")
    for k, v in ratios.items():
        spread = [rr[k] for rr in entry["ratios_per_round"]]
        print(f"  {k:62s} {v:6.2f}x  [{min(spread):.2f}-{max(spread):.2f}]")
    print(f"wrote {a.out} (kernel_grads)")
    return entry


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=512)
    ap.add_argument("--samples", type=int, default=32)
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--rounds", type=int, default=1, help="repeat the whole set; report per-ratio medians")
    ap.add_argument("--note", default="", help="free text stored with the result (e.g. 'machine shared')")
    ap.add_argument("--no-compile", action="store_true")
    ap.add_argument("--no-memory", action="store_true")
    ap.add_argument("--memory-size", type=int, default=1024)
    ap.add_argument("--memory-samples", type=int, default=64)
    ap.add_argument("--memory-runs", type=int, default=5,
                    help="fresh processes for the peak memory (peak RSS varies by ~0.1 GiB run to run: median)")
    ap.add_argument("--no-numba-compile", action="store_true",
                    help="skip the cold-cache compile time of the fused Numba kernel (a fresh process)")
    ap.add_argument("--threads", type=int, default=None, help="torch.set_num_threads (default: torch's)")
    ap.add_argument("--clock", choices=["wall", "cpu"], default="wall",
                    help="wall: perf_counter; cpu: process CPU time (sums threads; use with --threads 1 on a "
                         "busy machine, where OpenMP barriers make wall-clock ratios of many small ops unfair)")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "ssao.json"))
    ap.add_argument("--baseline-rev", default=None, metavar="REV",
                    help="also time the SSAO (ssao.py + _ssao_chunk.py) of this git revision, same rounds")
    ap.add_argument("--mode", choices=["all", "kernel"], default="all",
                    help="kernel: only the learned-kernel rows (kernel + weights gradients vs the 3 constants)")
    ap.add_argument("--kernel-size", type=int, nargs=2, default=[256, 192], metavar=("W", "H"),
                    help="--mode kernel: image size")
    ap.add_argument("--kernel-views", type=int, default=4, help="--mode kernel: views in the batch")
    a = ap.parse_args(argv)
    global CLOCK
    CLOCK = time.process_time if a.clock == "cpu" else time.perf_counter
    if a.threads:
        torch.set_num_threads(a.threads)
    if a.mode == "kernel":
        return _kernel_main(a)

    H = W = a.size
    S = a.samples
    gb = synthetic_gbuffer(H, W)
    pos, nrm, P = gb.position, gb.normal, gb.camera.proj
    compiled = None
    if not a.no_compile:
        t0 = time.perf_counter()
        cfn = torch.compile(ssao)
        with torch.no_grad():
            cfn(pos, nrm, P, radius=0.3, samples=S)
        t1 = time.perf_counter()
        cfg = torch.compile(lambda p, n, pr: ssao(p, n, pr, radius=0.3, samples=S, validate=False), fullgraph=True)
        with torch.no_grad():
            cfg(pos, nrm, P)
        compiled = (cfn, cfg, t1 - t0, time.perf_counter() - t1)
    old = None
    if a.baseline_rev is not None:
        try:
            old_fn = load_baseline_ssao(a.baseline_rev)
        except ValueError as e:
            print(f"bench_ssao: {e}", file=sys.stderr)
            raise SystemExit(2)
        old_c = None
        if not a.no_compile:
            old_c = torch.compile(old_fn)
            with torch.no_grad():
                old_c(pos, nrm, P, radius=0.3, samples=S)
        old = (old_fn, old_c)
    rounds = [_round(pos, nrm, P, S, a.repeats, compiled, old) for _ in range(a.rounds)]
    rows = {k: statistics.median(r[0][k] for r in rounds) for k in rounds[0][0]}
    ratios = {k: statistics.median(r[1][k] for r in rounds) for k in rounds[0][1]}
    b = statistics.median(r[2] for r in rounds)
    mem = None
    if not a.no_memory:
        runs = [peak_memory_child(a.memory_size, a.memory_samples) for _ in range(max(1, a.memory_runs))]
        peaks = sorted(r["peak_above_inputs_bytes"] for r in runs)
        mem = dict(runs[0], peak_above_inputs_bytes=statistics.median(peaks), runs=peaks)

    nb_compile = None if a.no_numba_compile else numba_compile_child()
    result = {
        "numba_compile_s": nb_compile,
        "size": [H, W], "samples": S, "repeats": a.repeats, "threads": torch.get_num_threads(), "clock": a.clock,
        "load_average": os.getloadavg(),
        "torch": torch.__version__, "machine": platform.processor() or platform.machine(),
        "platform": platform.platform(), "cpu_count": os.cpu_count(), "rounds": a.rounds, "note": a.note,
        "baseline_rev": a.baseline_rev,
        "times_s": rows, "baseline_s": b, "ratios": ratios,
        "ratios_per_round": [r[1] for r in rounds],
        # issue #14's targets (same-run ratios; memory in GiB above the inputs)
        "targets": {"forward_eager / baseline": 3.0, "forward_compiled / baseline": 1.5,
                    "forward_backward / forward (tau=0.05)": 2.5,
                    "forward_backward params only / forward (tau=0.05)": 2.0, "peak_memory_gib_1024_S64": 0.56},
        "memory": mem,
    }
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps(result, indent=2))
    print(f"ssao benchmark {H}x{W}, S={S}, {torch.get_num_threads()} threads, {a.clock} clock "
          f"(medians of {a.repeats}, {a.rounds} round(s); load average {os.getloadavg()[0]:.1f}; "
          f"{result['machine']}, {os.cpu_count()} CPUs{'; ' + a.note if a.note else ''})")
    for k, v in rows.items():
        print(f"  {k:32s} {v * 1e3:10.2f} ms" if not k.endswith("_s") else f"  {k:32s} {v:10.2f} s")
    for k, v in ratios.items():
        spread = [rr[k] for rr in result["ratios_per_round"]]
        t = result['targets'].get(k)
        print(f"  {k:52s} {v:6.2f}x  [{min(spread):.2f}-{max(spread):.2f}]"
              + (f"  (target <= {t})" if t else ""))
    if mem:
        print(f"  peak memory above inputs, fwd+bwd {a.memory_size}^2 S={a.memory_samples}: "
              f"{mem['peak_above_inputs_bytes'] / 2**30:.3f} GiB median of {len(mem['runs'])} processes "
              f"[{mem['runs'][0] / 2**30:.3f}-{mem['runs'][-1] / 2**30:.3f}] (target <= 0.56)")
    if nb_compile:
        print("  Numba kernel compile (cold cache, first fwd+bwd minus a compiled one): "
              + ", ".join(f"{k} {v:.1f} s" for k, v in nb_compile.items()))
    print(f"wrote {a.out}")
    return result


if __name__ == "__main__":
    main()
