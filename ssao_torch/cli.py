"""``ssao-torch``: the command line.

Subcommands (each reads an experiment config, ``configs/*.toml``; ``--scene`` overrides its scene):

* ``gbuffer``   rasterize the scene's views, write depth / normal / position PNGs
* ``ssao``      SSAO PNGs at the short / medium / long range presets (report figures 1–3)
* ``reference`` ray-traced AO (Embree) PNG + npz; ``--fill-cache`` (implied under ``torchrun``):
  fill the reference cache for every view of the config instead, sharded over the ranks
* ``fit``       fit radius / bias / power to the reference, write a run folder with a report
* ``shade``     deferred shading with 128 random point lights, AO on the ambient term
* ``figures``   the source report's figures on the bundled Sponza
* ``evaluate``  a run's fitted constants on any scene: MAE / RMSE per view against the reference
* ``export``    a run folder → self-contained GLSL shaders + C header (:mod:`ssao_torch.export`)
* ``verify``    run an export on the real OpenGL driver against ``ssao()`` (exit 1 below threshold)
* ``demo``      the whole pipeline on Sponza: G-buffer → SSAO → reference → fit → export → verify

Run ``ssao-torch <subcommand> --help`` for options.

``fit`` and ``reference`` also run under ``torchrun`` (``torchrun --nproc_per_node N -m
ssao_torch.cli fit --config ... --out RUN``; :mod:`ssao_torch.fit.distributed`): the views are
sharded over the ranks, rank 0 alone writes the run folder and prints; an error is printed once,
by rank 0, and every rank exits with status 2 (130 when interrupted).

Exit status: 0 done; 2 a usage or input mistake (bad option, config, scene file or output folder:
one line ``ssao-torch: error: <message>`` on stderr, ``-v`` adds the traceback); 130 interrupted
(Ctrl-C; ``fit`` prints the command that resumes it). Every output file lands inside ``--out``
(:func:`ssao_torch._io.path_under`); names taken from scene files and configs are file-name stems.
"""
from __future__ import annotations

import argparse
import logging
import shlex
import sys
import time
from pathlib import Path

from . import __version__
from ._io import check_stem, path_under
from .figures import RANGES as RANGE_PRESETS  # radius presets, multiples of the scene's scale

log = logging.getLogger("ssao_torch.cli")
DEFAULT_CONFIG = "demo"
PROG = "ssao-torch"

#: Exit statuses: a user mistake (argparse's convention) and an interrupted run (128 + SIGINT).
EXIT_USAGE = 2
EXIT_INTERRUPTED = 130

#: What counts as a user mistake (one line, exit 2) rather than a bug (traceback): the library's
#: argument errors (``RunFolderError``/``CheckpointError`` of the fit are ``ValueError``\ s) and
#: operating-system errors on the paths the user named (``PermissionError`` on ``--out``, ...).
USER_ERRORS = (ValueError, TypeError, OSError)


def _gl_errors() -> tuple:
    try:
        from .export import GLUnavailableError
    except ImportError:  # pragma: no cover - export is part of the package
        return ()
    return (GLUnavailableError,)


GL_ERRORS = _gl_errors()


# ------------------------------------------------------------------------------ option types
def _int_type(minimum: int):
    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer >= {minimum}, got {text!r}") from None
        if v < minimum:
            raise argparse.ArgumentTypeError(f"expected an integer >= {minimum}, got {text!r}")
        return v

    parse.__name__ = f"int>={minimum}"
    return parse


#: argparse ``type=`` functions: ``0`` (or ``-1``) is refused with exit 2, never taken for "unset".
positive_int = _int_type(1)
nonnegative_int = _int_type(0)


class Interrupted(Exception):
    """A command stopped by Ctrl-C after writing a consistent state (the fit's run folder)."""


# ------------------------------------------------------------------------------ helpers
def _out_dir(args, *parts: str) -> Path:
    """``--out`` (a folder, created by the writers), or a sub-folder of it."""
    return path_under(Path(args.out), *parts) if parts else Path(args.out)


