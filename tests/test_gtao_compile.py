"""GTAO under ``torch.compile`` (``fullgraph=True`` with ``validate=False``).

Without a graph to record, the pass's chunks run in one opaque op (``ssao_torch::gtao_slice_sums``,
an eager loop over blocks of rows; :func:`ssao_torch.gtao._gtao_sums_opaque`) and the rest of the
call (inputs, background, visibility, power) is compiled; with a graph, whole views are traced (the
autograd path). Compiled results must equal the eager ones (float tolerance: inductor fuses and
reorders the elementwise work around the op). The images are small and the chunk budget is shrunk
(``_POINTS_CPU``) so that a view is several blocks of rows, with a ragged last one.
"""
from __future__ import annotations

import importlib

import pytest
import torch

import ssao_torch as st
from ssao_torch.gtao import PARAM_NAMES, GTAOSettings

G = importlib.import_module("ssao_torch.gtao")        # ssao_torch.gtao is the function (package export)
H, W = 14, 20
ROW_PTS = 2 * W * 3 * 2                                # sample points of one row of one slice (2 views, High)


@pytest.fixture(scope="module")
def sponza():
    sc = st.load_scene("sponza")
    gb = st.rasterize(sc.mesh, sc.camera(W, H, views=[0, 2]))
    return gb, 0.1 * float(sc.scale)


@pytest.fixture
def small_chunks(monkeypatch):
    """Blocks of 3 rows (14 = 4 × 3 + 2: a ragged last block)."""
    monkeypatch.setattr(G, "_POINTS_CPU", 3 * ROW_PTS)
    monkeypatch.setattr(G, "_POINTS_OTHER", 3 * ROW_PTS)
    torch._dynamo.reset()
    yield
    torch._dynamo.reset()


def _settings(d, dtype, lookup="nearest", tau=0.05, grad=False):
    vals = {"radius": [d, 1.1 * d], "radius_multiplier": [1.3, 1.2], "falloff_range": [0.5, 0.6],
            "sample_distribution_power": [1.7, 2.1], "thin_occluder_compensation": [0.2, 0.0],
            "final_value_power": [1.8, 2.2]}
    ts = {k: torch.tensor(v, dtype=dtype, requires_grad=grad) for k, v in vals.items()}
    return GTAOSettings(**ts, lookup=lookup, tau=tau), ts


def _op_calls(graphs) -> int:
    op = torch.ops.ssao_torch.gtao_slice_sums.default
    return sum(n.target in (op, torch.ops.ssao_torch.gtao_slice_sums) for g in graphs for n in g.graph.nodes)


def _graphs(fn, *args):
    """The FX graphs dynamo hands to the backend for ``fn(*args)`` (run through them: aot-free)."""
    graphs = []

    def backend(gm, example_inputs):
        graphs.append(gm)
        return gm.forward

    out = torch.compile(fn, fullgraph=True, backend=backend)(*args)
    return out, graphs


def test_validate_false_equals_validate_true_eager(sponza):
    gb, d = sponza
    s, _ = _settings(d, torch.float32)
    a = st.gtao(gb.depth, s, gb.normal, gb.camera.proj, mask=gb.mask)
    b = st.gtao(gb.depth, s, gb.normal, gb.camera.proj, mask=gb.mask, validate=False)
    # tensor settings: without validation falloff_range > 0 is not read on the host (no sync), so both
    # falloff branches are computed and selected — the same values up to rounding
    torch.testing.assert_close(a, b, rtol=0, atol=1e-6)
    fl = s.replace(**{k: float(getattr(s, k)[0]) for k in PARAM_NAMES})   # Python numbers: decided for free
    assert torch.equal(st.gtao(gb.depth, fl, gb.normal, gb.camera.proj, mask=gb.mask, validate=False),
                       st.gtao(gb.depth, fl, gb.normal, gb.camera.proj, mask=gb.mask))
    with pytest.raises(TypeError, match="validate"):
        st.gtao(gb.depth, s, gb.normal, gb.camera.proj, mask=gb.mask, validate=1)
    bad = gb.depth.clone()
    bad[0, 0, 3, 4] = float("nan")
    with pytest.raises(ValueError, match="depth"):
        st.gtao(bad, s, gb.normal, gb.camera.proj, mask=gb.mask)


