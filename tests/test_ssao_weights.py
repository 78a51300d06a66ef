"""Per-sample kernel weights of :func:`ssao_torch.ssao.ssao` (``SSAOSettings.weights``).

With weights ``w`` (``(S,)``, ``>= 0``, not all zero) the estimator is
``ao = (1 − Σ_k w_k occ_k range_k / Σ_k w_k) ^ power`` (then strength); uniform weights give the
unweighted estimator, ``weights=None`` is the old path itself. The oracle is :func:`ssao_loop`
(forward), and for gradients its central differences in float64 (the AO is a rational function of
the weights, with the per-sample terms independent of them, so the differences are accurate to
~1e-9); the chunk's analytic backward, the checkpoint backward and the differentiable
(double-backward) backward are compared with each other and with ``gradcheck``.
"""
from __future__ import annotations

import dataclasses

import pytest
import torch

from ssao_torch.kernel import hemisphere_kernel, noise_tile, sphere_kernel
from ssao_torch.settings import SSAOSettings
from ssao_torch.ssao import SSAO, _ssao, ssao_loop

from test_ssao import step, untied, wavy

F64 = torch.float64


def with_weights(s: SSAOSettings, w) -> SSAOSettings:
    """``s`` with ``weights = w`` (through ``replace`` once settings.py has the field)."""
    if "weights" in {f.name for f in dataclasses.fields(SSAOSettings)}:
        return s.replace(weights=w)
    s = s.replace()
    object.__setattr__(s, "weights", w)
    return s


def _weights(S, seed=0, dtype=F64, device=None):
    g = torch.Generator().manual_seed(seed)
    return (0.2 + 2.0 * torch.rand(S, generator=g, dtype=F64)).to(device, dtype)


def _inputs(device=None):
    pos, nrm, mask, P = step(H=8, W=10, device=device)
    return pos, nrm, mask, P


def _loop(s, pos, nrm, P, mask):
    return ssao_loop(pos, nrm, P, settings=s, mask=mask, return_occlusion=True)


@pytest.mark.parametrize("lookup", ["nearest", "bilinear"])
@pytest.mark.parametrize("range_check,tau", [("none", 0.0), ("hard", 0.0), ("smooth", 0.0), ("hard", 0.1)])
def test_weighted_fast_path_matches_loop(device, lookup, range_check, tau):
    pos, nrm, mask, P = _inputs(device)
    k = sphere_kernel(7, seed=3, dtype=F64, device=device)
    w = _weights(7, seed=1, device=device)
    s = with_weights(SSAOSettings(radius=0.7, bias=0.02, power=1.7, kernel=k, lookup=lookup,
                                  range_check=range_check, tau=tau), w)
    ao, occ = _ssao(s, pos, nrm, P, mask=mask, chunk=3, return_occlusion=True)
    ao_ref, occ_ref = _loop(s, pos, nrm, P, mask)
    torch.testing.assert_close(ao, ao_ref, rtol=0, atol=1e-12)
    torch.testing.assert_close(occ, occ_ref, rtol=0, atol=1e-12)
    # not the unweighted result: the weights change something here
    s0 = SSAOSettings(radius=0.7, bias=0.02, power=1.7, kernel=k, lookup=lookup, range_check=range_check, tau=tau)
    assert float((_ssao(s0, pos, nrm, P, mask=mask) - ao).abs().max()) > 1e-3


def test_uniform_weights_equal_the_unweighted_estimator(device):
    pos, nrm, mask, P = _inputs(device)
    k = hemisphere_kernel(6, seed=2, dtype=F64, device=device)
    for scale in (1.0, 0.37):
        s0 = SSAOSettings(radius=0.6, bias=0.02, power=1.5, kernel=k, tau=0.1, range_check="hard")
        s = with_weights(s0, torch.full((6,), scale, dtype=F64, device=device))
        a0, o0 = _ssao(s0, pos, nrm, P, mask=mask, return_occlusion=True)
        a1, o1 = _ssao(s, pos, nrm, P, mask=mask, return_occlusion=True)
        torch.testing.assert_close(a1, a0, rtol=0, atol=1e-14)
        torch.testing.assert_close(o1, o0, rtol=0, atol=1e-13)
        assert float(a0.min()) < 0.9