def _check_out(out) -> None:
    """Refuse an ``--out`` that cannot be a folder before any work is done."""
    if str(out) == "":
        raise ValueError("--out: expected a folder path, got ''")
    p = Path(out)
    if p.exists() and not p.is_dir():
        raise ValueError(f"--out: {str(p)!r} exists and is not a folder")
    for parent in p.parents:
        if parent.exists():
            if not parent.is_dir():
                raise ValueError(f"--out: {str(parent)!r} exists and is not a folder")
            break


def _load_cfg(args):
    from .fit import load_config

    cfg = load_config(args.config)
    if getattr(args, "scene", None) is not None:
        try:
            cfg = cfg.replace(data={"scenes": [{"scene": args.scene}], "test_scenes": []})
        except ValueError as e:
            raise ValueError(f"--scene: {e}") from e
    w, h = getattr(args, "width", None), getattr(args, "height", None)
    if w is not None or h is not None:
        try:
            cfg = cfg.replace(data={"width": cfg.data.width if w is None else w,
                                    "height": cfg.data.height if h is None else h})
        except ValueError as e:
            raise ValueError(f"--width/--height: {e}") from e
    return cfg


def _view_ids(args, batch: int) -> list[int]:
    """The scene camera index of each rendered view (for file names)."""
    return list(args.views) if args.views is not None else list(range(batch))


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


def _stem(scene, *suffix) -> str:
    """An output file-name stem ``<scene>_...`` (the scene name is checked again: it came from a file)."""
    return check_stem("_".join([scene.name, *map(str, suffix)]), "scene name")


# ------------------------------------------------------------------------------ subcommands
def cmd_gbuffer(args) -> list[Path]:
    from .images import depth_to_rgb, normal_to_rgb, position_to_rgb, save_png

    cfg = _load_cfg(args)
    scene, gb = _scene_and_gbuffer(cfg, views=args.views)
    out = _out_dir(args)
    written = []
    for b in range(gb.batch_size):
        stem = _stem(scene, f"view{_view_ids(args, gb.batch_size)[b]}")
        written += [save_png(depth_to_rgb(gb.depth[b], gb.mask[b]), path_under(out, f"{stem}_depth.png")),
                    save_png(normal_to_rgb(gb.normal[b], gb.mask[b]), path_under(out, f"{stem}_normal.png")),
                    save_png(position_to_rgb(gb.position[b], gb.mask[b]), path_under(out, f"{stem}_position.png"))]
    return written


def _ssao_images(cfg, scene, gb, presets):
    """Classic SSAO of ``gb`` at the range presets with the config's settings (S, kernel pattern /
    seed / shape, range check; radius = preset × scale, bias = 0.05 radius, power 1, nearest)."""
    from .ssao import ssao

    imgs = {}
    for name in presets:
        r = RANGE_PRESETS[name] * scene.scale
        t0 = time.perf_counter()
        imgs[name] = ssao(gb, cfg.ssao.settings.replace(radius=r, bias=0.05 * r, power=1.0, lookup="nearest"))
        log.info("ssao %s (radius %.3g) in %.2f s", name, r, time.perf_counter() - t0)
    return imgs


def _fitted_views(args, *, with_reference: bool):
    """The scene's views (``--scene`` or the run's first scene) with the fitted parameters of
    ``--params``: returns ``(cfg, scene, views, values, d)``; ``d`` is ``--distance`` or the run's
    ``distance_over_scale`` × the scene's scale."""
    import math

    import torch

    from .export import load_params
    from .fit.config import config_from_dict
    from .fit.dataset import ViewSet

    params = load_params(args.params)
    try:
        cfg = config_from_dict(params["config"])
        values = _fitted_values(params, cfg)
    except (KeyError, TypeError) as e:
        raise ValueError(f"--params: {args.params}: not a params.json of ssao-torch fit ({e})") from None
    cfg = cfg.replace(data={"scenes": [{"scene": args.scene or cfg.data.scenes[0].scene}], "test_scenes": []})
    w, h = getattr(args, "width", None), getattr(args, "height", None)
    if w is not None or h is not None:
        cfg = cfg.replace(data={"width": cfg.data.width if w is None else w, "height": cfg.data.height if h is None else h})
    scene, gb = _scene_and_gbuffer(cfg, views=args.views)
    d = cfg.reference.distance * scene.scale if args.distance is None else float(args.distance)
    if not (math.isfinite(d) and d > 0):
        raise ValueError(f"--distance: expected a finite number > 0 (world units), got {args.distance!r}")
    if with_reference:
        ref, err = _reference(cfg, scene, gb, distance=d)
    else:
        ref = torch.ones_like(gb.depth)
        err = torch.zeros_like(gb.depth)
    wide, band = _guard(cfg, scene, gb)
    views = ViewSet(gbuffer=gb, reference=ref.to(gb.position.dtype), stderr=err.to(gb.position.dtype),
                    distance=torch.full((gb.batch_size,), d, dtype=gb.position.dtype),
                    scenes=(scene.name,) * gb.batch_size, views=tuple(_view_ids(args, gb.batch_size)),
                    guard_gbuffer=wide, guard_band=band)
    return cfg, scene, views, values, d


