"""The fused CPU backward of SSAO's per-pixel view inputs (``ssao_torch._coeff_numba``): the
coefficients ``A``, the lookup texture and the pixels' z.

Reference: autograd's own backward of the same torch forward (``ssao._view_inputs_torch``, the path
taken when :func:`ssao_torch._coeff_numba.usable` says no). The forward is that function itself
(``A``, ``tex``, ``pz`` bit for bit); the gradients to position, normal, radius and bias agree to
rounding, through the whole ``ssao()`` call and on the Function alone (batches with per-view radii,
background pixels, gradients to any subset of the inputs); a non-finite incoming gradient on a
background pixel stays out; float64 gradcheck and gradgradcheck (double backward: autograd's
backward of the recomputed forward); where it must not run (no graph, a ``pixels`` subset, a
``depth`` image, a projection with a gradient, Numba off, ``torch.func``) the torch path runs, and
without a position gradient ``tex``/``pz`` carry no graph (the parameter-gradient path keeps its
per-pixel Jacobian forward).
"""
from __future__ import annotations

import importlib

import pytest
import torch

pytest.importorskip("numba")

from ssao_torch import _coeff_numba as CN  # noqa: E402
from ssao_torch import _ssao_chunk  # noqa: E402
from ssao_torch.ssao import ssao  # noqa: E402

sm = importlib.import_module("ssao_torch.ssao")
F64 = torch.float64


def _gbuffer(dtype, B=2, H=11, W=14, seed=0):
    """A tilted wavy wall seen from the origin (z < 0), normals from its analytic gradient, a
    band of background pixels, per-view perspective projections."""
    g = torch.Generator().manual_seed(seed)
    y, x = torch.meshgrid(torch.linspace(-1, 1, H, dtype=F64), torch.linspace(-1, 1, W, dtype=F64), indexing="ij")
    pos, nrm = [], []
    for b in range(B):
        z = -3.0 - 0.3 * b - 0.2 * torch.sin(3 * x + b) * torch.cos(2 * y) - 0.4 * x
        pos.append(torch.stack((x * 1.2, y, z)))
        dzdx = -0.6 * torch.cos(3 * x + b) * torch.cos(2 * y) / 1.2 - 0.4 / 1.2
        dzdy = 0.4 * torch.sin(3 * x + b) * torch.sin(2 * y)
        n = torch.stack((-dzdx, -dzdy, torch.ones_like(z)))
        nrm.append(n / n.norm(dim=0, keepdim=True) * (1.0 + torch.rand(1, H, W, generator=g, dtype=F64)))
    pos, nrm = torch.stack(pos), torch.stack(nrm)
    mask = torch.ones(B, 1, H, W, dtype=torch.bool)
    mask[:, :, :2, :] = False
    if B > 1:
        mask[1, :, :, -3:] = False
    P = torch.zeros(B, 4, 4, dtype=F64)
    for b, f in enumerate((1.7, 1.9, 2.1)[:B]):
        n_, f_ = 0.1, 20.0
        P[b, 0, 0], P[b, 1, 1] = f * H / W, f
        P[b, 2, 2], P[b, 2, 3], P[b, 3, 2] = -(f_ + n_) / (f_ - n_), -2 * f_ * n_ / (f_ - n_), -1.0
    return pos.to(dtype), nrm.to(dtype), P.to(dtype), mask


def _grads(fused: bool, dtype, wants=("position", "normal", "radius", "bias"), **kw):
    pos, nrm, P, mask = _gbuffer(dtype)
    B = pos.shape[0]
    x = {"position": pos.clone().requires_grad_("position" in wants),
         "normal": nrm.clone().requires_grad_("normal" in wants),
         "radius": torch.tensor([0.35, 0.5], dtype=dtype, requires_grad="radius" in wants),
         "bias": torch.tensor([0.02, 0.01], dtype=dtype, requires_grad="bias" in wants)}
    orig = CN.usable
    calls = []

    def spy(*a):
        ok = orig(*a) and fused
        calls.append(ok)
        return ok
    CN.usable = spy
    try:
        ao = ssao(x["position"], x["normal"], P, radius=x["radius"], bias=x["bias"], samples=12, tau=0.05,
                  mask=mask, **kw)
        w = torch.linspace(0.5, 1.5, ao.numel(), dtype=dtype).view_as(ao)
        leaves = [x[k] for k in wants]
        gs = torch.autograd.grad((ao * w).sum(), leaves)
    finally:
        CN.usable = orig
    assert len(ao) == B
    return ao.detach(), dict(zip(wants, gs)), calls


