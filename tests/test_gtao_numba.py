"""The fused Numba kernel of GTAO's graph-free forward (``ssao_torch._gtao_numba``).

On the CPU with Numba enabled and nothing recording a graph or a tangent, :func:`ssao_torch.gtao._gtao`
computes the per-pixel slice sums with :func:`ssao_torch._gtao_numba.slice_sums` (and so does the
opaque op under ``torch.compile``). The reference is the torch path of the same call
(``SSAO_TORCH_NUMBA=0``: :func:`ssao_torch.gtao._chunk_sum`). The two agree to rounding, not bit for
bit (other transcendental functions, another order of a few operations), so:

* float64: an absolute bound on the AO and the visibility (both in [0, ~1.5]);
* float32: a robust criterion — nearly every pixel within 1e-5 of the torch path, every pixel
  within a loose bound, and the kernel at least as close to the float64 result as the torch path
  (the kernel's float32 error is rounding, not a different formula).

Covered: real scene G-buffers (both lookups, tau 0 and > 0, the hard-edge falloff, thin-occluder
compensation, every quality preset and noise kind, noise_index != 0), two views with per-view
settings and projections, background / masked pixels, tiny and odd image sizes (against the noise
period), the dispatch itself, non-finite depth with ``validate=False``, ``_sincos``'s accuracy, and
the compiled no-grad forward (the opaque op runs the kernel).
"""
from __future__ import annotations

import importlib
import itertools

import numpy as np
import pytest
import torch

import ssao_torch as st
from ssao_torch.gtao import GTAOSettings

from helpers import planes_gbuffer, view_camera

numba = pytest.importorskip("numba")

GN = importlib.import_module("ssao_torch._gtao_numba")
G = importlib.import_module("ssao_torch.gtao")        # ssao_torch.gtao is the function (package export)
F32, F64 = torch.float32, torch.float64

# float64: measured max |kernel − torch path| over the cases below 2.5e-14 (AO and visibility, 32×24
# Sponza / Cornell box; bilinear with the hard edge and the presets the largest); bound with ~40× margin
ATOL_F64 = 1e-12
# float32 (same cases, visibility and AO): measured max |kernel − torch| 6.0e-5 (the AO after the power
# 2.2; visibility 3e-5), at most 3 of 768 pixels (0.39 %) above 1e-5 — the fast acos's sqrt(1 − |x|)
# near |x| = 1 turns a one-ulp difference of a horizon cosine into ~1e-4 of an angle. Bounds: <= 1 %
# of the pixels above 1e-5 (at least one pixel allowed), all within 5e-4. Against the float64 torch
# path (the float32 rounding error itself, up to ~2e-4 for either path on the masked 37×13 corner):
# the kernel's mean error at most 1.15× the float32 torch path's (scenes); bound 1.5× (+ 1e-7).
F32_NEAR, F32_FRAC, F32_MAX = 1e-5, 0.01, 5e-4
F32_MEAN_RATIO = 1.5


from test_gtao import scene_gbuffers  # noqa: E402,F401 - the same fixture (Sponza and the Cornell box at 32×24, float64)


@pytest.fixture
def calls(monkeypatch):
    """Counts the kernel's runs (``_gtao_numba.slice_sums``; looked up on each call by ``_gtao`` and the
    opaque op)."""
    seen = []
    orig = GN.slice_sums

    def counting(*a, **kw):
        seen.append(a[0].shape[0])
        return orig(*a, **kw)

    monkeypatch.setattr(GN, "slice_sums", counting)
    return seen


def corner_gbuffer(H, W, dtype=F64, jitter=0.02):
    """An inner vertical corner (two walls meeting at x = 0, z = −3) and a floor, background above."""
    planes = [((1.0, 0.0, 1.0), (0.0, 0.0, -3.0)), ((-1.0, 0.0, 1.0), (0.0, 0.0, -3.0)),
              ((0.0, 1.0, 0.0), (0.0, -0.8, 0.0))]
    return planes_gbuffer(view_camera(H, W, 60.0), planes, jitter=jitter, dtype=dtype)