def _fitted_values(params: dict, cfg) -> dict:
    """The relative values of a run's ``params.json`` ``"fitted"`` block, checked: the six GTAO
    settings for a GTAO run (:func:`~ssao_torch.fit.gtao_params.gtao_values_from_block`), else the
    four SSAO scalars with a learned ``kernel``/``weights`` when fitted
    (:func:`~ssao_torch.fit.params.values_from_block`, S and the kernel shape from the run's config)."""
    f = params["fitted"]
    if params.get("estimator") == "gtao":
        from .fit.gtao_params import gtao_values_from_block

        return gtao_values_from_block(f, name="--params: fitted")
    from .fit.params import values_from_block

    return values_from_block(f, name="--params: fitted", kernel_shape=cfg.ssao.kernel_shape, samples=cfg.ssao.samples)


def _guard(cfg, scene, gb):
    """The guard band's wide G-buffer of ``gb``'s views and the band with ``[data] guard_band`` set
    (as the fitter's data set renders it), else ``(None, None)``."""
    if not getattr(cfg.data, "guard_band", 0):
        return None, None
    from .guard import rasterize_guarded

    return rasterize_guarded(scene.mesh, gb.camera, cfg.data.guard_band)


def cmd_ssao(args) -> list[Path]:
    from .images import save_png

    if getattr(args, "params", None) is not None:  # the fitted constants of a run, on any scene (hard shader + the run's blur)
        from .fit import evaluate_params

        cfg, scene, views, values, d = _fitted_views(args, with_reference=False)
        _, ao = evaluate_params(values, views, cfg)
        out = _out_dir(args)
        return [save_png(ao[b], path_under(out, f"{_stem(scene, f'view{v}', 'ssao', 'fitted')}.png"))
                for b, v in enumerate(views.views)]
    cfg = _load_cfg(args)
    scene, gb = _scene_and_gbuffer(cfg, views=args.views)
    presets = list(RANGE_PRESETS) if args.preset == "all" else [args.preset]
    out = _out_dir(args)
    written = []
    for name, ao in _ssao_images(cfg, scene, gb, presets).items():
        for b, v in enumerate(_view_ids(args, ao.shape[0])):
            written.append(save_png(ao[b], path_under(out, f"{_stem(scene, f'view{v}', 'ssao', name)}.png")))
    return written


def _reference(cfg, scene, gb, spp=None, distance=None):
    """The reference AO of ``gb``'s views, each view traced (and cached) on its own — the same
    entries the fitter uses (:mod:`ssao_torch.fit.dataset`), so ``reference``, ``evaluate`` and a
    fit agree on every view whichever views are asked for together."""
    import torch

    from .cache import cached_reference_ao, load_reference, reference_key
    from .reference import make_tracer

    spp = cfg.reference.spp if spp is None else spp
    d = cfg.reference.distance * scene.scale if distance is None else distance
    cache = cfg.reference.cache_dir or None
    t0 = time.perf_counter()
    tracer, aos, errs = [], [], []
    for b in range(gb.batch_size):
        g = gb[b]
        hit = None
        if cache is not None:  # a hit builds no BVH; the misses share one
            hit = load_reference(cache, *reference_key(scene.mesh, g, d, spp, cfg.reference.seed), dtype=g.bary.dtype,
                                 device=g.bary.device)
        if hit is None:
            if not tracer:
                tracer.append(make_tracer(scene.mesh))
            hit = cached_reference_ao(scene.mesh, g, d, spp=spp, seed=cfg.reference.seed, cache_dir=cache,
                                      return_stderr=True, tracer=tracer[0])
        aos.append(hit[0])
        errs.append(hit[1])
    log.info("reference AO (d = %.3g, %d spp, %d views) in %.2f s", d, spp, gb.batch_size, time.perf_counter() - t0)
    return torch.cat(aos), torch.cat(errs)


