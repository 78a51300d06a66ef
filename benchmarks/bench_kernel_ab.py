"""Interleaved A/B timing of the fused SSAO kernels (``ssao_torch/_ssao_numba.py``) of several git
revisions, in one process on the same captured inputs.

On a noisy shared machine a kernel's time moves by up to ~1.6× from one minute to the next (the
development VM, stop 26), so two separate runs cannot compare kernels a few per cent apart. This
script loads each revision's kernel module beside the current one (a copy of its source under
``.cache/kernel_ab/<commit>/``, so that Numba caches it between runs), captures the arguments of
one real G-buffer backward of the current ``ssao()`` (512², S = 32 by default, float32), and then
times, round-robin over the revisions, ``repeats`` times each:

* ``grad``: ``_run`` with the G-buffer backward's switches (texture gradient, the product's ``M``
  and ``X`` gradients: :func:`ssao_torch._ssao_numba.view_backward_product`'s call);
* ``values``: :func:`ssao_torch._ssao_numba.view_values` (the forward's values kernel).

It reports process-CPU medians, each revision's ratio to the first, and the largest difference of
each output against the first revision's (0 where a change keeps the bits). A revision whose
kernels take other arguments is reported as such (its rows skipped), not guessed at.
``WORKTREE`` names the working tree's file::

    python benchmarks/bench_kernel_ab.py --revs 0103c3b WORKTREE --repeats 15 --threads 1

Results: ``benchmarks/results/kernel_ab.json`` (``--out``). The first call of a revision compiles
its kernels (about a minute per revision here; cached after).
"""
from __future__ import annotations

import argparse
import json
import platform
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import torch  # noqa: E402

from benchmarks._common import load_module_copy, synthetic_gbuffer  # noqa: E402

KERNELS = "ssao_torch/_ssao_numba.py"


def _source(rev: str) -> tuple[str, str]:
    """``(label, source)`` of the kernel module at ``rev`` (``WORKTREE``: the working tree's file).
    Raises ``ValueError`` naming ``--revs``."""
    if rev == "WORKTREE":
        return "worktree", (ROOT / KERNELS).read_text()
    sha = subprocess.run(["git", "rev-parse", "--verify", "--quiet", f"{rev}^{{commit}}"], cwd=ROOT,
                         capture_output=True, text=True)
    src = subprocess.run(["git", "show", f"{rev}:{KERNELS}"], cwd=ROOT, capture_output=True, text=True)
    if sha.returncode or src.returncode:
        raise ValueError(f"--revs: expected git revisions with {KERNELS} (or WORKTREE), got {rev!r}")
    return sha.stdout.strip(), src.stdout


def load_kernels(rev: str, i: int):
    """The kernel module of ``rev`` as ``ssao_torch._ssao_numba_ab<i>`` (from a real file, so that
    Numba can cache it)."""
    label, text = _source(rev)
    return load_module_copy(text, f"ssao_torch._ssao_numba_ab{i}",
                            ROOT / ".cache" / "kernel_ab" / label / f"_ssao_numba_ab{i}.py")


def capture(size: int, samples: int) -> tuple:
    """The arguments of one G-buffer backward's kernel call (``view_backward_product``) of the
    current ``ssao()``: ``(g, M, X, A0, A1, A2, A3, tex, pz, radius, kh, wk, H, W, range_check,
    lookup, tau, needs)``."""
    from ssao_torch import _ssao_numba as K
    from ssao_torch.ssao import ssao

    seen = {}
    orig = K.view_backward_product

    def spy(*a, **kw):
        seen["args"] = a
        return orig(*a, **kw)

    K.view_backward_product = spy
    try:
        gb = synthetic_gbuffer(size, size)
        pos = gb.position.clone().requires_grad_(True)
        nrm = gb.normal.clone().requires_grad_(True)
        r = torch.tensor(0.3, requires_grad=True)
        ssao(pos, nrm, gb.camera.proj, radius=r, samples=samples, tau=0.05).mean().backward()
    finally:
        K.view_backward_product = orig
    if "args" not in seen:
        raise RuntimeError("the G-buffer backward did not take the fused kernel here (Numba off, or ATen's "
                           "scalar kernels?): nothing to compare")
    return seen["args"]