def test_compiled_without_graph_is_one_opaque_op(sponza, small_chunks):
    """No graph to record: one opaque op for the loop over the 5 blocks of rows (no traced chunk)."""
    gb, d = sponza
    s, ts = _settings(d, torch.float32)
    f = lambda dep: G.gtao(dep, s, gb.normal, gb.camera.proj, mask=gb.mask, validate=False)
    with torch.no_grad():
        out, graphs = _graphs(f, gb.depth)
    code = "\n".join(str(g.graph) for g in graphs)
    assert len(graphs) == 1 and _op_calls(graphs) == 1 and "index_select" not in code
    with torch.no_grad():
        assert torch.equal(out, f(gb.depth))         # the op runs the eager call's sums (the Numba kernel on the CPU)


@pytest.mark.numerics
@pytest.mark.parametrize("lookup,tau", [("nearest", 0.05)])
def test_inductor_forward_equals_eager(sponza, small_chunks, lookup, tau):
    """inductor, fullgraph, no graph to record: the compiled call equals the eager one."""
    gb, d = sponza
    s, _ = _settings(d, torch.float32, lookup, tau)
    f = lambda dep, n, P, m: G.gtao(dep, s, n, P, mask=m, validate=False, return_visibility=True)
    cf = torch.compile(f, fullgraph=True)
    args = (gb.depth, gb.normal, gb.camera.proj, gb.mask)
    with torch.no_grad():
        ref = f(*args)
        out = cf(*args)
    for o, r in zip(out, ref):
        torch.testing.assert_close(o, r, rtol=1e-5, atol=1e-6)
    assert float((1 - ref[0]).abs().max()) > 0.05                 # the case occludes something


@pytest.mark.numerics
@pytest.mark.parametrize("lookup", ["bilinear"])
def test_compiled_with_graph_equals_eager(sponza, small_chunks, lookup):
    """aot_eager, fullgraph, gradients to depth, normal and every setting (float64): the traced
    whole-view autograd path (no opaque op: it has no autograd formula) equals eager (the
    hand-derived backward, in blocks of rows) in value and gradient."""
    gb, d = sponza
    gb = gb.to(dtype=torch.float64)
    outs = []
    for compiled in (False, True):
        s, ts = _settings(d, torch.float64, lookup, 0.05, grad=True)
        dep, nrm = gb.depth.clone().requires_grad_(True), gb.normal.clone().requires_grad_(True)
        f = lambda dep, nrm, s=s: G.gtao(dep, s, nrm, gb.camera.proj, mask=gb.mask, validate=False)
        graphs = []

        def backend(gm, example_inputs):
            graphs.append(gm)
            from torch._dynamo.backends.debugging import aot_eager
            return aot_eager(gm, example_inputs)

        fn = torch.compile(f, fullgraph=True, backend=backend) if compiled else f
        ao = fn(dep, nrm)
        if compiled:
            assert len(graphs) == 1 and _op_calls(graphs) == 0
        w = torch.linspace(0.5, 1.5, ao.numel(), dtype=torch.float64).view_as(ao)
        outs.append((ao.detach(), torch.autograd.grad((ao * w).sum(), [dep, nrm] + [ts[k] for k in PARAM_NAMES])))
    torch.testing.assert_close(outs[1][0], outs[0][0], rtol=0, atol=1e-13)
    names = ("depth", "normal") + PARAM_NAMES
    for a, b, k in zip(outs[1][1], outs[0][1], names):
        torch.testing.assert_close(a, b, rtol=1e-9, atol=1e-11 * max(1.0, float(b.abs().max())), msg=k)
    assert all(float(b.abs().sum()) > 0 for b, k in zip(outs[0][1], names)
               if k != "sample_distribution_power" or lookup == "bilinear")


