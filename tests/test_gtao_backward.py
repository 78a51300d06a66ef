"""Tests of GTAO's hand-derived backward (:mod:`ssao_torch._gtao_chunk`) against its reference.

The reference is autograd's graph of the same chunk forward (``backward="autograd"`` of
:func:`ssao_torch.gtao._gtao`, the path used before the hand-derived one); the fast path
(``"analytic"``, the default) must give the same values and the same gradients to depth,
normal and the six settings, in every configuration (lookups, tau = 0 and > 0, the hard-edge
falloff, several chunks, per-view settings, partial requirements), keep double backward exact,
and actually be the path taken. The tests taking the ``path`` fixture run the fast path twice:
its torch form (``SSAO_TORCH_NUMBA=0``: the chunk forward with the hand reverse, the same values
as the reference bit for bit) and the fused CPU kernel (:mod:`ssao_torch._gtao_numba`: values and
derivatives to rounding, float64).
"""
from __future__ import annotations

import importlib

import pytest
import torch

import ssao_torch as st
from ssao_torch.gtao import PARAM_NAMES, GTAOSettings

from helpers import planes_gbuffer, view_camera

G = importlib.import_module("ssao_torch.gtao")        # ssao_torch.gtao is the function (package export)
C = importlib.import_module("ssao_torch._gtao_chunk")
F64 = torch.float64
VALUES = (0.0, 1.3, 0.5, 1.7, 0.2, 1.8)                 # radius (0 → the scene's d), then the other five


@pytest.fixture(scope="module")
def sponza():
    """Two views of Sponza at 20×14 (float64, with background) and the scene's distance ``d``."""
    sc = st.load_scene("sponza")
    gb = st.rasterize(sc.mesh, sc.camera(20, 14, views=[0, 2])).to(dtype=F64)
    return gb, 0.1 * float(sc.scale)


def _graph_nodes(t: torch.Tensor):
    """Every autograd node reachable from ``t.grad_fn``."""
    seen, stack = [], [t.grad_fn]
    while stack:
        n = stack.pop()
        if n is None or any(n is s for s in seen):
            continue
        seen.append(n)
        stack.extend(f for f, _ in n.next_functions)
    return seen


def _pass_node(t: torch.Tensor):
    nodes = [n for n in _graph_nodes(t) if type(n).__name__ == "_GTAOPassBackward"]
    return nodes[0] if nodes else None


def _run(gb, d, backward, *, lookup="nearest", tau=0.05, falloff=0.5, per_view=False, wants=("depth", "normal") +
         PARAM_NAMES, chunk=None, create_graph=False):
    """ao and the gradients of ``Σ w · ao`` to ``wants`` (None where not wanted)."""
    vals = dict(zip(PARAM_NAMES, (d,) + VALUES[1:]))
    vals["falloff_range"] = falloff
    ts = {}
    for k, v in vals.items():
        t = torch.tensor([v, 1.1 * v] if per_view else v, dtype=F64)
        if k == "falloff_range" and per_view:
            t = torch.tensor([falloff, min(1.0, 0.7 + falloff)], dtype=F64)
        ts[k] = t.requires_grad_(k in wants)
    dep = gb.depth.clone().requires_grad_("depth" in wants)
    nrm = gb.normal.clone().requires_grad_("normal" in wants)
    s = GTAOSettings(**ts, lookup=lookup, tau=tau)
    ao = G._gtao(s, dep, nrm, gb.camera.proj, mask=gb.mask, chunk=chunk, backward=backward)
    w = torch.linspace(0.5, 1.5, ao.numel(), dtype=F64).view_as(ao)
    inputs = {"depth": dep, "normal": nrm, **ts}
    names = [k for k in ("depth", "normal") + PARAM_NAMES if k in wants]
    grads = torch.autograd.grad((ao * w).sum(), [inputs[k] for k in names], create_graph=create_graph)
    return ao, dict(zip(names, grads)), inputs


@pytest.fixture(params=["torch", "kernel"])
def path(request, monkeypatch):
    """The fast path's form: ``"torch"`` (the chunk forward and its hand reverse) or ``"kernel"``
    (the fused Numba pass of :mod:`ssao_torch._gtao_numba`)."""
    monkeypatch.setenv("SSAO_TORCH_NUMBA", "1" if request.param == "kernel" else "0")
    return request.param


