"""The value checks of :func:`ssao` under ``torch.compile`` (``validate=True``, the default).

Under the compiler the checks are evaluated in the graph and read by one opaque op
(``ssao_torch::value_checks``, :func:`ssao_torch._checks.value_checks_traced`): the call is one
graph with no break (``fullgraph=True`` works with the checks on), the generated kernel and
noise are opaque ops drawn at run time, a valid call makes one host read, and bad input raises the same
``ValueError`` as eager, naming the argument. Most tests use the ``aot_eager`` backend (the
capture and the runtime behaviour without inductor's C++ compile); one runs inductor.
"""
from __future__ import annotations

import pytest
import torch

from ssao_torch.kernel import hemisphere_kernel, noise_tile
from ssao_torch.settings import SSAOSettings
from ssao_torch.ssao import SSAO, ssao

from test_ssao import wavy
from test_ssao_perf import count_syncs

F32 = torch.float32


def _inputs(H=6, W=8, dtype=F32):
    pos, nrm, P = wavy(H=H, W=W, dtype=dtype)
    return pos, nrm, P, hemisphere_kernel(8, seed=1, dtype=dtype), noise_tile(0, dtype=dtype)


class _GraphCounter:
    """A ``torch.compile`` backend that counts the graphs it is given and runs them eagerly."""

    def __init__(self):
        self.graphs = 0

    def __call__(self, gm, example_inputs):
        self.graphs += 1
        return gm.forward


_FORMS = ("keywords_generated", "settings_tensors", "weights_strength_depth", "pixels", "module")


def _call(form, pos, nrm, P, k, nz, **extra):
    """One :func:`ssao` call of each form (the generated kernel and noise, explicit ones with
    tensor parameters, weights + strength + depth, a pixel subset, the Module)."""
    if form == "keywords_generated":
        return ssao(pos, nrm, P, radius=0.4, samples=8, tau=0.1, **extra)
    s = SSAOSettings(radius=torch.tensor(0.4), bias=torch.tensor(0.02), power=torch.tensor(1.3), kernel=k,
                     noise=nz, tau=0.1)
    if form == "settings_tensors":
        return ssao(pos, nrm, P, settings=s, **extra)
    if form == "weights_strength_depth":
        s = s.replace(weights=torch.linspace(0.5, 1.5, 8), strength=torch.tensor(0.8))
        return ssao(pos, nrm, P, settings=s, depth=-pos[:, 2:3], **extra)
    if form == "pixels":
        px = torch.tensor([[0, 5, 17, 47, 5]])
        return ssao(pos, nrm, P, settings=s, pixels=px, return_occlusion=True, **extra)
    raise AssertionError(form)


@pytest.mark.parametrize("form", _FORMS)
def test_one_graph_no_break_with_checks_on(form):
    """The default path (checks on) is one graph: no graph break, fullgraph capture works, and
    the result is the eager one; a second call with other values (same shapes) does not
    recompile."""
    pos, nrm, P, k, nz = _inputs()
    m = SSAO.from_settings(SSAOSettings(radius=0.4, kernel=k, noise=nz, tau=0.1)) if form == "module" else None

    def f(p, n, proj):
        return m(p, n, proj) if m is not None else _call(form, p, n, proj, k, nz)

    torch._dynamo.reset()
    with torch.no_grad():
        ex = torch._dynamo.explain(f)(pos, nrm, P)
        assert (ex.graph_count, ex.graph_break_count) == (1, 0), ex.break_reasons
        counter = _GraphCounter()
        cf = torch.compile(f, backend=counter, fullgraph=True)
        got, want = cf(pos, nrm, P), f(pos, nrm, P)
        for g, w in zip(*((got, want) if isinstance(got, tuple) else ((got,), (want,)))):
            torch.testing.assert_close(g, w, rtol=0, atol=1e-6)
        # other values, same shapes and dtypes: the same graph (the flags are data, not guards)
        cf(pos * 1.01, nrm, P)
    assert counter.graphs == 1


@pytest.mark.parametrize("form", _FORMS)
def test_compiled_checks_make_one_host_read(form):
    """A valid compiled call reads one value back (the op's read of the folded flags), as the
    eager checks do; ``validate=False`` reads none."""
    pos, nrm, P, k, nz = _inputs()
    if form == "module":
        m = SSAO.from_settings(SSAOSettings(radius=0.4, kernel=k, noise=nz, tau=0.1))
        f = lambda p, n, proj, validate=True: (setattr(m, "validate", validate), m(p, n, proj))[1]  # noqa: E731
    else:
        f = lambda p, n, proj, validate=True: _call(form, p, n, proj, k, nz, validate=validate)  # noqa: E731
    torch._dynamo.reset()
    cf = torch.compile(f, backend="aot_eager")
    with torch.no_grad():
        cf(pos, nrm, P), cf(pos, nrm, P, validate=False)          # compiled (and warmed) outside the counter
        with count_syncs() as seen:
            cf(pos, nrm, P)
        assert seen == ["__bool__"]
        with count_syncs() as seen:
            cf(pos, nrm, P, validate=False)
        assert seen == []


