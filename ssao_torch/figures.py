"""Re-render the figures of the source report (Deckers, *SSAO in a Deferred Pipeline*) on the bundled Sponza.

Figures (PNG, 8-bit, in ``out_dir``):

* ``fig1_short_range.png``, ``fig2_medium_range.png``, ``fig3_long_range.png`` — SSAO at the
  short / medium / long radius presets (0.02 / 0.05 / 0.10 × the scene's ``scale``, bias 0.05·r),
  hemisphere kernel, smooth range check, with the report's fused 4-tap blur applied.
* ``fig4_range_check_v1.png``, ``fig5_range_check_v2.png`` — the two range checks at the long
  radius. The report does not spell them out; we take its reference's (Chapman) hard check
  ``[|p.z − z_s| < radius]`` as version 1 and LearnOpenGL's ``smoothstep(0, 1, radius / |p.z − z_s|)``
  as version 2 (``range_check="hard"`` / ``"smooth"``).
* ``fig6_shaded_128_lights.png`` — deferred Blinn–Phong shading with 128 seeded random point
  lights, ambient × (4-tap blurred) AO, ACES tone map, sRGB ("Shiny!").
* ``kernel_hemisphere_vs_sphere.png`` — short radius, no range check: hemisphere | Crytek sphere
  (both bias 0.05·r) | sphere without bias; ``figures.json`` records the mean AO on flat pixels
  (the report: sphere sampling leaves flat walls about 50 % occluded — half the sphere lies behind
  the plane; the bias spares the shortest samples).
* ``blurs.png`` — raw SSAO | 4-tap | LearnOpenGL 4×4 box | depth+normal cross-bilateral.
* ``temporal.png`` — one frame | 8 frames accumulated with a new noise rotation each (static
  camera) | the disocclusion mask (red = history rejected) after a camera step.

Usage::

    ssao-torch figures --out out/figures [--width 512 --height 384]
    python experiments/report_figures.py --out out/figures   # the same, more options

:func:`render_report_figures` is the entry point either way.
"""
from __future__ import annotations

import argparse
import json
import logging
import time
from pathlib import Path

import torch
import torch.nn.functional as F

from ._io import atomic_write_text, path_under
from .blur import bilateral_blur, blur_4tap, box_blur_4x4, temporal_accumulate
from .camera import Camera
from .images import hstack, save_png
from .kernel import noise_tile
from .raster import rasterize
from .scenes import load_scene
from .shading import random_lights, render_shaded_frame
from .ssao import ssao

log = logging.getLogger("ssao_torch.figures")

#: Radius presets as multiples of the scene's ``scale`` (bias = 0.05·radius, LearnOpenGL's ratio);
#: the CLI's ``ssao`` subcommand uses the same presets.
RANGES = {"short": 0.02, "medium": 0.05, "long": 0.10}


def _flat_mask(gb) -> torch.Tensor:
    """``(B, 1, H, W)`` pixels whose 9×9 neighbourhood is covered and shares one normal (flat walls)."""
    m = gb.mask.to(gb.normal.dtype)
    cov = F.avg_pool2d(m, 9, stride=1, padding=4, count_include_pad=True) > 0.999
    mean_n = F.avg_pool2d(gb.normal, 9, stride=1, padding=4, count_include_pad=True)
    return cov & (mean_n.norm(dim=1, keepdim=True) > 0.999) & gb.mask


