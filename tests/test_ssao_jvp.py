"""Forward mode through the SSAO chunk kernel (``ssao_torch._ssao_chunk._ViewOcclusionJvp``).

Under ``torch.func.jvp`` / ``jacfwd`` and :mod:`torch.autograd.forward_ad`, when only the
coefficients, the pixel z and the radius carry tangents (gradients to radius / bias / power /
strength or to the normals: the fitting case), the chunk loop's tangent is ``J · t`` from the
per-pixel Jacobian its forward accumulates, instead of a forward-mode pass through the whole graph.
Oracles: ``torch.func.jacrev`` (reverse mode through the plain autograd graph: no custom Function
is used without tangents inside ``torch.func``) and float64 central differences; the new Function
is checked to be the one taking the path (a count of its calls), and the fallbacks (tangents on
the looked-up texture, primals batched by ``vmap``) to give the same numbers as before.
"""
from __future__ import annotations

import time

import pytest
import torch
import torch.autograd.forward_ad as fwAD

import ssao_torch._ssao_chunk as chunk_mod
from ssao_torch import ssao
from ssao_torch.kernel import noise_tile, sphere_kernel
from ssao_torch.settings import SSAOSettings
from ssao_torch.ssao import _ssao

from helpers import numba_values_atol
from test_ssao import step, wavy

F64 = torch.float64
CASES = [("none", 0.1), ("hard", 0.1), ("smooth", 0.1), ("smooth", 0.0), ("hard", 0.0)]
X0 = torch.tensor([0.7, 0.02, 1.7, 0.8], dtype=F64)          # radius, bias, power, strength


@pytest.fixture
def jvp_calls(monkeypatch):
    """Counts the calls of the forward-mode Function (so a test can tell which path ran)."""
    calls = []
    orig = chunk_mod._ViewOcclusionJvp.apply

    def counting(*args):
        calls.append(1)
        return orig(*args)

    monkeypatch.setattr(chunk_mod._ViewOcclusionJvp, "apply", counting)
    return calls


def _scene():
    pos, nrm, P = wavy(H=8, W=10)
    k = sphere_kernel(7, seed=3, dtype=F64)
    return pos, nrm, P, k, noise_tile(0, dtype=F64)


def _weights(S):
    g = torch.Generator().manual_seed(1)
    return 0.2 + 2.0 * torch.rand(S, generator=g, dtype=F64)


def _param_fn(lookup, range_check, tau, weighted, strength=True, chunk=3):
    pos, nrm, P, k, nz = _scene()
    w = _weights(k.shape[0]) if weighted else None

    def f(x):
        extra = {"strength": x[3]} if strength else {}
        s = SSAOSettings(radius=x[0], bias=x[1], power=x[2], kernel=k, noise=nz, lookup=lookup,
                         range_check=range_check, tau=tau, weights=w, **extra)
        return _ssao(s, pos, nrm, P, chunk=chunk).flatten()
    return f


@pytest.mark.parametrize("weighted", [False, True])
@pytest.mark.parametrize("lookup", ["nearest", "bilinear"])
@pytest.mark.parametrize("range_check,tau", CASES)
def test_jacfwd_params_matches_jacrev(jvp_calls, lookup, range_check, tau, weighted):
    f = _param_fn(lookup, range_check, tau, weighted)
    Jf = torch.func.jacfwd(f)(X0)
    assert len(jvp_calls) == 1, "jacfwd did not take the forward-mode Function"
    Jr = torch.func.jacrev(f)(X0)
    assert Jf.shape == (80, 4)
    assert torch.isfinite(Jf).all()
    assert Jr.abs().max() > 0 and (tau == 0.0 or Jr[:, 0].abs().max() > 0)      # radius matters when relaxed
    torch.testing.assert_close(Jf, Jr, rtol=1e-10, atol=1e-12)
    # the primal under jacfwd is the plain forward's (to rounding where the fused Numba kernel computes it)
    torch.testing.assert_close(torch.func.jvp(f, (X0,), (torch.ones_like(X0),))[0], f(X0), rtol=0,
                               atol=numba_values_atol(X0))