def _rows(mod, args) -> dict:
    (g, M, X, A0, A1, A2, A3, tex, pz, radius, kh, wk, H, W, rc, lk, tau, needs) = args
    flags = dict(need_A=False, need_tex=True, need_kh=bool(needs[5]), need_wk=False, factors=(M, X),
                 need_X=True, need_M=bool(needs[0]))
    return {"grad": lambda: mod._run(g, A0, A1, A2, A3, tex, pz, radius, kh, wk, H, W, rc, lk, tau, **flags),
            "values": lambda: mod.view_values(A0, A1, A2, A3, tex, pz, radius, kh, wk, H, W, rc, lk, tau)}


def _flat(out):
    """The tensors of a row's output, in order (``None`` entries and dicts skipped)."""
    if isinstance(out, torch.Tensor):
        return [out]
    return [t for t in out if isinstance(t, torch.Tensor)]


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--revs", nargs="+", required=True, help="git revisions (or WORKTREE); the first is the reference")
    ap.add_argument("--size", type=int, default=512)
    ap.add_argument("--samples", type=int, default=32)
    ap.add_argument("--repeats", type=int, default=15)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "kernel_ab.json"))
    a = ap.parse_args(argv)
    if a.repeats < 1 or a.size < 8 or a.samples < 1 or a.threads < 1:
        ap.error("--repeats, --samples and --threads must be >= 1 and --size >= 8")
    try:
        mods = [load_kernels(rev, i) for i, rev in enumerate(a.revs)]
    except ValueError as exc:
        ap.error(str(exc))
    torch.set_num_threads(a.threads)
    args = capture(a.size, a.samples)
    rows, skipped, outs = {}, {}, {}
    t0 = time.perf_counter()
    for rev, mod in zip(a.revs, mods):
        for name, fn in _rows(mod, args).items():
            try:
                outs[(rev, name)] = _flat(fn())          # the first call compiles
            except TypeError as exc:                       # other arguments at that revision
                skipped[f"{rev}:{name}"] = " ".join(str(exc).split())[:200]
                continue
            rows[(rev, name)] = fn
    print(f"compiled / first calls: {time.perf_counter() - t0:.0f} s")
    times = {k: [] for k in rows}
    for _ in range(a.repeats):
        for k, fn in rows.items():
            t = time.process_time()
            fn()
            times[k].append(time.process_time() - t)
    result = {"revs": a.revs, "size": a.size, "samples": a.samples, "repeats": a.repeats, "threads": a.threads,
              "clock": "process CPU", "machine": platform.machine(), "torch": torch.__version__,
              "cpu_capability": torch.backends.cpu.get_cpu_capability(), "skipped": skipped, "rows": {}}
    ref = a.revs[0]
    for (rev, name), ts in times.items():
        med = statistics.median(ts)
        row = {"median_s": med, "min_s": min(ts), "max_s": max(ts)}
        if (ref, name) in times:
            row["ratio_to_first"] = med / statistics.median(times[(ref, name)])
            diffs = [float((x.double() - y.double()).abs().max()) if x.shape == y.shape and x.numel() else None
                     for x, y in zip(outs[(rev, name)], outs[(ref, name)])]
            row["max_abs_diff_to_first"] = diffs
        result["rows"][f"{rev}:{name}"] = row
        print(f"  {rev:>12} {name:<7} {1e3 * med:8.1f} ms  x{row.get('ratio_to_first', float('nan')):.3f}"
              f"  max|diff| {row.get('max_abs_diff_to_first')}")
    for k, why in skipped.items():
        print(f"  skipped {k}: {why}")
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps(result, indent=2))
    print(f"wrote {a.out}")
    return result


if __name__ == "__main__":
    main()
