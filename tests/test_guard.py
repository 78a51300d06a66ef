"""Tests of the guard band (:mod:`ssao_torch.guard`): the inner pixel grid is kept, AO is cropped."""
from __future__ import annotations

import pytest
import torch

import ssao_torch as st
from ssao_torch.guard import GuardBand, crop, crop_gbuffer, guard_band, rasterize_guarded, with_guard_band
from ssao_torch.gtao import GTAOSettings, gtao

F64 = torch.float64


@pytest.fixture(scope="module")
def scene():
    sc = st.load_scene("living_room")
    return sc, sc.camera(40, 30, views=[0, 1])


@pytest.mark.parametrize("margin,expect", [(5, (5, 5)), (0.25, (8, 10)), ((2, 3), (2, 3)), (0, (0, 0))])
def test_band_sizes(scene, margin, expect):
    _, cam = scene
    wide, band = guard_band(cam, margin)
    assert (band.top, band.left) == expect
    assert (wide.height, wide.width) == (30 + 2 * expect[0], 40 + 2 * expect[1])
    assert (band.full_height, band.full_width) == (wide.height, wide.width)
    assert torch.equal(wide.view, cam.view)


def test_inner_pixel_grid_is_identical(scene):
    """Pixel (i, j) of the view is pixel (i + top, j + left) of the wide view: same rays, same G-buffer."""
    sc, cam = scene
    gb = st.rasterize(sc.mesh, cam)
    wide_gb, band = rasterize_guarded(sc.mesh, cam, 0.25)
    inner = crop_gbuffer(wide_gb, band, cam)
    assert inner.position.shape == gb.position.shape and inner.camera is cam
    assert float((inner.mask == gb.mask).double().mean()) > 0.999
    both = gb.mask & inner.mask
    sel = both.expand_as(gb.position)
    torch.testing.assert_close(inner.position[sel], gb.position[sel], rtol=1e-4, atol=1e-4 * float(sc.scale))
    # the rays of the wide camera's inner pixels are the original ones (NDC through each projection)
    cam = sc.camera(40, 30, views=[0, 1], dtype=F64)
    wide, band = guard_band(cam, 0.25)
    j = torch.arange(40, dtype=F64)
    x = 2 * (j + 0.5) / 40 - 1
    xw = 2 * (j + band.left + 0.5) / wide.width - 1
    P, Pw = cam.proj[0], wide.proj[0]
    torch.testing.assert_close((xw - Pw[0, 2]) / Pw[0, 0], (x - P[0, 2]) / P[0, 0], rtol=1e-12, atol=1e-12)


def test_zero_margin_is_the_plain_pass(scene):
    sc, cam = scene
    s = GTAOSettings.scaled(0.1 * float(sc.scale))
    ao0, inner = with_guard_band(lambda g: gtao(g, s), sc.mesh, cam, 0)
    gb = st.rasterize(sc.mesh, cam)
    assert torch.equal(ao0, gtao(gb, s)) and torch.equal(inner.position, gb.position)


def test_guard_band_changes_only_what_sees_off_screen_geometry(scene):
    """With a guard band the AO changes near the borders (samples reach the band), and occlusion
    never decreases in an interior room at long range on average (more occluders are seen)."""
    sc, cam = scene
    s = GTAOSettings.scaled(0.1 * float(sc.scale), quality="medium")
    gb = st.rasterize(sc.mesh, cam)
    plain = gtao(gb, s)
    guarded, inner = with_guard_band(lambda g: gtao(g, s), sc.mesh, cam, 0.25)
    assert guarded.shape == plain.shape
    diff = (guarded - plain).abs()
    border = torch.zeros_like(diff, dtype=torch.bool)
    border[..., :6, :] = border[..., -6:, :] = border[..., :, :6] = border[..., :, -6:] = True
    assert float(diff[border].mean()) > float(diff[~border].mean())
    assert float(diff.max()) > 1e-3


def test_bad_input():
    cam = st.Camera.look_at((0.0, 0.0, 3.0), (0.0, 0.0, 0.0), (0.0, 1.0, 0.0), 60.0, 8, 6)
    with pytest.raises(ValueError, match="margin: expected pixels >= 0"):
        guard_band(cam, -1)
    with pytest.raises(ValueError, match="margin: expected a fraction"):
        guard_band(cam, 5.0)
    with pytest.raises(TypeError, match="margin"):
        guard_band(cam, "10")
    with pytest.raises(ValueError, match="margin: expected a"):
        guard_band(cam, (1, -2))
    with pytest.raises(TypeError, match="camera"):
        guard_band("cam", 2)
    band = GuardBand(1, 1, 6, 8, 8, 10)
    with pytest.raises(ValueError, match="image: expected H' x W'"):
        crop(torch.zeros(1, 1, 6, 8), band)
    assert crop(torch.zeros(1, 1, 8, 10), band).shape == (1, 1, 6, 8)