def _dist_config(args, *, what: str):
    """The config on every rank of a distributed run (``args._dist``), a load error on any rank
    refused on all of them (one message, printed by rank 0)."""
    from .fit.distributed import SINGLE

    ctx = getattr(args, "_dist", SINGLE)
    cfg, err = None, None
    try:
        cfg = _load_cfg(args)
    except USER_ERRORS as e:
        err = f"{what}: {_one_line(e)}"
    ctx.agree(err)
    return cfg


def cmd_fill_cache(args) -> list[Path]:
    """Every view's G-buffer and reference into ``reference.cache_dir``, sharded over the ranks."""
    from .fit.distributed import fill_reference_cache

    for opt in ("views", "spp"):
        if getattr(args, opt, None) is not None:
            raise ValueError(f"--{opt}: not used when filling the cache (every view of the config at its "
                             f"reference.spp is cached; the fit reads exactly those)")
    from .fit.distributed import SINGLE

    ctx = getattr(args, "_dist", SINGLE)
    cfg = _dist_config(args, what="--config")
    res = fill_reference_cache(cfg, ctx)
    if ctx.is_main:
        print(f"reference cache {cfg.reference.cache_dir}: {res['views']} views on {ctx.world_size} rank(s), "
              f"views per rank {[len(v) for v in res['views_per_rank']]}")
    return []


def cmd_reference(args) -> list[Path]:
    from .images import write_reference_outputs

    from .fit.distributed import SINGLE

    if getattr(args, "fill_cache", False) or getattr(args, "_dist", SINGLE).enabled:
        return cmd_fill_cache(args)
    cfg = _load_cfg(args)
    scene, gb = _scene_and_gbuffer(cfg, views=args.views)
    stem = _stem(scene, "reference")
    out = _out_dir(args)
    path_under(out, f"{stem}.npz")  # the writer below places <stem>* in out
    ao, err = _reference(cfg, scene, gb, spp=args.spp)
    meta = {"scene": scene.name, "max_distance": cfg.reference.distance * scene.scale,
            "spp": cfg.reference.spp if args.spp is None else args.spp, "seed": cfg.reference.seed,
            "views": args.views}
    res = write_reference_outputs(ao, err, out, stem, metadata=meta, view_ids=_view_ids(args, ao.shape[0]))
    return [p for v in res.values() for p in (v if isinstance(v, list) else [v])]


def cmd_evaluate(args) -> list[Path]:
    """MAE / RMSE / mean error of a run's fitted constants against the (cached) reference, per view."""
    import json

    from ._io import atomic_write_text
    from .fit import evaluate_params
    from .fit.metrics import evaluate

    cfg, scene, views, values, d = _fitted_views(args, with_reference=True)
    _, ao = evaluate_params(values, views, cfg)
    ref, m = views.reference.to(ao.dtype), views.mask
    rows = []
    for b, v in enumerate(views.views):
        r = evaluate(ao[b:b + 1], ref[b:b + 1], m[b:b + 1])
        rows.append({"scene": scene.name, "view": v, **r})
    pooled = evaluate(ao, ref, m)
    print(f"{'view':<28} {'MAE':>8} {'RMSE':>8} {'mean err':>9}")
    for r in rows:
        print(f"{scene.name + '_view' + str(r['view']):<28} {r['mae']:8.4f} {r['rmse']:8.4f} {r.get('mean_error', float('nan')):9.4f}")
    print(f"{'all views':<28} {pooled['mae']:8.4f} {pooled['rmse']:8.4f} {pooled.get('mean_error', float('nan')):9.4f}"
          f"   (d = {d:.6g}, {cfg.data.width}x{cfg.data.height}, hard shader, {cfg.ssao.eval_lookup} lookup)")
    if args.out is None:
        return []
    plain = {k: (v.tolist() if hasattr(v, "tolist") else v) for k, v in values.items()}  # a learned kernel/weights
    doc = {"params": str(args.params), "scene": scene.name, "d": d, "width": cfg.data.width,
           "height": cfg.data.height, "values": plain, "views": rows, "all": pooled}
    path = path_under(Path(args.out), f"{_stem(scene, 'evaluate')}.json")
    return [atomic_write_text(path, json.dumps(doc, indent=2))]