@pytest.mark.parametrize("dtype", [torch.float32, F64])
@pytest.mark.parametrize("wants", [("position", "normal", "radius", "bias"), ("position",), ("normal", "radius"),
                                   ("radius", "bias")])
def test_matches_autograd_through_ssao(dtype, wants):
    ao_f, g_f, calls_f = _grads(True, dtype, wants)
    ao_t, g_t, calls_t = _grads(False, dtype, wants)
    gbuffer = any(k in ("position", "normal") for k in wants)
    # the fused path ran (G-buffer gradients; with the parameters' alone autograd's one GEMM is as fast), then the
    # torch one
    assert calls_f and all(calls_f) == gbuffer and not any(calls_t)
    assert torch.equal(ao_f, ao_t)                              # same forward, bit for bit
    tol = 1e-11 if dtype == F64 else 2e-5
    for k in wants:
        a, b = g_f[k], g_t[k]
        assert torch.isfinite(a).all(), k
        scale = b.abs().max().clamp_min(1e-30)
        assert (a - b).abs().max() <= tol * scale, (k, float((a - b).abs().max() / scale))


def test_forward_is_the_torch_forward_bit_for_bit():
    pos, nrm, P, mask = _gbuffer(torch.float32)
    r = torch.tensor([0.3, 0.4], requires_grad=True)
    b = torch.tensor([0.02, 0.02])
    p = pos.clone().requires_grad_(True)
    frame = sm._frame(nrm, mask, torch.rand(4, 4, 3))
    z_bg = torch.full((2, 1, 1, 1), -64.0)
    assert CN.usable(p, frame[0] + frame[1] + frame[2], mask, P, r, b)
    fused = CN.view_inputs(sm._view_inputs_torch, p, frame, mask, P, r, b, z_bg)
    with torch.no_grad():
        ref = sm._view_inputs_torch(pos, frame, mask, P, r, b, z_bg)
    for a, c in zip(fused, ref):
        assert a.shape == c.shape and torch.equal(a.detach(), c)


def test_background_gradients_stay_out():
    # a non-finite incoming gradient on a background pixel (its A columns never reach the result)
    # gives 0 there, and nothing non-finite anywhere
    pos, nrm, P, mask = _gbuffer(F64)
    p = pos.clone().requires_grad_(True)
    n = nrm.clone().requires_grad_(True)
    r = torch.tensor([0.3, 0.4], dtype=F64, requires_grad=True)
    b = torch.tensor([0.02, 0.02], dtype=F64, requires_grad=True)
    frame = sm._frame(n, mask, torch.rand(4, 4, 3, dtype=F64))
    A, tex, pz = CN.view_inputs(sm._view_inputs_torch, p, frame, mask, P, r, b, torch.full((2, 1, 1, 1), -64.0,
                                                                                          dtype=F64))
    bg = ~mask.flatten(1)                                                          # (B, N)
    gA = torch.ones_like(A).masked_fill(bg[:, None, None, :], float("inf"))
    gtex = torch.ones_like(tex).masked_fill(~mask, float("nan"))
    gpz = torch.ones_like(pz).masked_fill(bg, float("inf"))
    gp, gn, gr, gb = torch.autograd.grad((A, tex, pz), (p, n, r, b), (gA, gtex, gpz))
    for g in (gp, gn, gr, gb):
        assert torch.isfinite(g).all()
    assert (gp.permute(0, 2, 3, 1)[~mask[:, 0]] == 0).all() and (gn.permute(0, 2, 3, 1)[~mask[:, 0]] == 0).all()


def test_gradcheck_and_gradgradcheck_f64():
    pos, nrm, P, mask = _gbuffer(F64, B=2, H=5, W=6)
    noise = torch.rand(4, 4, 3, dtype=F64)
    z_bg = torch.full((2, 1, 1, 1), -64.0, dtype=F64)

    def f(p, n, r, b):
        frame = sm._frame(n, mask, noise)
        assert CN.usable(p, frame[0] + frame[1] + frame[2], mask, P, r, b)
        A, tex, pz = CN.view_inputs(sm._view_inputs_torch, p, frame, mask, P, r, b, z_bg)
        return A.sin().sum(dim=(1, 2)), tex.cos(), pz * pz

    args = (pos.clone().requires_grad_(True), nrm.clone().requires_grad_(True),
            torch.tensor([0.3, 0.45], dtype=F64, requires_grad=True), torch.tensor([0.02, 0.03], dtype=F64,
                                                                                  requires_grad=True))
    assert torch.autograd.gradcheck(f, args, eps=1e-6, atol=1e-7)
    assert torch.autograd.gradgradcheck(f, args, eps=1e-6, atol=1e-6)


