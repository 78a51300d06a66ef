"""Tests of :class:`ssao_torch.settings.SSAOSettings` and of the two call forms of :func:`ssao`."""
from __future__ import annotations

import dataclasses
import json
import math

import pytest
import torch

from ssao_torch.kernel import MAX_SAMPLES, hemisphere_kernel, make_kernel, noise_tile
from ssao_torch.settings import LOOKUPS, RANGE_CHECKS, SETTINGS_FORMAT, SSAOSettings
from ssao_torch.ssao import SSAO, ssao, ssao_loop

from helpers import DTYPES, planes_gbuffer, view_camera

F64 = torch.float64

ROOM = [((0, 0, 1), (0, 0, -4)), ((0, 1, 0), (0, -1, 0)), ((0, -1, 0), (0, 1.2, 0)), ((1, 0, 0), (-1.5, 0, 0)),
        ((-1, 0, 0), (1.3, 0, 0))]


def room_gbuffer(H=10, W=12, dtype=F64, device=None, views=1):
    """The inside of a box (with a little normal jitter, so nothing ties), ``views`` copies."""
    gb = planes_gbuffer(view_camera(H, W), ROOM, jitter=0.05, dtype=dtype, device=device)
    if views > 1:
        from ssao_torch.gbuffer import GBuffer

        gb = GBuffer.cat([gb] * views)
    return gb


# ----------------------------------------------------------------------------------------------
# fields and their validation
# ----------------------------------------------------------------------------------------------

def test_defaults_are_the_estimators_defaults():
    s = SSAOSettings()
    assert (s.radius, s.bias, s.power, s.strength) == (0.5, 0.025, 1.0, 1.0)
    assert (s.samples, s.kernel_shape, s.kernel_seed, s.kernel, s.noise) == (64, "hemisphere", 0, None, None)
    assert (s.range_check, s.lookup, s.tau) == ("smooth", "bilinear", 0.0)
    assert RANGE_CHECKS == ("none", "hard", "smooth") and LOOKUPS == ("nearest", "bilinear")
    assert MAX_SAMPLES == 2 ** 20  # one definition (kernel.py), re-exported by settings
    import ssao_torch.settings as settings_mod

    assert settings_mod.MAX_SAMPLES is MAX_SAMPLES


def test_frozen_and_ints_become_floats():
    s = SSAOSettings(radius=1, bias=0, power=2)
    assert type(s.radius) is float and type(s.bias) is float and type(s.power) is float
    with pytest.raises(dataclasses.FrozenInstanceError):
        s.radius = 2.0


BAD = [
    # field, value, error type
    ("radius", 0.0, ValueError), ("radius", -0.5, ValueError), ("radius", math.nan, ValueError),
    ("radius", math.inf, ValueError), ("radius", "0.5", TypeError), ("radius", True, TypeError),
    ("radius", [0.5], TypeError), ("radius", torch.ones(2, 2), ValueError),
    ("radius", torch.tensor(0.5 + 0j), TypeError), ("radius", 10 ** 400, ValueError),
    ("bias", math.nan, ValueError), ("bias", -math.inf, ValueError), ("bias", None, TypeError),
    ("power", -1.0, ValueError), ("power", math.inf, ValueError), ("power", "1", TypeError),
    ("strength", -0.1, ValueError), ("strength", math.nan, ValueError), ("strength", torch.ones(1, 1), ValueError),
    ("samples", 0, ValueError), ("samples", -3, ValueError), ("samples", MAX_SAMPLES + 1, ValueError),
    ("samples", 4.0, TypeError), ("samples", True, TypeError), ("samples", "64", TypeError),
    ("kernel_shape", "cube", ValueError), ("kernel_shape", None, ValueError),
    ("kernel_seed", -1, ValueError), ("kernel_seed", 2 ** 62, ValueError), ("kernel_seed", 1.5, TypeError),
    ("kernel", torch.zeros(4, 2), ValueError), ("kernel", torch.zeros(0, 3), ValueError),
    ("kernel", torch.zeros(4, 3, dtype=torch.int64), TypeError), ("kernel", [[0.0, 0.0, 1.0]], TypeError),
    ("kernel", torch.zeros(1, 3).expand(MAX_SAMPLES + 1, 3), ValueError),
    ("noise", torch.zeros(4, 4, 2), ValueError), ("noise", torch.zeros(4, 4, 3, dtype=torch.int32), TypeError),
    ("range_check", "soft", ValueError), ("range_check", 1, ValueError),
    ("lookup", "cubic", ValueError), ("lookup", "NEAREST", ValueError),
    ("tau", -1.0, ValueError), ("tau", math.nan, ValueError), ("tau", "0.1", TypeError), ("tau", True, TypeError),
    ("tau", torch.ones(2), ValueError),
]