def test_zero_weight_drops_a_sample(device):
    # weight 0 on samples 3..5 = the kernel of samples 0..2 alone
    pos, nrm, mask, P = _inputs(device)
    k = sphere_kernel(6, seed=4, dtype=F64, device=device)
    w = torch.tensor([1.0, 1.0, 1.0, 0.0, 0.0, 0.0], dtype=F64, device=device)
    s = with_weights(SSAOSettings(radius=0.6, kernel=k, tau=0.1), w)
    ref = _ssao(SSAOSettings(radius=0.6, kernel=k[:3], tau=0.1), pos, nrm, P, mask=mask)
    torch.testing.assert_close(_ssao(s, pos, nrm, P, mask=mask, chunk=4), ref, rtol=0, atol=1e-14)


def _grads(mode, lookup, range_check, tau, device, create_graph=False):
    pos, nrm, mask, P = _inputs(device)
    pos = untied(pos, mask)         # no sample on its pixel's plane: the kink's subgradient is CPU-dependent
    p = pos.clone().requires_grad_(True)
    r = torch.tensor(0.65, dtype=F64, device=device, requires_grad=True)
    k = sphere_kernel(7, seed=5, dtype=F64, device=device).requires_grad_(True)
    w = _weights(7, seed=2, device=device).requires_grad_(True)
    s = with_weights(SSAOSettings(radius=r, bias=0.02, power=1.4, kernel=k, lookup=lookup, range_check=range_check,
                                  tau=tau), w)
    ao = _ssao(s, p, nrm, P, mask=mask, chunk=3, backward=mode)
    cw = torch.linspace(0.5, 1.5, ao.numel(), dtype=F64, device=device).view_as(ao)
    gs = torch.autograd.grad((ao * cw).sum(), (p, r, k, w), allow_unused=True, create_graph=create_graph)
    return [torch.zeros_like(x) if g is None else g.detach() for g, x in zip(gs, (p, r, k, w))], \
        (s, pos, nrm, P, mask, cw)


@pytest.mark.parametrize("lookup", ["nearest", "bilinear"])
@pytest.mark.parametrize("range_check,tau", [("hard", 0.0), ("none", 0.1), ("hard", 0.1), ("smooth", 0.0)])
def test_weight_gradients_match_loop_differences_in_every_backward(device, lookup, range_check, tau):
    g_a, (s, pos, nrm, P, mask, cw) = _grads("analytic", lookup, range_check, tau, device)
    g_c, _ = _grads("checkpoint", lookup, range_check, tau, device)
    g_g, _ = _grads("analytic", lookup, range_check, tau, device, create_graph=True)   # the graph backward
    for ga, gc, gg in zip(g_a, g_c, g_g):
        torch.testing.assert_close(ga, gc, rtol=1e-9, atol=1e-11)
        torch.testing.assert_close(gg, gc, rtol=1e-9, atol=1e-11)
    # the weight gradient against central differences of the slow loop
    w0 = s.weights.detach()
    sd = s.replace(radius=float(s.radius.detach()), kernel=s.kernel.detach())
    fd = torch.zeros_like(w0)
    h = 1e-6
    for i in range(w0.numel()):
        e = torch.zeros_like(w0)
        e[i] = h
        up = (_loop(with_weights(sd, w0 + e), pos, nrm, P, mask)[0] * cw).sum()
        dn = (_loop(with_weights(sd, w0 - e), pos, nrm, P, mask)[0] * cw).sum()
        fd[i] = (up - dn) / (2 * h)
    assert float(fd.abs().max()) > 1e-3                         # the weights matter here
    torch.testing.assert_close(g_a[3], fd, rtol=1e-6, atol=1e-8)


@pytest.mark.parametrize("mode", ["analytic", "checkpoint"])
def test_gradcheck_weights_and_kernel(device, mode):
    pos, nrm, P = wavy(H=5, W=6, seed=1, device=device)
    nz = noise_tile(1, dtype=F64, device=device)

    def f(k, w, r):
        s = with_weights(SSAOSettings(radius=r, bias=0.02, power=1.3, kernel=k, noise=nz, tau=0.3,
                                      range_check="hard"), w)
        return _ssao(s, pos, nrm, P, chunk=2, backward=mode)

    k = hemisphere_kernel(4, seed=1, dtype=F64, device=device).requires_grad_(True)
    w = _weights(4, seed=3, device=device).requires_grad_(True)
    r = torch.tensor(0.4, dtype=F64, device=device, requires_grad=True)
    assert torch.autograd.gradcheck(f, (k, w, r), eps=1e-6, atol=1e-6)


