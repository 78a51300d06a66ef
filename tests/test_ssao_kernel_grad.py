"""Kernel and weights gradients of :func:`ssao_torch.ssao.ssao` without recomputation, and
overflow at pixels that do not reach the result.

When the looked-up texture (position / depth) needs no gradient but the kernel offsets
(``SSAOSettings.kernel``) or the per-sample weights (``SSAOSettings.weights``) do — the
learned-kernel fit — the forward of ``_ssao_chunk._ViewOcclusion`` keeps the view's per-sample
Jacobian (``_SampleJacobian``: ``(S, N)`` rows) next to the per-pixel one, and the backward is
``Σ_pixels g · J`` (no chunk is recomputed). Oracles: the checkpoint backward (autograd's own
derivative of the same chunk), the recomputing analytic backward (taken above the memory budget),
``gradcheck`` in float64 and central differences of the slow loop :func:`ssao_loop`.

Overflow: an all-background (or partly background) G-buffer with kernel offsets ~1e20 (a fuzz
finding) used to give NaN gradients — the background's dummy frame around the eye projected to
``w <= 0`` and overflowed, and the background depth ``z_bg`` became −inf when ``|k|²`` overflowed.
Every backward path (recomputing, checkpoint, per-pixel Jacobian, per-sample Jacobian, double
backward, ``torch.func``, forward mode) must keep them finite, with exactly zero gradient at
pixels that do not reach the result.
"""
from __future__ import annotations

import itertools

import pytest
import torch

import ssao_torch._ssao_chunk as chunk_mod
from ssao_torch.conventions import perspective
from ssao_torch.kernel import noise_tile, sphere_kernel
from ssao_torch.settings import SSAOSettings
from ssao_torch.ssao import _ssao, ssao, ssao_loop

from helpers import numba_values_atol
from test_ssao import step

F64 = torch.float64
COMBOS = list(itertools.product(["nearest", "bilinear"], ["none", "hard", "smooth"], [0.0, 0.1]))


@pytest.fixture
def calls(monkeypatch):
    """Counts the applications of the per-pixel-Jacobian Function and of the recomputing one (per view)."""
    seen = {"view": 0, "chunk": 0}
    for name, cls in (("view", chunk_mod._ViewOcclusion), ("chunk", chunk_mod._ViewRecompute)):
        orig = cls.apply

        def counting(*args, _orig=orig, _name=name):
            seen[_name] += 1
            return _orig(*args)

        monkeypatch.setattr(cls, "apply", counting)
    return seen


def _scene(device=None):
    pos, nrm, mask, P = step(H=8, W=10, device=device)
    k = sphere_kernel(7, seed=3, dtype=F64, device=device)
    w = (0.2 + 2.0 * torch.rand(7, generator=torch.Generator().manual_seed(1), dtype=F64)).to(device)
    return pos, nrm, mask, P, k, w, noise_tile(0, dtype=F64, device=device)


def _grads(lookup, range_check, tau, backward="analytic", device=None, chunk=3):
    """(ao, [d/d kernel, d/d weights, d/d radius, d/d bias]) of a weighted sum of the AO."""
    pos, nrm, mask, P, k0, w0, nz = _scene(device)
    k = k0.clone().requires_grad_(True)
    w = w0.clone().requires_grad_(True)
    r = torch.tensor(0.7, dtype=F64, device=device, requires_grad=True)
    b = torch.tensor(0.02, dtype=F64, device=device, requires_grad=True)
    s = SSAOSettings(radius=r, bias=b, power=1.7, kernel=k, weights=w, noise=nz, lookup=lookup,
                     range_check=range_check, tau=tau)
    ao = _ssao(s, pos, nrm, P, mask=mask, chunk=chunk, backward=backward)
    gw = torch.rand(ao.shape, generator=torch.Generator().manual_seed(2), dtype=F64).to(device)
    xs = (k, w, r, b)
    gs = torch.autograd.grad((ao * gw).sum(), xs, allow_unused=True)
    return ao.detach(), [torch.zeros_like(x) if g is None else g for g, x in zip(gs, xs)]