def _run(monkeypatch, calls, numba_on: bool, *args, **kw):
    """``(ao, visibility)`` of a no-grad ``gtao`` call with the kernel on or off; checks the kernel
    ran exactly when on (so a comparison really compares the two paths)."""
    monkeypatch.setenv("SSAO_TORCH_NUMBA", "1" if numba_on else "0")
    n0 = len(calls)
    with torch.no_grad():
        out = st.gtao(*args, return_visibility=True, **kw)
    assert len(calls) - n0 == (1 if numba_on else 0)
    return out


def _both(monkeypatch, calls, *args, **kw):
    return _run(monkeypatch, calls, True, *args, **kw), _run(monkeypatch, calls, False, *args, **kw)


def _assert_f64(kernel, torch_path):
    for a, b in zip(kernel, torch_path):
        assert a.dtype == F64 and a.shape == b.shape
        torch.testing.assert_close(a, b, rtol=0, atol=ATOL_F64)


def _assert_f32(kernel, torch_path, ref64=None):
    """The float32 criterion (see ``F32_*``); ``ref64``: the float64 torch path's (ao, visibility)."""
    for i, (a, b) in enumerate(zip(kernel, torch_path)):
        assert a.dtype == F32 and a.shape == b.shape
        d = (a.double() - b.double()).abs()
        assert bool(torch.isfinite(a).all())
        n_far = int((d > F32_NEAR).sum())                # (one pixel always allowed: tiny images)
        assert n_far <= max(1.0, F32_FRAC * d.numel()), f"output {i}: {n_far} of {d.numel()} pixels beyond {F32_NEAR}"
        assert float(d.max()) <= F32_MAX, f"output {i}: max |diff| {float(d.max()):.3g}"
        if ref64 is not None:
            ek = (a.double() - ref64[i]).abs()
            et = (b.double() - ref64[i]).abs()
            assert float(ek.mean()) <= F32_MEAN_RATIO * float(et.mean()) + 1e-7, \
                f"output {i}: mean error {float(ek.mean()):.3g} vs the torch path's {float(et.mean()):.3g}"


def _check_scene(gb, ao, vis):
    """Background AO 1; something occluded (the case is not trivial)."""
    assert bool((ao[~gb.mask] == 1).all()) and bool((vis[~gb.mask] == 1).all())
    assert float(ao[gb.mask].min()) < 0.9


# ----------------------------------------------------------------------------------------------
# kernel vs torch path on real G-buffers
# ----------------------------------------------------------------------------------------------

@pytest.mark.parametrize("lookup,tau,falloff", list(itertools.product(["nearest", "bilinear"], [0.0, 0.05],
                                                                      [0.615, 0.0])))
@pytest.mark.parametrize("scene", ["sponza", "cornell_box"])
def test_kernel_matches_torch_path_on_scenes(monkeypatch, calls, scene_gbuffers, scene, lookup, tau, falloff):
    """Both lookups, tau 0 (max) and > 0 (relaxed max), falloff_range > 0 and == 0 (hard edge),
    thin-occluder compensation 0 and 0.3, noise_index 0 and 11: float64 tight, float32 robust."""
    gb, d = scene_gbuffers[scene]
    for thin, idx in ((0.0, 0), (0.3, 11)):
        s = GTAOSettings.scaled(d, lookup=lookup, tau=tau, falloff_range=falloff, thin_occluder_compensation=thin,
                                noise_index=idx)
        k64, t64 = _both(monkeypatch, calls, gb, s)
        _assert_f64(k64, t64)
        _check_scene(gb, *k64)
        g32 = gb.to(dtype=F32)
        k32, t32 = _both(monkeypatch, calls, g32, s)
        _assert_f32(k32, t32, t64)


@pytest.mark.parametrize("quality", ["low", "medium", "high", "ultra"])
def test_presets_and_noises_match_torch_path(monkeypatch, calls, scene_gbuffers, quality):
    """Every quality preset × every noise kind (periods 64, 4, 1), with noise_index != 0."""
    for scene, noise in itertools.product(("sponza", "cornell_box"), ("hilbert", "tile4", "none")):
        gb, d = scene_gbuffers[scene]
        s = GTAOSettings.scaled(d, quality=quality, noise=noise, noise_index=5 if noise != "none" else 0,
                                lookup="bilinear" if quality in ("low", "ultra") else "nearest")
        k64, t64 = _both(monkeypatch, calls, gb, s)
        _assert_f64(k64, t64)
        _check_scene(gb, *k64)
        k32, t32 = _both(monkeypatch, calls, gb.to(dtype=F32), s)
        _assert_f32(k32, t32, t64)