def _assert_same(a, b, path="torch"):
    """Same values (bit for bit on the torch form; within 1e-12 from the kernel, float64: the same
    formulas, other transcendental implementations and summation orders) and gradients."""
    ao_a, g_a, _ = a
    ao_b, g_b, _ = b
    if path == "torch":
        assert torch.equal(ao_a.detach(), ao_b.detach())
    else:
        torch.testing.assert_close(ao_a.detach(), ao_b.detach(), rtol=0, atol=1e-12)
    assert g_a.keys() == g_b.keys()
    for k in g_a:
        scale = max(1.0, float(g_b[k].abs().max()))
        torch.testing.assert_close(g_a[k], g_b[k], rtol=1e-9, atol=1e-11 * scale, msg=k)


@pytest.mark.parametrize("lookup", ["nearest", "bilinear"])
@pytest.mark.parametrize("tau", [0.0, 0.05])
@pytest.mark.parametrize("falloff", [0.5, 0.0])
def test_analytic_equals_autograd_reference(sponza, lookup, tau, falloff, path):
    """Values (bit for bit on the torch form) and gradients to depth, normal and all six per-view
    settings, including the hard edge (falloff 0 in one view: both branches selected per view)
    and tau = 0's ties."""
    gb, d = sponza
    kernel = _count_kernel_calls()
    a = _run(gb, d, "analytic", lookup=lookup, tau=tau, falloff=falloff, per_view=True)
    assert kernel["n"] == (1 if path == "kernel" else 0)
    b = _run(gb, d, "autograd", lookup=lookup, tau=tau, falloff=falloff, per_view=True)
    _assert_same(a, b, path)
    assert _pass_node(a[0]) is not None and _pass_node(b[0]) is None
    if falloff == 0.5 and tau == 0.0:                # the values with a graph are XeGTAO's main pass (the loop)
        s = GTAOSettings(**{k: v.detach() for k, v in a[2].items() if k in PARAM_NAMES}, lookup=lookup, tau=tau)
        torch.testing.assert_close(a[0].detach(), G.gtao_loop(gb, s), rtol=0, atol=1e-12)
    g = a[1]
    assert float(g["depth"].abs().sum()) > 0 and float(g["normal"].abs().sum()) > 0
    assert float(g["radius"].abs().sum()) > 0
    assert (float(g["sample_distribution_power"].abs().sum()) > 0) == (lookup == "bilinear")


def test_exact_max_ties_are_exercised(sponza):
    """At tau = 0 the per-side max has ties (samples out of range fall back to the low horizon
    exactly): the case where autograd's split rules (maximum: halves, amax: evenly) matter, so the
    reference comparison above covers them."""
    gb, d = sponza
    p = G._prepare(GTAOSettings.scaled(d), gb, None, None, None)
    effr = p.params["radius"] * p.params["radius_multiplier"]
    tex = torch.where(p.covered, p.depth, G._background_depth(p.depth, p.covered, effr))
    nrm = p.normal / p.normal.norm(dim=1, keepdim=True) * torch.tensor([1.0, 1.0, -1.0], dtype=F64).view(1, 3, 1, 1)
    keep = {}
    G._chunk_sum(tex, torch.where(p.covered, p.depth, 1.0), nrm, p.noise, p.consts, effr,
                 *(p.params[k] for k in ("falloff_range", "sample_distribution_power", "thin_occluder_compensation")),
                 [0, 1, 2], (0, 14), 14, 20, 3, 3, "nearest", 0.0, False, keep=keep)
    mv = keep["shc"].amax(dim=3, keepdim=True)
    assert int((keep["low"] == mv).sum()) > 10 and int((keep["low"] < mv).sum()) > 10
    assert int(((keep["shc"] == mv).sum(dim=3) > 1).sum()) > 10


def test_non_finite_derivatives_where_the_gradient_is_zero_stay_zero():
    """0 · inf = 0: a pixel whose output gradient is 0 (background) may hold an overflowing
    derivative without making the backward NaN."""
    B, H, W = 1, 2, 3
    J = torch.ones(B, 8, H, W, dtype=F64)
    J[0, :, 0, 0] = float("inf")
    g = torch.ones(B, H, W, dtype=F64)
    g[0, 0, 0] = 0.0
    cfg = ([], H, W, 1, 1, "nearest", 0.0, False)
    z = torch.ones(B, 1, H, W, dtype=F64)
    s1 = torch.ones(B, dtype=F64)
    out = C._vjp_from_jacobian(g, z, z, J, [], cfg, (False, True, True, True, True, False, True), (s1, s1, s1, s1))
    for t in out:
        assert t is None or bool(torch.isfinite(t).all())
    assert float(out[3]) == 5.0 and float(out[1][0, 0, 0, 0]) == 0.0


