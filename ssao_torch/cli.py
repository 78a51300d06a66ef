"""``ssao-torch``: the command line.

Subcommands (each reads an experiment config, ``configs/*.toml``; ``--scene`` overrides its scene):

* ``gbuffer``   rasterize the scene's views, write depth / normal / position PNGs
* ``ssao``      SSAO PNGs at the short / medium / long range presets (report figures 1–3)
* ``reference`` ray-traced AO (Embree) PNG + npz
* ``fit``       fit radius / bias / power to the reference, write a run folder with a report
* ``shade``     deferred shading with 128 random point lights, AO on the ambient term
* ``figures``   the source report's figures on the bundled Sponza
* ``demo``      the whole pipeline on Sponza: G-buffer → SSAO → reference → fit → report

Run ``ssao-torch <subcommand> --help`` for options.
"""
from __future__ import annotations

import argparse
import logging
import sys
import time
from pathlib import Path

from .figures import RANGES as RANGE_PRESETS  # radius presets, multiples of the scene's scale

log = logging.getLogger("ssao_torch.cli")
DEFAULT_CONFIG = "demo"


def _load_cfg(args):
    from .config import load_config

    cfg = load_config(args.config)
    if getattr(args, "scene", None):
        cfg = cfg.replace(data={"scenes": [{"scene": args.scene}], "test_scenes": []})
    if getattr(args, "width", None) or getattr(args, "height", None):
        cfg = cfg.replace(data={"width": args.width or cfg.data.width, "height": args.height or cfg.data.height})
    return cfg


def _view_ids(args, batch: int) -> list[int]:
    """The scene camera index of each rendered view (for file names)."""
    return list(args.views) if args.views else list(range(batch))


def _scene_and_gbuffer(cfg, views=None):
    from .raster import rasterize
    from .scenes import load_scene

    scene = load_scene(cfg.data.scenes[0].scene)
    cam = scene.camera(cfg.data.width, cfg.data.height, views=views)
    t0 = time.perf_counter()
    gb = rasterize(scene.mesh, cam)
    log.info("rasterized %s: %d views at %dx%d, %d triangles in %.2f s", scene.name, cam.batch_size,
             cam.width, cam.height, scene.mesh.num_faces, time.perf_counter() - t0)
    return scene, gb


def cmd_gbuffer(args) -> list[Path]:
    from .images import depth_to_rgb, normal_to_rgb, position_to_rgb, save_png

    cfg = _load_cfg(args)
    scene, gb = _scene_and_gbuffer(cfg, views=args.views)
    out = Path(args.out)
    written = []
    for b in range(gb.batch_size):
        stem = f"{scene.name}_view{_view_ids(args, gb.batch_size)[b]}"
        written += [save_png(depth_to_rgb(gb.depth[b], gb.mask[b]), out / f"{stem}_depth.png"),
                    save_png(normal_to_rgb(gb.normal[b], gb.mask[b]), out / f"{stem}_normal.png"),
                    save_png(position_to_rgb(gb.position[b], gb.mask[b]), out / f"{stem}_position.png")]
    return written


def _ssao_images(cfg, scene, gb, presets):
    from .ssao import ssao

    imgs = {}
    for name in presets:
        r = RANGE_PRESETS[name] * scene.scale
        t0 = time.perf_counter()
        imgs[name] = ssao(gb.position, gb.normal, gb.camera.proj, radius=r, bias=0.05 * r, power=1.0,
                          samples=cfg.ssao.samples, seed=cfg.ssao.kernel_seed, kernel_shape=cfg.ssao.kernel_shape,
                          range_check=cfg.ssao.range_check, lookup="nearest", mask=gb.mask)
        log.info("ssao %s (radius %.3g) in %.2f s", name, r, time.perf_counter() - t0)
    return imgs


def cmd_ssao(args) -> list[Path]:
    from .images import save_png

    cfg = _load_cfg(args)
    scene, gb = _scene_and_gbuffer(cfg, views=args.views)
    presets = list(RANGE_PRESETS) if args.preset == "all" else [args.preset]
    out = Path(args.out)
    written = []
    for name, ao in _ssao_images(cfg, scene, gb, presets).items():
        for b, v in enumerate(_view_ids(args, ao.shape[0])):
            written.append(save_png(ao[b], out / f"{scene.name}_view{v}_ssao_{name}.png"))
    return written


