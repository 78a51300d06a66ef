"""Kernel patterns (issue 12): the deterministic low-discrepancy kernels, ``SSAOSettings.kernel_pattern``
and the per-sample ``SSAOSettings.weights`` field."""
from __future__ import annotations

import math

import pytest
import torch

from ssao_torch.kernel import KERNEL_PATTERNS, KERNEL_SHAPES, make_kernel, pattern_kernel
from ssao_torch.settings import SSAOSettings

F64 = torch.float64
DETERMINISTIC = [p for p in KERNEL_PATTERNS if p != "random"]


def _ramp(S):
    t = torch.arange(S, dtype=F64) / S
    return 0.1 + 0.9 * t * t


@pytest.mark.parametrize("pattern", DETERMINISTIC)
@pytest.mark.parametrize("shape", KERNEL_SHAPES)
@pytest.mark.parametrize("S", [1, 8, 31, 32, 128])
def test_patterns_lengths_ball_hemisphere_and_determinism(pattern, shape, S):
    k = make_kernel(S, 0, shape, pattern=pattern, dtype=F64)
    assert k.shape == (S, 3) and torch.isfinite(k).all()
    # Chapman's ramp exactly: sample i has length lerp(0.1, 1, (i/S)^2) (< 1: inside the unit ball)
    torch.testing.assert_close(k.norm(dim=1), _ramp(S), rtol=1e-12, atol=1e-12)
    if shape == "hemisphere":
        assert (k[:, 2] > 0).all()
    elif S >= 8:
        assert (k[:, 2] < 0).any() and (k[:, 2] > 0).any()
    # deterministic: no seed dependence, the same numbers in float32 as the cast float64 ones
    assert torch.equal(k, make_kernel(S, 12345, shape, pattern=pattern, dtype=F64))
    assert torch.equal(make_kernel(S, 0, shape, pattern=pattern), k.float())
    assert torch.equal(pattern_kernel(S, pattern, shape, dtype=F64), k)


@pytest.mark.parametrize("shape", KERNEL_SHAPES)
@pytest.mark.parametrize("S", [16, 32, 64])
def test_patterns_are_stratified_in_solid_angle(shape, S):
    """Low discrepancy: splitting the solid-angle coordinate u (hemisphere 1 − z, sphere (1 − z)/2;
    cosine: 1 − z² resp. its sphere analogue) into S equal strata puts exactly one sample in each —
    a random draw of S almost never does."""
    for pattern in DETERMINISTIC:
        k = make_kernel(S, 0, shape, pattern=pattern, dtype=F64)
        z = k[:, 2] / k.norm(dim=1)
        if pattern == "fibonacci_cosine":
            u = 1 - z * z if shape == "hemisphere" else (1 - torch.sign(z) * z * z) / 2
        else:
            u = 1 - z if shape == "hemisphere" else (1 - z) / 2
        counts = torch.bincount((u * S + 1e-9).floor().long().clamp(0, S - 1), minlength=S)  # +1e-9: Hammersley sits on the left edges
        assert (counts == 1).all(), (pattern, counts.tolist())
    z = make_kernel(S, 0, shape, dtype=F64)
    z = z[:, 2] / z.norm(dim=1)
    u = 1 - z if shape == "hemisphere" else (1 - z) / 2
    assert not (torch.bincount((u * S).floor().long().clamp(0, S - 1), minlength=S) == 1).all()


@pytest.mark.parametrize("pattern", DETERMINISTIC)
def test_patterns_decorrelate_length_and_direction(pattern):
    """The length ramp runs over i; elevation and azimuth must not follow it (else all long samples
    would sit at the horizon or on one side)."""
    for S in (32, 64, 128):
        k = make_kernel(S, 0, pattern=pattern, dtype=F64)
        n = k.norm(dim=1)
        d = k / n[:, None]
        for comp in range(3):
            c = torch.corrcoef(torch.stack((n, d[:, comp])))[0, 1]
            assert abs(float(c)) < 0.35, (S, comp, float(c))
        # the azimuths cover the circle: the mean direction in xy is small
        assert float(d[:, :2].mean(dim=0).norm()) < 0.15


def test_cosine_pattern_is_denser_near_the_normal():
    z = {p: make_kernel(64, 0, pattern=p, dtype=F64) for p in ("fibonacci", "fibonacci_cosine")}
    zm = {p: float((k[:, 2] / k.norm(dim=1)).mean()) for p, k in z.items()}
    assert zm["fibonacci"] == pytest.approx(0.5, abs=1e-9)          # uniform in solid angle: E[z] = 1/2
    assert zm["fibonacci_cosine"] == pytest.approx(2 / 3, abs=0.01)  # cosine-weighted: E[z] = 2/3