def test_noise_index_changes_the_result(monkeypatch, calls, scene_gbuffers):
    """The kernel's slice/step tables follow noise_index (a kernel ignoring it would still match the
    torch path at index 0 only)."""
    gb, d = scene_gbuffers["sponza"]
    a = _run(monkeypatch, calls, True, gb, GTAOSettings.scaled(d, noise_index=0))[0]
    b = _run(monkeypatch, calls, True, gb, GTAOSettings.scaled(d, noise_index=9))[0]
    assert float((a - b).abs().max()) > 1e-3


# ----------------------------------------------------------------------------------------------
# views, sizes, background
# ----------------------------------------------------------------------------------------------

def test_two_views_per_view_settings_and_projections(monkeypatch, calls, scene_gbuffers):
    """B = 2 (Sponza and the Cornell box: their own projections) with every setting a (2,) tensor:
    each view of the batched kernel call equals the kernel on that view alone (its settings as Python
    numbers) and the batched torch path."""
    gs, _ = scene_gbuffers["sponza"]
    gc, d = scene_gbuffers["cornell_box"]
    both = st.GBuffer.cat([gs, gc])
    assert not torch.equal(both.camera.proj[0], both.camera.proj[1])     # per-view projections
    vals = {"radius": [0.8 * d, 1.3 * d], "radius_multiplier": [1.3, 1.2], "falloff_range": [0.5, 0.0],
            "sample_distribution_power": [1.7, 2.1], "thin_occluder_compensation": [0.2, 0.0],
            "final_value_power": [1.8, 2.2]}
    for dtype, lookup, tau in ((F64, "bilinear", 0.05), (F64, "nearest", 0.0), (F32, "bilinear", 0.0)):
        b = both.to(dtype=dtype)
        s = GTAOSettings(**{k: torch.tensor(v, dtype=dtype) for k, v in vals.items()}, lookup=lookup, tau=tau,
                         noise_index=3)
        n0 = len(calls)
        k, t = _both(monkeypatch, calls, b, s)
        assert calls[n0] == 2                                           # one kernel call for both views
        (_assert_f64 if dtype == F64 else _assert_f32)(k, t)
        for v in range(2):
            sv = s.replace(**{key: val[v] for key, val in vals.items()})
            alone = _run(monkeypatch, calls, True, b[v], sv)
            tol = ATOL_F64 if dtype == F64 else 1e-6
            for x, y in zip(alone, k):
                torch.testing.assert_close(x, y[v:v + 1], rtol=0, atol=tol)
        for v, g in enumerate((gs, gc)):
            assert float((k[0][v][g.mask[0]] - 1).abs().max()) > 0.05            # each view occludes


@pytest.mark.parametrize("H,W", [(1, 1), (1, 9), (9, 1), (37, 13), (13, 37), (67, 5)])
def test_small_and_odd_sizes(monkeypatch, calls, H, W):
    """1×1, one row, one column, odd sizes below the Hilbert noise period (64, not a multiple) and one
    above it (67 rows: the kernel's tables wrap at row 64), tile4 (period 4; 37 and 13 not multiples),
    both lookups (the bilinear reads past the right / bottom edge)."""
    gb = corner_gbuffer(H, W)
    assert bool(gb.mask.all())                                          # every pixel covered: mask some
    holes = gb.mask.clone()
    holes.view(-1)[1::4] = False                                        # (1×1: none)
    g32 = gb.to(dtype=F32)
    for noise, idx, lookup, tau in (("hilbert", 0, "bilinear", 0.0), ("hilbert", 17, "nearest", 0.05),
                                    ("tile4", 2, "bilinear", 0.05), ("none", 0, "nearest", 0.0)):
        s = GTAOSettings(radius=0.6, noise=noise, noise_index=idx, lookup=lookup, tau=tau)
        for mask in (gb.mask, holes):
            k, t = _both(monkeypatch, calls, gb.depth, s, gb.normal, gb.camera.proj, mask=mask)
            assert k[0].shape == (1, 1, H, W)
            _assert_f64(k, t)
            assert bool((k[0][~mask] == 1).all())
            k32, t32 = _both(monkeypatch, calls, g32.depth, s, g32.normal, g32.camera.proj, mask=mask)
            _assert_f32(k32, t32, t)
        if H * W > 100:
            assert float(k[0][holes].min()) < 0.95                      # something occludes


