"""The fused CPU backward of SSAO's last step, AO from the occlusion sums (``ssao_torch._ao_numba``).

Reference: autograd's own backward of the same torch forward (``ssao._ao_from_sums``). The
forward is that function itself (bit for bit); the gradients to the sums and to the power agree
to rounding, on sums that put ``1 − occ / S`` above 1, inside (0, 1), below ``eps²``, at 0 and
below 0 (the ``_safe_pow`` branches), on background pixels, with power 0, for float32 and
float64, and through whole ``ssao()`` calls; float64 gradcheck and gradgradcheck; a non-finite
incoming gradient on background pixels stays out; the cases it must not take (weights,
strength, the occlusion output, a ``pixels`` subset, no graph) keep the torch path.
"""
from __future__ import annotations

import importlib

import pytest
import torch

pytest.importorskip("numba")

from ssao_torch import _ao_numba as AN  # noqa: E402
from ssao_torch.settings import SSAOSettings  # noqa: E402
from ssao_torch.ssao import ssao  # noqa: E402

sm = importlib.import_module("ssao_torch.ssao")
F64 = torch.float64
S = 16


def _sums(dtype, B=2, H=6, W=7):
    """Occlusion sums covering every branch of ``_safe_pow``, and a coverage mask."""
    g = torch.Generator().manual_seed(3)
    occ = torch.rand(B, H, W, generator=g, dtype=F64) * S * 0.9
    eps2 = torch.finfo(dtype).eps ** 2
    occ[0, 0, :4] = torch.tensor([S, S + 0.5, -1.0, S * (1 - eps2 / 4)], dtype=F64)  # base 0, < 0, > 1, < eps²
    cov = torch.rand(B, H, W, generator=g) > 0.15
    cov[0, 0, :4] = True
    return occ.to(dtype), cov


def _grads(fused: bool, occ, power, cov, w):
    o = occ.clone().requires_grad_(True)
    p = power.clone().requires_grad_(power.requires_grad)
    leaves = [o] + ([p] if power.requires_grad else [])
    if fused:
        assert AN.usable(o, p, cov)
        out = AN.ao(sm._ao_from_sums, o, p, cov, S)
    else:
        out = sm._ao_from_sums(o, p, cov, S)
    return out.detach(), torch.autograd.grad((out * w).sum(), leaves)


@pytest.mark.parametrize("dtype", [torch.float32, F64])
@pytest.mark.parametrize("power", [[1.7, 0.6], [0.0, 2.0]])
@pytest.mark.parametrize("power_grad", [True, False])
def test_matches_autograd(dtype, power, power_grad):
    occ, cov = _sums(dtype)
    pw = torch.tensor(power, dtype=dtype).requires_grad_(power_grad)
    w = torch.linspace(-1.0, 2.0, occ.numel(), dtype=dtype).view_as(occ)
    a, ga = _grads(True, occ, pw, cov, w)
    b, gb = _grads(False, occ, pw, cov, w)
    assert torch.equal(a, b)                                     # the torch forward, bit for bit
    tol = 1e-12 if dtype == F64 else 1e-5
    for x, y in zip(ga, gb):
        assert torch.isfinite(x).all()
        assert (x - y).abs().max() <= tol * y.abs().max().clamp_min(1.0)


def test_background_gradient_stays_out():
    occ, cov = _sums(F64)
    o = occ.clone().requires_grad_(True)
    p = torch.tensor([1.3, 0.8], dtype=F64, requires_grad=True)
    out = AN.ao(sm._ao_from_sums, o, p, cov, S)
    g = torch.ones_like(out).masked_fill(~cov, float("inf"))
    go, gp = torch.autograd.grad(out, (o, p), g)
    assert torch.isfinite(go).all() and torch.isfinite(gp).all() and (go[~cov] == 0).all()


def test_gradcheck_and_gradgradcheck_f64():
    occ, cov = _sums(F64, H=3, W=4)
    occ = occ.clamp(0.5, S - 0.5)           # away from the kinks (base = 0, eps²), where finite differences fail

    def f(o, p):
        return AN.ao(sm._ao_from_sums, o, p, cov, S)
    args = (occ.clone().requires_grad_(True), torch.tensor([1.4, 0.7], dtype=F64, requires_grad=True))
    assert torch.autograd.gradcheck(f, args, eps=1e-6, atol=1e-8)
    assert torch.autograd.gradgradcheck(f, args, eps=1e-6, atol=1e-7)