def _reference(cfg, scene, gb, spp=None):
    from .reference import reference_ao

    d = cfg.reference.distance * scene.scale
    t0 = time.perf_counter()
    ao, err = reference_ao(scene.mesh, gb, d, spp=spp or cfg.reference.spp, seed=cfg.reference.seed,
                           cache_dir=cfg.reference.cache_dir or None, return_stderr=True)
    log.info("reference AO (d = %.3g, %d spp) in %.2f s", d, spp or cfg.reference.spp, time.perf_counter() - t0)
    return ao, err


def cmd_reference(args) -> list[Path]:
    from .reference import write_reference_outputs

    cfg = _load_cfg(args)
    scene, gb = _scene_and_gbuffer(cfg, views=args.views)
    ao, err = _reference(cfg, scene, gb, spp=args.spp)
    meta = {"scene": scene.name, "max_distance": cfg.reference.distance * scene.scale,
            "spp": args.spp or cfg.reference.spp, "seed": cfg.reference.seed, "views": args.views}
    out = write_reference_outputs(ao, err, Path(args.out), f"{scene.name}_reference", metadata=meta,
                                  view_ids=_view_ids(args, ao.shape[0]))
    return [p for v in out.values() for p in (v if isinstance(v, list) else [v])]


def cmd_fit(args) -> list[Path]:
    from .fit import run_fit

    run_fit(args.config, Path(args.out), resume=args.resume)
    report = Path(args.out) / "report.md"
    print(f"fit finished: {report}")
    return [report]


def cmd_shade(args) -> list[Path]:
    from .shading import random_lights, render_shaded_frame
    from .images import save_png

    cfg = _load_cfg(args)
    scene, gb = _scene_and_gbuffer(cfg, views=args.views)
    ao = _ssao_images(cfg, scene, gb, ["medium"])["medium"]
    lights = random_lights(args.lights, scene.mesh.bounds(), seed=args.seed)
    img = render_shaded_frame(gb, ao, lights, lights_space="world")
    out = Path(args.out)
    return [save_png(img[b], out / f"{scene.name}_view{v}_shaded.png") for b, v in enumerate(_view_ids(args, img.shape[0]))]


def cmd_figures(args) -> list[Path]:
    from .figures import render_report_figures

    return list(render_report_figures(Path(args.out), width=args.width or 512, height=args.height or 384))


#: Resolution of the demo's images (the fit itself runs at the config's, smaller, resolution).
DEMO_IMAGE_SIZE = (512, 384)


def _demo_comparison(cfg, out: Path, fit_dir: Path) -> list[Path]:
    """Reference | SSAO with baseline constants | SSAO with the fitted ones | |error|, on view 0 at
    :data:`DEMO_IMAGE_SIZE` (hard shader, the config's blur), with the MAE of each logged."""
    import json

    import torch

    from .dataset import ViewSet
    from .fit import baseline_params, evaluate_params
    from .images import heatmap, hstack, save_png

    scene, gb = _scene_and_gbuffer(cfg, views=[0])
    ref, err = _reference(cfg, scene, gb)
    d = cfg.reference.distance * scene.scale
    views = ViewSet(gbuffer=gb, reference=ref, stderr=err, distance=torch.tensor([d], dtype=ref.dtype),
                    scenes=(scene.name,), views=(0,))
    fitted = json.loads((fit_dir / "params.json").read_text())["fitted"]
    values = {"radius": fitted["radius_over_d"], "bias": fitted["bias_over_d"], "power": fitted["power"],
              "strength": fitted["strength"]}
    m0, ao0 = evaluate_params(baseline_params(), views, cfg)
    m1, ao1 = evaluate_params(values, views, cfg)
    log.info("view 0 at %dx%d: MAE baseline %.4f -> fitted %.4f", gb.width, gb.height, m0["mae"], m1["mae"])
    panel = hstack([ref[0], ao0[0], ao1[0], heatmap((ao1[0] - ref[0]).abs() * gb.mask[0])])
    return [save_png(panel, out / f"{scene.name}_reference_baseline_fitted_error.png")]


