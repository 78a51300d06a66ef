"""The learned kernel and per-sample weights in the fitter (issue 12): the parametrisation, θ's
layout, the float64 gradcheck of the loss w.r.t. the kernel (and weight) parameters, Adam and LBFGS
on a synthetic target, and the params.json plain-data round trip.

Everything runs on an analytic G-buffer (the inside of a box, tests/helpers.planes_gbuffer) with a
synthetic target: no ray tracing, no reference cache, tiny images."""
from __future__ import annotations

import math

import pytest
import torch

from ssao_torch.fit.config import config_from_dict
from ssao_torch.fit.dataset import ViewSet
from ssao_torch.fit.model import fixed_settings, objective, render
from ssao_torch.fit.optimizers import fit
from ssao_torch.fit.params import (ParamSpace, as_value_tensors, check_kernel_values, decode_kernel, decode_weights,
                                   encode_kernel, encode_weights, param_block, values_from_block)
from ssao_torch.kernel import KERNEL_PATTERNS, KERNEL_SHAPES, make_kernel

from helpers import planes_gbuffer, view_camera

F64 = torch.float64
ROOM = [((0, 0, 1), (0, 0, -4)), ((0, 1, 0), (0, -1, 0)), ((0, -1, 0), (0, 1.2, 0)), ((1, 0, 0), (-1.5, 0, 0)),
        ((-1, 0, 0), (1.3, 0, 0))]
TAU = 0.05


def _estimator_has_weights() -> bool:
    """True once ssao() reads SSAOSettings.weights (helper H1's estimator change)."""
    from ssao_torch.settings import SSAOSettings
    from ssao_torch.ssao import ssao

    gb = _views(8, 10).gbuffer
    a = ssao(gb, SSAOSettings(samples=4, radius=1.0))
    b = ssao(gb, SSAOSettings(samples=4, radius=1.0, weights=torch.tensor([1.0, 0.0, 0.0, 0.0], dtype=F64)))
    return not torch.equal(a, b)


def _views(H=12, W=16, dtype=F64, target=None) -> ViewSet:
    gb = planes_gbuffer(view_camera(H, W), ROOM, jitter=0.05, dtype=dtype)
    ref = torch.ones(1, 1, H, W, dtype=dtype) if target is None else target
    return ViewSet(gb, ref, torch.zeros_like(ref), torch.tensor([1.0], dtype=dtype), ("room",), (0,))


def _cfg(params, *, S=6, optimizer="adam", steps=20, lr=0.05, lookup="bilinear", pattern="random", shape="hemisphere",
         init=None):
    return config_from_dict({
        "name": "k",
        "data": {"width": 16, "height": 12, "scenes": [{"scene": "cornell_box"}]},
        "ssao": {"samples": S, "blur": "none", "range_check": "smooth", "kernel_pattern": pattern, "kernel_shape": shape},
        "fit": {"optimizer": optimizer, "steps": steps, "lr": lr, "params": params, "lookup": lookup, "loss": "l2",
                "tau_schedule": "constant", "tau_start": TAU, "tau_end": TAU, "tau_stages": 1, "init": init or {}},
    })


# ---------------------------------------------------------------------------------- parametrisation
@pytest.mark.parametrize("pattern", KERNEL_PATTERNS)
@pytest.mark.parametrize("shape", KERNEL_SHAPES)
def test_kernel_encode_decode_round_trip(pattern, shape):
    k = make_kernel(32, 3, shape, pattern=pattern, dtype=F64)
    torch.testing.assert_close(decode_kernel(encode_kernel(k, shape), shape), k, rtol=0, atol=1e-9)


@pytest.mark.parametrize("shape", KERNEL_SHAPES)
def test_any_theta_decodes_inside_the_ball_and_hemisphere(shape):
    g = torch.Generator().manual_seed(0)
    th = 6.0 * torch.randn(500, 4, generator=g, dtype=F64)
    k = decode_kernel(th, shape)
    assert torch.isfinite(k).all() and (k.norm(dim=1) < 1).all()
    if shape == "hemisphere":
        assert (k[:, 2] > 0).all()
    else:
        assert (k[:, 2] < 0).any()
    # also at the clamp bounds of θ (±12): finite, in the ball
    k = decode_kernel(torch.tensor([[12.0, -12.0, -12.0, 12.0], [0.0, 0.0, 0.0, -12.0]], dtype=F64), shape)
    assert torch.isfinite(k).all() and (k.norm(dim=1) < 1).all()


def test_weights_encode_decode():
    w = torch.tensor([0.5, 1.0, 2.0, 0.25], dtype=F64)
    d = decode_weights(encode_weights(w))
    torch.testing.assert_close(d, w / w.mean())
    assert float(d.mean()) == pytest.approx(1.0)
    assert (decode_weights(torch.tensor([-30.0, 0.0, 30.0], dtype=F64)) >= 0).all()
    for bad, needle in ((torch.tensor([1.0, -1.0]), ">= 0"), (torch.zeros(3), "all zero"), (torch.ones(2, 2), "shape")):
        with pytest.raises(ValueError, match="weights: .*" + needle):
            encode_weights(bad)


