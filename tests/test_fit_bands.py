"""Row bands (:mod:`ssao_torch.fit.bands`, ``[fit] pixel_fraction``): the stochastic objective.

The band loss must be the full loss restricted to the bands' rows — the same AO values and the
same gradients there, for every blur (its halo) and with a guard band — and a fit with it must
evaluate fewer pixels per step and still fit.
"""
from __future__ import annotations

import pytest
import torch

from ssao_torch import fit as F
from ssao_torch.fit.bands import BAND_ROWS, BLUR_HALO, band_pixels, band_windows, draw_bands
from ssao_torch.fit.config import config_from_dict
from ssao_torch.fit.dataset import build_dataset
from ssao_torch.fit.distributed import ShardedObjective
from ssao_torch.fit.dataset import InMemoryViews
from ssao_torch.fit.metrics import image_loss
from ssao_torch.fit.model import band_rows_of, objective, render, render_bands
from ssao_torch.fit.gtao_params import space_from_config

BLURS = sorted(BLUR_HALO)


def _cfg(cache, blur="box4x4", guard=0, **fit):
    return config_from_dict({
        "name": "bands",
        "data": {"width": 24, "height": 40, "guard_band": guard,
                 "scenes": [{"scene": "cornell_box", "train_views": [0, 1], "test_views": [3]}]},
        "reference": {"distance": 0.1, "spp": 8, "cache_dir": str(cache)},
        "ssao": {"samples": 8, "blur": blur, "range_check": "hard"},
        "fit": {"tau_schedule": "constant", "tau_start": 0.05, "tau_end": 0.05, **fit},
    })


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return tmp_path_factory.mktemp("cache")


@pytest.fixture(scope="module")
def datasets(cache):
    return {g: build_dataset(_cfg(cache, guard=g)) for g in (0, 3)}


@pytest.mark.parametrize("H", [1, 15, 16, 17, 40])
@pytest.mark.parametrize("blur", BLURS)
def test_bands_partition_the_rows_and_windows_add_the_halo(H, blur):
    bands = band_windows(H, blur)
    rows = [r for b in bands for r in range(*b.rows)]
    assert rows == list(range(H))
    up, down = BLUR_HALO[blur]
    for b in bands:
        (a, e), (w0, w1) = b.rows, b.window
        assert e - a <= BAND_ROWS and (w0, w1) == (max(0, a - up), min(H, e + down))


def test_draw_bands_is_deterministic_distinct_and_varies():
    d = [draw_bands(10, 0.3, seed=1, draw=i) for i in range(20)]
    assert all(len(x) == 3 and len(set(x)) == 3 and x == sorted(x) and 0 <= min(x) and max(x) < 10 for x in d)
    assert d[0] == draw_bands(10, 0.3, seed=1, draw=0)
    assert len({tuple(x) for x in d}) > 5
    assert draw_bands(10, 0.3, seed=2, draw=0) != d[0] or draw_bands(10, 0.3, seed=2, draw=1) != d[1]
    assert draw_bands(3, 0.01, 0, 0).__len__() == 1 and draw_bands(3, 1.0, 0, 0) == [0, 1, 2]


def test_band_pixels_are_the_window_rows():
    bands = band_windows(40, "box4x4")[1:]
    px = band_pixels(bands, 5)
    rows = [r for b in bands for r in range(*b.window)]
    assert px.tolist() == [r * 5 + c for r in rows for c in range(5)]
    px = band_pixels(bands[:1], 5, row_offset=2, col_offset=3, full_width=11)
    assert px[:5].tolist() == [(bands[0].window[0] + 2) * 11 + 3 + c for c in range(5)]


def _theta(cfg):
    space = space_from_config(cfg)
    th = space.theta0(dtype=torch.float64)
    g = torch.Generator().manual_seed(0)
    return (th + 0.2 * torch.randn(th.shape, generator=g, dtype=torch.float64)).requires_grad_(True), space