def test_background_and_masked_pixels(monkeypatch, calls, scene_gbuffers):
    """An explicit mask removing a block of covered pixels: those pixels are background (AO 1) and
    are far for the neighbours' samples, in both paths alike."""
    gb, d = scene_gbuffers["sponza"]
    mask = gb.mask.clone()
    mask[..., 6:14, 10:22] = False
    assert bool((gb.mask & ~mask).any())
    s = GTAOSettings.scaled(d, lookup="bilinear", tau=0.05)
    k, t = _both(monkeypatch, calls, gb.depth, s, gb.normal, gb.camera.proj, mask=mask)
    _assert_f64(k, t)
    assert bool((k[0][~mask] == 1).all()) and bool((k[1][~mask] == 1).all())
    full = _run(monkeypatch, calls, True, gb.depth, s, gb.normal, gb.camera.proj, mask=gb.mask)[0]
    assert float((full - k[0])[mask].abs().max()) > 1e-3                  # the mask reaches the neighbours
    # an all-background view: every pixel 1
    none = torch.zeros_like(gb.mask)
    k, t = _both(monkeypatch, calls, gb.depth, s, gb.normal, gb.camera.proj, mask=none)
    assert bool((k[0] == 1).all()) and torch.equal(k[0], t[0])


# ----------------------------------------------------------------------------------------------
# dispatch
# ----------------------------------------------------------------------------------------------

def test_dispatch(monkeypatch, calls):
    """The kernel runs for a graph-free eager CPU call (also under ``no_grad`` with tensors that
    require grad), never with a tensor requiring grad, a forward-mode tangent, or
    ``SSAO_TORCH_NUMBA=0``."""
    gb = corner_gbuffer(8, 10)
    monkeypatch.setenv("SSAO_TORCH_NUMBA", "1")
    s = GTAOSettings(radius=0.6)
    ref = st.gtao(gb, s)
    assert len(calls) == 1 and not ref.requires_grad
    r = torch.tensor(0.6, dtype=F64, requires_grad=True)
    out = st.gtao(gb, GTAOSettings(radius=r))                            # a setting requires grad
    assert len(calls) == 1 and out.requires_grad
    torch.testing.assert_close(out.detach(), ref, rtol=0, atol=ATOL_F64)
    dep = gb.depth.clone().requires_grad_(True)                          # the depth requires grad
    out = st.gtao(dep, s, gb.normal, gb.camera.proj, mask=gb.mask)
    assert len(calls) == 1 and out.requires_grad
    with torch.no_grad():                                                # no graph: the kernel
        out = st.gtao(dep, GTAOSettings(radius=r), gb.normal, gb.camera.proj, mask=gb.mask)
    assert len(calls) == 2 and not out.requires_grad
    import torch.autograd.forward_ad as fwAD
    with torch.no_grad(), fwAD.dual_level():                             # a tangent: the torch path
        dual = fwAD.make_dual(gb.depth, torch.ones_like(gb.depth))
        out = st.gtao(dual, s, gb.normal, gb.camera.proj, mask=gb.mask)
        assert fwAD.unpack_dual(out).tangent is not None
    assert len(calls) == 2
    monkeypatch.setenv("SSAO_TORCH_NUMBA", "0")
    off = st.gtao(gb, s)
    assert len(calls) == 2
    torch.testing.assert_close(off, ref, rtol=0, atol=ATOL_F64)
    monkeypatch.setenv("SSAO_TORCH_NUMBA", "1")                          # read on every call
    st.gtao(gb, s)
    assert len(calls) == 3
    st.gtao(gb.to(dtype=F32), s)
    assert len(calls) == 4


# ----------------------------------------------------------------------------------------------
# non-finite input, _sincos
# ----------------------------------------------------------------------------------------------

