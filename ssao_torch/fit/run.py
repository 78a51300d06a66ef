r"""The run: data set → fit → evaluation → run folder (``params.json``, panels, loss curve,
report, log, checkpoint).

:func:`run_fit` (``ssao-torch fit --config CONFIG --out RUN_DIR`` and
``experiments/train.py``) writes ``params.json``, PNG panels, a loss-curve plot, a markdown report
and ``checkpoint.pt`` into the run folder, each atomically. A non-empty run folder is refused
(:class:`RunFolderError`) unless ``resume=True`` (continue from its checkpoint) or
``overwrite=True`` (remove the previous run's files first). ``checkpoint.pt`` holds tensors and plain
data only, is loaded with ``torch.load(weights_only=True)`` and checked (format version, config
fingerprint, fields) before use (:mod:`ssao_torch.fit.checkpoint`).

``params.json`` records ``"estimator": "ssao"``, ``"format_version"`` (:data:`PARAMS_FORMAT_VERSION`)
and ``"settings"``: the first scene's fitted :class:`~ssao_torch.settings.SSAOSettings` in world
units (:meth:`~ssao_torch.settings.SSAOSettings.to_dict` without the kernel/noise tensors), next
to the relative values, the per-scene absolute values and the fixed ``"ssao"`` table.
"""
from __future__ import annotations

import json
import logging
import platform
import re
import time
from dataclasses import dataclass
from pathlib import Path

import torch

from .._io import atomic_write_text, check_stem, path_under
from .config import load_config
from .dataset import Dataset, ViewSet, build_dataset
from .evaluation import evaluate_params, hard_loss_trace
from .optimizers import BridgeCache, FitOutcome, fit
from .params import ParamSpace, baseline_params

__all__ = ["FitResult", "RunFolderError", "RUN_FILES", "PARAMS_FORMAT_VERSION", "run_fit"]

log = logging.getLogger("ssao_torch.fit")

#: ``params.json``'s ``"format_version"`` (read by :func:`ssao_torch.export.load_params`)
PARAMS_FORMAT_VERSION = 1


@dataclass
class FitResult:
    """What :func:`run_fit` returns (the same content as ``RUN_DIR/params.json``).

    Attributes:
        status: ``"completed"`` or ``"interrupted"``.
        values: fitted relative values ``{radius, bias, power, strength}`` (radius/bias ÷ d).
        metrics: ``{"baseline"|"fitted": {"train"|"test": metrics}}`` (hard, shipped lookup).
        outcome: the :class:`FitOutcome` (history included).
        info: the ``params.json`` dict.
        out_dir: the run folder; ``params_path``, ``report_path``: files in it.
    """

    status: str
    values: dict
    metrics: dict
    outcome: FitOutcome
    info: dict
    out_dir: Path
    params_path: Path
    report_path: Path