def _wall(dtype=torch.float32, H=9, W=10):
    y, x = torch.meshgrid(torch.linspace(-1, 1, H, dtype=F64), torch.linspace(-1, 1, W, dtype=F64), indexing="ij")
    z = -3.0 - 0.3 * torch.sin(3 * x) * torch.cos(2 * y)
    pos = torch.stack((x, y, z))[None]
    nrm = torch.stack((0.9 * torch.cos(3 * x) * torch.cos(2 * y), -0.6 * torch.sin(3 * x) * torch.sin(2 * y),
                       torch.ones_like(z)))[None]
    P = torch.tensor([[1.8, 0, 0, 0], [0, 1.8, 0, 0], [0, 0, -1.01, -0.2], [0, 0, -1, 0]], dtype=F64)
    return pos.to(dtype), nrm.to(dtype), P.to(dtype)


def test_through_ssao_matches_torch_path(monkeypatch):
    pos, nrm, P = _wall()

    def run(fused):
        monkeypatch.setattr(AN, "usable", AN.usable if fused else (lambda *a: False))
        p = pos.clone().requires_grad_(True)
        r = torch.tensor(0.4, requires_grad=True)
        pw = torch.tensor(1.6, requires_grad=True)
        ao = ssao(p, nrm, P, radius=r, power=pw, samples=8, tau=0.05)
        return (ao.detach(),) + torch.autograd.grad(ao.square().sum(), (p, r, pw))
    orig = AN.usable
    calls = []
    monkeypatch.setattr(AN._AO, "apply", staticmethod(lambda *a, _f=AN._AO.apply: calls.append(1) or _f(*a)))
    a = run(True)
    assert calls
    monkeypatch.setattr(AN, "usable", orig)
    b = run(False)
    assert torch.equal(a[0], b[0])
    for x, y in zip(a[1:], b[1:]):
        assert (x - y).abs().max() <= 1e-5 * y.abs().max().clamp_min(1.0)


@pytest.mark.parametrize("case", ["weights", "strength", "return_occlusion", "pixels", "no_graph"])
def test_torch_path_where_it_must_not_run(case, monkeypatch):
    pos, nrm, P = _wall()
    monkeypatch.setattr(AN._AO, "apply", lambda *a: (_ for _ in ()).throw(AssertionError("fused path taken")))
    r = torch.tensor(0.4, requires_grad=case != "no_graph")
    kw = {"weights": torch.ones(8)} if case == "weights" else {"strength": 0.8} if case == "strength" else \
        {"return_occlusion": True} if case == "return_occlusion" else \
        {"pixels": torch.arange(0, 90, 7)[None]} if case == "pixels" else {}
    if case == "weights":  # per-sample weights come with a settings object
        out = ssao(pos, nrm, P, settings=SSAOSettings(radius=r, samples=8, tau=0.05, weights=kw["weights"]))
    else:
        out = ssao(pos, nrm, P, radius=r, samples=8, tau=0.05, **kw)
    ao = out[0] if isinstance(out, tuple) else out
    if ao.requires_grad:
        ao.sum().backward()
    assert torch.isfinite(ao).all()


def test_create_graph_with_a_power_tied_into_the_sums_matches_torch_path(monkeypatch):
    # the power an ancestor of the sums (a bias tied to it): the create_graph backward counts each path once
    pos, nrm, P = _wall(F64)
    orig = AN.usable

    def grads(fused):
        monkeypatch.setattr(AN, "usable", orig if fused else (lambda *a: False))
        pw = torch.tensor(1.6, dtype=F64, requires_grad=True)
        p = pos.clone().requires_grad_(True)
        ao = ssao(p, nrm, P, radius=0.4, bias=0.05 * pw, power=pw, samples=8, tau=0.2)
        g1, = torch.autograd.grad(ao.square().sum(), pw, create_graph=True)
        g2, = torch.autograd.grad(g1, p)
        return g1.detach(), g2
    a, b = grads(True), grads(False)
    for x, y in zip(a, b):
        assert torch.allclose(x, y, rtol=1e-9, atol=1e-11)


def test_batched_backward_matches_torch_path(monkeypatch):
    pos, nrm, P = _wall(F64, H=5, W=6)
    orig = AN.usable

    def jac(fused):
        monkeypatch.setattr(AN, "usable", orig if fused else (lambda *a: False))
        return torch.autograd.functional.jacobian(
            lambda pw: ssao(pos, nrm, P, radius=0.4, power=pw, samples=4, tau=0.2).flatten(),
            torch.tensor(1.6, dtype=F64), vectorize=True)
    assert torch.allclose(jac(True), jac(False), rtol=1e-10, atol=1e-12)