@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf")])
def test_non_finite_depth_without_checks(monkeypatch, calls, bad):
    """``validate=False`` with a non-finite covered position (as
    tests/test_gtao_backward.py::test_non_finite_depth_without_checks_does_not_crash, without a graph):
    the kernel completes (a NaN coordinate never indexes out of bounds), the shape is right, pixels
    far from the bad one are finite and, where the torch path completes, the kernel is finite wherever
    it is and agrees with it far from the bad pixel. (The torch path's nearest lookup raises
    ``IndexError`` at ``-inf``.)"""
    from test_ssao import wavy

    pos, nrm, P = wavy(H=12, W=14, dtype=F32)
    pos = pos.clone()
    pos[0, 2, 1, 12] = bad
    for lookup in ("bilinear", "nearest"):
        s = GTAOSettings(radius=0.05, lookup=lookup, tau=0.05)
        k = _run(monkeypatch, calls, True, pos, s, nrm, P, validate=False)
        assert k[0].shape == (1, 1, 12, 14) and k[1].shape == (1, 1, 12, 14)
        assert torch.isfinite(k[0][..., 7:, :4]).all() and torch.isfinite(k[1][..., 7:, :4]).all()
        try:
            t = _run(monkeypatch, calls, False, pos, s, nrm, P, validate=False)
        except IndexError:                              # the torch path's nearest lookup: a NaN texel index
            assert lookup == "nearest"
            continue
        for a, b in zip(k, t):
            assert bool(torch.isfinite(a)[torch.isfinite(b)].all())
            # values: far from the bad pixel only (near it, the module allows the kernel's values to differ;
            # measured: 6e-7 wherever both are finite)
            torch.testing.assert_close(a[..., 7:, :4], b[..., 7:, :4], rtol=0, atol=F32_MAX)


@numba.njit(cache=False)
def _sincos_many(x, s, c):  # pragma: no cover - compiled
    for i in range(x.size):
        s[i], c[i] = GN._sincos(x[i])


def test_sincos_accuracy():
    """``_sincos`` (the kernel's arithmetic sin / cos) on a dense float64 grid of [−10, 10] and the
    special points: measured max |error| against numpy's 1.11e-16 (half an ulp of 1) for both, also up
    to |x| = 1e5; bound 2.5e-16 absolute. On |x| <= π/4 (no reduction) within 2 ulps relative.
    NaN and ±inf give NaN."""
    x = np.concatenate([np.linspace(-10.0, 10.0, 400_001),
                        np.array([0.0, -0.0, 1e-300, 5e-324, np.pi / 4, np.pi / 2, np.pi, 1.5 * np.pi,
                                  2 * np.pi, -np.pi / 2, -np.pi, 3 * np.pi, 7.0, -9.42477796076938]),
                        np.linspace(-1e5, 1e5, 20_001)])
    s, c = np.empty_like(x), np.empty_like(x)
    _sincos_many(x, s, c)
    es, ec = np.abs(s - np.sin(x)), np.abs(c - np.cos(x))
    assert es.max() <= 2.5e-16 and ec.max() <= 2.5e-16, (es.max(), ec.max())
    small = np.abs(x) <= np.pi / 4
    xs = x[small]
    assert np.all(np.abs(s[small] - np.sin(xs)) <= 2 * np.spacing(np.abs(np.sin(xs))))
    assert np.all(np.abs(c[small] - np.cos(xs)) <= 2 * np.spacing(np.abs(np.cos(xs))))
    assert s[np.nonzero(x == 0.0)[0][0]] == 0.0 and c[np.nonzero(x == 0.0)[0][0]] == 1.0
    bad = np.array([np.nan, np.inf, -np.inf])
    sb, cb = np.empty(3), np.empty(3)
    _sincos_many(bad, sb, cb)
    assert np.isnan(sb).all() and np.isnan(cb).all()


# ----------------------------------------------------------------------------------------------
# torch.compile
# ----------------------------------------------------------------------------------------------