@pytest.mark.parametrize("guard", [0, 3])
@pytest.mark.parametrize("blur", BLURS)
def test_band_render_equals_the_full_render_on_the_band_rows(cache, datasets, blur, guard):
    """Values and gradients (radius, bias, power, kernel, weights) of a weighted sum over the drawn
    bands' rows: the band render against the full render cropped to the same rows."""
    cfg = _cfg(cache, blur=blur, guard=guard, params=["radius", "bias", "power", "kernel", "weights"])
    tr = datasets[guard].train.to(dtype=torch.float64)
    allb = band_windows(tr.reference.shape[2], blur)
    bands = [allb[0], allb[2]]                                 # the top band (an image border) and the last
    fixed = F.fixed_settings(cfg, dtype=torch.float64)
    out = {}
    for kind in ("bands", "full"):
        th, space = _theta(cfg)
        vals = space.values(th)
        if kind == "bands":
            ao = render_bands(vals, tr, cfg, bands, tau=0.05, lookup="bilinear", fixed=fixed)
        else:
            ao = band_rows_of(render(vals, tr, cfg, tau=0.05, lookup="bilinear", fixed=fixed), bands)
        w = torch.linspace(0.5, 1.5, ao.numel(), dtype=torch.float64).view_as(ao)
        (ao * w).sum().backward()
        out[kind] = (ao.detach(), th.grad)
    assert out["bands"][0].shape == (2, 1, 16 + 8, 24)
    assert float(out["full"][0].min()) < 0.95
    torch.testing.assert_close(out["bands"][0], out["full"][0], rtol=0, atol=1e-12)
    torch.testing.assert_close(out["bands"][1], out["full"][1], rtol=1e-9, atol=1e-12)


def test_objective_over_bands_is_the_restricted_loss(cache, datasets):
    cfg = _cfg(cache, loss="l1")
    tr = datasets[0].train.to(dtype=torch.float64)
    bands = band_windows(40, "box4x4")[1:2]
    th, space = _theta(cfg)
    got = objective(th, space, tr, cfg, tau=0.05, bands=bands)
    ao = render(space.values(th), tr, cfg, tau=0.05, lookup=cfg.fit.lookup)
    want = image_loss("l1", band_rows_of(ao, bands), band_rows_of(tr.reference, bands).to(ao.dtype),
                      band_rows_of(tr.mask, bands))
    torch.testing.assert_close(got, want, rtol=1e-12, atol=0)
    # and the sharded objective (one process) with a draw is that draw's band loss, Horvitz–Thompson
    # weighted: the band mean · (covered band pixels m) · n_bands / (k · all covered pixels N)
    cfg = _cfg(cache, loss="l1", pixel_fraction=0.4)
    obj = ShardedObjective(cfg, space, InMemoryViews(tr))
    for draw in (0, 1, 7):
        bands = [band_windows(40, "box4x4")[i] for i in draw_bands(3, 0.4, cfg.seed, draw)]
        m, N = int(band_rows_of(tr.mask, bands).sum()), tr.n_covered
        torch.testing.assert_close(obj(th.detach(), tau=0.05, draw=draw),
                                   objective(th.detach(), space, tr, cfg, tau=0.05, bands=bands) * m * 3 / (1 * N),
                                   rtol=1e-12, atol=0)
    torch.testing.assert_close(obj(th.detach(), tau=0.05), objective(th.detach(), space, tr, cfg, tau=0.05),
                               rtol=1e-12, atol=0)


def _grad_of(obj, th, **kw):
    t = th.detach().clone().requires_grad_(True)
    loss = obj(t, tau=0.05, grad=True, **kw)
    return loss, t.grad


def test_band_loss_is_unbiased_and_independent_of_the_batching(cache, datasets, monkeypatch):
    """The mean over every single-band draw of the band loss (and gradient) is the whole-image
    loss (gradient) exactly — also when a view's band is all background — and a draw gives the
    same loss with one batch or one view per batch (Horvitz–Thompson weights, not band means)."""
    import ssao_torch.fit.bands as FB

    cfg = _cfg(cache, loss="l1", pixel_fraction=0.34)           # k = 1 of 3 bands
    tr = datasets[0].train.to(dtype=torch.float64)
    mask = tr.gbuffer.mask.clone()
    mask[1, :, 16:32] = False                                    # view 1: band 1 uncovered
    from dataclasses import replace as dc_replace

    tr = dc_replace(tr, gbuffer=dc_replace(tr.gbuffer, mask=mask))
    th, space = _theta(cfg)
    whole = ShardedObjective(cfg, space, InMemoryViews(tr))
    full, gfull = _grad_of(whole, th)
    monkeypatch.setattr(FB, "draw_bands", lambda n, f, seed, draw: [draw % n])
    parts = [_grad_of(whole, th, draw=i) for i in range(3)]
    torch.testing.assert_close(sum(p[0] for p in parts) / 3, full, rtol=1e-12, atol=0)
    torch.testing.assert_close(sum(p[1] for p in parts) / 3, gfull, rtol=1e-10, atol=1e-15)
    one = ShardedObjective(cfg, space, InMemoryViews(tr, batch=1))
    for i in range(3):
        got = _grad_of(one, th, draw=i)
        torch.testing.assert_close(got[0], parts[i][0], rtol=1e-12, atol=0)
        torch.testing.assert_close(got[1], parts[i][1], rtol=1e-10, atol=1e-15)


