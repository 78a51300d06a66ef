"""Fuzz suite (issue #9): hypothesis over the argument domains of the public functions.

Run it (CI profile: fixed seed, sized to finish in about a minute on one core)::

    .venv/bin/python -m pytest -q -p no:cacheprovider tests/test_fuzz.py

Nightly profile (20x the examples, a fresh random seed each run, failures shrunk to a minimal
call; a failure prints the seed and a ``@reproduce_failure`` blob to replay it)::

    HYPOTHESIS_PROFILE=nightly .venv/bin/python -m pytest -q -p no:cacheprovider tests/test_fuzz.py
    # or: make fuzz-nightly;  replay a nightly failure with  --hypothesis-seed=<printed seed>

The CI profile does not shrink (a shrink costs minutes per failure; the failure message already
shows the call and its mutations); ``HYPOTHESIS_PROFILE=ci-shrink`` runs the CI examples and
shrinks what fails to a minimal call.

Each example draws a small valid call (H, W <= 16, B <= 2, <= 16 samples; a synthetic G-buffer of
planes, a perspective ``proj`` from :func:`ssao_torch.conventions.perspective`, a box mesh from
``trimesh.creation.box``) and then mutates up to two arguments: wrong rank, wrong channel count,
B/H/W mismatched between arguments, zero-size dims; float16/bfloat16/int/bool dtypes; NaN/±inf;
1e-30/1e30 magnitudes; None/str/list/ndarray in place of a tensor; out-of-domain scalars, ints
(``2**40`` and up for sizes) and choices. The property (:func:`fuzz_strategies.check_call`):

* the call raises ``ValueError``/``TypeError`` whose message names a mutated argument (only
  allowed when something was mutated: a valid call must return); or
* it returns finite values (on covered pixels where the function has a mask), and, where the
  function is differentiable (ssao w.r.t. radius/bias/power/position/normal, the blurs, shade,
  tone_map, interpolate, the metric losses), finite gradients of the summed outputs.

Any other exception, a NaN/inf value or gradient, or an error that does not name the argument
fails the test; hypothesis then shrinks the call and prints it (``mutations:`` lists what was
changed). ``test_checker_*`` show the checker itself fails on broken functions.

Verified with hypothesis 6.173.3 (pinned in constraints.txt). During the suite
``SSAO_TORCH_MAX_BYTES`` is set to 1G, so a size guard refuses the huge sizes (``2**40`` and up;
an unguarded allocation of that size fails at once instead of using memory).
"""
from __future__ import annotations

import math
import os

import pytest
import torch
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st

import fuzz_strategies as fz
import ssao_torch
from ssao_torch._checks import MEMORY_LIMIT_ENV

# ------------------------------------------------------------------------------------ profiles
_HEALTH = [HealthCheck.too_slow, HealthCheck.data_too_large, HealthCheck.large_base_example,
           HealthCheck.filter_too_much]
# CI: fixed seed, no shrinking (shrinking a failure costs minutes; the failure message already
# lists the call and its mutations). ci-shrink: the same examples, shrunk to a minimal call.
settings.register_profile("ci", derandomize=True, deadline=None, database=None, print_blob=True,
                          suppress_health_check=_HEALTH, phases=[Phase.explicit, Phase.generate])
settings.register_profile("ci-shrink", settings.get_profile("ci"), phases=list(Phase))
settings.register_profile("nightly", derandomize=False, deadline=None, database=None, print_blob=True,
                          suppress_health_check=_HEALTH, phases=list(Phase))
PROFILE = os.environ.get("HYPOTHESIS_PROFILE", "ci")
PROFILE = PROFILE if PROFILE in ("ci", "ci-shrink", "nightly") else "ci"
_SCALE = 20 if PROFILE == "nightly" else 1


def fuzz(n: int):
    """Settings of one fuzz test: ``n`` examples in CI, ``20 n`` nightly."""
    return settings(settings.get_profile(PROFILE), max_examples=n * _SCALE)


@pytest.fixture(autouse=True, scope="module")
def _small_memory_limit():
    old = os.environ.get(MEMORY_LIMIT_ENV)
    os.environ[MEMORY_LIMIT_ENV] = "1G"
    yield
    if old is None:
        os.environ.pop(MEMORY_LIMIT_ENV, None)
    else:
        os.environ[MEMORY_LIMIT_ENV] = old


# ------------------------------------------------------------------------------ the fuzz tests
@fuzz(240)
@given(st.data())
def test_fuzz_ssao(data):
    fz.check_call(fz.build_ssao(data.draw))


@fuzz(300)
@given(st.data())
def test_fuzz_position_from_depth(data):
    fz.check_call(fz.build_position_from_depth(data.draw))


@fuzz(300)
@given(st.data())
def test_fuzz_kernels(data):
    fz.check_call(fz.build_kernel(data.draw))


