"""Row blocks ("tiles") of the GTAO chunk loop (:func:`ssao_torch.gtao._plan`) and the in-place,
one-slice-at-a-time forward.

Each chunk is a block of pixel rows with all (or some) of the slices; every pixel's slice sum
depends only on its own depth and normal, the per-view settings and the depths its samples read,
so a tiled call must give the same values and the same gradients (the hand-derived backward,
settings only, the autograd reference, double backward, forward mode) as one block. The suite's
images fit in one block at the default budget, so these tests shrink the budget (``_POINTS_CPU``)
until a view is many blocks of a few rows, with a ragged last one, and some chunks split the
slices. The in-place forward (no graph) must give the values of the forward with a graph bit for
bit (the same elementwise ops).
"""
from __future__ import annotations

import importlib

import pytest
import torch

import ssao_torch as st
from ssao_torch.gtao import PARAM_NAMES, GTAOSettings

G = importlib.import_module("ssao_torch.gtao")        # ssao_torch.gtao is the function (package export)
F64 = torch.float64
H, W, B = 14, 20, 2
ROW_PTS = B * W * 3 * 2                                # sample points of one row of one slice (High: 3 steps)


@pytest.fixture(scope="module")
def sponza():
    """Two views of Sponza at 20×14 (float64, with background) and the scene's distance ``d``."""
    sc = st.load_scene("sponza")
    gb = st.rasterize(sc.mesh, sc.camera(W, H, views=[0, 2])).to(dtype=F64)
    return gb, 0.1 * float(sc.scale)


@pytest.fixture(autouse=True)
def torch_path(monkeypatch):
    """Pin the torch path (``SSAO_TORCH_NUMBA=0``): these tests exercise its row blocks, its in-place
    forward and their bit-identity with the graph forward; a no-grad CPU call would otherwise run the
    fused Numba kernel (``ssao_torch._gtao_numba``, equal to rounding only; tested in
    tests/test_gtao_numba.py)."""
    monkeypatch.setenv("SSAO_TORCH_NUMBA", "0")


@pytest.fixture
def budget(monkeypatch):
    """``budget(points)``: the sample points per chunk (``None``: one block for the whole image)."""
    def set_(points):
        points = 2 ** 40 if points is None else points
        monkeypatch.setattr(G, "_POINTS_CPU", points)
        monkeypatch.setattr(G, "_POINTS_OTHER", points)
    return set_


def _settings(d, lookup, tau, falloff, grad=False):
    vals = {"radius": [d, 1.1 * d], "radius_multiplier": [1.3, 1.2], "falloff_range": [falloff, 0.6],
            "sample_distribution_power": [1.7, 2.1], "thin_occluder_compensation": [0.2, 0.0],
            "final_value_power": [1.8, 2.2]}
    ts = {k: torch.tensor(v, dtype=F64, requires_grad=grad) for k, v in vals.items()}
    return GTAOSettings(**ts, lookup=lookup, tau=tau), ts


def test_plan_tiles_cover_every_row_and_slice_once(sponza, budget):
    gb, d = sponza
    p = G._prepare(GTAOSettings.scaled(d), gb, None, None, None)
    for points, per_slice, rows, kc in ((3 * ROW_PTS, True, 3, 3), (3 * ROW_PTS, False, 1, 3),
                                        (2 * ROW_PTS, False, 1, 2), (1, True, 1, 3), (None, True, H, 3)):
        budget(points)
        plan = G._plan(p, None, B, H, W, per_slice=per_slice)
        cover = torch.zeros(3, H, dtype=torch.int64)
        for ids, (r0, r1) in plan:
            assert 1 <= r1 - r0 <= rows and len(ids) <= kc
            cover[ids, r0:r1] += 1
        assert bool((cover == 1).all()), (points, per_slice)
        assert max(r1 - r0 for _, (r0, r1) in plan) == rows and max(len(i) for i, _ in plan) == kc
    budget(3 * ROW_PTS)
    blocks = sorted({rr for _, rr in G._plan(p, None, B, H, W, per_slice=True)})
    assert blocks[-1] == (12, 14)                       # ragged: 3, 3, 3, 3, 2 rows