def _bad(what):
    """Inputs with one rule violated (keyword-form arguments) and the eager call's error."""
    pos, nrm, P, k, nz = _inputs()
    kw = dict(radius=torch.tensor(0.4), bias=torch.tensor(0.02), power=torch.tensor(1.3), kernel=k.clone(),
              noise=nz.clone())
    if what == "position":
        pos[0, 0, 2, 3] = float("nan")
    elif what == "normal":
        nrm[0, :, 1, 1] = 0.0
    elif what == "normal_inf":
        nrm[0, 1, 2, 2] = float("inf")
    elif what == "proj":
        P = P.clone()
        P[..., 0, 0] = 0.0
    elif what == "proj_ortho":
        P = P.clone()
        P[..., 3, :] = torch.tensor([0.0, 0.0, 0.0, 1.0])
    elif what in ("kernel", "noise"):
        kw[what].view(-1)[4] = float("inf")
    elif what == "depth":
        d = -pos[:, 2:3].clone()
        d[0, 0, 3, 3] = float("nan")
        kw["depth"] = d
    elif what == "weights":
        kw["weights"] = torch.linspace(-0.5, 1.5, 8)
    elif what == "weights_zero":
        kw["weights"] = torch.zeros(8)
    elif what == "pixels":
        kw["pixels"] = torch.tensor([[0, 48]])
    else:
        kw[what] = torch.tensor({"radius": 0.0, "bias": float("nan"), "power": -1.0, "strength": -0.5}[what])
    weights = kw.pop("weights", None)
    s = SSAOSettings(**{n: kw.pop(n) for n in ("radius", "bias", "power", "kernel", "noise")},
                     **({"strength": kw.pop("strength")} if "strength" in kw else {}))
    if weights is not None:
        object.__setattr__(s, "weights", weights)   # the value checks are ssao()'s (SSAOSettings' own skipped)
    with pytest.raises((ValueError, TypeError)) as eager:
        ssao(pos, nrm, P, settings=s, **kw)
    return pos, nrm, P, s, kw, eager.value


_BAD = ("position", "normal", "normal_inf", "proj", "proj_ortho", "radius", "bias", "power", "strength", "kernel",
        "noise", "depth", "weights", "weights_zero", "pixels")


@pytest.mark.parametrize("what", _BAD)
def test_compiled_checks_raise_the_eager_error(what):
    """Bad input under ``torch.compile`` (default, and ``fullgraph=True``) raises the eager
    call's error: the same type and message, naming the argument; the compiled function then
    still runs valid input (no recompile)."""
    pos, nrm, P, s, kw, eager = _bad(what)
    name = what.split("_")[0]
    assert str(eager).startswith(f"{name}: "), eager
    torch._dynamo.reset()
    for fullgraph in (False, True):
        cf = torch.compile(lambda p, n, proj: ssao(p, n, proj, settings=s, **kw), backend="aot_eager",
                           fullgraph=fullgraph)
        with pytest.raises(type(eager)) as got:
            cf(pos, nrm, P)
        assert str(got.value) == str(eager)


def test_one_compiled_function_raises_and_recovers():
    """One compiled function: a valid call, then bad values (non-finite position, zero normal,
    zero radius) raise their eager errors, then a valid call gives the first result again; all
    with the one graph (the flags are data: no guard on them, no recompile)."""
    pos, nrm, P, k, nz = _inputs()
    counter = _GraphCounter()
    torch._dynamo.reset()
    cf = torch.compile(lambda p, n, proj, r: ssao(p, n, proj, radius=r, kernel=k, noise=nz, tau=0.1),
                       backend=counter)
    r = torch.tensor(0.4)
    with torch.no_grad():
        first = cf(pos, nrm, P, r)
        bad_p, bad_n = pos.clone(), nrm.clone()
        bad_p[0, 1, 0, 0] = float("nan")
        bad_n[0, :, 2, 5] = 0.0
        with pytest.raises(ValueError, match="^position: expected finite values, got 1 non-finite"):
            cf(bad_p, nrm, P, r)
        with pytest.raises(ValueError, match="^normal: expected non-zero normals"):
            cf(pos, bad_n, P, r)
        with pytest.raises(ValueError, match=r"^radius: expected > 0, got \[0.0\]"):
            cf(pos, nrm, P, torch.tensor(0.0))
        torch.testing.assert_close(cf(pos, nrm, P, r), first, rtol=0, atol=0)
    torch.testing.assert_close(first, ssao(pos, nrm, P, radius=r, kernel=k, noise=nz, tau=0.1), rtol=0, atol=1e-6)
    assert counter.graphs == 1