@fuzz(300)
@given(st.data())
def test_fuzz_blur_4tap_and_box(data):
    fz.check_call(fz.build_blur(data.draw))


@fuzz(200)
@given(st.data())
def test_fuzz_bilateral_blur(data):
    fz.check_call(fz.build_bilateral(data.draw))


@fuzz(300)
@given(st.data())
def test_fuzz_temporal_accumulate(data):
    fz.check_call(fz.build_temporal(data.draw))


@fuzz(200)
@given(st.data())
def test_fuzz_shade(data):
    fz.check_call(fz.build_shade(data.draw))


@fuzz(300)
@given(st.data())
def test_fuzz_random_lights(data):
    fz.check_call(fz.build_random_lights(data.draw))


@fuzz(300)
@given(st.data())
def test_fuzz_tone_map(data):
    fz.check_call(fz.build_tone_map(data.draw))


@fuzz(300)
@given(st.data())
def test_fuzz_camera(data):
    fz.check_call(fz.build_camera(data.draw))


@fuzz(300)
@given(st.data())
def test_fuzz_rasterize(data):
    fz.check_call(fz.build_rasterize(data.draw))


@fuzz(120)
@given(st.data())
def test_fuzz_interpolate(data):
    fz.check_call(fz.build_interpolate(data.draw))


@fuzz(200)
@given(st.data())
def test_fuzz_reference_ao(data):
    fz.check_call(fz.build_reference_ao(data.draw))


@fuzz(300)
@given(st.data())
def test_fuzz_metrics(data):
    fz.check_call(fz.build_metric(data.draw))


# ---------------------------------------------------------------- the checker is not vacuous
def _ok(x):
    if not isinstance(x, torch.Tensor):
        raise TypeError(f"x: expected a torch.Tensor, got {type(x).__name__}")
    return x * 2


def _call(fn, x, *, mutated=True, grad=False):
    x = x.clone().requires_grad_(True) if grad else x
    c = fz.Call("toy", fn, {"x": x}, names={"x"}, grads={"x": x} if grad else {})
    if mutated:
        c.desc.append("x: something")
    return c


def test_checker_accepts_good_behaviour():
    assert fz.check_call(_call(_ok, torch.ones(3), mutated=False, grad=True)) == "returned"
    assert fz.check_call(_call(_ok, "abc")) == "raised"                       # TypeError naming x


@pytest.mark.parametrize("fn, x, grad, match", [
    (lambda x: x / 0 * 0, torch.ones(3), False, "non-finite output"),                     # NaN output
    (lambda x: torch.full_like(x, math.inf), torch.ones(3), False, "non-finite output"),  # inf output
    (lambda x: x[5], torch.ones(3), False, "raised IndexError"),                          # wrong exception type
    (lambda x: (_ for _ in ()).throw(RuntimeError("boom")), torch.ones(3), False, "raised RuntimeError"),
    (lambda x: (_ for _ in ()).throw(ValueError("something is wrong")), torch.ones(3), False, "does not name"),
    (lambda x: x.sqrt(), torch.zeros(3), True, "non-finite gradient"),                    # d sqrt(0) = inf
    (lambda x: torch.where(x > 0, x.log(), x), torch.zeros(3), True, "non-finite gradient"),  # 0 * inf in where
])
def test_checker_flags_broken_functions(fn, x, grad, match):
    with pytest.raises(fz.FuzzFailure, match=match):
        fz.check_call(_call(fn, x, grad=grad))


def test_checker_flags_valid_input_that_raises():
    def refuses(x):
        raise ValueError("x: refused")
    with pytest.raises(fz.FuzzFailure, match="valid input raised"):
        fz.check_call(_call(refuses, torch.ones(3), mutated=False))


def _broken_ssao(*args, **kwargs):
    """ssao with its errors made acceptable (a ValueError naming every argument) and NaN results."""
    try:
        out = ssao_torch.ssao(*args, **kwargs)
    except Exception as e:  # noqa: BLE001
        if not isinstance(e, (ValueError, TypeError)):
            raise
        raise ValueError(f"position normal proj radius bias power mask depth kernel noise: {e}") from e
    ao = out[0] if isinstance(out, tuple) else out
    return ao * math.nan


def test_checker_catches_a_broken_ssao_through_the_same_strategies():
    """The ssao strategy finds the NaN of a deliberately broken wrapper (so the fuzz is not vacuous)."""
    @settings(settings.get_profile("ci"), max_examples=40)
    @given(st.data())
    def run(data):
        fz.check_call(fz.build_ssao(data.draw, fn=_broken_ssao))

    with pytest.raises(BaseException) as info:
        run()
    text = repr(info.value) + "".join(repr(e) for e in getattr(info.value, "exceptions", ()))
    assert "non-finite output" in text, text