def cmd_demo(args) -> list[Path]:
    out = Path(args.out)
    W, H = DEMO_IMAGE_SIZE
    ns = argparse.Namespace(config=args.config, scene=None, width=W, height=H, views=[0], out=out / "gbuffer",
                            preset="all", spp=None, resume=False, lights=128, seed=0)
    written = cmd_gbuffer(ns)
    ns.out = out / "ssao"
    written += cmd_ssao(ns)
    ns.out = out / "reference"
    written += cmd_reference(ns)
    written += cmd_fit(argparse.Namespace(config=args.config, out=out / "fit", resume=False))
    written += _demo_comparison(_load_cfg(ns), out / "compare", out / "fit")
    ns.out = out / "shade"
    written += cmd_shade(ns)
    print(f"demo finished; report: {out / 'fit' / 'report.md'}; "
          f"reference vs SSAO: {out / 'compare'}")
    return written


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="ssao-torch", description=__doc__.split("\n\n")[0])
    p.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = p.add_subparsers(dest="command", required=True)

    def add(name, fn, help_, *, scene=True):
        sp = sub.add_parser(name, help=help_, description=help_)
        sp.set_defaults(func=fn)
        sp.add_argument("--config", default=DEFAULT_CONFIG,
                        help="experiment config: a path or a name in configs/ (default: %(default)s)")
        if scene:
            sp.add_argument("--scene", help="bundled scene name or scene TOML (overrides the config's first scene)")
            sp.add_argument("--width", type=int, help="image width (overrides the config)")
            sp.add_argument("--height", type=int, help="image height (overrides the config)")
            sp.add_argument("--views", type=int, nargs="+", help="camera indices (default: all)")
        return sp

    sp = add("gbuffer", cmd_gbuffer, "rasterize and write depth/normal/position PNGs")
    sp.add_argument("--out", default="out/gbuffer")
    sp = add("ssao", cmd_ssao, "write SSAO PNGs at the range presets")
    sp.add_argument("--out", default="out/ssao")
    sp.add_argument("--preset", choices=[*RANGE_PRESETS, "all"], default="all")
    sp = add("reference", cmd_reference, "ray-trace the reference AO (PNG + npz)")
    sp.add_argument("--out", default="out/reference")
    sp.add_argument("--spp", type=int, help="rays per pixel (overrides the config)")
    sp = add("fit", cmd_fit, "fit SSAO parameters to the reference", scene=False)
    sp.add_argument("--out", required=True, help="run folder")
    sp.add_argument("--resume", action="store_true", help="continue from RUN_DIR/checkpoint.pt")
    sp = add("shade", cmd_shade, "deferred shading with random point lights")
    sp.add_argument("--out", default="out/shade")
    sp.add_argument("--lights", type=int, default=128)
    sp.add_argument("--seed", type=int, default=0)
    sp = sub.add_parser("figures", help="render the source report's figures on Sponza")
    sp.set_defaults(func=cmd_figures)
    sp.add_argument("--out", default="out/figures")
    sp.add_argument("--width", type=int)
    sp.add_argument("--height", type=int)
    sp = sub.add_parser("demo", help="the whole pipeline on the bundled Sponza")
    sp.set_defaults(func=cmd_demo)
    sp.add_argument("--config", default=DEFAULT_CONFIG)
    sp.add_argument("--out", default="out/demo")
    return p


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="%(asctime)s %(name)s %(levelname)s: %(message)s", datefmt="%H:%M:%S")
    logging.getLogger("jax").setLevel(logging.WARNING)  # its backend probing is not news
    try:
        written = args.func(args)
    except (ValueError, TypeError, FileNotFoundError) as e:
        log.error("%s", e)
        return 2
    for p in written:
        log.info("wrote %s", p)
    return 0


if __name__ == "__main__":
    sys.exit(main())