@pytest.mark.parametrize("wants", [("depth",), ("normal",), ("radius", "falloff_range"), PARAM_NAMES,
                                   ("sample_distribution_power",), ("thin_occluder_compensation", "normal")])
@pytest.mark.parametrize("lookup", ["nearest", "bilinear"])
def test_partial_requirements_equal_reference(sponza, wants, lookup, path):
    """Only some inputs need gradients (the Jacobian's channels are computed as needed)."""
    gb, d = sponza
    _assert_same(_run(gb, d, "analytic", lookup=lookup, wants=wants),
                 _run(gb, d, "autograd", lookup=lookup, wants=wants), path)


def test_settings_only_keeps_no_sample_sized_tensors(sponza, path):
    """Settings-only (the fitting case): the backward is ``g · J`` from the forward, nothing per
    sample is kept; with a depth gradient, one derivative and the lookup per sample (nearest: the
    texel's int32 index; bilinear: the grid point) — at most 3 numbers' worth per sample."""
    gb, d = sponza
    r = torch.tensor(d, dtype=F64, requires_grad=True)
    node = _pass_node(G._gtao(GTAOSettings(radius=r, tau=0.05), gb))
    saved = node.saved_tensors
    assert len(saved) == 10 and all(t.numel() <= 8 * gb.depth.numel() for t in saved)
    dep = gb.depth.clone().requires_grad_(True)
    node = _pass_node(G._gtao(GTAOSettings.scaled(d, tau=0.05), dep, gb.normal, gb.camera.proj, mask=gb.mask))
    extra = node.saved_tensors[10:]
    samples = gb.depth.numel() * 3 * 3 * 2
    assert sum(c.numel() for c in extra[0::2]) == samples and sum(g.numel() for g in extra[1::2]) == samples
    assert all(g.dtype == torch.int32 for g in extra[1::2])                   # nearest: texel indices
    node = _pass_node(G._gtao(GTAOSettings.scaled(d, tau=0.05, lookup="bilinear"), dep, gb.normal, gb.camera.proj,
                              mask=gb.mask))
    extra = node.saved_tensors[10:]
    assert sum(c.numel() for c in extra[0::2]) == samples and sum(g.numel() for g in extra[1::2]) == 2 * samples


#: the fused kernel's gradient passes counted by :func:`_spy_kernel`
_KERNEL_CALLS: dict = {"n": 0}


def _count_kernel_calls() -> dict:
    """Count the fused kernel's gradient passes (``{"n": calls}``) from here on."""
    _KERNEL_CALLS["n"] = 0
    return _KERNEL_CALLS


@pytest.fixture(autouse=True)
def _spy_kernel(monkeypatch):
    """Every test of the file: :func:`ssao_torch._gtao_numba.pass_jacobians` counts its calls into
    ``_KERNEL_CALLS`` (read through :func:`_count_kernel_calls`)."""
    from ssao_torch import _gtao_numba

    real = _gtao_numba.pass_jacobians

    def spy(*a, **k):
        _KERNEL_CALLS["n"] += 1
        return real(*a, **k)
    monkeypatch.setattr(_gtao_numba, "pass_jacobians", spy)


def _count_chunk_calls(monkeypatch) -> dict:
    """Count the chunk forwards (``{"n": calls}``) run from here on."""
    calls = {"n": 0}
    real = G._chunk_sum

    def spy(*a, **k):
        calls["n"] += 1
        return real(*a, **k)
    monkeypatch.setattr(C, "_chunk_sum", spy)
    return calls


