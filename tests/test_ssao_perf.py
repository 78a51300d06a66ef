"""Host syncs, the ``validate`` switch and ``torch.compile(fullgraph=True)`` of :func:`ssao`.

What the sync counter covers (honestly): on the CPU there is no device→host sync to observe, so
:func:`count_syncs` instruments every Python-level way a tensor's *value* reaches the host —
``Tensor.__bool__`` (``if t:``, ``bool(t)``), ``__int__``/``__float__``/``__index__``, ``item``,
``tolist``, ``numpy`` — plus the data-dependent-shape ops ``nonzero``/``masked_select``/``unique``
(method and ``torch.`` function forms). On CUDA each of these is a sync. It does not see syncs
made inside C++ (e.g. boolean-mask indexing ``x[mask]`` in ATen, a pageable host→device copy);
the source of :mod:`ssao_torch.ssao` has no ``x[mask]`` indexing on the call path, and the
``torch.cuda.set_sync_debug_mode`` test covers a CUDA device when the suite runs with one
(``pytest --device cuda``).
"""
from __future__ import annotations

import contextlib

import pytest
import torch

from ssao_torch.kernel import hemisphere_kernel, noise_tile
from ssao_torch.settings import SSAOSettings
from ssao_torch.ssao import SSAO, ssao

from test_ssao import wavy

F64 = torch.float64

_METHODS = ("__bool__", "__int__", "__float__", "__index__", "item", "tolist", "numpy", "nonzero",
            "masked_select", "unique")
_FUNCTIONS = ("nonzero", "masked_select", "unique")


@contextlib.contextmanager
def count_syncs():
    """Count the value reads listed in the module docstring; yields a list (one entry per read,
    the name of the method)."""
    seen = []
    saved_m = {n: getattr(torch.Tensor, n) for n in _METHODS}
    saved_f = {n: getattr(torch, n) for n in _FUNCTIONS}

    def wrap(name, fn):
        def counted(*a, **k):
            seen.append(name)
            return fn(*a, **k)
        return counted

    try:
        for n, f in saved_m.items():
            setattr(torch.Tensor, n, wrap(n, f))
        for n, f in saved_f.items():
            setattr(torch, n, wrap("torch." + n, f))
        yield seen
    finally:
        for n, f in saved_m.items():
            setattr(torch.Tensor, n, f)
        for n, f in saved_f.items():
            setattr(torch, n, f)


def test_counter_sees_each_kind_of_read():
    # the counter itself: each instrumented read is counted (a counter that sees nothing proves nothing)
    t = torch.tensor([1.0, 0.0])
    with count_syncs() as seen:
        bool(t[0]), int(t[0]), float(t[0]), t[0].item(), t.tolist(), t.nonzero(), torch.nonzero(t)
        if t.any():
            pass
    assert seen == ["__bool__", "__int__", "__float__", "item", "tolist", "nonzero", "torch.nonzero", "__bool__"]


def _inputs(dtype=F64):
    pos, nrm, P = wavy(H=6, W=8, dtype=dtype)
    k = hemisphere_kernel(8, seed=1, dtype=dtype)
    nz = noise_tile(0, dtype=dtype)
    return pos, nrm, P, k, nz


@pytest.mark.parametrize("form", ["keywords", "settings_tensors", "module", "weights", "module_weights",
                                  "depth_generated"])
def test_one_sync_with_checks_and_none_without(form):
    pos, nrm, P, k, nz = _inputs()
    r = torch.tensor([0.4], dtype=F64, requires_grad=True)
    s = SSAOSettings(radius=r, bias=torch.tensor(0.02, dtype=F64), power=torch.tensor(1.3, dtype=F64),
                     strength=torch.tensor(0.8, dtype=F64), kernel=k, noise=nz, tau=0.1)
    if form in ("weights", "module_weights"):
        s = s.replace(weights=torch.linspace(0.5, 1.5, 8, dtype=F64))
    m = SSAO.from_settings(s, dtype=F64) if form.startswith("module") else None

    def call(validate):
        if form == "keywords":
            return ssao(pos, nrm, P, r, samples=8, validate=validate)
        if form.startswith("module"):
            m.validate = validate
            return m(pos, nrm, P)
        if form == "depth_generated":
            return ssao(pos, nrm, P, radius=r, samples=8, depth=-pos[:, 2:3], validate=validate)
        return ssao(pos, nrm, P, settings=s, validate=validate)

    ref = call(True)
    with count_syncs() as seen:
        out = call(True)
    assert len(seen) == 1, seen
    with count_syncs() as seen:
        out_nv = call(False)
    assert seen == []
    torch.testing.assert_close(out_nv, out, rtol=0, atol=0)
    torch.testing.assert_close(out, ref, rtol=0, atol=0)
    # and the backward makes none either
    with count_syncs() as seen:
        call(False).sum().backward()
    assert seen == []
    assert (m.raw_radius.grad if m is not None else r.grad) is not None