@pytest.mark.parametrize("fit,msg", [
    ({"pixel_fraction": 0.0}, "fit.pixel_fraction: expected > 0"),
    ({"pixel_fraction": 1.5}, "fit.pixel_fraction: expected <= 1"),
    ({"pixel_fraction": "half"}, "fit.pixel_fraction: expected a number"),
    ({"pixel_fraction": 0.5, "optimizer": "lbfgs"}, "fit.pixel_fraction: 0.5 < 1 .* fit.optimizer = 'lbfgs'"),
    ({"pixel_fraction": 0.5, "optimizer": "levenberg_marquardt"}, "fit.pixel_fraction: 0.5 < 1"),
    ({"pixel_fraction": 0.5, "loss": "ssim"}, "fit.pixel_fraction: 0.5 < 1 .* fit.loss = 'ssim'"),
])
def test_bad_pixel_fraction_is_refused_naming_the_key(cache, fit, msg):
    with pytest.raises(ValueError, match=msg):
        _cfg(cache, **fit)


def test_gtao_refuses_bands(cache):
    d = _cfg(cache).to_dict()
    d["ssao"] = {"method": "gtao", "blur": "box4x4"}
    d["fit"] = {"pixel_fraction": 0.5}
    with pytest.raises(ValueError, match="fit.pixel_fraction: 0.5 < 1 .* ssao.method = 'gtao'"):
        config_from_dict(d)


@pytest.mark.numerics
def test_adam_on_bands_evaluates_fewer_pixels_and_still_fits(cache, datasets, monkeypatch):
    """Recovering known constants (a target rendered by SSAO itself at ``TRUE``; radius and power
    fitted, as test_fit's Adam recovery) with 40 Adam steps on ``pixel_fraction = 0.34`` (one band
    of three per step): every training step's SSAO call evaluates one window (at most 19 of 40
    rows), and both constants are recovered as with whole images (within 5 %; the start is 1.0 / 1.0)."""
    import importlib

    from ssao_torch.fit.dataset import ViewSet

    S = importlib.import_module("ssao_torch.ssao")
    tr0 = datasets[0].train
    TRUE = {"radius": 1.6, "bias": 0.12, "power": 2.0, "strength": 1.0}
    cfg0 = _cfg(cache, steps=40, lr=0.1, loss="l1", tau_start=0.01, tau_end=0.01, params=["radius", "power"],
                init={"bias": TRUE["bias"]})
    tgt = render({k: torch.tensor(v) for k, v in TRUE.items()}, tr0, cfg0, tau=0.01, lookup="bilinear").detach()
    tr = ViewSet(tr0.gbuffer, tgt, tr0.stderr, tr0.distance, tr0.scenes, tr0.views)
    calls = []
    real = S.ssao

    def spy(*a, **k):
        calls.append(None if k.get("pixels") is None else k["pixels"].shape[1])
        return real(*a, **k)

    for frac in (1.0, 0.34):
        cfg = cfg0.replace(fit={"pixel_fraction": frac})
        calls.clear()
        monkeypatch.setattr(S, "ssao", spy)
        o = F.fit(cfg, tr, progress=False)
        monkeypatch.setattr(S, "ssao", real)
        for k in ("radius", "power"):
            assert o.values[k] == pytest.approx(TRUE[k], rel=0.05), (frac, o.values)
        if frac < 1:
            # 40 training steps on one window each; the rest: the hard-loss selection on whole images
            sub = [m for m in calls if m is not None]
            assert len(sub) == 40 and all(m <= 19 * 24 for m in sub) and len(set(sub)) > 1, calls
            assert [h["kind"] for h in o.history] == ["band"] * 40
        else:
            assert calls and all(m is None for m in calls)