@pytest.mark.parametrize("lookup,range_check,tau", COMBOS)
def test_sample_jacobian_matches_checkpoint_and_recompute(device, monkeypatch, calls, lookup, range_check, tau):
    ao, g = _grads(lookup, range_check, tau, device=device)
    assert calls == {"view": 1, "chunk": 0}                # the per-sample Jacobian path, nothing recomputed
    ao_c, g_c = _grads(lookup, range_check, tau, "checkpoint", device=device)
    monkeypatch.setattr(chunk_mod, "_SAMPLE_JACOBIAN_MAX_BYTES", 0)     # over budget: the recomputing backward
    ao_r, g_r = _grads(lookup, range_check, tau, device=device)
    assert calls["view"] == 1 and calls["chunk"] == 1    # the one view, recomputed chunk by chunk in backward
    pos, nrm, mask, P, k, w, nz = _scene(device)
    s = SSAOSettings(radius=0.7, bias=0.02, power=1.7, kernel=k, weights=w, noise=nz, lookup=lookup,
                     range_check=range_check, tau=tau)
    with torch.no_grad():
        ao0 = _ssao(s, pos, nrm, P, mask=mask, chunk=3)
    # the Jacobian and recomputing paths' values: the no-grad forward's bit for bit (both the torch
    # loop's, or both the fused Numba kernels'); the checkpoint's: the torch loop's (to rounding)
    for a in (ao, ao_r):
        torch.testing.assert_close(a, ao0, rtol=0, atol=0)
    torch.testing.assert_close(ao_c, ao0, rtol=0, atol=numba_values_atol(pos))
    for x, xc, xr in zip(g, g_c, g_r):
        torch.testing.assert_close(x, xc, rtol=1e-9, atol=1e-11)
        torch.testing.assert_close(x, xr, rtol=1e-9, atol=1e-11)
    assert g[1].abs().sum() > 0                              # weights: always a gradient
    if tau > 0:
        assert g[0].abs().sum() > 0 and g[2].abs().sum() > 0


@pytest.mark.parametrize("lookup", ["nearest", "bilinear"])
@pytest.mark.parametrize("range_check", ["hard", "smooth"])
def test_gradcheck_kernel_and_weights(device, lookup, range_check):
    pos, nrm, mask, P, k, w, nz = _scene(device)

    def f(kk, ww):
        s = SSAOSettings(radius=0.7, bias=0.02, power=1.7, kernel=kk, weights=ww, noise=nz, lookup=lookup,
                         range_check=range_check, tau=0.3)
        return ssao(pos, nrm, P, settings=s, mask=mask, chunk=3)

    kk = k.clone().requires_grad_(True)
    ww = w.clone().requires_grad_(True)
    assert torch.autograd.gradcheck(f, (kk, ww), eps=1e-6, atol=1e-6)


def test_kernel_gradient_matches_central_differences_of_the_loop():
    """The slow per-pixel loop, differentiated by central differences (float64, smooth at tau > 0)."""
    pos, nrm, mask, P, k, w, nz = _scene()
    s = SSAOSettings(radius=0.7, bias=0.02, power=1.7, kernel=k, weights=w, noise=nz, lookup="bilinear",
                     range_check="smooth", tau=0.3)
    kk = k.clone().requires_grad_(True)
    ww = w.clone().requires_grad_(True)
    ao = ssao(pos, nrm, P, settings=s.replace(kernel=kk, weights=ww), mask=mask, chunk=3)
    gk, gw = torch.autograd.grad(ao.sum(), (kk, ww))
    torch.testing.assert_close(ao.detach(), ssao_loop(pos, nrm, P, settings=s.replace(kernel=k), mask=mask),
                               rtol=0, atol=1e-12)
    h = 1e-6
    for (i, j) in ((0, 0), (2, 1), (5, 2), (6, 0)):
        kp, km = k.clone(), k.clone()
        kp[i, j] += h
        km[i, j] -= h
        fd = (ssao_loop(pos, nrm, P, settings=s.replace(kernel=kp), mask=mask).sum()
              - ssao_loop(pos, nrm, P, settings=s.replace(kernel=km), mask=mask).sum()) / (2 * h)
        torch.testing.assert_close(gk[i, j], fd, rtol=1e-5, atol=1e-7)
    for i in (0, 3):
        wp, wm = w.clone(), w.clone()
        wp[i] += h
        wm[i] -= h
        fd = (ssao_loop(pos, nrm, P, settings=s.replace(kernel=k, weights=wp), mask=mask).sum()
              - ssao_loop(pos, nrm, P, settings=s.replace(kernel=k, weights=wm), mask=mask).sum()) / (2 * h)
        torch.testing.assert_close(gw[i], fd, rtol=1e-5, atol=1e-7)
    assert gk.abs().sum() > 0