@pytest.mark.parametrize("lookup", ["nearest", "bilinear"])
@pytest.mark.parametrize("tau", [0.0, 0.05])
@pytest.mark.parametrize("falloff", [0.5, 0.0])
def test_tiled_forward_equals_one_block_and_the_graph_forward(sponza, budget, lookup, tau, falloff):
    """No graph (the in-place forward, one slice at a time) in tiles of 3 rows = one block = the
    forward with a graph (tiles of 1 row, split slices), bit for bit."""
    gb, d = sponza
    s, ts = _settings(d, lookup, tau, falloff)
    budget(None)
    with torch.no_grad():
        ref, vref = G.gtao(gb, s, return_visibility=True)
    budget(3 * ROW_PTS)
    with torch.no_grad():
        out, vis = G.gtao(gb, s, return_visibility=True)
    assert torch.equal(out, ref) and torch.equal(vis, vref)
    budget(2 * ROW_PTS)
    sg, tg = _settings(d, lookup, tau, falloff, grad=True)
    for backward in ("analytic", "autograd"):
        a = G._gtao(sg, gb, backward=backward)
        assert a.requires_grad and torch.equal(a.detach(), ref), backward
    assert float((1 - ref).abs().max()) > 0.05          # the case occludes something


def _grads(gb, d, lookup, tau, falloff, backward, wants, create_graph=False):
    s, ts = _settings(d, lookup, tau, falloff, grad=False)
    for k in ts:
        ts[k].requires_grad_(k in wants)
    s = s.replace(**ts)
    dep = gb.depth.clone().requires_grad_("depth" in wants)
    nrm = gb.normal.clone().requires_grad_("normal" in wants)
    ao = G._gtao(s, dep, nrm, gb.camera.proj, mask=gb.mask, backward=backward)
    w = torch.linspace(0.5, 1.5, ao.numel(), dtype=F64).view_as(ao)
    xs = [x for x in [dep, nrm] + [ts[k] for k in PARAM_NAMES] if x.requires_grad]
    gs = torch.autograd.grad((ao * w).sum(), xs, create_graph=create_graph)
    if create_graph:                                    # a second-order term through every first-order gradient
        gs = torch.autograd.grad(sum((g * g).sum() for g in gs), xs, allow_unused=True)
        gs = tuple(torch.zeros_like(x) if g is None else g for g, x in zip(gs, xs))
    return ao.detach(), gs


ALL = ("depth", "normal") + PARAM_NAMES


@pytest.mark.parametrize("lookup", ["nearest", "bilinear"])
@pytest.mark.parametrize("tau", [0.0, 0.05])
@pytest.mark.parametrize("backward,wants", [("analytic", ALL), ("analytic", PARAM_NAMES),
                                            ("analytic", ("depth",)), ("autograd", ALL)])
def test_tiled_gradients_equal_one_block(sponza, budget, lookup, tau, backward, wants):
    gb, d = sponza
    budget(None)
    ref = _grads(gb, d, lookup, tau, 0.5, backward, wants)
    budget(3 * ROW_PTS)                                 # analytic: 3-row blocks; autograd: 1 row
    out = _grads(gb, d, lookup, tau, 0.5, backward, wants)
    assert torch.equal(out[0], ref[0])
    for g, r in zip(out[1], ref[1]):
        torch.testing.assert_close(g, r, rtol=1e-10, atol=1e-12 * max(1.0, float(r.abs().max())))
    assert all(float(r.abs().sum()) > 0 for r, k in zip(ref[1], [k for k in ALL if k in wants])
               if k != "sample_distribution_power" or lookup == "bilinear")