def _resume_hint(config, out) -> str:
    import os

    prog = PROG
    if os.environ.get("WORLD_SIZE", "1") not in ("", "1") and "RANK" in os.environ:
        prog = f"torchrun --nproc_per_node {os.environ.get('LOCAL_WORLD_SIZE', os.environ['WORLD_SIZE'])} -m ssao_torch.cli"
    return (f"interrupted, resume with: {prog} fit --config {shlex.quote(str(config))} "
            f"--out {shlex.quote(str(out))} --resume")


def cmd_fit(args) -> list[Path]:
    import torch

    from .fit import load_config
    from .fit import run_fit

    ctx = getattr(args, "_dist", None)
    dtype = {None: None, "float32": torch.float32, "float64": torch.float64}[getattr(args, "dtype", None)]
    if ctx is not None and ctx.enabled:
        cfg = _dist_config(args, what="--config")
    else:
        cfg = load_config(args.config)  # a bad config is refused before the run folder is touched
    out = _out_dir(args)
    res = run_fit(cfg, out, resume=args.resume, overwrite=args.overwrite, dist=ctx, dtype=dtype,
                  progress=ctx is None or ctx.is_main)
    if getattr(res, "status", "completed") == "interrupted":
        raise Interrupted(_resume_hint(args.config, out))
    if ctx is not None and not ctx.is_main:
        return []
    report = getattr(res, "report_path", None) or path_under(out, "report.md")
    print(f"fit finished: {report}")
    return [Path(report)]


def cmd_shade(args) -> list[Path]:
    from .shading import random_lights, render_shaded_frame
    from .images import save_png

    cfg = _load_cfg(args)
    scene, gb = _scene_and_gbuffer(cfg, views=args.views)
    ao = _ssao_images(cfg, scene, gb, ["medium"])["medium"]
    lights = random_lights(args.lights, scene.mesh.bounds(), seed=args.seed)
    img = render_shaded_frame(gb, ao, lights, lights_space="world")
    out = _out_dir(args)
    return [save_png(img[b], path_under(out, f"{_stem(scene, f'view{v}', 'shaded')}.png"))
            for b, v in enumerate(_view_ids(args, img.shape[0]))]


def cmd_figures(args) -> list[Path]:
    from .figures import render_report_figures

    return list(render_report_figures(_out_dir(args), width=512 if args.width is None else args.width,
                                      height=384 if args.height is None else args.height, scene=args.scene))


def cmd_export(args) -> list[Path]:
    from .export import export_run, export_summary

    files = export_run(args.run_dir, args.out, distance=args.distance, scene=args.scene, overwrite=args.overwrite)
    print(export_summary(files))
    return list(files.values())


class VerifyFailed(Exception):
    """The exported shader differs from the torch model beyond the threshold (exit 1)."""


def cmd_verify(args) -> list[Path]:
    from .export import verify_scene

    diff = path_under(args.export_dir, "verify") if args.diff is None else Path(args.diff)
    rep = verify_scene(args.export_dir, args.scene, views=args.views, width=args.width, height=args.height,
                       depth_only=args.depth_only, diff_dir=diff, threshold=args.threshold)
    if not args.quiet:
        for line in rep.lines():
            print(line)
    print(rep.summary())
    if not rep.passed:
        raise VerifyFailed(rep.summary())
    return []