def test_layout_values_and_settings():
    cfg = _cfg(["radius", "power", "kernel", "weights"], S=6)
    sp = ParamSpace.from_config(cfg)
    lay = sp.layout()
    assert sp.fitted == ("radius", "power", "kernel", "weights") and sp.samples == 6
    assert (lay["radius"], lay["power"], lay["kernel"], lay["weights"]) == (slice(0, 1), slice(1, 2), slice(2, 26),
                                                                           slice(26, 32))
    assert sp.size == 32
    th = sp.theta0(dtype=F64)
    v = sp.values(th)
    # the start is the configured kernel and equal weights
    torch.testing.assert_close(v["kernel"], cfg.ssao.settings.kernel_tensor(dtype=F64), rtol=0, atol=1e-9)
    torch.testing.assert_close(v["weights"], torch.ones(6, dtype=F64))
    assert float(v["bias"]) == pytest.approx(0.05)
    s = ParamSpace.settings(v, torch.tensor([2.0, 3.0], dtype=F64), fixed_settings(cfg, dtype=F64))
    assert s.kernel is v["kernel"] or torch.equal(s.kernel, v["kernel"])
    torch.testing.assert_close(s.weights, v["weights"])
    torch.testing.assert_close(s.radius, 2.0 * torch.tensor([2.0, 3.0], dtype=F64) / 2.0)
    with pytest.raises(ValueError, match=r"theta: expected shape \(32,\)"):
        sp.values(torch.zeros(4, dtype=F64))
    # plain data: floats and nested lists
    f = sp.values_float(th)
    assert isinstance(f["radius"], float) and len(f["kernel"]) == 6 and len(f["kernel"][0]) == 3
    assert len(f["weights"]) == 6
    # the scalar-only space is unchanged
    sp3 = ParamSpace.from_config(_cfg(["radius", "bias", "power"]))
    assert sp3.size == 3 and "kernel" not in sp3.values(sp3.theta0(dtype=F64))


def test_kernel_start_follows_the_pattern_and_the_sphere_shape():
    sp = ParamSpace.from_config(_cfg(["kernel"], S=8, pattern="hammersley", shape="sphere"))
    k = sp.values(sp.theta0(dtype=F64))["kernel"]
    torch.testing.assert_close(k, make_kernel(8, 0, "sphere", pattern="hammersley", dtype=F64), rtol=0, atol=1e-9)
    assert (k[:, 2] < 0).any()


# ---------------------------------------------------------------------------------- gradients
@pytest.mark.parametrize("lookup", ["bilinear", "nearest"])
def test_gradcheck_loss_wrt_kernel_parameters(lookup):
    """float64 gradcheck of the fit loss w.r.t. the kernel block of θ (through the sample
    positions, the projected lookup and the relaxed depth test / range check)."""
    cfg = _cfg(["radius", "bias", "power", "kernel"], S=4, lookup=lookup, init={"radius": 0.6, "bias": 0.02})
    sp = ParamSpace.from_config(cfg)
    g = torch.Generator().manual_seed(1)
    target = torch.rand(1, 1, 12, 16, generator=g, dtype=F64)
    views = _views(target=target)
    fixed = fixed_settings(cfg, dtype=F64)
    th0 = sp.theta0(dtype=F64)
    ks = sp.layout()["kernel"]
    head, tail = th0[:ks.start], th0[ks.stop:]

    def f(tk):
        return objective(torch.cat((head, tk, tail)), sp, views, cfg, tau=TAU, lookup=lookup, fixed=fixed)

    tk = th0[ks].clone().requires_grad_()
    (grad,) = torch.autograd.grad(f(tk), tk)
    assert torch.isfinite(grad).all() and (grad != 0).sum() >= grad.numel() // 2
    assert torch.autograd.gradcheck(f, (tk,), eps=1e-6, atol=1e-6, rtol=1e-4)


def test_gradcheck_loss_wrt_weight_parameters():
    if not _estimator_has_weights():
        pytest.skip("the estimator does not read SSAOSettings.weights yet (helper H1's change)")
    cfg = _cfg(["radius", "weights"], S=5)
    sp = ParamSpace.from_config(cfg)
    target = torch.rand(1, 1, 12, 16, generator=torch.Generator().manual_seed(2), dtype=F64)
    views, fixed = _views(target=target), fixed_settings(cfg, dtype=F64)
    th0 = sp.theta0(dtype=F64)
    ws = sp.layout()["weights"]

    def f(tw):
        return objective(torch.cat((th0[:ws.start], tw)), sp, views, cfg, tau=TAU, fixed=fixed)

    tw = (th0[ws] + 0.3 * torch.randn(5, generator=torch.Generator().manual_seed(3), dtype=F64)).requires_grad_()
    assert torch.autograd.gradcheck(f, (tw,), eps=1e-6, atol=1e-7, rtol=1e-4)