@pytest.mark.parametrize("field,value,error", BAD, ids=[f"{f}={v!r:.20}" for f, v, _ in BAD])
def test_bad_values_name_the_field(field, value, error):
    with pytest.raises(error, match=rf"^{field}: "):
        SSAOSettings(**{field: value})


def test_messages_are_the_keyword_forms():
    # the keyword form of ssao() builds the settings: its messages are the settings' ones
    with pytest.raises(ValueError, match=r"^radius: expected > 0, got \[-0.5\]$"):
        SSAOSettings(radius=-0.5)
    with pytest.raises(ValueError, match=r"^bias: expected finite values"):
        SSAOSettings(bias=math.inf)
    with pytest.raises(ValueError, match=r"^samples: expected an int >= 1, got 0$"):
        SSAOSettings(samples=0)
    with pytest.raises(ValueError, match=r"^samples: expected an int in \[1, 1048576\]"):
        SSAOSettings(samples=2 ** 40)
    with pytest.raises(ValueError, match=r"^kernel: expected at least 1 sample"):
        SSAOSettings(kernel=torch.zeros(0, 3))
    with pytest.raises(ValueError, match=r"^kernel: expected at most 1048576 samples"):
        SSAOSettings(kernel=torch.zeros(1, 3).expand(MAX_SAMPLES + 1, 3))


def test_tensor_settings_are_checked_by_ssao():
    # a tensor's values (and batch size) are checked where the batch is known, without a host sync here
    # (one bad setting at a time: the estimator may check shapes before values)
    s = SSAOSettings(radius=torch.tensor(-1.0, dtype=F64))
    assert float(s.radius) == -1.0
    gb = room_gbuffer(H=4, W=5)
    with pytest.raises(ValueError, match=r"^radius: expected > 0"):
        ssao(gb, s)
    with pytest.raises(ValueError, match=r"^bias: expected shape \(\) or \(1,\)"):
        ssao(gb, SSAOSettings(bias=torch.tensor([0.0, 0.1], dtype=F64)))
    with pytest.raises(ValueError, match=r"^strength: expected >= 0"):
        ssao(gb, SSAOSettings(strength=torch.tensor([-1.0], dtype=F64)))
    # tau: a one-element tensor is read as its value
    assert SSAOSettings(tau=torch.tensor([0.25])).tau == 0.25
    # an explicit kernel decides the sample count
    assert SSAOSettings(samples=3, kernel=torch.zeros(5, 3)).samples == 5


# ----------------------------------------------------------------------------------------------
# replace, scaled, to_dict / from_dict
# ----------------------------------------------------------------------------------------------

def test_replace_revalidates_and_keeps_the_original():
    s = SSAOSettings(radius=0.3, samples=16)
    t = s.replace(power=2.0, range_check="hard")
    assert (t.radius, t.samples, t.power, t.range_check) == (0.3, 16, 2.0, "hard")
    assert (s.power, s.range_check) == (1.0, "smooth")
    with pytest.raises(ValueError, match=r"^radius: "):
        s.replace(radius=-1.0)
    with pytest.raises(TypeError):
        s.replace(colour="red")
    # samples / kernel_shape drop an explicit kernel unless one is given too
    k = SSAOSettings(kernel=hemisphere_kernel(5))
    assert k.samples == 5 and k.replace(radius=0.2).kernel is k.kernel
    assert k.replace(samples=8).kernel is None and k.replace(samples=8).samples == 8
    assert k.replace(kernel_shape="sphere").kernel is None
    k2 = torch.zeros(3, 3)
    assert k.replace(samples=99, kernel=k2).samples == 3