def test_double_backward_through_ssao_matches_torch_path():
    # the fitter's Jacobians: two reverse passes (create_graph=True) through the whole call
    def hess(fused):
        pos, nrm, P, mask = _gbuffer(F64, H=7, W=8)
        p = pos.clone().requires_grad_(True)
        r = torch.tensor([0.35, 0.5], dtype=F64, requires_grad=True)
        orig = CN.usable
        CN.usable = orig if fused else (lambda *a: False)
        try:
            ao = ssao(p, nrm, P, radius=r, samples=6, tau=0.2, mask=mask, range_check="smooth")
            gr, = torch.autograd.grad(ao.sum(), r, create_graph=True)
            gp, = torch.autograd.grad(gr.sum(), p)
        finally:
            CN.usable = orig
        return gr.detach(), gp
    (a1, a2), (b1, b2) = hess(True), hess(False)
    assert torch.allclose(a1, b1, rtol=1e-10, atol=1e-12) and torch.allclose(a2, b2, rtol=1e-9, atol=1e-11)


@pytest.mark.parametrize("case", ["no_graph", "pixels", "depth", "proj_grad", "numba_off", "func"])
def test_torch_path_where_the_kernel_must_not_run(case, monkeypatch):
    pos, nrm, P, mask = _gbuffer(torch.float32, B=1)
    P, mask = P[:1], mask[:1]
    spy = []
    monkeypatch.setattr(CN._ViewInputs, "apply", lambda *a: spy.append(1) or (_ for _ in ()).throw(AssertionError))
    p = pos.clone().requires_grad_(case != "no_graph")
    kw = {}
    if case == "pixels":
        kw["pixels"] = torch.arange(0, 40, 3)[None]
    if case == "depth":
        kw["depth"] = -pos[:, 2:3].clone().requires_grad_(True)
    if case == "proj_grad":
        P = P.clone().requires_grad_(True)
    if case == "numba_off":
        monkeypatch.setenv("SSAO_TORCH_NUMBA", "0")
    if case == "func":
        out = torch.func.grad(lambda x: ssao(x, nrm, P, radius=0.4, samples=4, tau=0.1, mask=mask).sum())(pos)
        assert torch.isfinite(out).all() and not spy
        return
    ao = ssao(p, nrm, P, radius=0.4, samples=4, tau=0.1, mask=mask, **kw)
    if ao.requires_grad:
        ao.sum().backward()
    assert not spy


def test_parameter_gradients_keep_the_jacobian_forward(monkeypatch):
    # without a position gradient tex / pz carry no graph, so the chunk loop still takes the per-pixel
    # Jacobian forward (_ViewOcclusion), not the recomputing one
    pos, nrm, P, mask = _gbuffer(torch.float32)
    taken = []
    orig = _ssao_chunk._ViewOcclusion.apply
    monkeypatch.setattr(_ssao_chunk._ViewOcclusion, "apply", lambda *a: taken.append(1) or orig(*a))
    n = nrm.clone().requires_grad_(True)
    r = torch.tensor([0.3, 0.4], requires_grad=True)
    ssao(pos, n, P, radius=r, samples=6, tau=0.05, mask=mask).sum().backward()
    assert taken and r.grad is not None and n.grad is not None


def _toggle(fused):
    return CN.usable if fused else (lambda *a: False)