def render_report_figures(out_dir, width: int = 512, height: int = 384, *, scene: str = "sponza", view: int = 0,
                          samples: int = 32, lights: int = 128, seed: int = 0, device=None) -> list[Path]:
    """Render the report's figures into ``out_dir``; returns the written files (PNGs + ``figures.json``).

    Args:
        out_dir: output folder (created).
        width, height: image size in pixels.
        scene: bundled scene name or scene TOML (default the report's Sponza).
        view: camera index of the scene.
        samples: SSAO kernel size.
        lights: number of random point lights for figure 6.
        seed: seed of the kernel, the noise tile and the light field.
        device: torch device (default CPU).
    """
    out = Path(out_dir)
    t_start = time.perf_counter()
    sc = load_scene(scene, device=device)  # a bad scene is refused before anything is created
    out.mkdir(parents=True, exist_ok=True)
    cam = sc.camera(width, height, views=[view], device=device)
    gb = rasterize(sc.mesh, cam)
    log.info("rasterized %s at %dx%d in %.1f s", sc.name, width, height, time.perf_counter() - t_start)
    mask = gb.mask
    written: list[Path] = []
    stats: dict = {"scene": sc.name, "view": view, "size": [width, height], "samples": samples, "seed": seed}

    def run(radius_frac, range_check="smooth", kernel_shape="hemisphere", noise=None, bias_frac=0.05):
        r = radius_frac * sc.scale
        return ssao(gb.position, gb.normal, cam.proj, radius=r, bias=bias_frac * r, power=1.0, samples=samples,
                    seed=seed, kernel_shape=kernel_shape, range_check=range_check, lookup="nearest", mask=mask,
                    noise=noise)

    with torch.no_grad():
        # Figures 1–3: short / medium / long range, blurred with the report's 4-tap.
        aos = {}
        for i, (name, frac) in enumerate(RANGES.items(), start=1):
            aos[name] = run(frac)
            written.append(save_png(blur_4tap(aos[name], mask)[0], path_under(out, f"fig{i}_{name}_range.png")))
            stats[f"mean_ao_{name}"] = float(aos[name][mask].mean())
        # Figures 4–5: range check version 1 (hard) vs version 2 (smooth), long range.
        v1 = run(RANGES["long"], range_check="hard")
        written.append(save_png(blur_4tap(v1, mask)[0], path_under(out, "fig4_range_check_v1.png")))
        written.append(save_png(blur_4tap(aos["long"], mask)[0], path_under(out, "fig5_range_check_v2.png")))
        stats["mean_ao_long_range_check_v1"] = float(v1[mask].mean())
        stats["mean_ao_long_range_check_v2"] = float(aos["long"][mask].mean())
        # Figure 6: deferred shading with `lights` random point lights, ambient × AO.
        lf = random_lights(lights, sc.mesh.bounds(), seed=seed, device=device)  # defaults: 1–3 unit radii
        frame = render_shaded_frame(gb, aos["medium"], lf, lights_space="world", ambient=0.15, specular=0.5,
                                    shininess=32.0, ao_blur="4tap", exposure=0.8)
        written.append(save_png(frame[0], path_under(out, f"fig6_shaded_{lights}_lights.png")))
        # Hemisphere vs sphere kernel, no range check and no bias (the "flat walls 50 % occluded"
        # remark: half the sphere lies behind a plane; a bias of 0.05·r would spare the short samples).
        hemi0 = run(RANGES["short"], range_check="none", kernel_shape="hemisphere", bias_frac=0.0)
        sph0 = run(RANGES["short"], range_check="none", kernel_shape="sphere", bias_frac=0.0)
        hemi = run(RANGES["short"], range_check="none", kernel_shape="hemisphere")
        sph = run(RANGES["short"], range_check="none", kernel_shape="sphere")
        flat = _flat_mask(gb)
        stats["flat_pixels"] = int(flat.sum())
        if flat.any():
            for key, a in (("hemisphere_bias_0.05r", hemi), ("sphere_bias_0.05r", sph),
                           ("hemisphere_bias0", hemi0), ("sphere_bias0", sph0)):
                stats[f"mean_ao_flat_{key}"] = float(a[flat].mean())
        written.append(save_png(hstack([blur_4tap(a, mask)[0] for a in (hemi, sph, sph0)]),
                            path_under(out, "kernel_hemisphere_vs_sphere.png")))
        # Blur family on the medium-range AO.
        raw = aos["medium"]
        panels = [raw, blur_4tap(raw, mask), box_blur_4x4(raw, mask),
                  bilateral_blur(raw, gb.depth, gb.normal, kernel_size=7, sigma_space=2.0, mask=mask)]
        written.append(save_png(hstack([p[0] for p in panels]), path_under(out, "blurs.png")))
        # Temporal accumulation: static camera, a new noise rotation per frame; then a camera step.
        frames = 8
        hist = None
        for k in range(frames):
            ao_k = run(RANGES["medium"], noise=noise_tile(seed + 1 + k, device=device))
            alpha = 1.0 / (k + 1)
            hist, _ = temporal_accumulate(ao_k, hist, gb, cam, gb.depth if hist is not None else None, alpha=alpha)
        eye = cam.eye[0]
        spec = sc.cameras[view]
        step = torch.tensor(spec.target, dtype=torch.float64) - torch.tensor(spec.eye, dtype=torch.float64)
        side = torch.linalg.cross(step, torch.tensor(spec.up, dtype=torch.float64))
        side = side / side.norm() * 0.03 * sc.scale
        cam2 = Camera.look_at(eye.double().cpu() + side, torch.tensor(spec.target, dtype=torch.float64) + side,
                              spec.up, spec.fov_y, width, height, near=sc.near, far=sc.far, device=device)
        gb2 = rasterize(sc.mesh, cam2)
        ao2 = ssao(gb2.position, gb2.normal, cam2.proj, radius=RANGES["medium"] * sc.scale,
                   bias=0.05 * RANGES["medium"] * sc.scale, samples=samples, seed=seed, range_check="smooth",
                   lookup="nearest", mask=gb2.mask, noise=noise_tile(seed + 1 + frames, device=device))
        hist2, valid2 = temporal_accumulate(ao2, hist, gb2, cam, gb.depth, alpha=0.1)
        rejected = gb2.mask & ~valid2
        vis = hist2[0].expand(3, -1, -1).clone()
        vis[0] = torch.where(rejected[0, 0], torch.ones_like(vis[0]), vis[0])
        vis[1:] = torch.where(rejected[0], torch.zeros_like(vis[1:]), vis[1:])
        one = run(RANGES["medium"], noise=noise_tile(seed + 1, device=device))
        written.append(save_png(hstack([one[0], hist[0], vis]), path_under(out, "temporal.png")))
        # noise on flat pixels (where the AO has no geometric detail): the residual of a 4×4 box blur
        sel = flat if flat.any() else mask
        stats["temporal_flat_noise_std_1_frame"] = float((one - box_blur_4x4(one, mask))[sel].std())
        stats[f"temporal_flat_noise_std_{frames}_frames"] = float((hist - box_blur_4x4(hist, mask))[sel].std())
        stats["temporal_rejected_fraction_after_step"] = float(rejected.sum() / gb2.mask.sum())
    stats["seconds"] = time.perf_counter() - t_start
    jp = atomic_write_text(path_under(out, "figures.json"), json.dumps(stats, indent=2))
    written.append(jp)
    log.info("wrote %d files to %s in %.1f s", len(written), out, stats["seconds"])
    return written


def main(argv=None) -> list[Path]:
    from .cli import nonnegative_int, positive_int

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="out/figures")
    ap.add_argument("--width", type=positive_int, default=512)
    ap.add_argument("--height", type=positive_int, default=384)
    ap.add_argument("--scene", default="sponza")
    ap.add_argument("--view", type=nonnegative_int, default=0)
    ap.add_argument("--samples", type=positive_int, default=32)
    ap.add_argument("--lights", type=positive_int, default=128)
    ap.add_argument("--seed", type=nonnegative_int, default=0)
    ap.add_argument("--device", default=None)
    a = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    paths = render_report_figures(a.out, a.width, a.height, scene=a.scene, view=a.view, samples=a.samples,
                                  lights=a.lights, seed=a.seed, device=a.device)
    for p in paths:
        print(p)
    return paths