def test_scaled():
    s = SSAOSettings.scaled(2.0, samples=16)
    assert s.radius == 2.0 and s.bias == pytest.approx(2.0 * 0.025 / 0.5) and s.samples == 16
    assert SSAOSettings.scaled(1.0, bias=0.3).bias == 0.3
    with pytest.raises(ValueError, match=r"^distance: "):
        SSAOSettings.scaled(0.0)
    with pytest.raises(TypeError, match=r"^distance: "):
        SSAOSettings.scaled("1")


def test_kernel_and_noise_tensors():
    s = SSAOSettings(samples=12, kernel_seed=4, kernel_shape="sphere")
    assert torch.equal(s.kernel_tensor(dtype=F64), make_kernel(12, 4, "sphere", dtype=F64))
    assert torch.equal(s.kernel_tensor(), make_kernel(12, 4, "sphere"))   # generated in float64, then cast
    assert torch.equal(s.noise_tensor(dtype=F64), noise_tile(4, dtype=F64))
    k, n = torch.rand(3, 3), torch.rand(4, 4, 3)
    e = SSAOSettings(kernel=k, noise=n)
    assert torch.equal(e.kernel_tensor(), k) and torch.equal(e.noise_tensor(), n)


def _same(a: SSAOSettings, b: SSAOSettings) -> bool:
    return json.dumps(a.to_dict(), sort_keys=True) == json.dumps(b.to_dict(), sort_keys=True)


def test_to_dict_from_dict_round_trip():
    cases = [
        SSAOSettings(),
        SSAOSettings(radius=0.3, bias=-0.01, power=2.5, strength=0.7, samples=7, kernel_shape="sphere",
                     kernel_seed=11, range_check="hard", lookup="nearest", tau=0.05),
        SSAOSettings(radius=torch.tensor([0.3, 0.6], dtype=F64, requires_grad=True), bias=torch.tensor(0.02),
                     kernel=hemisphere_kernel(4, seed=2, dtype=F64), noise=noise_tile(3, dtype=F64)),
    ]
    for s in cases:
        d = s.to_dict()
        assert d["format"] == SETTINGS_FORMAT and d["estimator"] == "ssao"
        text = json.dumps(d)                                # plain JSON
        back = SSAOSettings.from_dict(json.loads(text))
        assert _same(s, back)
        for f in ("samples", "kernel_shape", "kernel_seed", "range_check", "lookup", "tau"):
            assert getattr(back, f) == getattr(s, f)
        for f in ("kernel", "noise"):
            if getattr(s, f) is not None:
                assert torch.equal(getattr(back, f), getattr(s, f).double())
    r = SSAOSettings.from_dict(cases[2].to_dict())
    assert isinstance(r.radius, torch.Tensor) and r.radius.tolist() == pytest.approx([0.3, 0.6])
    assert r.bias == pytest.approx(0.02)                    # a 0-d tensor comes back as a float
    assert "kernel" not in cases[2].to_dict(include_tensors=False)


def test_from_dict_refusals():
    d = SSAOSettings().to_dict()
    with pytest.raises(ValueError, match=r"^settings: unknown key"):
        SSAOSettings.from_dict({**d, "colour": 1})
    with pytest.raises(ValueError, match=r"^settings: expected estimator 'ssao'"):
        SSAOSettings.from_dict({**d, "estimator": "gtao"})
    with pytest.raises(ValueError, match=r"^settings: expected format"):
        SSAOSettings.from_dict({**d, "format": 99})
    with pytest.raises(TypeError, match=r"^settings: expected a dict"):
        SSAOSettings.from_dict([("radius", 0.5)])
    with pytest.raises(ValueError, match=r"^radius: "):
        SSAOSettings.from_dict({**d, "radius": -1.0})


# ----------------------------------------------------------------------------------------------
# ssao(gbuffer, settings) == the keyword form, bit for bit
# ----------------------------------------------------------------------------------------------