@pytest.mark.parametrize("case", ["noise", "tied_bias"])
def test_create_graph_with_dependent_inputs_matches_torch_path(case, monkeypatch):
    # inputs that are one another's ancestors in the caller's graph (the torch frame's b = n × t when the
    # noise has a gradient; a bias tied to the radius): the create_graph backward must count each path once
    pos, nrm, P, mask = _gbuffer(F64, H=7, W=8)
    orig = CN.usable

    def grads(fused):
        monkeypatch.setattr(CN, "usable", orig if fused else (lambda *a: False))
        r = torch.tensor([0.35, 0.5], dtype=F64, requires_grad=True)
        nz = (torch.rand(4, 4, 3, dtype=F64, generator=torch.Generator().manual_seed(1)) - 0.5).requires_grad_(
            case == "noise")
        b = 0.1 * r if case == "tied_bias" else torch.tensor([0.02, 0.01], dtype=F64)
        p = pos.clone().requires_grad_(True)
        ao = ssao(p, nrm, P, radius=r, bias=b, noise=nz, samples=6, tau=0.2, mask=mask)
        leaf = nz if case == "noise" else r
        g1, = torch.autograd.grad(ao.square().sum(), leaf, create_graph=True)
        g2, = torch.autograd.grad(g1.sum(), p)
        g1p, = torch.autograd.grad(ssao(p, nrm, P, radius=r, bias=b, noise=nz, samples=6, tau=0.2,
                                        mask=mask).square().sum(), leaf)
        return g1.detach(), g2, g1p
    a, b_ = grads(True), grads(False)
    for x, y in zip(a, b_):
        assert torch.allclose(x, y, rtol=1e-9, atol=1e-11)
    assert torch.allclose(a[0], a[2], rtol=1e-10, atol=1e-12)     # create_graph's first order = the plain one


def test_batched_backward_matches_torch_path(monkeypatch):
    # torch.autograd.functional.jacobian(vectorize=True): legacy-batched incoming gradients (no data for the
    # kernel) take autograd's backward of the recomputed forward
    pos, nrm, P, mask = _gbuffer(F64, H=5, W=6)
    orig = CN.usable

    def jac(fused, p):
        monkeypatch.setattr(CN, "usable", orig if fused else (lambda *a: False))

        def f(r):
            return ssao(p, nrm, P, radius=r, samples=4, tau=0.2, mask=mask).flatten()
        return torch.autograd.functional.jacobian(f, torch.tensor([0.35, 0.5], dtype=F64), vectorize=True)
    assert torch.allclose(jac(True, pos), jac(False, pos), rtol=1e-10, atol=1e-12)
    # with a position gradient too (the chunk loop's recomputing backward also sees batched gradients)
    pg = pos.clone().requires_grad_(True)
    assert torch.allclose(jac(True, pg), jac(False, pos), rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("dtype", [torch.float32, F64])
def test_several_tiles_and_views(dtype, monkeypatch):
    # H·W over the kernel's tile (256 pixels) with a partial last tile, three views
    pos, nrm, P, mask = _gbuffer(dtype, B=3, H=21, W=29)
    orig = CN.usable

    def run(fused):
        monkeypatch.setattr(CN, "usable", orig if fused else (lambda *a: False))
        p, n = pos.clone().requires_grad_(True), nrm.clone().requires_grad_(True)
        r = torch.tensor([0.3, 0.45, 0.6], dtype=dtype, requires_grad=True)
        b = torch.tensor([0.02, 0.0, 0.05], dtype=dtype, requires_grad=True)
        ao = ssao(p, n, P, radius=r, bias=b, samples=8, tau=0.05, mask=mask)
        return (ao.detach(),) + torch.autograd.grad((ao * ao).sum(), (p, n, r, b))
    a, b_ = run(True), run(False)
    assert torch.equal(a[0], b_[0])
    tol = 1e-11 if dtype == F64 else 2e-5
    for x, y in zip(a[1:], b_[1:]):
        assert (x - y).abs().max() <= tol * y.abs().max().clamp_min(1e-30)


def test_non_finite_radius_without_checks_stays_where_the_torch_path_has_it(monkeypatch):
    # validate=False with radius = inf: the kernel's selects must not turn NaN (a zero formed from the
    # radius did): the same non-finite entries of the position gradient as the torch path
    pos, nrm, P, mask = _gbuffer(torch.float32, B=1)
    P, mask = P[:1], mask[:1]
    orig = CN.usable

    def run(fused):
        monkeypatch.setattr(CN, "usable", orig if fused else (lambda *a: False))
        p = pos.clone().requires_grad_(True)
        ao = ssao(p, nrm, P, radius=torch.tensor([float("inf")]), samples=4, tau=0.05, mask=mask, validate=False)
        g, = torch.autograd.grad(ao.sum(), p)
        return g
    a, b = run(True), run(False)
    assert torch.equal(~torch.isfinite(a), ~torch.isfinite(b))
    bg = ~mask.expand_as(a)
    assert (a[bg] == 0).all()