def test_double_backward_through_the_kernel(device):
    pos, nrm, mask, P, k, w, nz = _scene(device)

    def f(kk, r):
        s = SSAOSettings(radius=r, bias=0.02, power=1.3, kernel=kk, noise=nz, lookup="bilinear",
                         range_check="hard", tau=0.3)
        return ssao(pos, nrm, P, settings=s, mask=mask, chunk=4)

    kk = k[:4].clone().requires_grad_(True)
    r = torch.tensor(0.6, dtype=F64, device=device, requires_grad=True)
    assert torch.autograd.gradgradcheck(f, (kk, r), eps=1e-6, atol=1e-5)


def test_sample_jacobian_rows_kept(monkeypatch):
    """Only the rows that are needed and not identically zero are kept, and their memory is what the
    budget counts (rows · S · N · itemsize per view)."""
    rows = chunk_mod._sample_rows
    assert rows("bilinear", "hard", 0.1, True, True) == ("dX", "dY", "dWr", "de", "c")
    assert rows("nearest", "hard", 0.1, True, False) == ("de",)          # nearest: piecewise constant lookup
    assert rows("nearest", "smooth", 0.0, True, True) == ("c",)
    assert rows("bilinear", "smooth", 0.0, True, False) == ("dX", "dY", "dWr")
    assert rows("bilinear", "hard", 0.0, True, False) == ()
    kept = []
    orig = chunk_mod._view_jacobians

    def spy(*a, **kw):
        out = orig(*a, **kw)
        kept.append([None if t is None else tuple(t.shape) for t in out[4]])
        return out

    monkeypatch.setattr(chunk_mod, "_view_jacobians", spy)
    _grads("bilinear", "hard", 0.1)
    assert kept == [[(7, 80)] * 5]


# ----------------------------------------------------------------------------------------------
# overflow at pixels that do not reach the result (fuzz finding: all background, kernel ~1e20)
# ----------------------------------------------------------------------------------------------

def _huge_kernel_scene(p_background: float, dtype=torch.float32):
    H, W = 6, 7
    g = torch.Generator().manual_seed(1)
    proj = perspective(torch.tensor([60.0], dtype=F64), W / H, 0.1, 100.0).to(dtype)
    mask = torch.rand(1, 1, H, W, generator=g) >= p_background
    pos = torch.zeros(1, 3, H, W, dtype=dtype)
    pos[:, 2] = -2.0 - torch.rand(H, W, generator=g).to(dtype)
    pos = torch.where(mask, pos, torch.zeros((), dtype=dtype))
    pos[:, 2:3][~mask] = 1.0                                  # z > 0: background
    nrm = torch.zeros(1, 3, H, W, dtype=dtype)
    nrm[:, 2] = 1.0
    k = torch.rand(8, 3, generator=torch.Generator().manual_seed(0)).to(dtype)
    k[:, 2] = k[:, 2].abs()
    return pos, nrm, mask, proj, k


def _check_finite_zero_outside(ao, leaves: dict, grads, mask):
    assert bool(torch.isfinite(ao).all()) and bool((ao[~mask.expand_as(ao)] == 1).all())
    for (name, _), g in zip(leaves.items(), grads):
        if g is None:
            continue
        assert bool(torch.isfinite(g).all()), (name, g)
        if name in ("position", "normal"):
            assert bool((g[~mask.expand_as(g)] == 0).all()), name   # background: exactly 0


@pytest.mark.parametrize("p_background", [1.0, 0.4])
@pytest.mark.parametrize("scale", [1e20, 1e30])
@pytest.mark.parametrize("grads", ["params", "gbuffer", "kernel"])
def test_huge_kernel_gradients_finite_on_every_reverse_path(p_background, scale, grads):
    pos, nrm, mask, proj, k = _huge_kernel_scene(p_background)
    for (lookup, range_check, tau), backward in itertools.product(COMBOS, ("analytic", "checkpoint")):
        leaves = {"radius": torch.tensor(0.5), "bias": torch.tensor(0.01), "power": torch.tensor(1.3)}
        if grads == "gbuffer":
            leaves.update(position=pos.clone(), normal=nrm.clone())
        if grads == "kernel":
            leaves.update(kernel=k * scale, weights=torch.rand(8, generator=torch.Generator().manual_seed(3)) + 0.1)
        for v in leaves.values():
            v.requires_grad_(True)
        kw = {n: leaves.get(n, d) for n, d in (("position", pos), ("normal", nrm), ("kernel", k * scale))}
        s = SSAOSettings(radius=leaves["radius"], bias=leaves["bias"], power=leaves["power"], kernel=kw["kernel"],
                         weights=leaves.get("weights"), lookup=lookup, range_check=range_check, tau=tau)
        ao = _ssao(s, kw["position"], kw["normal"], proj, mask=mask, chunk=3, backward=backward)
        gs = torch.autograd.grad(ao.sum(), list(leaves.values()), allow_unused=True)
        _check_finite_zero_outside(ao, leaves, gs, mask)