FORMS = [
    dict(),
    dict(radius=0.4, bias=0.02, power=1.7, samples=8, seed=1, lookup="nearest", range_check="hard"),
    dict(radius=0.6, samples=8, kernel_shape="sphere", tau=0.05, range_check="smooth", strength=0.6),
    dict(radius=0.3, samples=12, lookup="bilinear", range_check="none", power=0.5, strength=1.5, seed=3),
]


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("kw", FORMS, ids=["defaults", "nearest-hard", "sphere-tau-strength", "none-strength"])
def test_gbuffer_settings_form_equals_keyword_form(device, dtype, kw):
    gb = room_gbuffer(dtype=dtype, device=device)
    skw = dict(kw)
    if "seed" in skw:
        skw["kernel_seed"] = skw.pop("seed")
    s = SSAOSettings(**skw)
    want = ssao(gb.position, gb.normal, gb.camera.proj, mask=gb.mask, **kw)
    for got in (ssao(gb, s), ssao(gb, settings=s), ssao(gb.position, gb.normal, gb.camera.proj, settings=s,
                                                        mask=gb.mask)):
        assert got.dtype == dtype and got.device == gb.position.device
        assert torch.equal(got, want)
    if not kw:
        assert torch.equal(ssao(gb), want)                  # default settings
    ao, occ = ssao(gb, s, return_occlusion=True)
    ao2, occ2 = ssao(gb.position, gb.normal, gb.camera.proj, mask=gb.mask, return_occlusion=True, **kw)
    assert torch.equal(ao, ao2) and torch.equal(occ, occ2)


def test_gbuffer_form_overrides_and_errors():
    gb = room_gbuffer(H=6, W=7)
    s = SSAOSettings(samples=8)
    # proj= and mask= override the buffer's
    mask = gb.mask.clone()
    mask[..., :2, :] = False
    got = ssao(gb, s, mask=mask)
    assert torch.equal(got, ssao(gb.position, gb.normal, gb.camera.proj, samples=8, mask=mask))
    assert bool((got[~mask] == 1).all())
    assert torch.equal(ssao(gb, s, gb.camera.proj.clone()), ssao(gb, s))
    # mixing a settings object with setting keywords
    with pytest.raises(TypeError, match=r"^settings: got an SSAOSettings and the setting keyword\(s\) radius"):
        ssao(gb, s, radius=0.3)
    with pytest.raises(TypeError, match=r"^settings: .*samples, tau"):
        ssao(gb.position, gb.normal, gb.camera.proj, settings=s, samples=4, tau=0.1)
    with pytest.raises(TypeError, match=r"^settings: given twice"):
        ssao(gb, s, settings=s)
    with pytest.raises(TypeError, match=r"^settings: expected an SSAOSettings"):
        ssao(gb, settings={"radius": 0.5})
    with pytest.raises(TypeError, match=r"^normal: expected a tensor"):
        ssao(gb.position, s, gb.camera.proj)
    with pytest.raises(ValueError, match=r"^normal: expected None when a GBuffer is given"):
        ssao(gb, gb.normal)
    with pytest.raises(ValueError, match=r"^proj: expected a projection matrix"):
        ssao(dataclasses.replace(gb, camera=None), s)
    # a keyword left at None takes the default
    assert torch.equal(ssao(gb, radius=None, samples=8), ssao(gb, s))


def test_loop_accepts_both_forms():
    gb = room_gbuffer(H=5, W=6)
    s = SSAOSettings(radius=0.5, samples=4, lookup="nearest", range_check="hard", strength=0.5)
    a = ssao_loop(gb, s)
    b = ssao_loop(gb.position, gb.normal, gb.camera.proj, radius=0.5, samples=4, lookup="nearest",
                  range_check="hard", strength=0.5, mask=gb.mask)
    assert torch.equal(a, b) and a.shape == (1, 1, 5, 6) and a.dtype == F64
    torch.testing.assert_close(a, ssao(gb, s), rtol=0, atol=1e-12)
    ao, occ = ssao_loop(gb, s, return_occlusion=True)
    assert torch.equal(ao, a) and occ.shape == a.shape


# ----------------------------------------------------------------------------------------------
# strength
# ----------------------------------------------------------------------------------------------