def test_pattern_errors_name_the_argument():
    with pytest.raises(ValueError, match="kernel_pattern"):
        make_kernel(8, pattern="sobol")
    with pytest.raises(ValueError, match="kernel_pattern"):
        pattern_kernel(8, "random")
    with pytest.raises(ValueError, match="kernel_shape"):
        pattern_kernel(8, "hammersley", "cube")
    with pytest.raises(ValueError, match="samples"):
        pattern_kernel(0, "hammersley")


# ---------------------------------------------------------------------------------- settings
def test_settings_kernel_pattern():
    s = SSAOSettings(samples=16, kernel_pattern="hammersley")
    assert s.kernel_pattern == "hammersley" and s.kernel is None
    assert torch.equal(s.kernel_tensor(dtype=F64), pattern_kernel(16, "hammersley", dtype=F64))
    assert torch.equal(SSAOSettings(samples=16).kernel_tensor(dtype=F64), make_kernel(16, 0, dtype=F64))
    # a pattern change drops an explicit kernel, as samples/kernel_shape do
    e = SSAOSettings(kernel=torch.zeros(4, 3))
    assert e.replace(kernel_pattern="fibonacci").kernel is None
    with pytest.raises(ValueError, match="kernel_pattern"):
        SSAOSettings(kernel_pattern="grid")
    d = s.to_dict()
    assert d["kernel_pattern"] == "hammersley"
    assert SSAOSettings.from_dict(d).kernel_pattern == "hammersley"
    # an older dict without the key is the random kernel
    d.pop("kernel_pattern")
    assert SSAOSettings.from_dict(d).kernel_pattern == "random"


@pytest.mark.parametrize("weights,error,needle", [
    (torch.ones(7), ValueError, r"weights: expected shape \(8,\)"),
    (torch.ones(8, 1), ValueError, r"weights: expected shape \(8,\)"),
    (torch.ones(8, dtype=torch.int64), TypeError, "weights: expected a real floating"),
    ([1.0] * 8, TypeError, "weights: expected a tensor"),
    (torch.tensor([1.0] * 7 + [-0.1]), ValueError, "weights: expected values >= 0"),
    (torch.zeros(8), ValueError, "weights: expected at least one weight > 0"),
    (torch.tensor([1.0] * 7 + [math.nan]), ValueError, "weights: expected finite"),
    (torch.tensor([1.0] * 7 + [math.inf]), ValueError, "weights: expected finite"),
])
def test_settings_weights_refusals_name_weights(weights, error, needle):
    with pytest.raises(error, match=needle):
        SSAOSettings(samples=8, weights=weights)


def test_settings_weights_follow_the_kernel():
    w = torch.linspace(0.5, 2.0, 8, dtype=F64)
    s = SSAOSettings(samples=8, weights=w)
    assert s.weights is w and torch.equal(s.weights_tensor(dtype=F64), w)
    assert SSAOSettings().weights is None and SSAOSettings().weights_tensor() is None
    # an explicit kernel's S decides: weights must match it
    SSAOSettings(kernel=torch.zeros(5, 3), weights=torch.ones(5))
    with pytest.raises(ValueError, match=r"weights: expected shape \(5,\)"):
        SSAOSettings(kernel=torch.zeros(5, 3), weights=torch.ones(8))
    # a change of S drops the weights (per sample); the same S keeps them
    assert s.replace(samples=16).weights is None
    assert s.replace(kernel=torch.zeros(4, 3)).weights is None
    assert s.replace(kernel=torch.zeros(8, 3)).weights is w
    assert s.replace(radius=0.2).weights is w
    # weights that need a gradient are fine (the fitter's)
    g = torch.ones(8, requires_grad=True)
    assert SSAOSettings(samples=8, weights=g * 2).weights.requires_grad
    # plain data round trip
    d = s.to_dict()
    assert d["weights"] == w.tolist() and "weights" not in s.to_dict(include_tensors=False)
    torch.testing.assert_close(SSAOSettings.from_dict(d).weights, w)


def test_ssao_uses_the_settings_kernel_pattern():
    from helpers import planes_gbuffer, view_camera
    from ssao_torch.ssao import ssao

    room = [((0, 0, 1), (0, 0, -4)), ((0, 1, 0), (0, -1, 0)), ((1, 0, 0), (-1.5, 0, 0))]
    gb = planes_gbuffer(view_camera(12, 16), room, jitter=0.05, dtype=F64)
    s = SSAOSettings(samples=8, radius=1.0, kernel_pattern="hammersley", lookup="nearest")
    explicit = s.replace(kernel=s.kernel_tensor(dtype=F64))
    assert torch.equal(ssao(gb, s), ssao(gb, explicit))