def test_tiled_hard_edge_and_split_slices_equal_one_block(sponza, budget):
    """falloff 0 in one view (both branches selected) and chunks of 2 of the 3 slices."""
    gb, d = sponza
    budget(None)
    ref = _grads(gb, d, "bilinear", 0.05, 0.0, "analytic", ALL)
    budget(2 * ROW_PTS)
    for backward in ("analytic", "autograd"):
        out = _grads(gb, d, "bilinear", 0.05, 0.0, backward, ALL)
        torch.testing.assert_close(out[0], ref[0], rtol=0, atol=1e-13)
        for g, r in zip(out[1], ref[1]):
            torch.testing.assert_close(g, r, rtol=1e-9, atol=1e-11 * max(1.0, float(r.abs().max())))


def test_tiled_double_backward_equals_one_block(sponza, budget):
    gb, d = sponza
    wants = ("depth", "radius", "falloff_range")
    budget(None)
    ref = _grads(gb, d, "nearest", 0.05, 0.5, "analytic", wants, create_graph=True)
    budget(3 * ROW_PTS)
    out = _grads(gb, d, "nearest", 0.05, 0.5, "analytic", wants, create_graph=True)
    for g, r in zip(out[1], ref[1]):
        torch.testing.assert_close(g, r, rtol=1e-9, atol=1e-11 * max(1.0, float(r.abs().max())))
    assert float(ref[1][0].abs().sum()) > 0


def test_tiled_forward_mode_equals_one_block(sponza, budget):
    """Forward mode (the graph path; nearest: grid_sample has no forward-mode derivative)."""
    gb, d = sponza
    s, _ = _settings(d, "nearest", 0.05, 0.5)
    t = torch.linspace(-1.0, 1.0, gb.depth.numel(), dtype=F64).view_as(gb.depth)
    f = lambda dep: G.gtao(dep, s, gb.normal, gb.camera.proj, mask=gb.mask)
    budget(None)
    ref = torch.func.jvp(f, (gb.depth,), (t,))
    budget(ROW_PTS)
    out = torch.func.jvp(f, (gb.depth,), (t,))
    torch.testing.assert_close(out[0], ref[0], rtol=0, atol=1e-13)
    torch.testing.assert_close(out[1], ref[1], rtol=1e-10, atol=1e-12 * float(ref[1].abs().max()))
    assert float(ref[1].abs().max()) > 0


@pytest.mark.parametrize("lookup", ["nearest", "bilinear"])
def test_thin_zero_shortcut_equals_reference(sponza, lookup):
    """thin_occluder_compensation = 0 in every view: the forward without a graph and the hand
    backward reuse the sample distance as the falloff distance; values bit for bit and every
    gradient (thin's included) equal the autograd reference, which keeps the separate node."""
    gb, d = sponza
    wants = ("depth", "normal") + PARAM_NAMES
    outs = []
    for backward in ("analytic", "autograd"):
        s, ts = _settings(d, lookup, 0.05, 0.5)
        ts = {k: (torch.zeros(2, dtype=F64) if k == "thin_occluder_compensation" else v).requires_grad_(True)
              for k, v in ts.items()}
        dep = gb.depth.clone().requires_grad_(True)
        nrm = gb.normal.clone().requires_grad_(True)
        ao = G._gtao(s.replace(**ts), dep, nrm, gb.camera.proj, mask=gb.mask, backward=backward)
        w = torch.linspace(0.5, 1.5, ao.numel(), dtype=F64).view_as(ao)
        outs.append((ao.detach(), torch.autograd.grad((ao * w).sum(), [dep, nrm] + [ts[k] for k in PARAM_NAMES])))
    with torch.no_grad():
        plain = G.gtao(gb, s.replace(**{k: v.detach() for k, v in ts.items()}))
    assert torch.equal(outs[0][0], outs[1][0]) and torch.equal(plain, outs[0][0])
    for a, b, k in zip(outs[0][1], outs[1][1], wants):
        torch.testing.assert_close(a, b, rtol=1e-9, atol=1e-11 * max(1.0, float(b.abs().max())), msg=k)
    assert float(outs[1][1][wants.index("thin_occluder_compensation")].abs().sum()) > 0