def _versions() -> dict:
    from importlib import metadata

    from .. import __version__

    v = {"ssao_torch": __version__, "python": platform.python_version(), "platform": platform.platform()}
    for pkg in ("torch", "numpy", "kornia", "jax", "optimistix", "equinox", "embreex", "trimesh"):
        try:
            v[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            v[pkg] = None
    return v


def _param_block(values: dict, space: ParamSpace | None = None) -> dict:
    out = {"radius_over_d": values["radius"], "bias_over_d": values["bias"], "power": values["power"],
           "strength": values["strength"]}
    if space is not None:
        out["fitted_parameters"] = list(space.fitted)
    return out


def _absolute(values: dict, distances: dict) -> dict:
    return {sc: {"d": d, "radius": values["radius"] * d, "bias": values["bias"] * d, "power": values["power"],
                 "strength": values["strength"]} for sc, d in distances.items()}


class RunFolderError(ValueError):
    """A run folder :func:`run_fit` refuses as given: a path that is a file, a non-empty folder
    without ``resume=True``/``overwrite=True``, both at once, or ``overwrite=True`` on a folder that
    holds no run. The message is one line naming the folder and what to do."""


#: Files a run writes into its folder (``views/`` holds the PNG panels); ``overwrite=True``
#: removes exactly these (and the temporaries of an interrupted write), nothing else.
RUN_FILES = ("params.json", "report.md", "loss_curve.png", "checkpoint.pt", "fit.log")
_RUN_MARKERS = ("params.json", "checkpoint.pt", "fit.log")


def _is_run_temp(name: str) -> bool:
    # _io.atomic_write's temporaries (".<name>.<random>.tmp<suffix>") and the old fixed ones
    return bool(re.fullmatch(r"\..+\.tmp(\.[A-Za-z0-9]+)?", name)) or name.endswith((".pt.tmp", ".json.tmp"))


def _prepare_run_folder(out: Path, *, resume: bool, overwrite: bool) -> list[Path]:
    """Check ``out`` against ``resume``/``overwrite`` and create it; returns the previous run's
    files removed (``overwrite=True``). Raises :class:`RunFolderError`."""
    if not isinstance(resume, bool) or not isinstance(overwrite, bool):
        raise TypeError(f"resume, overwrite: expected bools, got {type(resume).__name__}, {type(overwrite).__name__}")
    if resume and overwrite:
        raise RunFolderError(f"run folder {out}: resume=True continues it and overwrite=True replaces it; "
                             f"pass one of them")
    if out.exists() and not out.is_dir():
        raise RunFolderError(f"run folder {out}: exists and is not a folder; choose another path")
    out.mkdir(parents=True, exist_ok=True)
    entries = sorted(out.iterdir())
    if not entries or resume:
        return []
    if not overwrite:
        raise RunFolderError(f"run folder {out} is not empty ({len(entries)} entries); pass resume=True to continue "
                             f"it or overwrite=True to replace it (CLI: --resume / --overwrite)")
    if not any((out / m).is_file() for m in _RUN_MARKERS):
        raise RunFolderError(f"run folder {out}: overwrite=True, but it holds no run ({', '.join(_RUN_MARKERS)} "
                             f"missing); refusing to delete anything in it, choose an empty or new folder")
    removed = []
    for p in entries:
        if p.is_file() and (p.name in RUN_FILES or _is_run_temp(p.name)):
            removed.append(p)
    views = out / "views"
    if views.is_dir() and not views.is_symlink():
        removed += [p for p in sorted(views.iterdir()) if p.is_file() and (p.suffix == ".png" or _is_run_temp(p.name))]
    for p in removed:
        p.unlink()
    if views.is_dir() and not views.is_symlink() and not any(views.iterdir()):
        views.rmdir()
    return removed


def _panel_names(split: str, vs: ViewSet) -> list[str]:
    """``<split>_<scene>_<view>`` stems of the view panels (scene names checked: no paths)."""
    return [check_stem(f"{split}_{sc}_{v}", f"view panel name (split {split!r}, scene {sc!r}, view {v})")
            for sc, v in zip(vs.scenes, vs.views)]


def run_fit(config, out_dir, *, resume: bool = False, overwrite: bool = False, progress: bool = True, callback=None,
            dataset: Dataset | None = None, device=None, panels: bool = True, hard_trace_points: int = 25,
            bridges: BridgeCache | None = None) -> FitResult:
    """The whole pipeline: data set (cached) → fit → evaluation → run folder.

    Args:
        config: an :class:`ExperimentConfig`, a TOML path or a bundled config name (``"demo"``).
        out_dir: the run folder (created). It receives ``params.json`` (fitted radius/bias/power/
            strength as multiples of d and absolute per scene; S, kernel seed/shape, range check,
            blur, lookups; hard-algorithm metrics before/after on train and test views; the
            config, seed and versions; status), ``views/<split>_<scene>_<view>.png`` panels, a
            loss-curve plot ``loss_curve.png``, ``report.md``, ``fit.log`` and ``checkpoint.pt``,
            each written atomically (a temporary file, then a rename: an interrupted write never
            leaves a half file). Panel names are built from scene names, which must be file-name
            stems (:func:`ssao_torch._io.check_stem`): nothing is written outside ``out_dir``.
        resume: continue from ``out_dir/checkpoint.pt`` (same config required; a folder without
            one starts from scratch).
        overwrite: replace the previous run in a non-empty ``out_dir``: its files
            (:data:`RUN_FILES`, ``views/*.png``) are removed first; other files are kept.
        progress: show tqdm progress bars.
        callback: passed to :func:`fit` (``callback(step, theta)`` after each step).
        dataset: a prebuilt :class:`~ssao_torch.fit.dataset.Dataset` (default: :func:`build_dataset`).
        device: torch device of the data set when it is built here.
        panels: write the PNG panels.
        hard_trace_points: iterates re-evaluated with the hard algorithm for the loss plot.
        bridges: passed to :func:`fit` (reuse compiled optimistix solvers across runs).

    Returns:
        :class:`FitResult`. A Ctrl-C during the optimisation (or the loss-curve trace) still writes
        a valid run folder with ``"status": "interrupted"`` and the best parameters so far.

    Raises:
        RunFolderError: ``out_dir`` is a file, or a non-empty folder and neither ``resume`` nor
            ``overwrite`` is set (or both are), or ``overwrite`` names a folder without a run.
        CheckpointError: ``resume=True`` and ``checkpoint.pt`` is unusable (see
            :func:`~ssao_torch.fit.checkpoint.load_checkpoint`).
        ValueError: a scene name that is not a file-name stem (with ``panels=True``).
    """
    cfg = load_config(config)
    out = Path(out_dir)
    removed = _prepare_run_folder(out, resume=resume, overwrite=overwrite)
    handler = logging.FileHandler(path_under(out, "fit.log"))
    handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
    log.addHandler(handler)
    if log.level == logging.NOTSET or log.level > logging.INFO:
        log.setLevel(logging.INFO)
    try:
        if overwrite and removed:
            log.warning("overwriting existing run folder %s (removed %d files of the previous run)", out, len(removed))
        torch.manual_seed(cfg.seed)
        t0 = time.perf_counter()
        data = dataset if dataset is not None else build_dataset(cfg, device=device)
        t_data = time.perf_counter() - t0
        splits = [(sp, vs) for sp, vs in (("train", data.train), ("test", data.test)) if vs is not None]
        names = {sp: _panel_names(sp, vs) for sp, vs in splits} if panels else {}  # before any work
        log.info("data set: %d train views, %d test views (%.1f s)", data.train.batch_size,
                 0 if data.test is None else data.test.batch_size, t_data)
        space = ParamSpace.from_config(cfg)
        outcome = fit(cfg, data.train, checkpoint=path_under(out, "checkpoint.pt"), resume=resume, progress=progress,
                      callback=callback, bridges=bridges)
        status = outcome.status
        base = baseline_params()
        metrics = {"baseline": {}, "fitted": {}}
        imgs = {}
        for split, vs in splits:
            mb, aob = evaluate_params(base, vs, cfg)
            mf, aof = evaluate_params(outcome.values, vs, cfg)
            metrics["baseline"][split], metrics["fitted"][split] = mb, mf
            imgs[split] = (vs, aob, aof)
        try:
            trace = hard_loss_trace(outcome, data.train, cfg, max_points=hard_trace_points, space=space)
        except KeyboardInterrupt:  # only the loss plot's hard points are lost; resume recomputes them
            log.warning("interrupted while tracing the hard loss: the loss curve has no hard-loss points")
            status, trace = "interrupted", []
        first = next(iter(data.distances))
        fitted_settings = ParamSpace.settings(outcome.values, torch.tensor([float(data.distances[first])],
                                                                           dtype=torch.float64), cfg.ssao.settings)
        settings = fitted_settings.to_dict(include_tensors=False)
        settings.update({k: settings[k][0] for k in ("radius", "bias")})  # one scene: floats, not lists
        info = {
            "estimator": "ssao",
            "format_version": PARAMS_FORMAT_VERSION,
            "name": cfg.name,
            "status": status,
            "seed": cfg.seed,
            "fitted": _param_block(outcome.values, space),
            "baseline": _param_block(base),
            "fitted_absolute": _absolute(outcome.values, data.distances),
            "baseline_absolute": _absolute(base, data.distances),
            "distance_over_scale": cfg.reference.distance,
            "ssao": {"samples": cfg.ssao.samples, "kernel_seed": cfg.ssao.kernel_seed,
                     "kernel_shape": cfg.ssao.kernel_shape, "range_check": cfg.ssao.range_check,
                     "blur": cfg.ssao.blur, "eval_lookup": cfg.ssao.eval_lookup, "eval_tau": 0.0,
                     "fit_lookup": cfg.fit.lookup},
            "fit": {"loss": cfg.fit.loss, "tau_start": cfg.fit.tau_start, "tau_end": cfg.fit.tau_end,
                    "tau_schedule": cfg.fit.tau_schedule},
            "metrics": metrics,
            "metrics_note": "hard algorithm (tau = 0) with ssao.eval_lookup, mean over covered pixels of all views",
            "optimizer": {"name": outcome.optimizer, "n_evals": outcome.n_evals, "steps": outcome.steps,
                          "wall_time_s": outcome.wall_time_s, "messages": outcome.messages,
                          "theta": outcome.theta},
            "hard_loss_trace": [{k: t[k] for k in ("eval", "time_s", "hard_loss")} for t in trace],
            "reference_noise_mae": float((data.train.stderr[data.train.mask]).mean()),
            "dataset_time_s": t_data,
            "views": {"train": [f"{s}:{v}" for s, v in zip(data.train.scenes, data.train.views)],
                      "test": [] if data.test is None else [f"{s}:{v}" for s, v in zip(data.test.scenes, data.test.views)]},
            "settings": settings,
            "settings_scene": first,
            "config": cfg.to_dict(),
            "config_source": cfg.source,
            "versions": _versions(),
        }
        params_path = atomic_write_text(path_under(out, "params.json"), json.dumps(info, indent=2))
        from .report import plot_loss_curve, save_panels, write_markdown

        images = []
        if panels:
            views_dir = path_under(out, "views")
            for split, (vs, aob, aof) in imgs.items():
                ps = save_panels(vs.reference, aob, aof, vs.mask, names=names[split], out_dir=views_dir)
                images += [p.relative_to(out).as_posix() for p in ps]
        plot_loss_curve(outcome.history, path_under(out, "loss_curve.png"), hard_trace=trace,
                        title=f"{cfg.name}: {outcome.optimizer}, loss {cfg.fit.loss}")
        report_path = write_markdown(info, path_under(out, "report.md"), images=images, loss_plot="loss_curve.png")
        ft, bt = metrics["fitted"].get("test") or metrics["fitted"]["train"], \
            metrics["baseline"].get("test") or metrics["baseline"]["train"]
        log.info("%s: MAE baseline %.4f -> fitted %.4f (%s views); report %s", cfg.name, bt["mae"], ft["mae"],
                 "test" if "test" in metrics["fitted"] else "train", report_path)
        return FitResult(status, outcome.values, metrics, outcome, info, out, params_path, report_path)
    finally:
        log.removeHandler(handler)
        handler.close()