def test_gradgradcheck_weights(device):
    pos, nrm, P = wavy(H=4, W=5, seed=2, device=device)
    k = hemisphere_kernel(3, seed=2, dtype=F64, device=device)

    def f(w, r):
        s = with_weights(SSAOSettings(radius=r, bias=0.027, kernel=k, tau=0.3, range_check="smooth"), w)
        return _ssao(s, pos, nrm, P, chunk=2)

    w = _weights(3, seed=4, device=device).requires_grad_(True)
    r = torch.tensor(0.41, dtype=F64, device=device, requires_grad=True)
    assert torch.autograd.gradgradcheck(f, (w, r), eps=1e-6, atol=1e-5)


def test_weights_through_torch_func(device):
    # inside torch.func the plain autograd graph of the weighted chunk is used
    pos, nrm, P = wavy(H=4, W=5, device=device)
    k = hemisphere_kernel(4, seed=1, dtype=F64, device=device)

    def f(w):
        return _ssao(with_weights(SSAOSettings(radius=0.4, kernel=k, tau=0.2), w), pos, nrm, P).flatten()

    w = _weights(4, seed=5, device=device)
    J = torch.func.jacrev(f)(w)
    J_ref = torch.autograd.functional.jacobian(f, w)
    assert J.abs().sum() > 0
    torch.testing.assert_close(J, J_ref, rtol=1e-10, atol=1e-12)


_HAS_FIELD = "weights" in {f.name for f in dataclasses.fields(SSAOSettings)}


@pytest.mark.skipif(not _HAS_FIELD, reason="SSAOSettings.weights not in settings.py yet")
def test_module_keeps_weights_as_a_buffer(device):
    pos, nrm, mask, P = _inputs(device)
    k = sphere_kernel(5, seed=1, dtype=F64, device=device)
    w = _weights(5, seed=6, device=device)
    s = SSAOSettings(radius=0.6, kernel=k, tau=0.1, weights=w)
    m = SSAO.from_settings(s, dtype=F64)
    assert dict(m.named_buffers())["weights"].shape == (5,)
    torch.testing.assert_close(m(pos, nrm, P, mask=mask), _ssao(s, pos, nrm, P, mask=mask), rtol=0, atol=1e-12)
    torch.testing.assert_close(m.settings.weights, w)
    # float32 inputs: the buffer is cast like the kernel
    out32 = m(pos.float(), nrm.float(), P.float(), mask=mask)
    torch.testing.assert_close(out32.double(), _ssao(s, pos, nrm, P, mask=mask), rtol=0, atol=1e-5)
    m0 = SSAO.from_settings(s.replace(weights=None), dtype=F64)
    assert m0.weights is None and float((m0(pos, nrm, P, mask=mask) - m(pos, nrm, P, mask=mask)).abs().max()) > 1e-4


@pytest.mark.parametrize("bad,err,msg", [
    ([1.0, 2.0, 3.0], TypeError, "weights: expected a tensor"),
    (torch.ones(5, dtype=F64), ValueError, r"weights: expected shape \(6,\)"),
    (torch.ones(6, 1, dtype=F64), ValueError, r"weights: expected shape \(6,\)"),
    (torch.ones(6, dtype=torch.int64), TypeError, "weights: expected a floating tensor"),
    (torch.tensor([1.0, 1.0, float("nan"), 1.0, 1.0, 1.0], dtype=F64), ValueError, "weights"),
    (torch.tensor([1.0, 1.0, float("inf"), 1.0, 1.0, 1.0], dtype=F64), ValueError, "weights"),
    (torch.tensor([1.0, -0.5, 1.0, 1.0, 1.0, 1.0], dtype=F64), ValueError, "weights: expected values >= 0"),
    (torch.zeros(6, dtype=F64), ValueError, "weights: expected at least one weight > 0"),
    (torch.ones(6, dtype=F64, device="meta"), ValueError, "weights: expected device"),
])
def test_bad_weights_raise_naming_weights(bad, err, msg):
    pos, nrm, mask, P = _inputs()
    s0 = SSAOSettings(radius=0.6, kernel=sphere_kernel(6, seed=1, dtype=F64))
    if isinstance(bad, torch.Tensor) and bad.device.type == "meta":   # values of a meta tensor cannot be read: set after the settings' checks
        s = with_weights(s0, torch.ones(6, dtype=F64))
        object.__setattr__(s, "weights", bad)
        with pytest.raises(err, match=msg):
            _ssao(s, pos, nrm, P, mask=mask)
        return
    try:
        s = with_weights(s0, bad)
    except (TypeError, ValueError) as e:        # settings.py validates some of these itself
        assert "weights" in str(e)
        return
    with pytest.raises(err, match=msg):
        _ssao(s, pos, nrm, P, mask=mask)
    with pytest.raises(err, match=msg):
        ssao_loop(pos, nrm, P, settings=s, mask=mask)