def test_fast_path_runs_no_reverse_recomputation(sponza, monkeypatch, path):
    """A plain backward calls no chunk forward (no recomputation) and autograd records no
    per-chunk graph; the reference path records the chunks. The kernel form runs one fused pass
    per forward and no chunk at all."""
    gb, d = sponza
    calls = _count_chunk_calls(monkeypatch)
    kernel = _count_kernel_calls()
    ao, _, _ = _run(gb, d, "analytic")
    n_fwd = calls["n"]
    if path == "kernel":
        assert n_fwd == 0 and kernel["n"] == 1
    else:
        assert n_fwd == len(G._plan(G._prepare(GTAOSettings(), gb, None, None, None), None, 2, 14, 20))
        assert kernel["n"] == 0
    ao2, _, _ = _run(gb, d, "analytic")          # forward + backward: still only the forward's chunks
    assert calls["n"] == 2 * n_fwd and kernel["n"] == (2 if path == "kernel" else 0)
    assert len(_graph_nodes(ao)) < 60
    ref, _, _ = _run(gb, d, "autograd")
    assert len(_graph_nodes(ref)) > 200


def test_depth_gradient_over_the_memory_budget_takes_the_checkpointed_path(sponza, monkeypatch, path):
    """With a depth gradient the hand backward keeps 3 numbers per sample point; above the graph
    budget the pass falls back to the checkpointed autograd path (bounded memory), same values and
    gradients. Settings-only gradients keep nothing per sample and stay on the fast path."""
    gb, d = sponza
    budget = gb.depth.numel() * 3 * 3 * 2 * 3 * 8 - 1      # just below what depth would keep (float64)
    monkeypatch.setattr(G, "_GRAPH_BUDGET", budget)
    dep = gb.depth.clone().requires_grad_(True)
    ao = G._gtao(GTAOSettings.scaled(d, tau=0.05), dep, gb.normal, gb.camera.proj, mask=gb.mask)
    assert _pass_node(ao) is None                           # not the hand-derived Function
    r = torch.tensor(d, dtype=F64, requires_grad=True)
    assert _pass_node(G._gtao(GTAOSettings(radius=r, tau=0.05), gb)) is not None
    _assert_same(_run(gb, d, "analytic"), _run(gb, d, "autograd"), path)
    monkeypatch.setattr(G, "_GRAPH_BUDGET", budget + 1)    # exactly what it keeps: the fast path
    ao = G._gtao(GTAOSettings.scaled(d, tau=0.05), dep, gb.normal, gb.camera.proj, mask=gb.mask)
    assert _pass_node(ao) is not None


def test_chunks_and_row_blocks_equal_reference(sponza, monkeypatch, path):
    """Many row blocks (the kernel form: one pass, its per-sample outputs split by the blocks for
    the backward) and chunks of 2 slices (the kernel form falls back to the torch form)."""
    gb, d = sponza
    monkeypatch.setattr(G, "_POINTS_CPU", 1000)   # many row blocks, one slice per chunk
    kernel = _count_kernel_calls()
    a = _run(gb, d, "analytic", lookup="bilinear")
    assert kernel["n"] == (1 if path == "kernel" else 0)
    assert len(G._plan(G._prepare(GTAOSettings(), gb, None, None, None), None, 2, 14, 20)) > 6
    _assert_same(a, _run(gb, d, "autograd", lookup="bilinear"), path)
    a = _run(gb, d, "analytic")                   # nearest: the texel indices split by the blocks
    _assert_same(a, _run(gb, d, "autograd"), path)
    monkeypatch.setattr(G, "_POINTS_CPU", 2 ** 16)
    kernel = _count_kernel_calls()
    a = _run(gb, d, "analytic", chunk=2)
    assert kernel["n"] == 0                       # slices split across chunks: the torch form
    _assert_same(a, _run(gb, d, "autograd", chunk=2))


def test_gradcheck_through_the_analytic_path(path):
    """float64 gradcheck of the fast path to depth, normal and the six settings (both lookups)."""
    gb = planes_gbuffer(view_camera(5, 6, 60.0), [((1.0, 0.0, 1.0), (0.0, 0.0, -3.0)),
                                                  ((-1.0, 0.0, 1.0), (0.0, 0.0, -3.0))], jitter=0.05, dtype=F64)
    depth, normal = gb.depth.clone().requires_grad_(True), gb.normal.clone().requires_grad_(True)
    vals = [torch.tensor(v, dtype=F64, requires_grad=True) for v in (0.6,) + VALUES[1:]]
    for lookup in ("bilinear", "nearest"):
        def f(dep, nrm, *p):
            s = GTAOSettings(**dict(zip(PARAM_NAMES, p)), lookup=lookup, tau=0.05, quality="medium")
            return G._gtao(s, dep, nrm, gb.camera.proj, mask=gb.mask, backward="analytic")
        assert _pass_node(f(depth, normal, *vals)) is not None
        assert torch.autograd.gradcheck(f, (depth, normal, *vals), eps=1e-6, atol=1e-6, rtol=1e-4, fast_mode=True)