@pytest.mark.parametrize("lookup", ["nearest", "bilinear"])
@pytest.mark.parametrize("range_check", ["hard", "smooth"])
def test_jacfwd_params_matches_finite_differences(lookup, range_check):
    f = _param_fn(lookup, range_check, 0.1, True)
    Jf = torch.func.jacfwd(f)(X0)
    h = 1e-6
    cols = [(f(X0 + h * e) - f(X0 - h * e)) / (2 * h) for e in torch.eye(4, dtype=F64)]
    torch.testing.assert_close(Jf, torch.stack(cols, 1), rtol=1e-5, atol=1e-7)


@pytest.mark.parametrize("weighted", [False, True])
@pytest.mark.parametrize("range_check,tau", [("hard", 0.1), ("smooth", 0.0)])
def test_forward_ad_dual_matches_jacfwd(jvp_calls, range_check, tau, weighted):
    f = _param_fn("bilinear", range_check, tau, weighted)
    t = torch.tensor([0.3, -1.1, 0.5, 0.7], dtype=F64)
    with fwAD.dual_level():
        out = fwAD.unpack_dual(f(fwAD.make_dual(X0, t)))
    assert len(jvp_calls) == 1
    torch.testing.assert_close(out.primal, f(X0), rtol=0, atol=numba_values_atol(X0))
    torch.testing.assert_close(out.tangent, torch.func.jacfwd(f)(X0) @ t, rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("lookup", ["nearest", "bilinear"])
@pytest.mark.parametrize("range_check,tau", [("hard", 0.1), ("smooth", 0.05)])
def test_jacfwd_normal_matches_jacrev(jvp_calls, lookup, range_check, tau):
    pos, nrm, P, k, nz = _scene()

    def f(n):
        return ssao(pos, n, P, 0.7, 0.02, 1.5, kernel=k, noise=nz, lookup=lookup, range_check=range_check, tau=tau,
                    chunk=4).flatten()
    Jf = torch.func.jacfwd(f)(nrm)
    assert len(jvp_calls) == 1
    Jr = torch.func.jacrev(f)(nrm)
    assert Jr.abs().max() > 0
    torch.testing.assert_close(Jf, Jr, rtol=1e-10, atol=1e-12)


def test_position_tangents_fall_back_to_the_graph(jvp_calls):
    """Position moves the looked-up texture: no J · t rule for that, the graph path runs (nearest:
    grid_sample has no forward-mode derivative) and agrees with jacrev."""
    pos, nrm, mask, P = step(H=6, W=8)
    k = sphere_kernel(5, seed=2, dtype=F64)
    nz = noise_tile(0, dtype=F64)

    def f(p):
        return ssao(p, nrm, P, 0.6, 0.02, 1.3, kernel=k, noise=nz, lookup="nearest", range_check="hard", tau=0.1,
                    mask=mask).flatten()
    Jf = torch.func.jacfwd(f)(pos)
    assert len(jvp_calls) == 0
    torch.testing.assert_close(Jf, torch.func.jacrev(f)(pos), rtol=1e-10, atol=1e-12)


def test_vmapped_primals_fall_back_and_match_a_loop(jvp_calls):
    """Primals batched by vmap (a batch of parameter points): the graph path, same Jacobians."""
    f = _param_fn("nearest", "hard", 0.1, False)
    xs = torch.stack((X0, X0 * 1.1, X0 * 0.9))
    Jv = torch.func.vmap(torch.func.jacfwd(f))(xs)
    assert len(jvp_calls) == 0
    for x, J in zip(xs, Jv):
        torch.testing.assert_close(J, torch.func.jacrev(f)(x), rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("lookup", ["nearest", "bilinear"])
def test_forward_mode_with_a_reverse_pass_keeps_the_graph_path(jvp_calls, lookup):
    """J is a non-differentiable output of the forward-mode Function, so second-order mixes
    (jacrev of jacfwd, forward_ad on tensors that require grad) keep the autograd graph: the same
    second derivatives as reverse over reverse (nearest; bilinear: grid_sample has no forward-mode
    derivative, as before)."""
    f = _param_fn(lookup, "hard", 0.1, True, strength=False)
    x = X0[:3]

    def g(x_):
        return f(torch.cat((x_, X0[3:]))).sum()
    H_rr = torch.func.jacrev(torch.func.jacrev(g))(x)
    t = torch.tensor([0.2, 0.3, -0.4], dtype=F64)
    x1 = x.clone().requires_grad_(True)
    if lookup == "bilinear":
        with pytest.raises(NotImplementedError, match="grid_sampler_2d"):
            torch.func.jacrev(torch.func.jacfwd(g))(x)
        return
    torch.testing.assert_close(torch.func.jacrev(torch.func.jacfwd(g))(x), H_rr, rtol=1e-8, atol=1e-10)
    with fwAD.dual_level():
        tan = fwAD.unpack_dual(g(fwAD.make_dual(x1, t))).tangent
    (gr,) = torch.autograd.grad(tan, x1)
    torch.testing.assert_close(gr, H_rr @ t, rtol=1e-8, atol=1e-10)
    assert len(jvp_calls) == 0


def test_timing_jacfwd_vs_primal():
    """Not an assertion: prints the cost of a jacfwd Jacobian (4 parameters) against one primal."""
    pos, nrm, P = wavy(H=48, W=64)
    k = sphere_kernel(16, seed=3, dtype=F64)
    nz = noise_tile(0, dtype=F64)

    def f(x):
        s = SSAOSettings(radius=x[0], bias=x[1], power=x[2], strength=x[3], kernel=k, noise=nz, lookup="bilinear",
                         range_check="smooth", tau=0.05)
        return _ssao(s, pos, nrm, P).flatten()

    def best(fn, n=3):
        ts = []
        for _ in range(n):
            t0 = time.perf_counter()
            fn()
            ts.append(time.perf_counter() - t0)
        return min(ts)
    tp = best(lambda: f(X0))
    tf = best(lambda: torch.func.jacfwd(f)(X0))
    print(f"\nssao 48x64 S=16 float64: primal {tp * 1e3:.1f} ms, jacfwd (4 columns) {tf * 1e3:.1f} ms "
          f"({tf / tp:.1f}x; shared machine, min of 3)")


def test_all_background_with_huge_kernel_keeps_parameter_gradients_finite():
    """Fuzz finding: an all-background G-buffer with kernel offsets ~1e20 — the background pixels'
    per-pixel Jacobian overflows, but they do not reach the result (g = 0): the radius / bias /
    power gradients are 0, not NaN (parameter-only path, the fitting case)."""
    from ssao_torch import ssao
    pos = torch.zeros(1, 3, 4, 4)
    pos[:, 2] = 1.0                                   # z > 0: every pixel is background
    nrm = torch.zeros(1, 3, 4, 4)
    nrm[:, 2] = 1.0
    proj = torch.tensor([[1.0, 0, 0, 0], [0, 1, 0, 0], [0, 0, -1.002, -0.2002], [0, 0, -1, 0]])[None]
    k = torch.rand(8, 3, generator=torch.Generator().manual_seed(0))
    k[:, 2] = k[:, 2].abs()
    for scale in (1e20, 1e30):
        for tau in (0.0, 0.05):
            r = torch.tensor(0.5, requires_grad=True)
            b = torch.tensor(0.01, requires_grad=True)
            ao = ssao(pos, nrm, proj, radius=r, bias=b, power=1.0, samples=8, kernel=k * scale, tau=tau,
                      range_check="smooth")
            ao.sum().backward()
            assert torch.equal(ao, torch.ones_like(ao))
            assert r.grad == 0 and b.grad == 0, (scale, tau, r.grad, b.grad)
