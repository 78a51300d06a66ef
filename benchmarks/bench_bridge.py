"""Benchmark the torch → JAX bridge: callback overhead, Jacobian cost, solve times.

Usage: ``python benchmarks/bench_bridge.py [--repeats 7] [--size 64] [--threads N]``

Measures, in the same run (so ratios are meaningful on a noisy machine), medians over repeats:

* ``r`` direct in torch vs through ``jax.jit(bridge.fn)`` (the pure_callback + DLPack overhead);
* ``J`` by ``torch.func.jacfwd`` directly vs ``jax.jit(jax.jacfwd(bridge.fn))`` (one callback);
* every solver on a 3-parameter exponential decay (N=20) and on an image-sized 4-parameter
  residual (N = size², SSAO-like: a smooth falloff fitted per pixel); first call (trace +
  compile) and the median of the compiled reruns, with steps and callback counts (bridges built
  with ``on_nonfinite="reject"``).

Writes ``benchmarks/results/bridge.json`` and prints a table.
"""
from __future__ import annotations

import argparse
import json
import platform
import statistics
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import torch

from ssao_torch.fit.bridge import METHODS, TorchResidualBridge, solve


def _median_time(f, repeats: int, inner: int = 1) -> float:
    f()  # warm-up
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(inner):
            f()
        ts.append((time.perf_counter() - t0) / inner)
    return statistics.median(ts)


def exp_problem():
    t = np.linspace(0.0, 4.0, 20)
    y = 2.0 * np.exp(-1.3 * t) + 0.5 + 0.02 * np.random.default_rng(0).standard_normal(20)

    def res(x, args):
        return x[0] * torch.exp(-x[1] * args[:20]) + x[2] - args[20:]

    return "expdecay_N20_P3", res, 3, 20, np.concatenate([t, y]), np.array([1.0, 1.0, 0.0])


def image_problem(size: int):
    """r = intensity * (1 - exp(-(d/radius)^power)) + bias - target over a size x size image."""
    yy, xx = np.meshgrid(np.linspace(-1, 1, size), np.linspace(-1, 1, size), indexing="ij")
    d = np.sqrt(xx**2 + yy**2).ravel() + 0.05
    truth = (0.8, 0.6, 2.0, 0.1)
    target = truth[0] * (1 - np.exp(-((d / truth[1]) ** truth[2]))) + truth[3]
    target = target + 0.01 * np.random.default_rng(1).standard_normal(target.shape)
    n = size * size

    def res(x, args):
        dd, tgt = args[:n], args[n:]
        return x[0] * (1 - torch.exp(-((dd / x[1]) ** x[2]))) + x[3] - tgt

    return f"falloff_N{n}_P4", res, 4, n, np.concatenate([d, target]), np.array([0.5, 0.5, 1.5, 0.0])


def bench_problem(name, res, P, N, args, x0, repeats):
    # "reject": BFGS's first identity-Hessian step overshoots into NaN territory on the image
    # residual; its line search then backtracks (counted in n_nonfinite).
    b = TorchResidualBridge(res, P, N, len(args), on_nonfinite="reject")
    xt, at = torch.tensor(x0), torch.tensor(args)
    xj, aj = jnp.asarray(x0), jnp.asarray(args)
    fn_jit = jax.jit(b.fn)
    jac_jit = jax.jit(jax.jacfwd(b.fn))
    t_r_torch = _median_time(lambda: res(xt, at), repeats, inner=20)
    t_r_bridge = _median_time(lambda: fn_jit(xj, aj).block_until_ready(), repeats, inner=20)
    t_j_torch = _median_time(lambda: torch.func.jacfwd(res)(xt, at), repeats, inner=5)
    t_j_bridge = _median_time(lambda: jac_jit(xj, aj).block_until_ready(), repeats, inner=5)
    row = {
        "problem": name,
        "residual_torch_us": t_r_torch * 1e6,
        "residual_bridge_us": t_r_bridge * 1e6,
        "residual_ratio": t_r_bridge / t_r_torch,
        "jacobian_torch_us": t_j_torch * 1e6,
        "jacobian_bridge_us": t_j_bridge * 1e6,
        "jacobian_ratio": t_j_bridge / t_j_torch,
        "solves": {},
    }
    for method in METHODS:
        first = solve(b, x0, args, method=method, max_steps=500)
        times = [solve(b, x0, args, method=method, max_steps=500).wall_time_s for _ in range(repeats)]
        last = solve(b, x0, args, method=method, max_steps=500)
        row["solves"][method] = {
            "result": last.result,
            "steps": last.steps,
            "n_calls": last.n_calls,
            "n_jac_calls": last.n_jac_calls,
            "n_nonfinite": last.n_nonfinite,
            "loss": last.loss,
            "first_call_s": first.wall_time_s,
            "median_s": statistics.median(times),
            "per_jacobian_us": statistics.median(times) / max(last.n_jac_calls, 1) * 1e6,
        }
    row["n_traces"] = b.n_traces
    return row


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--size", type=int, default=64, help="image side of the SSAO-like residual")
    ap.add_argument("--threads", type=int, default=0, help="torch.set_num_threads (0: torch's default)")
    ap.add_argument("--out", default=str(Path(__file__).parent / "results" / "bridge.json"))
    a = ap.parse_args()
    if a.threads > 0:  # on a loaded 2-core box, 2 OpenMP threads can make a 60 us op take 12 ms
        torch.set_num_threads(a.threads)
    rows = [bench_problem(*exp_problem(), a.repeats), bench_problem(*image_problem(a.size), a.repeats)]
    out = {
        "benchmark": "bridge",
        "machine": platform.platform(),
        "torch": torch.__version__,
        "jax": jax.__version__,
        "torch_threads": torch.get_num_threads(),
        "repeats": a.repeats,
        "rows": rows,
    }
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps(out, indent=2))
    print(f"{'problem':<20} {'r torch us':>10} {'r bridge us':>11} {'ratio':>6} {'J torch us':>10} {'J bridge us':>11} {'ratio':>6}")
    for r in rows:
        print(
            f"{r['problem']:<20} {r['residual_torch_us']:>10.1f} {r['residual_bridge_us']:>11.1f} {r['residual_ratio']:>6.2f}"
            f" {r['jacobian_torch_us']:>10.1f} {r['jacobian_bridge_us']:>11.1f} {r['jacobian_ratio']:>6.2f}"
        )
    print(f"\n{'problem':<20} {'method':<20} {'result':<12} {'steps':>5} {'jac':>4} {'first s':>8} {'median ms':>9} {'loss':>10}")
    for r in rows:
        for m, s in r["solves"].items():
            print(
                f"{r['problem']:<20} {m:<20} {s['result']:<12} {s['steps']:>5} {s['n_jac_calls']:>4}"
                f" {s['first_call_s']:>8.2f} {s['median_s'] * 1e3:>9.2f} {s['loss']:>10.3g}"
            )
    print(f"\nwrote {a.out}")


if __name__ == "__main__":
    main()
