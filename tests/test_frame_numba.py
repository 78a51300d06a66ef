"""The fused CPU backward of SSAO's per-pixel tangent frame (``ssao_torch._frame_numba``).

Reference: autograd's own backward of the same torch forward (``ssao._tbn``). The frame's values
are the torch forward's bit for bit; the normal's gradient agrees to rounding (float64 1e-12,
float32 1e-5, relative to its scale), on normals of every length, background pixels, a zero
noise vector, normals parallel to the pixel's noise vector (the fallback tangent) on both sides
of the ``|n_x| < 0.9`` choice; float64 gradcheck and gradgradcheck (double backward: autograd's
backward of the recomputed forward); where it must not run (no gradient, noise with a gradient,
Numba off) the plain torch function is used.
"""
from __future__ import annotations

import importlib

import pytest
import torch

pytest.importorskip("numba")

from ssao_torch import _frame_numba as FN  # noqa: E402

sm = importlib.import_module("ssao_torch.ssao")
F64 = torch.float64


def _inputs(dtype, B=2, H=13, W=17):
    g = torch.Generator().manual_seed(0)
    nrm = torch.randn(B, 3, H, W, generator=g, dtype=F64) * 3.0
    noise = torch.rand(4, 4, 3, generator=g, dtype=F64) * 2 - 1
    noise[1, 2] = 0.0                                              # a zero noise vector: fallback tangent
    noise[0, 0] = torch.tensor([0.3, 0.4, 0.5], dtype=F64)         # |n̂_x| = 0.42 < 0.9: fallback a = e_x
    noise[1, 1] = torch.tensor([0.95, 0.1, 0.05], dtype=F64)       # |n̂_x| = 0.99 ≥ 0.9: fallback a = e_y
    cov = torch.rand(B, 1, H, W, generator=g) > 0.2
    special = ((0, 0, 0, noise[0, 0] * 2.0),                       # parallel to the pixel's noise vector
               (0, 4, 4, -noise[0, 0] * 0.5),                      # antiparallel
               (1, 1, 1, noise[1, 1] * 3.0),
               (1, 5, 9, torch.tensor([1.0, 0.0, 0.0], dtype=F64)))  # n = e_x: Gram–Schmidt of the noise
    for b, i, j, v in special:
        if b < B and i < H and j < W:
            cov[b, 0, i, j] = True
            nrm[b, :, i, j] = v
    return nrm.to(dtype), cov, noise.to(dtype)


def _frame_and_grad(fn, nrm, cov, noise, weights):
    x = nrm.clone().requires_grad_(True)
    t, b, n = fn(x, cov, noise)
    comps = (*t, *b, *n)
    loss = sum((c * w).sum() for c, w in zip(comps, weights) if w is not None)
    g, = torch.autograd.grad(loss, x)
    return [c.detach() for c in comps], g


def _fused(x, cov, noise):
    return FN.tbn(sm._tbn, sm._unit_noise, x, cov, noise, sm._GS_EPS2)


@pytest.mark.parametrize("dtype", [torch.float32, F64])
@pytest.mark.parametrize("which", ["all", "t_only", "b_only", "n_only"])
def test_matches_autograd(dtype, which):
    nrm, cov, noise = _inputs(dtype)
    g = torch.Generator().manual_seed(1)
    ws = [torch.randn(nrm.shape[0], *nrm.shape[2:], generator=g, dtype=F64).to(dtype) for _ in range(9)]
    keep = {"all": range(9), "t_only": range(0, 3), "b_only": range(3, 6), "n_only": range(6, 9)}[which]
    ws = [w if i in keep else None for i, w in enumerate(ws)]
    ca, ga = _frame_and_grad(sm._tbn, nrm, cov, noise, ws)
    cb, gb = _frame_and_grad(_fused, nrm, cov, noise, ws)
    for a, b in zip(ca, cb):
        assert torch.equal(a, b)                                  # the torch forward's values, bit for bit
    scale = float(ga.abs().max())
    assert scale > 0
    rtol = 1e-12 if dtype == F64 else 1e-5
    torch.testing.assert_close(gb, ga, rtol=rtol, atol=rtol * scale)
    assert torch.all(gb[~cov.expand_as(gb)] == 0)                  # background pixels: no gradient


def test_fallback_pixels_take_the_fallback_derivative():
    """At the pixels whose tangent is the fallback one, the gradient differs from what the
    Gram–Schmidt formula would give; matching autograd there shows the branch is the forward's."""
    nrm, cov, noise = _inputs(F64)
    ws = [torch.ones(nrm.shape[0], *nrm.shape[2:], dtype=F64)] * 9
    _, ga = _frame_and_grad(sm._tbn, nrm, cov, noise, ws)
    _, gb = _frame_and_grad(_fused, nrm, cov, noise, ws)
    for b, i, j in ((0, 0, 0), (0, 4, 4), (1, 1, 1)):
        torch.testing.assert_close(gb[b, :, i, j], ga[b, :, i, j], rtol=1e-12, atol=1e-12)
        assert ga[b, :, i, j].abs().sum() > 0