def test_huge_kernel_with_zero_upstream_gradient_everywhere():
    """power = 0: the AO is constant, every pixel's upstream gradient is 0 — the gradients are 0."""
    pos, nrm, mask, proj, k = _huge_kernel_scene(0.4)
    kk = (k * 1e30).requires_grad_(True)
    w = torch.ones(8, requires_grad=True)
    r = torch.tensor(0.5, requires_grad=True)
    p = pos.clone().requires_grad_(True)
    for x in (None, p):
        s = SSAOSettings(radius=r, bias=0.01, power=0.0, kernel=kk, weights=w, tau=0.1)
        ao = ssao(pos if x is None else x, nrm, proj, settings=s, mask=mask)
        leaves = [kk, w, r] + ([] if x is None else [x])
        for g in torch.autograd.grad(ao.sum(), leaves, allow_unused=True):
            assert g is None or bool((g == 0).all())


def test_huge_kernel_double_backward_and_torch_func_finite():
    for p_bg, scale in itertools.product((1.0, 0.4), (1e20, 1e30)):
        pos, nrm, mask, proj, k = _huge_kernel_scene(p_bg)
        kern, nz = k * scale, noise_tile(0)

        def f(x, position=pos):
            s = SSAOSettings(radius=x[0], bias=x[1], power=x[2], kernel=kern, noise=nz, tau=0.1,
                             lookup="bilinear")
            return ssao(position, nrm, proj, settings=s, mask=mask).sum()

        x = torch.tensor([0.5, 0.01, 1.3], requires_grad=True)
        (g,) = torch.autograd.grad(f(x), x, create_graph=True)             # double backward: recomputing
        (h,) = torch.autograd.grad(g.sum(), x)
        assert bool(torch.isfinite(g).all()) and bool(torch.isfinite(h).all())
        p = pos.clone().requires_grad_(True)
        (g2,) = torch.autograd.grad(f(x, p), x, create_graph=True)
        gp = torch.autograd.grad(g2.sum(), p)[0]
        assert bool(torch.isfinite(g2).all()) and bool(torch.isfinite(gp).all())
        assert bool((gp[~mask.expand_as(gp)] == 0).all())
        x0 = x.detach()
        for J in (torch.func.jacrev(f)(x0), torch.func.jacfwd(f)(x0), torch.func.grad(f)(x0)):
            assert bool(torch.isfinite(J).all()), J                  # plain graph / forward-mode rule


@pytest.mark.parametrize("lookup,range_check,tau", [c for c in COMBOS if c[2] > 0 or c[1] == "smooth"])
def test_pixel_z_gradient_with_a_separate_depth_buffer(device, calls, lookup, range_check, tau):
    """``depth=`` given (no gradient) and the position requiring one: the looked-up texture is
    constant, so the per-pixel-Jacobian path runs with the pixel-z derivative (through the range
    check only) — equal to the checkpoint backward."""
    pos, nrm, mask, P, k, w, nz = _scene(device)
    depth = (-pos[:, 2:3]).where(mask, torch.zeros((), dtype=F64, device=device)) * 1.01
    gw = torch.rand(1, 1, 8, 10, generator=torch.Generator().manual_seed(4), dtype=F64).to(device)
    out = []
    for backward in ("analytic", "checkpoint"):
        p = pos.clone().requires_grad_(True)
        r = torch.tensor(0.7, dtype=F64, device=device, requires_grad=True)
        s = SSAOSettings(radius=r, bias=0.02, power=1.7, kernel=k, weights=w, noise=nz, lookup=lookup,
                         range_check=range_check, tau=tau)
        ao = _ssao(s, p, nrm, P, mask=mask, depth=depth, chunk=3, backward=backward)
        out.append(torch.autograd.grad((ao * gw).sum(), (p, r)))
    assert calls["view"] == 1 and calls["chunk"] == 0
    for a, b in zip(*out):
        torch.testing.assert_close(a, b, rtol=1e-9, atol=1e-11)
    if range_check != "none" and tau > 0:
        assert out[0][0][:, 2].abs().sum() > 0