@pytest.mark.parametrize("tau", [0.5, 0.05, 1e-3, 1e-12, 1e-30])
def test_relaxed_max_equals_softmax_mean(tau):
    """tau > 0: the per-side relaxed max (the shifted form, the low horizon apart, floored exponents)
    equals the literal softmax-weighted mean of the concatenated candidates in value and gradient
    (float64), ties with the max included (samples at the low horizon, as out-of-range samples are);
    the in-place form gives the same values bit for bit; never above the max."""
    g = torch.Generator().manual_seed(3)
    shape = (2, 2, 3, 1, 4, 5)
    low = (torch.rand(shape, generator=g, dtype=F64) * 2 - 1)
    vals = torch.rand((2, 2, 3, 4, 4, 5), generator=g, dtype=F64) * 2 - 1
    vals[:, :, 0, :2] = low[:, :, 0]                                  # ties with the low horizon
    vals[:, :, 1, 1] = vals[:, :, 1, 0]                               # ties between samples
    vals[..., 0, 0] = -1.0
    low[..., 0, 0] = 1.0                                              # the low horizon far above every sample
    lo, va = low.clone().requires_grad_(True), vals.clone().requires_grad_(True)
    out = G._smooth_max(lo, va, 3, tau)
    allv = torch.cat((low, vals), dim=3).requires_grad_(True)
    ref = (torch.softmax(allv / tau, dim=3) * allv).sum(dim=3)
    torch.testing.assert_close(out, ref, rtol=0, atol=1e-14)
    assert bool((out <= torch.maximum(low.squeeze(3), vals.amax(3)) + 0.0).all())
    with torch.no_grad():
        assert torch.equal(G._smooth_max(low, vals, 3, tau, None, True), out.detach())
    w = torch.linspace(0.5, 1.5, out.numel(), dtype=F64).view_as(out)
    g_lo, g_va = torch.autograd.grad((out * w).sum(), (lo, va))
    (g_all,) = torch.autograd.grad((ref * w).sum(), (allv,))
    if tau < 1e-6:       # the literal softmax is ill-conditioned at ties here (1/τ · rounding): its limit, the
        mx = allv.detach().amax(dim=3, keepdim=True)                 # max split evenly between tied maxima
        ties = (allv.detach() == mx).to(F64)
        g_all = w.unsqueeze(3) * ties / ties.sum(dim=3, keepdim=True)
    atol = max(1.0, 1.0 / tau) * 1e-12 if tau > 1e-6 else 1e-9
    torch.testing.assert_close(g_lo, g_all[:, :, :, :1], rtol=0, atol=atol)
    torch.testing.assert_close(g_va, g_all[:, :, :, 1:], rtol=0, atol=atol)
    assert float(g_va.abs().sum()) > 0


@pytest.mark.parametrize("tau", [1e-20, 1e-30])
def test_tiny_tau_gradients_are_the_hard_max_ones(tau):
    """Below the exponent floor's reach (τ → 0) the relaxed GTAO's values and gradients (hand
    backward and autograd alike) are those of τ = 0: a floored weight counts as exactly 0, so
    nothing grows like e^−60/τ (a weight kept at e^−60 made d/dradius 1e4 times too large at 1e-30)."""
    import ssao_torch as st

    sc = st.load_scene("sponza")
    gb = st.rasterize(sc.mesh, sc.camera(20, 14, views=[0])).to(dtype=F64)
    d = 0.1 * float(sc.scale)
    out = {}
    for t, backward in ((0.0, "analytic"), (tau, "analytic"), (tau, "autograd")):
        r = torch.tensor(d, dtype=F64, requires_grad=True)
        dep = gb.depth.clone().requires_grad_(True)
        ao = G._gtao(GTAOSettings(radius=r, tau=t, lookup="bilinear"), dep, gb.normal, gb.camera.proj,
                     mask=gb.mask, backward=backward)
        out[(t, backward)] = (ao.detach(), *torch.autograd.grad(ao.sum(), (r, dep)))
    ref = out[(0.0, "analytic")]
    assert float(ref[1].abs()) > 0
    for k in ((tau, "analytic"), (tau, "autograd")):
        for a, b in zip(out[k], ref):
            torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-12)