@pytest.mark.parametrize("dtype", DTYPES)
def test_strength_scales_the_occlusion_after_the_power(device, dtype):
    gb = room_gbuffer(dtype=dtype, device=device)
    base = SSAOSettings(radius=0.6, samples=8, power=1.6, tau=0.05)
    ao1 = ssao(gb, base)
    assert torch.equal(ssao(gb, base.replace(strength=1.0)), ao1)      # 1 is exactly off
    m = gb.mask
    assert float(ao1[m].min()) < 0.9                                   # real occlusion
    for k in (0.0, 0.5, 2.0):
        got = ssao(gb, base.replace(strength=k))
        torch.testing.assert_close(got[m], 1.0 - k * (1.0 - ao1[m]), rtol=0,
                                   atol=1e-6 if dtype == torch.float32 else 1e-14)
        assert bool((got[~m] == 1).all())
    assert bool((ssao(gb, base.replace(strength=0.0))[m] == 1).all())
    # the loop agrees
    small = room_gbuffer(H=5, W=6, dtype=dtype, device=device)
    s = base.replace(strength=0.4)
    torch.testing.assert_close(ssao_loop(small, s), ssao(small, s), rtol=0,
                               atol=2e-5 if dtype == torch.float32 else 1e-12)


def test_strength_tensor_per_view_with_gradient(device):
    gb = room_gbuffer(H=6, W=8, device=device, views=2)
    base = SSAOSettings(radius=0.6, samples=8)
    ao1 = ssao(gb, base)
    k = torch.tensor([0.5, 2.0], dtype=F64, device=device, requires_grad=True)
    ao = ssao(gb, base.replace(strength=k))
    want = 1.0 - k.detach().view(2, 1, 1, 1) * (1.0 - ao1)
    torch.testing.assert_close(ao, torch.where(gb.mask, want, torch.ones_like(want)), rtol=0, atol=1e-14)
    (g,) = torch.autograd.grad(ao.sum(), k)
    torch.testing.assert_close(g, -((1.0 - ao1) * gb.mask).sum(dim=(1, 2, 3)), rtol=1e-12, atol=1e-12)
    # a 0-d tensor of 1 is applied (differentiably), and equals the float up to rounding
    one = torch.tensor(1.0, dtype=F64, device=device, requires_grad=True)
    torch.testing.assert_close(ssao(gb, base.replace(strength=one)), ao1, rtol=0, atol=1e-15)


# ----------------------------------------------------------------------------------------------
# the Module reads and writes the settings object
# ----------------------------------------------------------------------------------------------

def test_module_from_settings_and_settings_property(device):
    gb = room_gbuffer(device=device)
    s = SSAOSettings(radius=0.4, bias=0.03, power=1.5, strength=0.8, samples=8, kernel_seed=2, tau=0.05,
                     range_check="hard")
    m = SSAO.from_settings(s, dtype=F64).to(device)
    torch.testing.assert_close(m(gb), ssao(gb, s), rtol=0, atol=1e-12)
    cur = m.settings
    assert isinstance(cur, SSAOSettings) and isinstance(cur.radius, torch.Tensor) and cur.radius.requires_grad
    assert float(cur.radius.detach()) == pytest.approx(0.4) and float(cur.power.detach()) == pytest.approx(1.5)
    assert (cur.strength, cur.samples, cur.kernel_seed, cur.tau, cur.range_check) == (0.8, 8, 2, 0.05, "hard")
    assert torch.equal(cur.kernel, m.kernel) and torch.equal(cur.noise, m.noise)
    # the property round-trips: a Module from the current settings renders the same
    torch.testing.assert_close(SSAO.from_settings(cur, dtype=F64).to(device)(gb), m(gb), rtol=0, atol=1e-12)
    # the constructor keywords build the same settings
    k = SSAO(radius=0.4, bias=0.03, power=1.5, strength=0.8, samples=8, seed=2, tau=0.05, range_check="hard",
             dtype=F64).to(device)
    assert torch.equal(k(gb), m(gb))
    with pytest.raises(TypeError, match=r"^settings: "):
        SSAO(radius=0.3, settings=s)
    with pytest.raises(ValueError, match=r"^bias: expected > 0"):  # softplus parameters: > 0
        SSAO.from_settings(s.replace(bias=0.0))