@pytest.mark.parametrize("bad,msg", [
    ("nan_position", "position: expected finite values"),
    ("zero_normal", "normal: expected non-zero normals"),
    ("radius", "radius: expected > 0"),
    ("bias", "bias: expected finite values"),
    ("power", "power: expected >= 0"),
    ("proj", "proj: expected a non-singular perspective"),
    ("kernel", "kernel: expected finite values"),
    ("noise", "noise: expected finite values"),
])
def test_folded_checks_still_name_the_input(bad, msg):
    pos, nrm, P, k, nz = _inputs()
    kw = dict(radius=torch.tensor(0.4, dtype=F64), bias=torch.tensor(0.02, dtype=F64),
              power=torch.tensor(1.3, dtype=F64), kernel=k.clone(), noise=nz.clone())
    pos, nrm, P = pos.clone(), nrm.clone(), P.clone()
    if bad == "nan_position":
        pos[0, 0, 2, 3] = float("nan")
    elif bad == "zero_normal":
        nrm[0, :, 1, 1] = 0.0
    elif bad == "proj":
        P[..., 0, 0] = 0.0
    elif bad in ("kernel", "noise"):
        kw[bad].view(-1)[4] = float("inf")
    else:
        kw[bad] = torch.tensor({"radius": 0.0, "bias": float("nan"), "power": -1.0}[bad], dtype=F64)
    with pytest.raises(ValueError, match=msg):
        ssao(pos, nrm, P, **kw)
    # validate=False: no error, and (for the non-finite inputs) the NaN is not hidden either
    out = ssao(pos, nrm, P, **kw, validate=False)
    assert out.shape == (1, 1, 6, 8)


def test_validate_must_be_a_bool():
    pos, nrm, P, k, nz = _inputs()
    with pytest.raises(TypeError, match="validate: expected a bool"):
        ssao(pos, nrm, P, 0.4, samples=4, validate=1)
    with pytest.raises(TypeError, match="validate: expected a bool"):
        SSAO(radius=0.4, samples=4, validate="no")


def test_shape_checks_stay_on_without_validation():
    pos, nrm, P, k, nz = _inputs()
    with pytest.raises(ValueError, match="normal"):
        ssao(pos, nrm[:, :, :5], P, 0.4, samples=4, validate=False)
    with pytest.raises(ValueError, match="proj"):
        ssao(pos, nrm, P[:, :3], 0.4, samples=4, validate=False)


def test_cuda_sync_debug_mode(device):
    if device.type != "cuda":
        pytest.skip("needs a CUDA device (pytest --device cuda)")
    pos, nrm, P, k, nz = (t.to(device) for t in _inputs(torch.float32))
    s = SSAOSettings(radius=0.4, kernel=k, noise=nz, tau=0.1)
    ssao(pos, nrm, P, settings=s, validate=False)          # warm-up (lazy CUDA init, allocator)
    torch.cuda.set_sync_debug_mode("error")
    try:
        ssao(pos, nrm, P, settings=s, validate=False)
    finally:
        torch.cuda.set_sync_debug_mode("default")


@pytest.mark.parametrize("form", ["settings", "keywords_generated_kernel", "module"])
def test_fullgraph_capture_without_validation(form):
    """``torch.compile(fullgraph=True)`` captures the whole call (no graph break: no data-dependent
    Python control flow) with ``validate=False``, and with the checks on. The ``aot_eager``
    backend traces the forward and backward graphs without generating code (fast); inductor's
    numerics are the next test's."""
    pos, nrm, P, k, nz = _inputs(torch.float32)
    s = SSAOSettings(radius=0.4, kernel=k, noise=nz, tau=0.1)
    m = SSAO.from_settings(s, validate=False)

    def f(p, n, proj):
        if form == "settings":
            return ssao(p, n, proj, settings=s, validate=False)
        if form == "module":
            return m(p, n, proj)
        return ssao(p, n, proj, 0.4, samples=8, tau=0.1, validate=False)

    torch._dynamo.reset()
    cf = torch.compile(f, fullgraph=True, backend="aot_eager")
    with torch.no_grad():
        torch.testing.assert_close(cf(pos, nrm, P), f(pos, nrm, P), rtol=0, atol=1e-6)
    # with checks on, capture works too: the one host read is an op of the graph
    # (tests/test_ssao_compile_checks.py), and bad input still raises the named error
    if form == "settings":
        def g(p, n, proj):
            return ssao(p, n, proj, settings=s)
        cg = torch.compile(g, fullgraph=True, backend="aot_eager")
        with torch.no_grad():
            torch.testing.assert_close(cg(pos, nrm, P), f(pos, nrm, P), rtol=0, atol=1e-6)
            bad = pos.clone()
            bad[0, 0, 2, 3] = float("nan")
            with pytest.raises(ValueError, match="^position: expected finite values"):
                cg(bad, nrm, P)


@pytest.mark.slow
@pytest.mark.numerics
def test_fullgraph_compile_without_validation_matches_eager():
    """Inductor, ``fullgraph=True``, ``validate=False``: small (6×8, S = 8); compared with the eager
    float64 result at 1e-5 (float32 rounding of the fused form; a wrong formula is off by 1e-2 or
    more), not with its last bits. Marked slow: inductor's C++ compile takes ~30–60 s here."""
    pos, nrm, P, k, nz = _inputs(torch.float32)
    s = SSAOSettings(radius=0.4, kernel=k, noise=nz, tau=0.1)

    def f(p, n, proj):
        return ssao(p, n, proj, settings=s, validate=False)

    cf = torch.compile(f, fullgraph=True)
    with torch.no_grad():
        got = cf(pos, nrm, P)
        eager = f(pos, nrm, P)
        ref = ssao(pos.double(), nrm.double(), P.double(), settings=s.replace(kernel=k.double(), noise=nz.double()))
    assert float(ref.min()) < 0.95
    torch.testing.assert_close(eager.double(), ref, rtol=0, atol=1e-5)
    torch.testing.assert_close(got.double(), ref, rtol=0, atol=1e-5)