#: Resolution of the demo's images (the fit itself runs at the config's, smaller, resolution).
DEMO_IMAGE_SIZE = (512, 384)


def _demo_comparison(cfg, out: Path, fit_dir: Path) -> list[Path]:
    """Reference | SSAO with baseline constants | SSAO with the fitted ones | |error|, on view 0 at
    :data:`DEMO_IMAGE_SIZE` (hard shader, the config's blur), with the MAE of each logged."""
    import json

    import torch

    from .fit import ViewSet, baseline_params, evaluate_params
    from .fit.gtao_params import gtao_baseline_params
    from .images import heatmap, hstack, save_png

    scene, gb = _scene_and_gbuffer(cfg, views=[0])
    ref, err = _reference(cfg, scene, gb)
    d = cfg.reference.distance * scene.scale
    wide, band = _guard(cfg, scene, gb)
    views = ViewSet(gbuffer=gb, reference=ref, stderr=err, distance=torch.tensor([d], dtype=ref.dtype),
                    scenes=(scene.name,), views=(0,), guard_gbuffer=wide, guard_band=band)
    values = _fitted_values(json.loads(path_under(fit_dir, "params.json").read_text()), cfg)
    base = gtao_baseline_params() if getattr(cfg.ssao, "method", "ssao") == "gtao" else baseline_params()
    m0, ao0 = evaluate_params(base, views, cfg)
    m1, ao1 = evaluate_params(values, views, cfg)
    log.info("view 0 at %dx%d: MAE baseline %.4f -> fitted %.4f", gb.width, gb.height, m0["mae"], m1["mae"])
    panel = hstack([ref[0], ao0[0], ao1[0], heatmap((ao1[0] - ref[0]).abs() * gb.mask[0])])
    return [save_png(panel, path_under(out, f"{_stem(scene, 'reference_baseline_fitted_error')}.png"))]


def cmd_demo(args) -> list[Path]:
    from .fit import load_config

    cfg = load_config(args.config)  # refused before anything is written
    from .scenes import load_scene

    load_scene(cfg.data.scenes[0].scene)
    out = _out_dir(args)
    W, H = DEMO_IMAGE_SIZE
    ns = argparse.Namespace(config=args.config, scene=None, width=W, height=H, views=[0],
                            out=path_under(out, "gbuffer"), preset="all", spp=None, resume=False, lights=128, seed=0,
                            params=None, distance=None)
    written = cmd_gbuffer(ns)
    ns.out = path_under(out, "ssao")
    written += cmd_ssao(ns)
    ns.out = path_under(out, "reference")
    written += cmd_reference(ns)
    fit_dir = path_under(out, "fit")
    written += cmd_fit(argparse.Namespace(config=args.config, out=fit_dir, resume=False, overwrite=True))
    written += _demo_comparison(_load_cfg(ns), path_under(out, "compare"), fit_dir)
    ns.out = path_under(out, "shade")
    written += cmd_shade(ns)
    exp = path_under(out, "export")
    written += cmd_export(argparse.Namespace(run_dir=fit_dir, out=exp, distance=None, scene=None, overwrite=True))
    cmd_verify(argparse.Namespace(export_dir=exp, scene=cfg.data.scenes[0].scene, views=None, width=cfg.data.width,
                                  height=cfg.data.height, depth_only=False, diff=None, threshold=0.999, quiet=True))
    print(f"demo finished; report: {path_under(fit_dir, 'report.md')}; reference vs SSAO: {path_under(out, 'compare')}")
    return written