# ---------------------------------------------------------------------------------- optimisers
def _synthetic(cfg, true_kernel):
    """Target = SSAO with the true kernel (same constants, tau = TAU, bilinear)."""
    views = _views()
    vals = as_value_tensors({"radius": 1.0, "bias": 0.05, "power": 1.0, "strength": 1.0, "kernel": true_kernel},
                            dtype=F64)
    tgt = render(vals, views, cfg, tau=TAU, lookup="bilinear").detach()
    return _views(target=tgt)


@pytest.mark.numerics
@pytest.mark.parametrize("optimizer,steps,lr", [("adam", 40, 0.05), ("lbfgs", 15, 1.0)])
def test_adam_and_lbfgs_fit_the_kernel(optimizer, steps, lr):
    cfg = _cfg(["kernel"], S=6, optimizer=optimizer, steps=steps, lr=lr)
    start = cfg.ssao.settings.kernel_tensor(dtype=F64)
    true = make_kernel(6, 0, pattern="fibonacci_cosine", dtype=F64)
    views = _synthetic(cfg, true)
    sp = ParamSpace.from_config(cfg)
    l0 = float(objective(sp.theta0(dtype=F64), sp, views, cfg, tau=TAU))
    out = fit(cfg, views, progress=False)
    th = torch.tensor(out.theta, dtype=F64)
    l1 = float(objective(th, sp, views, cfg, tau=TAU))
    assert l0 > 0 and l1 < 0.5 * l0, (l0, l1)
    k = torch.tensor(out.values["kernel"], dtype=F64)
    assert k.shape == (6, 3) and (k.norm(dim=1) < 1).all() and (k[:, 2] > 0).all()
    assert not torch.allclose(k, start)


# ---------------------------------------------------------------------------------- plain data
def test_param_block_round_trip():
    cfg = _cfg(["radius", "kernel", "weights"], S=4)
    sp = ParamSpace.from_config(cfg)
    th = sp.theta0(dtype=F64) + 0.1
    vals = sp.values_float(th)
    block = param_block(vals, sp)
    assert block["fitted_parameters"] == ["radius", "kernel", "weights"]
    import json

    back = values_from_block(json.loads(json.dumps(block)))
    assert back["radius"] == vals["radius"] and back["strength"] == 1.0
    torch.testing.assert_close(back["kernel"], torch.tensor(vals["kernel"], dtype=F64), rtol=0, atol=0)
    torch.testing.assert_close(back["weights"], torch.tensor(vals["weights"], dtype=F64), rtol=0, atol=0)
    # the scalar-only block is today's
    b3 = param_block({"radius": 1.0, "bias": 0.05, "power": 2.0, "strength": 1.0})
    assert b3 == {"radius_over_d": 1.0, "bias_over_d": 0.05, "power": 2.0, "strength": 1.0}
    assert "kernel" not in values_from_block(b3)


@pytest.mark.parametrize("key,value,needle", [
    ("kernel", [[0.0, 0.0, 0.5]] * 3 + [[0.0, 0.0]], r"fitted\.kernel: expected"),
    ("kernel", [[0.0, 0.0, 0.5]] * 3 + [[0.9, 0.9, 0.1]], r"fitted\.kernel: expected offsets inside the unit ball"),
    ("kernel", [[0.0, 0.0, 0.5]] * 3 + [[0.1, 0.1, -0.2]], r"fitted\.kernel: expected a hemisphere kernel"),
    ("kernel", [[0.0, 0.0, math.nan]] * 4, r"fitted\.kernel: expected finite"),
    ("kernel", "abc", r"fitted\.kernel: expected an \(S, 3\) array"),
    ("weights", [1.0, 1.0, -1.0, 1.0], r"fitted\.weights: expected weights >= 0"),
    ("weights", [0.0, 0.0, 0.0, 0.0], r"fitted\.weights: expected at least one weight > 0"),
    ("weights", [1.0, 1.0, 1.0], r"fitted\.weights: expected one weight per sample"),
])
def test_values_from_block_refusals_name_the_key(key, value, needle):
    block = {"radius_over_d": 1.0, "bias_over_d": 0.05, "power": 1.0, "strength": 1.0,
             "kernel": [[0.0, 0.0, 0.5]] * 4}
    block[key] = value
    with pytest.raises(ValueError, match=needle):
        values_from_block(block)


def test_check_kernel_values_sphere_allows_negative_z():
    k = make_kernel(8, 0, "sphere", dtype=F64)
    check_kernel_values(k, shape="sphere")
    with pytest.raises(ValueError, match="hemisphere"):
        check_kernel_values(k, shape="hemisphere")