def test_compiled_no_grad_forward_runs_the_kernel(monkeypatch, calls, scene_gbuffers):
    """``torch.compile`` (fullgraph, ``validate=False``, no grad; dynamo's graph run as it is): one opaque
    op, which runs the kernel (outside dynamo's frames) and matches the eager kernel call; with
    ``SSAO_TORCH_NUMBA=0`` the op's torch loop runs instead, and matches too."""
    gb, d = scene_gbuffers["sponza"]
    gb = gb.to(dtype=F32)
    s = GTAOSettings(radius=torch.tensor([d]), falloff_range=torch.tensor([0.5]), lookup="bilinear", tau=0.05,
                     thin_occluder_compensation=0.2)
    graphs = []

    def backend(gm, example_inputs):
        graphs.append(gm)
        return gm.forward

    f = lambda dep: G.gtao(dep, s, gb.normal, gb.camera.proj, mask=gb.mask, validate=False)
    op = torch.ops.ssao_torch.gtao_slice_sums.default
    torch._dynamo.reset()
    try:
        monkeypatch.setenv("SSAO_TORCH_NUMBA", "1")
        cf = torch.compile(f, fullgraph=True, backend=backend)
        with torch.no_grad():
            out = cf(gb.depth)
            assert len(calls) == 1
            ref = f(gb.depth)
            assert len(calls) == 2
        assert len(graphs) == 1
        assert sum(n.target in (op, torch.ops.ssao_torch.gtao_slice_sums) for n in graphs[0].graph.nodes) == 1
        torch.testing.assert_close(out, ref, rtol=0, atol=1e-6)
        assert float((1 - ref[gb.mask]).abs().max()) > 0.05
        monkeypatch.setenv("SSAO_TORCH_NUMBA", "0")
        with torch.no_grad():
            off = cf(gb.depth)
        assert len(calls) == 2                                               # the op's torch loop
        _assert_f32((off,), (ref,))
    finally:
        torch._dynamo.reset()


@pytest.mark.parametrize("dtype", [F32, F64])
def test_scatter_equals_index_add(dtype):
    """The nearest texture gradient's fused scatter (:func:`ssao_torch._gtao_numba.scatter_texture`)
    equals ``index_add_`` of ``coef · g`` (the torch form of ``_gtao_chunk._vjp_from_jacobian``) on
    a row block given as a strided view, with repeated indices across views, and an infinite
    ``coef`` where ``g`` is 0 contributes 0 (not NaN)."""
    gen = torch.Generator().manual_seed(3)
    B, C, H, W, r0, r1 = 2, 6, 9, 7, 3, 8
    full = torch.randn(B, C, H, W, generator=gen, dtype=dtype)
    coef = full[:, :, r0:r1]                                            # non-contiguous, as the kernel's blocks
    look = torch.randint(0, B * H * W, (B, C, H, W), generator=gen, dtype=torch.int32)[:, :, r0:r1]
    g = torch.randn(B, H, W, generator=gen, dtype=dtype)
    g[1, r0 + 1, 2] = 0.0
    coef[1, 4, 1, 2] = float("inf")
    ref = torch.zeros(B, 1, H, W, dtype=dtype)
    gc = coef * g[:, None, r0:r1]
    gc = torch.where((g != 0)[:, None, r0:r1], gc, torch.zeros((), dtype=dtype))
    ref.view(-1).index_add_(0, look.reshape(-1).long(), gc.reshape(-1))
    out = torch.zeros(B, 1, H, W, dtype=dtype)
    assert GN.scatter_texture(out, coef, look, g, r0)
    assert bool(torch.isfinite(out).all())
    torch.testing.assert_close(out, ref, rtol=1e-6 if dtype == F32 else 1e-13, atol=1e-6 if dtype == F32 else 1e-13)
    assert not GN.scatter_texture(out, coef, look.long(), g, r0)          # int64 indices: the torch ops' job


def test_noise_cached_under_inference_mode_serves_a_gradient_call():
    """The cached noise table is a normal tensor even when its first use is under
    ``torch.inference_mode()`` (an inference tensor cannot be saved for a backward: the next call
    with gradients failed)."""
    G._noise.cache_clear()
    gb = planes_gbuffer(view_camera(7, 9, 60.0), [((0.0, 0.0, 1.0), (0.0, 0.0, -3.0))], jitter=0.05, dtype=F64)
    with torch.inference_mode():
        G.gtao(gb, GTAOSettings(radius=0.5))
    r = torch.tensor(0.5, dtype=F64, requires_grad=True)
    dep = gb.depth.clone().requires_grad_(True)
    ao = G.gtao(dep, GTAOSettings(radius=r), gb.normal, gb.camera.proj, mask=gb.mask)
    ao.sum().backward()
    assert r.grad is not None and bool(torch.isfinite(dep.grad).all())