# ------------------------------------------------------------------------------ parser and main
def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=PROG, description=__doc__.split("\n\n")[0])
    p.add_argument("-v", "--verbose", action="store_true", help="debug logging (and tracebacks of errors)")
    p.add_argument("--version", action="version", version=f"{PROG} {__version__}")
    sub = p.add_subparsers(dest="command", required=True)

    def add(name, fn, help_, *, scene=True):
        sp = sub.add_parser(name, help=help_, description=help_)
        sp.set_defaults(func=fn)
        sp.add_argument("--config", default=DEFAULT_CONFIG,
                        help="experiment config: a path or a name in configs/ (default: %(default)s)")
        if scene:
            sp.add_argument("--scene", help="bundled scene name or scene TOML (overrides the config's first scene)")
            sp.add_argument("--width", type=positive_int, help="image width (overrides the config)")
            sp.add_argument("--height", type=positive_int, help="image height (overrides the config)")
            sp.add_argument("--views", type=nonnegative_int, nargs="+", help="camera indices (default: all)")
        return sp

    sp = add("gbuffer", cmd_gbuffer, "rasterize and write depth/normal/position PNGs")
    sp.add_argument("--out", default="out/gbuffer")
    sp = add("ssao", cmd_ssao, "write SSAO PNGs at the range presets, or with a run's fitted constants")
    sp.add_argument("--out", default="out/ssao")
    sp.add_argument("--params", help="RUN_DIR or RUN_DIR/params.json: render the fitted constants instead of the presets")
    sp.add_argument("--distance", type=float, help="with --params: d in world units (default: the run's d/scale × the scene's scale)")
    sp.add_argument("--preset", choices=[*RANGE_PRESETS, "all"], default="all")
    sp = add("reference", cmd_reference, "ray-trace the reference AO (PNG + npz), or fill the cache (--fill-cache)")
    sp.add_argument("--out", default="out/reference")
    sp.add_argument("--spp", type=positive_int, help="rays per pixel (overrides the config)")
    sp.add_argument("--fill-cache", action="store_true",
                    help="cache the G-buffer and reference of every view of the config (train and test) instead of "
                         "writing images; implied under torchrun, where the views are sharded over the ranks")
    sp = add("fit", cmd_fit, "fit SSAO parameters to the reference", scene=False)
    sp.add_argument("--out", required=True, help="run folder")
    g = sp.add_mutually_exclusive_group()
    g.add_argument("--resume", action="store_true", help="continue from RUN_DIR/checkpoint.pt")
    g.add_argument("--overwrite", action="store_true", help="replace the run folder's previous results")
    sp.add_argument("--dtype", choices=["float32", "float64"],
                    help="float type of the fit (default: float32; the optimistix solvers keep their state in "
                         "float64 and evaluate the residual in fit.residual_dtype, 'auto' = this)")
    sp = add("evaluate", cmd_evaluate, "MAE/RMSE of a run's fitted constants against the reference, per view",
             scene=True)
    sp.add_argument("--params", required=True, help="RUN_DIR or RUN_DIR/params.json")
    sp.add_argument("--distance", type=float, help="d in world units (default: the run's d/scale × the scene's scale)")
    sp.add_argument("--out", help="folder for <scene>_evaluate.json (default: print only)")
    sp = add("shade", cmd_shade, "deferred shading with random point lights")
    sp.add_argument("--out", default="out/shade")
    sp.add_argument("--lights", type=positive_int, default=128)
    sp.add_argument("--seed", type=nonnegative_int, default=0)
    sp = sub.add_parser("figures", help="render the source report's figures on Sponza")
    sp.set_defaults(func=cmd_figures)
    sp.add_argument("--out", default="out/figures")
    sp.add_argument("--width", type=positive_int, help="image width (default 512)")
    sp.add_argument("--height", type=positive_int, help="image height (default 384)")
    sp.add_argument("--scene", default="sponza", help="bundled scene name or scene TOML (default: %(default)s)")
    sp = sub.add_parser("export", help="export a fitted run as GLSL shaders + a C header",
                        description="write ssao.frag, ssao_blur.frag, ssao_constants.h, settings.json and a "
                                    "README into --out (a new folder), with the run's constants baked in")
    sp.set_defaults(func=cmd_export)
    sp.add_argument("run_dir", help="run folder of `ssao-torch fit` (holds params.json)")
    sp.add_argument("--out", required=True, help="export folder (created; must not exist or be empty)")
    g = sp.add_mutually_exclusive_group()
    g.add_argument("--distance", type=float, help="d in world units: radius/bias = the run's multiples of d times D")
    g.add_argument("--scene", help="take d from this scene (a run scene, a bundled name or a scene TOML)")
    sp.add_argument("--overwrite", action="store_true", help="replace an existing export folder")
    sp = sub.add_parser("verify", help="run an export on the real OpenGL driver and compare with ssao()",
                        description="rasterize the scene's views, run the exported shaders on a headless "
                                    "OpenGL 3.3 context and compare with ssao() at tau = 0 (nearest) + the blur; "
                                    "exit 1 if a view has fewer than --threshold of covered pixels within 1/S")
    sp.set_defaults(func=cmd_verify)
    sp.add_argument("export_dir", help="folder written by `ssao-torch export`")
    sp.add_argument("--scene", required=True, help="bundled scene name or scene TOML")
    sp.add_argument("--views", type=nonnegative_int, nargs="+", help="camera indices (default: all)")
    sp.add_argument("--width", type=positive_int, default=256)
    sp.add_argument("--height", type=positive_int, default=192)
    sp.add_argument("--depth-only", action="store_true", help="check the SSAO_DEPTH_ONLY variant")
    sp.add_argument("--diff", help="folder for the diff images (default: EXPORT_DIR/verify)")
    sp.add_argument("--threshold", type=float, default=0.999, help="minimum fraction within 1/S (default 0.999)")
    sp.add_argument("--quiet", action="store_true", help="print only the summary line")
    sp = sub.add_parser("demo", help="the whole pipeline on the bundled Sponza")
    sp.set_defaults(func=cmd_demo)
    sp.add_argument("--config", default=DEFAULT_CONFIG)
    sp.add_argument("--out", default="out/demo")
    return p