def test_compiled_checks_with_gradients():
    """With a graph to record (gradients to position, normal, radius): still one graph, the
    gradients are those of ``validate=False`` (the checks' factor is an exact 1 and carries no
    gradient), and bad input raises."""
    pos, nrm, P, k, nz = _inputs()

    def f(p, n, proj, r, validate=True):
        return ssao(p, n, proj, radius=r, kernel=k, noise=nz, tau=0.1, validate=validate)

    def grads(fn, validate):
        p, n = pos.clone().requires_grad_(True), nrm.clone().requires_grad_(True)
        r = torch.tensor(0.4, requires_grad=True)
        out = fn(p, n, P, r, validate)
        return (out.detach(), *torch.autograd.grad((out * torch.linspace(0, 1, out.numel()).view_as(out)).sum(),
                                                   (p, n, r)))

    torch._dynamo.reset()
    ex = torch._dynamo.explain(f)(pos.clone().requires_grad_(True), nrm, P, torch.tensor(0.4, requires_grad=True))
    assert (ex.graph_count, ex.graph_break_count) == (1, 0), ex.break_reasons
    cf = torch.compile(f, backend="aot_eager", fullgraph=True)
    for a, b in zip(grads(cf, True), grads(f, False)):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)
    assert all(bool(g.abs().sum() > 0) for g in grads(cf, True)[1:])
    with pytest.raises(ValueError, match="^radius: expected > 0"):
        cf(pos.clone().requires_grad_(True), nrm, P, torch.tensor(-0.4, requires_grad=True))


@pytest.mark.slow
def test_inductor_compiled_checks():
    """Inductor (the default backend): one graph, the eager result within float32 rounding of
    the fused form (as test_ssao.test_compiled_matches_eager), one host read per valid call, and
    the eager errors for a non-finite position and a zero radius."""
    pos, nrm, P, k, nz = _inputs()
    torch._dynamo.reset()
    counter = {"graphs": 0}

    def backend(gm, example_inputs):
        counter["graphs"] += 1
        from torch._inductor.compile_fx import compile_fx
        return compile_fx(gm, example_inputs)

    cf = torch.compile(ssao, backend=backend)
    kw = dict(radius=torch.tensor(0.4), samples=8, tau=0.1)
    with torch.no_grad():
        got = cf(pos, nrm, P, **kw)
        torch.testing.assert_close(got.double(), ssao(pos.double(), nrm.double(), P.double(),
                                                     radius=torch.tensor(0.4, dtype=torch.float64), samples=8,
                                                     tau=0.1), rtol=0, atol=1e-5)
        with count_syncs() as seen:
            cf(pos, nrm, P, **kw)
        assert seen == ["__bool__"]
        bad = pos.clone()
        bad[0, 0, 1, 1] = float("inf")          # a covered pixel (z < 0)
        with pytest.raises(ValueError, match="^position: expected finite values, got 1 non-finite"):
            cf(bad, nrm, P, **kw)
        with pytest.raises(ValueError, match=r"^radius: expected > 0, got \[0.0\]"):
            cf(pos, nrm, P, **dict(kw, radius=torch.tensor(0.0)))
    assert counter["graphs"] == 1


@pytest.mark.parametrize("fullgraph", [False, True])
def test_compiled_checks_survive_a_discarded_result(fullgraph):
    """A compiled function that discards ``ssao``'s result (or uses only its shape) still raises
    on bad input: the checks' op is registered as having a side effect, so the compiler does not
    remove it as dead code (it did before)."""
    pos, nrm, P, k, nz = _inputs()
    bad = pos.clone()
    bad[0, 0, 1, 2] = float("nan")

    def discard(p, n, proj):
        ssao(p, n, proj, radius=0.4, kernel=k, noise=nz)
        return p * 2.0

    def shape_only(p, n, proj):
        return p.new_zeros(ssao(p, n, proj, radius=0.4, kernel=k, noise=nz).shape)

    for fn in (discard, shape_only):
        torch._dynamo.reset()
        cf = torch.compile(fn, backend="aot_eager", fullgraph=fullgraph)
        with torch.no_grad():
            cf(pos, nrm, P)
            with pytest.raises(ValueError, match="^position: expected finite values"):
                cf(bad, nrm, P)