@pytest.mark.numerics
def test_compiled_chunk_switch_equals_eager(sponza, small_chunks, monkeypatch):
    """``_COMPILED_CHUNK``: the opaque op's loop through the separately compiled chunk
    (``dynamic=True``: one graph for the 3-row blocks and the ragged 2-row one; dynamo's graph run
    eagerly here, inductor's compile of the chunk takes minutes) equals the eager call."""
    gb, d = sponza
    monkeypatch.setenv("SSAO_TORCH_NUMBA", "0")       # the op's chunk loop (else the Numba kernel computes the sums)
    monkeypatch.setattr(G, "_COMPILED_CHUNK", True)
    monkeypatch.setattr(G, "_CHUNK_BACKEND", "eager")
    G._compiled_chunk.cache_clear()
    try:
        s, _ = _settings(d, torch.float32, "bilinear", 0.05)
        f = lambda dep: G.gtao(dep, s, gb.normal, gb.camera.proj, mask=gb.mask, validate=False)
        with torch.no_grad():
            out = torch.compile(f, fullgraph=True, backend="aot_eager")(gb.depth)
            ref = f(gb.depth)
        torch.testing.assert_close(out, ref, rtol=1e-5, atol=1e-6)
        assert G._compiled_chunk.cache_info().currsize == 1           # the compiled chunk ran
    finally:
        G._compiled_chunk.cache_clear()


def test_compiled_with_a_gradient_to_proj_only_traces_the_graph(sponza, small_chunks):
    """A gradient to the projection alone is a graph to record too: the traced whole-view path
    (no opaque op, which has no autograd formula), the eager gradient (recording backend: no
    compile)."""
    gb, d = sponza
    s, _ = _settings(d, torch.float32)
    P = gb.camera.proj.clone().requires_grad_(True)
    f = lambda P: G.gtao(gb.depth, s, gb.normal, P, mask=gb.mask, validate=False)
    out, graphs = _graphs(f, P)
    assert out.requires_grad and _op_calls(graphs) == 0
    (g,) = torch.autograd.grad(out.sum(), P)
    (ref,) = torch.autograd.grad(f(P).sum(), P)
    torch.testing.assert_close(g, ref, rtol=1e-4, atol=1e-6)
    assert float(g.abs().sum()) > 0


def test_compiled_noise_index_and_resolution_changes(sponza):
    """The noise is traced (the period's Hilbert table is the only constant), so under
    ``fullgraph=True`` with the default dynamic shapes a change of ``noise_index`` (TAA: frame %
    64) re-traces once into a graph that serves every index, and a change of resolution compiles
    for the new size instead of failing; every result equals eager bit for bit (the R2 product is
    formed exactly and rounded once, whatever the compiler fuses)."""
    sc = st.load_scene("sponza")
    d = 0.1 * float(sc.scale)
    torch._dynamo.reset()
    graphs = []

    def backend(gm, example_inputs):
        graphs.append(gm)
        return gm.forward

    f = torch.compile(lambda g, s: st.gtao(g, s, validate=False), backend=backend, fullgraph=True)
    try:
        gb = st.rasterize(sc.mesh, sc.camera(16, 12, views=[0]))
        for idx in (0, 1, 63, 30):
            s = GTAOSettings.scaled(d, noise_index=idx)
            assert torch.equal(f(gb, s), st.gtao(gb, s)), idx
        assert len(graphs) == 2, f"{len(graphs)} graphs for 4 noise indices"
        for (h, w, idx) in [(10, 14, 7), (9, 13, 30)]:
            gb = st.rasterize(sc.mesh, sc.camera(w, h, views=[0]))
            s = GTAOSettings.scaled(d, noise_index=idx)
            assert torch.equal(f(gb, s), st.gtao(gb, s)), (h, w, idx)
    finally:
        torch._dynamo.reset()


def test_gtao_noise_is_xegtao_r2_in_float32():
    """The tensor form of the noise equals XeGTAO's float32 formula computed elementwise in numpy."""
    import numpy as np

    n = G.gtao_noise(5, 70, "hilbert", 9)
    for (i, j) in [(0, 0), (4, 69), (3, 64), (2, 17)]:
        idx = np.float32(G.hilbert_index(j, i) + 288 * 9)
        v = np.float32(0.5) + idx * np.array(G._R2, dtype=np.float32)
        assert np.array_equal(n[i, j].numpy(), v - np.floor(v)), (i, j)