def _one_line(e: BaseException) -> str:
    if isinstance(e, OSError) and e.filename is not None and e.strerror:
        msg = f"{e.filename}: {e.strerror}" + (f" (-> {e.filename2})" if e.filename2 is not None else "")
    else:
        msg = str(e) or type(e).__name__
    return " ".join(msg.split())


def error(message: str) -> int:
    """Print ``ssao-torch: error: <message>`` (one line) on stderr; return the usage exit status."""
    print(f"{PROG}: error: {' '.join(str(message).split())}", file=sys.stderr)
    return EXIT_USAGE


def main(argv=None) -> int:
    try:
        args = build_parser().parse_args(argv)
    except SystemExit as e:  # --help, --version, or a usage error argparse has already printed
        return e.code if isinstance(e.code, int) else (0 if e.code is None else EXIT_USAGE)
    from .fit.distributed import SINGLE, init_distributed, launched_by_torchrun

    ctx = SINGLE
    if args.command in ("fit", "reference") and launched_by_torchrun():
        try:
            ctx = init_distributed()
        except (RuntimeError, ValueError) as e:
            return error(f"torch.distributed: {_one_line(e)}")
    args._dist = ctx
    level = logging.DEBUG if args.verbose else logging.INFO
    fmt = "%(asctime)s %(name)s %(levelname)s: %(message)s"
    if ctx.enabled:
        fmt = f"%(asctime)s [rank {ctx.rank}] %(name)s %(levelname)s: %(message)s"
        if not ctx.is_main and not args.verbose:
            level = logging.WARNING
    logging.basicConfig(level=level, format=fmt, datefmt="%H:%M:%S")
    logging.getLogger("jax").setLevel(logging.WARNING)  # its backend probing is not news
    quiet = not ctx.is_main  # ranks > 0: exit status only, rank 0 says what happened
    try:
        if getattr(args, "out", None) is not None and ctx.is_main:
            _check_out(args.out)
        written = args.func(args)
    except VerifyFailed:
        return 1
    except Interrupted as e:
        if not quiet:
            print(str(e) if args.command == "fit" else "interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except KeyboardInterrupt:
        if not quiet:
            print(_resume_hint(args.config, args.out) if args.command == "fit" else "interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except GL_ERRORS as e:  # no OpenGL context: what to install, one line
        return error(_one_line(e))
    except USER_ERRORS as e:
        log.debug("%s: %s", type(e).__name__, e, exc_info=True)  # -v: the traceback too
        return EXIT_USAGE if quiet else error(_one_line(e))
    finally:
        ctx.close()
    for p in written:
        log.info("wrote %s", p)
    return 0


if __name__ == "__main__":
    sys.exit(main())