def test_double_backward_equals_reference(sponza, path):
    """create_graph: the backward recomputes with autograd, so Hessian-vector products (to the
    settings, depth and normal) equal the reference's, and the Jacobian from two reverse passes
    (the fitter's ``double_vjp``) too."""
    gb, d = sponza

    def hvp(backward):
        ao, g, x = _run(gb, d, backward, lookup="bilinear", create_graph=True)
        v = sum((gi * torch.linspace(-1, 1, gi.numel(), dtype=F64).view_as(gi)).sum() for gi in g.values())
        keys = list(g)
        return torch.autograd.grad(v, [x[k] for k in keys])
    for a, b in zip(hvp("analytic"), hvp("autograd")):       # same math, other summation order
        torch.testing.assert_close(a, b, rtol=1e-6, atol=1e-8 * max(1.0, float(b.abs().max())))

    def jac(backward):
        r = torch.tensor(d, dtype=F64, requires_grad=True)
        s = GTAOSettings(radius=r, lookup="bilinear", tau=0.05)
        ao = G._gtao(s, gb, backward=backward).reshape(-1)
        u = torch.zeros_like(ao, requires_grad=True)
        (g,) = torch.autograd.grad(ao, r, u, create_graph=True)
        (col,) = torch.autograd.grad(g, u, torch.ones_like(g))
        return col
    torch.testing.assert_close(jac("analytic"), jac("autograd"), rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("lookup", ["nearest", "bilinear"])
def test_second_pass_to_the_output_gradient_equals_reference(lookup, path):
    """``∂⟨∂⟨u, ao⟩/∂x, v⟩/∂u = J v`` (x = depth, normal, radius): the create_graph backward's own
    backward to ``u`` comes from the forward's Jacobian (texture adjoint included) and equals autograd's;
    one order further (a graph again) is exact too."""
    gb = planes_gbuffer(view_camera(6, 7, 60.0), [((1.0, 0.0, 1.0), (0.0, 0.0, -3.0)),
                                                  ((-1.0, 0.0, 1.0), (0.0, 0.0, -3.0))], jitter=0.05, dtype=F64)
    res = {}
    for backward in ("analytic", "autograd"):
        dep, nrm = gb.depth.clone().requires_grad_(True), gb.normal.clone().requires_grad_(True)
        r = torch.tensor(0.6, dtype=F64, requires_grad=True)
        ao = G._gtao(GTAOSettings(radius=r, lookup=lookup, tau=0.05, quality="medium"), dep, nrm, gb.camera.proj,
                     mask=gb.mask, backward=backward)
        u = torch.zeros_like(ao, requires_grad=True)
        gd, gn, gr = torch.autograd.grad(ao, (dep, nrm, r), u, create_graph=True)
        v = (gd * torch.linspace(-1, 1, gd.numel(), dtype=F64).view_as(gd)).sum() + \
            (gn * torch.linspace(0, 1, gn.numel(), dtype=F64).view_as(gn)).sum() + 0.7 * gr
        (jv,) = torch.autograd.grad(v, u, retain_graph=True)
        (jv_graph,) = torch.autograd.grad(v, u, create_graph=True)
        (third,) = torch.autograd.grad((jv_graph * ao).sum(), r)
        res[backward] = (jv, third)
    torch.testing.assert_close(res["analytic"][0], res["autograd"][0], rtol=1e-10, atol=1e-12)
    assert float(res["autograd"][0].abs().max()) > 0.1
    torch.testing.assert_close(res["analytic"][1], res["autograd"][1], rtol=1e-9, atol=1e-12)


def test_fitter_double_vjp_jacobian_equals_reference_without_recomputation(sponza, monkeypatch, path):
    """The fitter's Jacobian (:func:`ssao_torch.fit.bridge.jacobian_double_vjp`: a create_graph
    backward, then a batched second pass to ``u``) equals the reference's and recomputes no chunk."""
    from ssao_torch.fit.bridge import jacobian_double_vjp

    gb, d = sponza
    gb = gb[0]
    x0 = torch.tensor([d, 1.3, 0.5, 1.7, 0.2, 1.8], dtype=F64)

    def f(x, backward):
        s = GTAOSettings(**dict(zip(PARAM_NAMES, x.unbind())), lookup="bilinear", tau=0.05, quality="medium")
        return G._gtao(s, gb, backward=backward).reshape(-1)
    calls = _count_chunk_calls(monkeypatch)
    kernel = _count_kernel_calls()
    r1, J1 = jacobian_double_vjp(lambda x: f(x, "analytic"), x0)
    if path == "kernel":
        assert calls["n"] == 0 and kernel["n"] == 1
    else:
        assert calls["n"] == len(G._plan(G._prepare(GTAOSettings(quality="medium"), gb, None, None, None), None, 1,
                                         14, 20))
    r2, J2 = jacobian_double_vjp(lambda x: f(x, "autograd"), x0)
    torch.testing.assert_close(r1, r2, rtol=0, atol=0 if path == "torch" else 1e-12)
    torch.testing.assert_close(J1, J2, rtol=1e-9, atol=1e-11 * float(J2.abs().max()))
    assert bool((J1.abs().sum(0) > 0).all())


def test_torch_func_transforms_take_the_reference_path(sponza):
    """Under torch.func (jacrev) the pass uses autograd's graph: the Jacobian equals the fast
    path's gradients row by row (here the weighted sum's gradient)."""
    gb, d = sponza
    gb = gb[0]
    x0 = torch.tensor([d, 1.3, 0.5, 1.7, 0.2, 1.8], dtype=F64)
    w = torch.linspace(0.5, 1.5, 14 * 20, dtype=F64)

    def f(x):
        s = GTAOSettings(**dict(zip(PARAM_NAMES, x.unbind())), lookup="bilinear", tau=0.05, quality="low")
        return G._gtao(s, gb).reshape(-1)
    jr = torch.func.jacrev(f)(x0)
    x = x0.clone().requires_grad_(True)
    (g,) = torch.autograd.grad((f(x) * w).sum(), x)
    torch.testing.assert_close(w @ jr, g, rtol=1e-10, atol=1e-12)


@pytest.mark.numerics
@pytest.mark.parametrize("lookup", ["nearest", "bilinear"])
def test_float32_gradients_close_to_reference(sponza, lookup, path):
    """float32: the torch form gives the reference's values (the one forward) and gradients within
    float32 rounding of the reference's (both branch on the same float32 values). The kernel's
    float32 values are within float32 rounding of the reference's, and its gradients as close to
    the float64 gradients as the float32 reference's own (the normal's gradient goes through
    FastACos' ``1/sqrt(1 − |x|)``: a float32 ulp of a horizon cosine near 1 moves it by up to ~1e-2
    in either path, so the kernel cannot be held to the reference's own bits there)."""
    gb, d = sponza
    gb32 = gb.to(dtype=torch.float32)
    a = _run(gb32, d, "analytic", lookup=lookup)
    b = _run(gb32, d, "autograd", lookup=lookup)
    assert a[0].dtype == torch.float32
    if path == "torch":
        assert torch.equal(a[0], b[0])
        for k in a[1]:
            ref = b[1][k].double()
            err = float((a[1][k].double() - ref).abs().max())
            assert err <= 1e-4 * max(1.0, float(ref.abs().max())), (k, err)
        return
    torch.testing.assert_close(a[0], b[0], rtol=0, atol=5e-4)
    c = _run(gb, d, "autograd", lookup=lookup)                    # the float64 gradients
    for k in a[1]:
        ref = c[1][k]
        scale = max(1.0, float(ref.abs().max()))
        e_kernel = (a[1][k].double() - ref).abs()
        e_ref32 = (b[1][k].double() - ref).abs()
        assert float(e_kernel.max()) <= 2.0 * float(e_ref32.max()) + 1e-4 * scale, k
        assert float(e_kernel.mean()) <= 1.5 * float(e_ref32.mean()) + 1e-6 * scale, k


def test_background_and_extremes_finite_and_equal_reference(path):
    """Grazing normals, huge radius (samples off-screen, clamped), tiny radius, falloff 0 and
    power 0, tau → 0: finite gradients, equal to the reference."""
    H, W = 6, 8
    cam = view_camera(H, W, 90.0)
    gb = planes_gbuffer(cam, [((0.0, 0.0, 1.0), (0.0, 0.0, -2.0))], dtype=F64)
    nrm = gb.normal.clone()
    pos = gb.position
    vv = -pos / pos.norm(dim=1, keepdim=True)
    graze = torch.linalg.cross(vv, torch.tensor([0.0, 1.0, 0.0], dtype=F64).view(1, 3, 1, 1).expand_as(vv), dim=1)
    nrm[:, :, :, :3] = graze[:, :, :, :3] / graze[:, :, :, :3].norm(dim=1, keepdim=True)
    nrm[:, :, 0, 5] = torch.tensor([0.0, 1.0, 0.0], dtype=F64)
    mask = gb.mask.clone()
    mask[:, :, -1, :2] = False                                       # some background
    for tau in (0.0, 1e-12, 1e-3):
        for radius, fr, fvp in ((0.3, 0.615, 2.2), (50.0, 0.0, 0.0), (1e-3, 1.0, 5.0)):
            outs = []
            for backward in ("analytic", "autograd"):
                ts = [torch.tensor(v, dtype=F64, requires_grad=True) for v in (radius, fr, fvp, 0.3)]
                dep, n = gb.depth.clone().requires_grad_(True), nrm.clone().requires_grad_(True)
                s = GTAOSettings(radius=ts[0], falloff_range=ts[1], final_value_power=ts[2],
                                 thin_occluder_compensation=ts[3], lookup="bilinear", tau=tau)
                ao = G._gtao(s, dep, n, cam.proj, mask=mask, backward=backward)
                outs.append(torch.autograd.grad(ao.sum(), [dep, n, *ts]))
            for x, y in zip(*outs):
                assert bool(torch.isfinite(x).all())
                torch.testing.assert_close(x, y, rtol=1e-8, atol=1e-9)


def test_backward_argument_is_checked(sponza):
    gb, d = sponza
    with pytest.raises(ValueError, match="backward"):
        G._gtao(GTAOSettings.scaled(d), gb, backward="fast")


def test_adjoint_keeps_a_live_non_finite_derivative():
    """The second pass (the fitter's double_vjp Jacobian) zeroes a non-finite derivative only where
    the direction is 0; against a live direction it stays non-finite, for the bridge to refuse."""
    J = torch.zeros(1, 8, 2, 3, dtype=F64)
    J[0, C._JR, 0, 1] = float("inf")
    cfg = ([], 2, 3, 1, 1, "nearest", 0.0, None)
    g = torch.zeros(1, 2, 3, dtype=F64)
    live = C._adjoint(J, [], (None, None, None, torch.ones(1, dtype=F64), None, None, None), cfg, g)
    assert torch.isinf(live[0, 0, 1]) and torch.isfinite(live).sum() == 5
    dead = C._adjoint(J, [], (None, None, None, torch.zeros(1, dtype=F64), None, None, None), cfg, g)
    assert torch.equal(dead, torch.zeros_like(dead))


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf")])
def test_non_finite_depth_without_checks_does_not_crash(bad, path):
    """``validate=False`` with a non-finite covered position: with the bilinear lookup forward and
    backward complete (a NaN lookup coordinate crashed ATen's ``grid_sampler_2d_backward``, a
    segfault; now ``_math.finite_grid`` sends it to the centre) and pixels far from the bad one
    keep finite values and gradients; the nearest lookup completes or raises ``IndexError`` (a NaN
    texel index: an exception, never a crash; its forward is left without the extra pass)."""
    from test_ssao import wavy

    pos, nrm, P = wavy(H=12, W=14, dtype=torch.float32)
    pos = pos.clone()
    pos[0, 2, 1, 12] = bad
    for lookup in ("bilinear", "nearest"):
        for _ in range(3):                                              # memory errors did not fail every time
            x = pos.clone().requires_grad_(True)
            r = torch.tensor(0.05, requires_grad=True)
            try:
                ao = st.gtao(x, GTAOSettings(radius=r, lookup=lookup, tau=0.05), nrm, P, validate=False)
                ao.sum().backward()
            except IndexError:
                assert lookup == "nearest"
                continue
            assert ao.shape == (1, 1, 12, 14) and r.grad is not None
            assert torch.isfinite(ao[..., 7:, :4]).all() and torch.isfinite(x.grad[..., 7:, :4]).all()