def test_gradcheck_and_double_backward():
    nrm, cov, noise = _inputs(F64, B=2, H=5, W=5)

    def f(x):
        return torch.stack([c for v in _fused(x, cov, noise) for c in v])

    x = nrm.clone().requires_grad_(True)
    assert torch.autograd.gradcheck(f, (x,))
    assert torch.autograd.gradgradcheck(f, (x,))


def test_runs_only_where_it_may(monkeypatch):
    nrm, cov, noise = _inputs(torch.float32, B=1, H=4, W=5)
    calls = []
    orig = FN._frame_backward_kernel
    monkeypatch.setattr(FN, "_frame_backward_kernel", lambda *a: (calls.append(1), orig(*a))[1])

    def run(x, nz):
        t, b, n = _fused(x, cov, nz)
        if x.requires_grad:
            torch.stack([*t, *b, *n]).sum().backward()

    run(nrm.clone().requires_grad_(True), noise)
    assert calls == [1]
    calls.clear()
    run(nrm, noise)                                               # no gradient wanted: the plain function
    run(nrm.clone().requires_grad_(True), noise.clone().requires_grad_(True))   # noise needs one: autograd
    monkeypatch.setenv("SSAO_TORCH_NUMBA", "0")
    run(nrm.clone().requires_grad_(True), noise)
    assert calls == []
    with torch.no_grad():
        t, _, _ = _fused(nrm.clone().requires_grad_(True), cov, noise)
    assert t[0].grad_fn is None


@pytest.mark.parametrize("scale", [1e-20, 1e-14, 1e15, 1e20])
def test_normals_of_extreme_length(scale):
    """float32 normals far from unit length: ``_tbn`` scales each by a power of two before the
    normalisation (the unit normal is the same bit for bit), so neither |n|² nor the backward of
    ``rsqrt`` over- or underflows — autograd's gradient (the torch path) and the fused one stay
    finite and agree with the float64 result (before, autograd gave inf below ~1e-13 and lost
    the radial term above ~1e15)."""
    nrm, cov, noise = _inputs(torch.float32)
    g = torch.Generator().manual_seed(3)
    ws = [torch.randn(nrm.shape[0], *nrm.shape[2:], generator=g) for _ in range(9)]
    x = (nrm.double() * scale).float()
    ca, ga = _frame_and_grad(sm._tbn, x, cov, noise, ws)
    cb, gb = _frame_and_grad(_fused, x, cov, noise, ws)
    cr, gr = _frame_and_grad(sm._tbn, x.double(), cov, noise.double(), [w.double() for w in ws])
    for a, b, c in zip(ca, cb, cr):
        assert torch.equal(a, b)
        torch.testing.assert_close(a.double(), c, rtol=0, atol=1e-4)    # the frame itself is right
    assert torch.isfinite(ga).all() and torch.isfinite(gb).all()
    sc = float(gr.abs().max())
    for got in (ga, gb):
        torch.testing.assert_close(got.double(), gr, rtol=1e-4, atol=1e-4 * sc)


def test_scaling_keeps_the_unit_normal_bit_for_bit():
    """The power-of-two scaling of ``_tbn`` leaves ``n / |n|`` unchanged, bit for bit, on normals of
    ordinary lengths (exact scalings of |n|², its sqrt and the quotient)."""
    g = torch.Generator().manual_seed(4)
    for dtype in (torch.float32, F64):
        n = (torch.randn(1, 3, 64, 64, generator=g, dtype=F64) * torch.exp(torch.randn(1, 1, 64, 64, generator=g,
                                                                                      dtype=F64))).to(dtype)
        cov = torch.ones(1, 1, 64, 64, dtype=torch.bool)
        _, _, (n0, n1, n2) = sm._tbn(n, cov, torch.zeros(4, 4, 3, dtype=dtype))
        il = torch.rsqrt(n[:, 0] * n[:, 0] + n[:, 1] * n[:, 1] + n[:, 2] * n[:, 2])
        assert torch.equal(torch.stack((n0, n1, n2), 1), n * il[:, None])


def test_scaling_of_the_longest_float32_normals_stays_normal():
    """A float32 normal with a component ≥ 2^127 is scaled by 2^-126 (a normal number), not 2^-127
    (subnormal: flushed to 0 under ``torch.set_flush_denormal(True)``, which made the unit normal NaN)."""
    n = torch.zeros(1, 3, 1, 2)
    n[0, :, 0, 0] = torch.tensor([2e38, 1e38, 0.0])
    n[0, :, 0, 1] = torch.tensor([0.0, -3e38, 1e38])
    cov = torch.ones(1, 1, 1, 2, dtype=torch.bool)
    want = n.double() / n.double().norm(dim=1, keepdim=True)
    if not torch.set_flush_denormal(True):
        pytest.skip("this CPU has no flush-denormal mode")
    try:
        for flush in (True, False):
            torch.set_flush_denormal(flush)
            _, _, nh = sm._tbn(n, cov, torch.zeros(4, 4, 3))
            torch.testing.assert_close(torch.stack(nh, 1).double(), want, rtol=0, atol=1e-6)
    finally:
        torch.set_flush_denormal(False)                             # torch's default
