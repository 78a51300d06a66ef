"""Experiment configs for fitting SSAO to the ray-traced reference (TOML, strictly validated).

An experiment config names the scenes (bundled names or scene-file paths: cameras live in the scene
files, never here), the split of views/scenes into train and test, the resolution, the reference
(max distance ``d`` as a multiple of each scene's ``scale``, spp, seed, cache), the SSAO settings
that stay fixed (S, kernel seed and shape, range check, blur) and the fit settings (optimiser,
steps, learning rate, loss, parameters to fit, tau schedule). Layout::

    name = "sponza_short"          # optional, default: the file's stem; a file-name stem (no "/", "..")
    seed = 0                       # global seed (recorded in params.json)

    [data]
    width = 128                    # pixels per view
    height = 96
    test_scenes = []               # held-out scenes: all their views are test views
    [[data.scenes]]                # training scenes, one table each
    scene = "sponza"               # bundled name or path to a scene TOML (relative to this file)
    train_views = [0, 1, 2]        # indices into the scene file's [[cameras]]
    test_views = [3, 4]            # default: train = all but the last, test = the last

    [reference]
    distance = 0.02                # max distance d as a multiple of each scene's `scale`
    spp = 64
    seed = 0
    cache_dir = ".cache/reference" # relative to the working directory; "" disables the cache

    [ssao]                         # SSAOSettings fields (validated there; cfg.ssao.settings) + blur, eval_lookup
    method = "ssao"                # the estimator: "ssao" (classic hemisphere SSAO) | "gtao" (XeGTAO's main pass)
    samples = 32                   # S
    kernel_seed = 0
    kernel_shape = "hemisphere"    # or "sphere"
    kernel_pattern = "random"      # "random" (from kernel_seed) | "fibonacci" | "fibonacci_cosine" | "hammersley"
    range_check = "hard"           # "none" | "hard" | "smooth"
    blur = "box4x4"                # "none" | "box4x4" | "4tap" | "bilateral"
    eval_lookup = "nearest"        # lookup of the reported (shipped, tau = 0) metrics

    [gtao]                         # method = "gtao" only: GTAOSettings' fixed fields (validated there)
    quality = "high"               # "low" 1x2 | "medium" 2x2 | "high" 3x3 | "ultra" 9x3 slices x steps
    slice_count = 3                # optional: overrides the quality's counts
    steps_per_slice = 3
    noise = "hilbert"              # "hilbert" (XeGTAO's) | "tile4" | "none"
    noise_index = 0

    [fit]
    optimizer = "adam"             # "adam" | "lbfgs" | "levenberg_marquardt" | "gauss_newton" | "bfgs"
    steps = 150                    # Adam steps / LBFGS outer steps / max solver steps per tau stage
    lr = 0.1                       # learning rate in the unconstrained space (default 0.1 Adam, 1.0 LBFGS)
    loss = "l2"                    # "l2" | "l1" | "ssim"
    params = ["radius", "bias", "power"]   # subset of radius, bias, power, strength, kernel, weights
    tau_start = 0.005              # the tau schedule anneals from tau_start to tau_end (geometric)
    tau_end = 0.0005
    tau_schedule = "geometric"     # "geometric" | "linear" | "constant"
    tau_stages = 3                 # number of tau stages for LBFGS and the optimistix solvers
    lookup = "bilinear"            # lookup while fitting ("bilinear" gives gradients w.r.t. samples)
    checkpoint_every = 25          # steps between checkpoints (RUN_DIR/checkpoint.pt)
    rtol = 1e-5                    # optimistix solver tolerances
    atol = 1e-7
    residual_dtype = "auto"        # optimistix solvers: dtype torch evaluates the residual and its Jacobian in
                                   # ("auto" = the training data's, float32 unless `fit --dtype float64`,
                                   # float64 if rtol < 1e-6; "float32" | "float64"); solver state: float64
    init_grid = false              # start from the best point of a small grid (hard loss, see fit/optimizers.py)
    pixel_fraction = 1.0           # (0, 1]: each Adam step's loss over this fraction of each view's rows,
                                   # drawn afresh per step in bands of 16 rows (fit/bands.py); 1 = whole images
    kernel_reg = 0.0               # >= 0: pull a fitted kernel/weights towards their start (see below); 0 = off
    lm_damping = "trust_region"    # levenberg_marquardt's damping: "trust_region" (a trust region in θ, radius 1
                                   # at the start) | "scaled" (λ0 = 1e-3·max diag JᵀJ) | "unit" (λ0 = 1, optimistix's)
    [fit.init]                     # optional starting point as multiples of d (default: the baseline)
    radius = 1.0
    bias = 0.05
    power = 1.0
    strength = 1.0

With ``[ssao] method = "gtao"`` the estimator is :func:`ssao_torch.gtao.gtao` (fixed settings from
the ``[gtao]`` table, ``cfg.gtao``; ``samples``/``kernel_*``/``range_check`` are not read) and
``fit.params`` / ``[fit.init]`` take the GTAO setting names (:data:`ssao_torch.gtao.PARAM_NAMES`:
``radius`` — a multiple of d —, ``radius_multiplier``, ``falloff_range``,
``sample_distribution_power``, ``thin_occluder_compensation``, ``final_value_power``; default all
six); see :mod:`ssao_torch.fit.gtao_params`. ``[data] guard_band`` (pixels as an int, or a
fraction of each side as a float; default 0 = none) asks for G-buffers rendered with a guard band
(:mod:`ssao_torch.guard`), for every estimator.

``fit.params`` may also name ``"kernel"`` (the S tangent-space offsets, fitted from the configured
kernel) and ``"weights"`` (one weight per sample, from all equal): see
:class:`ssao_torch.fit.params.ParamSpace`. Those two are fitted by ``"adam"``/``"lbfgs"`` only (the
optimistix solvers and ``init_grid`` are refused with them).

``fit.kernel_reg`` (λ, unit-free, ``0 <= λ <= 1e4``; default 0 = no penalty, today's fit bit for
bit) adds to the objective the optimiser sees (every Adam/LBFGS evaluation and the final
selection) the penalty :func:`ssao_torch.fit.optimizers.kernel_penalty`::

    R(θ) = λ · L0 · ( mean_i |k_i − k0_i|²  +  mean_i (w_i − w0_i)² )

``k`` the fitted offsets (in radii, inside the unit ball), ``w`` the weights (mean 1), ``k0``/``w0``
their start (the configured kernel, all-equal weights), each term only when that tensor is fitted;
``L0`` the start's hard training loss (shipped lookup), so λ is a fraction of the loss: λ = 1 prices
moving every sample by one radius like the whole start loss. Values > 0 need ``"kernel"`` or
``"weights"`` in ``fit.params`` (so never the optimistix solvers, which cannot fit those).

Any unknown key or invalid value raises ``ValueError`` naming the key (``fit.optimizer: expected
one of [...], got 'adamw'``); numbers must be finite and in a sensible range (``reference.distance
<= 100``, sizes, spp, steps and seeds bounded, see the ``*_BELOW`` constants). :func:`load_config` reads a file; :func:`config_from_dict` validates
a dict (as parsed from TOML); :meth:`ExperimentConfig.to_dict` gives back the validated dict.

>>> cfg = config_from_dict({"data": {"width": 32, "height": 24, "scenes": [{"scene": "cornell_box"}]},
...                         "reference": {"distance": 0.1}})
>>> cfg.fit.optimizer, cfg.data.scenes[0].scene, cfg.reference.distance
('adam', 'cornell_box', 0.1)
>>> config_from_dict({"fit": {"optimiser": "adam"}})  # doctest: +ELLIPSIS
Traceback (most recent call last):
...
ValueError: config: [fit]: unknown key(s) ['optimiser']; expected [...]
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, fields, is_dataclass
from pathlib import Path
from types import MappingProxyType

from ..blur import BLUR_NAMES
from .._checks import check_choice, check_int
from .._io import check_stem, read_toml
from ..gtao import PARAM_NAMES as GTAO_PARAMS
from ..gtao import GTAOSettings
from ..settings import LOOKUPS, SSAOSettings

__all__ = [
    "SceneSplit",
    "DataConfig",
    "ReferenceConfig",
    "SSAOTable",
    "SETTINGS_KEYS",
    "FitConfig",
    "ExperimentConfig",
    "load_config",
    "config_from_dict",
    "OPTIMIZERS",
    "TORCH_OPTIMIZERS",
    "BRIDGE_OPTIMIZERS",
    "LOSSES",
    "PARAMS",
    "SCALAR_PARAMS",
    "TENSOR_PARAMS",
    "BLURS",
    "CONFIG_DIR",
    "METHODS",
    "GTAO_PARAMS",
    "GTAO_KEYS",
]

#: Bundled experiment configs (``configs/`` at the repository root).
CONFIG_DIR = Path(__file__).resolve().parents[2] / "configs"

TORCH_OPTIMIZERS = ("adam", "lbfgs")
BRIDGE_OPTIMIZERS = ("levenberg_marquardt", "gauss_newton", "bfgs")
OPTIMIZERS = TORCH_OPTIMIZERS + BRIDGE_OPTIMIZERS
LOSSES = ("l2", "l1", "ssim")
#: the fitted scalars (``[fit.init]`` keys) and the per-sample tensors (``"kernel"``: (S, 3) offsets,
#: ``"weights"``: (S,)); ``fit.params`` is a subset of all of them
SCALAR_PARAMS = ("radius", "bias", "power", "strength")
TENSOR_PARAMS = ("kernel", "weights")
PARAMS = SCALAR_PARAMS + TENSOR_PARAMS
BLURS = BLUR_NAMES  # ssao_torch.blur.BLUR_NAMES
#: ``[ssao] method``: the estimator being fitted
METHODS = ("ssao", "gtao")
#: the ``[gtao]`` table's keys: :class:`~ssao_torch.gtao.GTAOSettings`' fixed (not fitted) fields
GTAO_KEYS = ("quality", "slice_count", "steps_per_slice", "noise", "noise_index")
TAU_SCHEDULES = ("geometric", "linear", "constant")
#: ``fit.residual_dtype``: the dtype torch evaluates the optimistix solvers' residual and Jacobian in
#: ("auto": the training data's dtype). float32 columns agree with float64 ones to ~1e-5 and give
#: Gauss–Newton steps within 1.6e-4° (``benchmarks/bench_fit.py --check-jacobian``) at ~0.55× the time.
RESIDUAL_DTYPES = ("auto", "float32", "float64")
#: ``fit.lm_damping``: how Levenberg–Marquardt damps its steps (:func:`ssao_torch.fit.bridge.solve`,
#: ``damping``; measured in ``benchmarks/bench_fit.py --lm-dampings``)
LM_DAMPINGS = ("trust_region", "scaled", "unit")
#: the smallest ``fit.rtol`` a float32 residual can meet (its sum of squares resolves ~1e-7).
FLOAT32_MIN_RTOL = 1e-6


@dataclass(frozen=True)
class SceneSplit:
    """One training scene and its split of views (indices into the scene file's cameras).

    ``train_views``/``test_views`` of ``None`` mean the default: train = all but the last view,
    test = the last view (resolved by :mod:`ssao_torch.fit.dataset` once the scene is loaded).
    """

    scene: str
    train_views: tuple[int, ...] | None = None
    test_views: tuple[int, ...] | None = None


@dataclass(frozen=True)
class DataConfig:
    """Scenes, split and resolution (``width`` × ``height`` pixels per view)."""

    scenes: tuple[SceneSplit, ...] = (SceneSplit("sponza"),)
    test_scenes: tuple[str, ...] = ()
    width: int = 128
    height: int = 96
    #: views per batch when the fitter streams views from the reference cache (0: all views at once)
    batch_views: int = 0
    #: guard band of the G-buffers (:func:`ssao_torch.guard.guard_band`): pixels per side (int) or a
    #: fraction of each dimension per side (float); 0 = none
    guard_band: int | float = 0


@dataclass(frozen=True)
class ReferenceConfig:
    """Ray-traced reference: ``d = distance · scene.scale`` (world units), ``spp`` rays per pixel."""

    distance: float = 0.1
    spp: int = 64
    seed: int = 0
    cache_dir: str = ".cache/reference"


#: The ``[ssao]`` keys that are :class:`~ssao_torch.settings.SSAOSettings` fields (validated there);
#: the table's other keys (``blur``, ``eval_lookup``) belong to the fitting pipeline, not the estimator.
SETTINGS_KEYS = ("samples", "kernel_seed", "kernel_shape", "kernel_pattern", "range_check")
#: The ``[ssao]`` table's defaults where they differ from :class:`~ssao_torch.settings.SSAOSettings`'s
#: (LearnOpenGL's ``kernelSize = 64`` and ``"smooth"`` range check): S = 32, the report's hard check.
SETTINGS_DEFAULTS = MappingProxyType({"samples": 32, "range_check": "hard"})


@dataclass(frozen=True)
class SSAOTable:
    """The ``[ssao]`` table: the estimator settings that are not fitted, as ``settings`` (an
    :class:`~ssao_torch.settings.SSAOSettings` with radius/bias/power/strength at their defaults:
    the fitter sets them per view; ``lookup`` = ``eval_lookup`` and ``tau = 0``, i.e. the shipped
    shader), plus the pipeline's ``blur`` (one of :data:`BLURS`, applied after SSAO) and
    ``eval_lookup`` (the lookup of the reported, hard metrics). The settings' fields read through:
    ``table.samples`` is ``table.settings.samples``."""

    settings: SSAOSettings = field(default_factory=lambda: SSAOSettings(**SETTINGS_DEFAULTS, lookup="nearest"))
    blur: str = "box4x4"
    eval_lookup: str = "nearest"
    #: the estimator: ``"ssao"`` (``settings``) or ``"gtao"`` (the config's ``gtao`` settings)
    method: str = "ssao"

    def __getattr__(self, name: str):
        # only reached for names that are not fields (samples, kernel_seed, ...): the settings'
        if name.startswith("__") or name == "settings":
            raise AttributeError(name)
        return getattr(self.settings, name)

    def to_dict(self) -> dict:
        """The table as plain data (the keys a config file may hold)."""
        return {**{k: getattr(self.settings, k) for k in SETTINGS_KEYS}, "blur": self.blur,
                "eval_lookup": self.eval_lookup, "method": self.method}


@dataclass(frozen=True)
class GTAOTable:
    """The ``[gtao]`` table: the fixed settings of GTAO as ``settings`` (a
    :class:`~ssao_torch.gtao.GTAOSettings` with the continuous settings at XeGTAO's defaults — the
    fitter sets them per view —, ``lookup = "nearest"``, ``tau = 0``: the shipped pass)."""

    settings: GTAOSettings = field(default_factory=GTAOSettings)

    def __getattr__(self, name: str):
        if name.startswith("__") or name == "settings":
            raise AttributeError(name)
        return getattr(self.settings, name)

    def to_dict(self) -> dict:
        return {k: getattr(self.settings, k) for k in GTAO_KEYS}


@dataclass(frozen=True)
class FitConfig:
    """Optimiser and objective settings. ``init`` holds starting values as multiples of d
    (radius, bias) or absolute (power, strength); missing entries take the baseline's value.
    ``init_grid``: start instead from the best point (hard training loss) of
    :data:`ssao_torch.fit.params.INIT_GRID` over the fitted parameters (the start included).
    ``residual_dtype`` (optimistix solvers only): the dtype torch computes the residual and its
    Jacobian in, ``"auto"`` = the training data's (float32 unless ``fit --dtype float64``), or
    float64 when ``rtol`` < 1e-6 (float32 sums cannot resolve that; ``"float32"`` with such an
    ``rtol`` is refused); the
    solver's iterate, linear algebra and tolerances stay float64 (JAX), the residual is promoted at
    the bridge. ``pixel_fraction`` (Adam only; 1 = whole images): each step's loss over that
    fraction of each view's rows, in random bands (:mod:`ssao_torch.fit.bands`). ``lm_damping``
    (``levenberg_marquardt`` only): ``"trust_region"`` (default; a trust region in ``θ``, radius 1
    at the start, each step's damping fitted to it), ``"scaled"`` (``λ₀ = 10⁻³ · max diag(JᵀJ)``)
    or ``"unit"`` (``λ₀ = 1``, optimistix's default and this project's before stop 23; far too
    strong for ``r = e/√N``: its first steps barely move) — see :func:`ssao_torch.fit.bridge.solve`."""

    optimizer: str = "adam"
    steps: int = 150
    lr: float = 0.1
    loss: str = "l2"
    params: tuple[str, ...] = ("radius", "bias", "power")
    tau_start: float = 0.005
    tau_end: float = 0.0005
    tau_schedule: str = "geometric"
    tau_stages: int = 3
    lookup: str = "bilinear"
    checkpoint_every: int = 25
    rtol: float = 1e-5
    atol: float = 1e-7
    init: dict = field(default_factory=dict)
    init_grid: bool = False
    residual_dtype: str = "auto"
    pixel_fraction: float = 1.0
    #: λ of the kernel/weights penalty (see the module docstring; 0 = none)
    kernel_reg: float = 0.0
    lm_damping: str = "trust_region"


@dataclass(frozen=True)
class ExperimentConfig:
    """A whole experiment. ``source`` is the file it was read from (``None`` for a dict)."""

    name: str = "experiment"
    seed: int = 0
    data: DataConfig = field(default_factory=DataConfig)
    reference: ReferenceConfig = field(default_factory=ReferenceConfig)
    ssao: SSAOTable = field(default_factory=SSAOTable)
    fit: FitConfig = field(default_factory=FitConfig)
    source: str | None = None
    gtao: GTAOTable = field(default_factory=GTAOTable)

    def to_dict(self) -> dict:
        """The validated config as plain data (TOML/JSON-serialisable; ``None`` entries dropped)."""

        def clean(v):
            if isinstance(v, dict):
                return {k: clean(x) for k, x in v.items() if x is not None}
            if isinstance(v, (list, tuple)):
                return [clean(x) for x in v]
            return v

        d = {}
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, (SSAOTable, GTAOTable)):  # holds a settings object: only the table's keys
                d[f.name] = v.to_dict()
            else:
                d[f.name] = clean(asdict(v)) if is_dataclass(v) else v
        d.pop("source", None)
        if self.ssao.method != "gtao":
            d.pop("gtao", None)  # read with method = "gtao" only
        return d

    def replace(self, **sections) -> "ExperimentConfig":
        """A copy with some sections/fields overridden, re-validated, e.g.
        ``cfg.replace(fit={"optimizer": "lbfgs"})`` (dict entries merge into the section)."""
        d = self.to_dict()
        for k, v in sections.items():
            if isinstance(v, dict) and isinstance(d.get(k), dict):
                d[k] = {**d[k], **v}
            else:
                d[k] = v
        return config_from_dict(d, base_dir=None if self.source is None else Path(self.source).parent,
                                source=self.source)


# ----------------------------------------------------------------------------------------------
# validation helpers


def _check_keys(d, where: str, allowed) -> None:
    if not isinstance(d, dict):
        raise ValueError(f"config: {where}: expected a table, got {type(d).__name__}")
    unknown = set(d) - set(allowed)
    if unknown:
        raise ValueError(f"config: {where}: unknown key(s) {sorted(unknown)}; expected {sorted(allowed)}")


#: Upper bounds of the config's numbers: generous, but a typo (``distance = 1e300``, ``spp =
#: 10000000000``) is refused here instead of overflowing or exhausting memory later.
SEED_BELOW = 2 ** 62       # every seed (the kernel's limit)
SIZE_BELOW = 2 ** 15       # data.width / data.height
SPP_BELOW = 10 ** 6
SAMPLES_BELOW = 10 ** 4
STEPS_BELOW = 10 ** 7      # fit.steps, fit.checkpoint_every
MAX_DISTANCE = 100.0      # reference.distance, a multiple of the scene's scale
MAX_INIT = 1e5            # fit.init.* (the fit clamps θ to ±12: e^12 ≈ 1.6e5)
MAX_KERNEL_REG = 1e4      # fit.kernel_reg (λ = 1e4 already pins the kernel to its start)


def _int(v, key: str, *, lo: int | None = None, below: int | None = None) -> int:
    if isinstance(v, bool) or not isinstance(v, int):
        raise ValueError(f"config: {key}: expected an integer, got {v!r}")
    return check_int(v, f"config: {key}", minimum=lo, below=below)


def _float(v, key: str, *, positive: bool = True, allow_zero: bool = False, hi: float | None = None,
           below: float | None = None, lo: float | None = None) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise ValueError(f"config: {key}: expected a number, got {v!r}")
    try:
        v = float(v)
    except OverflowError:  # a TOML integer too large for a float
        raise ValueError(f"config: {key}: expected a finite number, got {v!r}") from None
    if not math.isfinite(v):
        raise ValueError(f"config: {key}: expected a finite number, got {v!r}")
    if positive and not (v > 0 or (allow_zero and v == 0)):
        raise ValueError(f"config: {key}: expected {'>= 0' if allow_zero else '> 0'}, got {v!r}")
    if lo is not None and v < lo and not (allow_zero and v == 0):
        raise ValueError(f"config: {key}: expected >= {lo:g}{' (or 0)' if allow_zero else ''}, got {v!r}")
    if hi is not None and v > hi:
        raise ValueError(f"config: {key}: expected <= {hi:g}, got {v!r}")
    if below is not None and not v < below:
        raise ValueError(f"config: {key}: expected < {below:g}, got {v!r}")
    return v


def _choice(v, key: str, choices) -> str:
    if not isinstance(v, str):
        raise ValueError(f"config: {key}: expected one of {list(choices)}, got {v!r}")
    return check_choice(v, f"config: {key}", choices)


def _bool(v, key: str) -> bool:
    if not isinstance(v, bool):
        raise ValueError(f"config: {key}: expected true or false, got {v!r}")
    return v


def _str(v, key: str) -> str:
    if not isinstance(v, str):
        raise ValueError(f"config: {key}: expected a string, got {v!r}")
    return v


def _views(v, key: str) -> tuple[int, ...] | None:
    if v is None:
        return None
    if not isinstance(v, list) or not v:
        raise ValueError(f"config: {key}: expected a non-empty list of view indices, got {v!r}")
    out = tuple(_int(x, f"{key}[{i}]", lo=0) for i, x in enumerate(v))
    if len(set(out)) != len(out):
        raise ValueError(f"config: {key}: expected distinct view indices, got {list(out)}")
    return out


def _scene_ref(v, key: str, base_dir: Path | None) -> str:
    """A bundled name stays a name; a path (has a suffix or a separator) is resolved against the
    config file's folder when relative."""
    s = _str(v, key)
    if not s:
        raise ValueError(f"config: {key}: expected a bundled scene name or a scene file path, got ''")
    if (s.endswith(".toml") or "/" in s) and base_dir is not None and not Path(s).is_absolute():
        cand = (base_dir / s)
        if cand.is_file():
            return str(cand.resolve())
    return s


_TOP = frozenset({"name", "seed", "data", "reference", "ssao", "fit", "gtao"})
_DATA = frozenset({"scenes", "test_scenes", "width", "height", "batch_views", "guard_band"})
_SCENE = frozenset({"scene", "train_views", "test_views"})
_REF = frozenset({"distance", "spp", "seed", "cache_dir"})
_SSAO = frozenset({*SETTINGS_KEYS, "blur", "eval_lookup", "method"})
_GTAO = frozenset(GTAO_KEYS)
_FIT = frozenset({"optimizer", "steps", "lr", "loss", "params", "tau_start", "tau_end", "tau_schedule", "tau_stages",
        "lookup", "checkpoint_every", "rtol", "atol", "init", "init_grid", "residual_dtype", "pixel_fraction",
        "kernel_reg", "lm_damping"})


def _ssao_table(sd: dict) -> SSAOTable:
    """``[ssao]`` → :class:`SSAOTable`; the estimator's keys are validated by
    :class:`~ssao_torch.settings.SSAOSettings` (its message, prefixed ``config: ssao.``)."""
    kw = {**SETTINGS_DEFAULTS, **{k: sd[k] for k in SETTINGS_KEYS if k in sd}}
    try:
        settings = SSAOSettings(**kw, lookup=_choice(sd.get("eval_lookup", "nearest"), "ssao.eval_lookup", LOOKUPS))
    except (TypeError, ValueError) as e:
        raise ValueError(f"config: ssao.{e}") from None
    _int(settings.samples, "ssao.samples", lo=1, below=SAMPLES_BELOW)  # the config's own, tighter cap
    return SSAOTable(settings, _choice(sd.get("blur", "box4x4"), "ssao.blur", BLURS), settings.lookup,
                     _choice(sd.get("method", "ssao"), "ssao.method", METHODS))


def _gtao_table(gd: dict) -> GTAOTable:
    """``[gtao]`` → :class:`GTAOTable` (validated by :class:`~ssao_torch.gtao.GTAOSettings`, its
    message prefixed ``config: gtao.``)."""
    try:
        return GTAOTable(GTAOSettings(**{k: gd[k] for k in GTAO_KEYS if k in gd}))
    except (TypeError, ValueError) as e:
        raise ValueError(f"config: gtao.{e}") from None


def _guard_band(v):
    """``data.guard_band``: pixels per side (int >= 0, < 2^15) or a fraction per side (float in [0, 4])."""
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise ValueError(f"config: data.guard_band: expected pixels (an int >= 0) or a fraction per side (a float "
                         f"in [0, 4]), got {v!r}")
    if isinstance(v, int):
        return _int(v, "data.guard_band", lo=0, below=SIZE_BELOW)
    return _float(v, "data.guard_band", allow_zero=True, hi=4.0)


def config_from_dict(d: dict, *, base_dir=None, source: str | None = None, name: str | None = None) -> ExperimentConfig:
    """Validate a config dict (as parsed from TOML) into an :class:`ExperimentConfig`.

    Args:
        d: the parsed config; missing sections/keys take the defaults of the dataclasses above.
        base_dir: folder that relative scene paths are resolved against (the config's folder).
        source: recorded as ``ExperimentConfig.source``.
        name: default for ``name`` when the dict has none.

    Raises:
        ValueError: an unknown key or an invalid value, naming it (``config: fit.lr: ...``).
    """
    _check_keys(d, "top level", _TOP)
    base_dir = None if base_dir is None else Path(base_dir)

    # [data]
    dd = d.get("data", {})
    _check_keys(dd, "[data]", _DATA)
    scenes_raw = dd.get("scenes", [{"scene": "sponza"}])
    if not isinstance(scenes_raw, list):
        raise ValueError(f"config: data.scenes: expected a list of [[data.scenes]] tables, got {scenes_raw!r}")
    scenes = []
    for i, s in enumerate(scenes_raw):
        if isinstance(s, str):
            s = {"scene": s}
        _check_keys(s, f"data.scenes[{i}]", _SCENE)
        if "scene" not in s:
            raise ValueError(f"config: data.scenes[{i}]: missing key 'scene'")
        tv = _views(s.get("train_views"), f"data.scenes[{i}].train_views")
        sv = _views(s.get("test_views"), f"data.scenes[{i}].test_views")
        if tv is not None and sv is not None and set(tv) & set(sv):
            raise ValueError(f"config: data.scenes[{i}]: train_views and test_views overlap: "
                             f"{sorted(set(tv) & set(sv))}")
        scenes.append(SceneSplit(_scene_ref(s["scene"], f"data.scenes[{i}].scene", base_dir), tv, sv))
    if not scenes:
        raise ValueError("config: data.scenes: expected at least one training scene")
    test_raw = dd.get("test_scenes", [])
    if not isinstance(test_raw, list):
        raise ValueError(f"config: data.test_scenes: expected a list of scene names/paths, got {test_raw!r}")
    test_scenes = tuple(_scene_ref(s, f"data.test_scenes[{i}]", base_dir) for i, s in enumerate(test_raw))
    names = [s.scene for s in scenes] + list(test_scenes)
    if len(set(names)) != len(names):
        raise ValueError(f"config: data: a scene is listed twice across scenes/test_scenes: {names}")
    data = DataConfig(tuple(scenes), test_scenes, _int(dd.get("width", 128), "data.width", lo=4, below=SIZE_BELOW),
                      _int(dd.get("height", 96), "data.height", lo=4, below=SIZE_BELOW),
                      _int(dd.get("batch_views", 0), "data.batch_views", lo=0, below=1 << 20),
                      _guard_band(dd.get("guard_band", 0)))

    # [reference]
    rd = d.get("reference", {})
    _check_keys(rd, "[reference]", _REF)
    ref = ReferenceConfig(_float(rd.get("distance", 0.1), "reference.distance", hi=MAX_DISTANCE),
                          _int(rd.get("spp", 64), "reference.spp", lo=2, below=SPP_BELOW),
                          _int(rd.get("seed", 0), "reference.seed", lo=0, below=SEED_BELOW),
                          _str(rd.get("cache_dir", ".cache/reference"), "reference.cache_dir"))

    # [ssao]
    sd = d.get("ssao", {})
    _check_keys(sd, "[ssao]", _SSAO)
    ssao = _ssao_table(sd)
    gd = d.get("gtao", {})
    _check_keys(gd, "[gtao]", _GTAO)
    if gd and ssao.method != "gtao":
        raise ValueError(f"config: [gtao]: the table is read with [ssao] method = 'gtao' only, got method = "
                         f"{ssao.method!r}")
    gtao = _gtao_table(gd)
    is_gtao = ssao.method == "gtao"
    names = GTAO_PARAMS if is_gtao else PARAMS

    # [fit]
    fd = d.get("fit", {})
    _check_keys(fd, "[fit]", _FIT)
    opt = _choice(fd.get("optimizer", "adam"), "fit.optimizer", OPTIMIZERS)
    loss = _choice(fd.get("loss", "l2"), "fit.loss", LOSSES)
    if loss == "ssim" and opt in ("levenberg_marquardt", "gauss_newton", "bfgs"):
        raise ValueError(f"config: fit.loss: 'ssim' has no residual form for the optimistix solvers "
                         f"(fit.optimizer = {opt!r}); use 'l2' or 'l1', or optimizer 'adam'/'lbfgs'")
    params = fd.get("params", list(GTAO_PARAMS) if is_gtao else ["radius", "bias", "power"])
    if not isinstance(params, list) or not params:
        raise ValueError(f"config: fit.params: expected a non-empty list from {list(names)}, got {params!r}")
    for i, p in enumerate(params):
        if is_gtao and p in PARAMS and p not in GTAO_PARAMS:
            raise ValueError(f"config: fit.params[{i}]: {p!r} is a classic SSAO setting; with [ssao] method = 'gtao' "
                             f"expected one of {list(GTAO_PARAMS)}")
        _choice(p, f"fit.params[{i}]", names)
    if len(set(params)) != len(params):
        raise ValueError(f"config: fit.params: expected distinct names, got {params}")
    params = tuple(p for p in names if p in params)  # canonical order
    tensors = [p for p in params if p in TENSOR_PARAMS]
    if tensors and opt in BRIDGE_OPTIMIZERS:
        raise ValueError(f"config: fit.params: {tensors} (per-sample tensors) are fitted by 'adam' or 'lbfgs' only, "
                         f"not by fit.optimizer = {opt!r}; drop them from fit.params or change the optimizer")
    if tensors and fd.get("init_grid", False) is True:
        raise ValueError(f"config: fit.init_grid: the start grid covers the scalars only; not available with "
                         f"{tensors} in fit.params (set init_grid = false)")
    init = fd.get("init", {})
    _check_keys(init, "[fit.init]", GTAO_PARAMS if is_gtao else SCALAR_PARAMS)
    if is_gtao:
        init = {k: _float(v, f"fit.init.{k}", allow_zero=k in ("falloff_range", "thin_occluder_compensation"),
                          lo=1.0 / MAX_INIT, hi=1.0 if k == "falloff_range" else MAX_INIT) for k, v in init.items()}
    else:
        init = {k: _float(v, f"fit.init.{k}", allow_zero=(k == "bias"), lo=1.0 / MAX_INIT, hi=MAX_INIT)
                for k, v in init.items()}
    tau_start = _float(fd.get("tau_start", 0.005), "fit.tau_start", allow_zero=True, hi=10.0)
    tau_end = _float(fd.get("tau_end", 0.0005), "fit.tau_end", allow_zero=True, hi=10.0)
    sched = _choice(fd.get("tau_schedule", "geometric"), "fit.tau_schedule", TAU_SCHEDULES)
    if sched == "geometric" and (tau_start == 0) != (tau_end == 0):
        raise ValueError(f"config: fit.tau_end: a geometric schedule needs tau_start and tau_end both > 0 "
                         f"(or both 0), got tau_start={tau_start}, tau_end={tau_end}")
    if tau_end > tau_start:
        raise ValueError(f"config: fit.tau_end: expected <= tau_start ({tau_start}) (annealing towards hard), got {tau_end}")
    lr_default = 1.0 if opt == "lbfgs" else 0.1
    fit = FitConfig(opt, _int(fd.get("steps", 150), "fit.steps", lo=1, below=STEPS_BELOW),
                    _float(fd.get("lr", lr_default), "fit.lr", hi=1e3), loss, params, tau_start, tau_end, sched,
                    _int(fd.get("tau_stages", 3), "fit.tau_stages", lo=1, below=1000),
                    _choice(fd.get("lookup", "bilinear"), "fit.lookup", LOOKUPS),
                    _int(fd.get("checkpoint_every", 25), "fit.checkpoint_every", lo=1, below=STEPS_BELOW),
                    _float(fd.get("rtol", 1e-5), "fit.rtol", below=1.0), _float(fd.get("atol", 1e-7), "fit.atol", below=1.0),
                    init, _bool(fd.get("init_grid", False), "fit.init_grid"),
                    _choice(fd.get("residual_dtype", "auto"), "fit.residual_dtype", RESIDUAL_DTYPES),
                    _float(fd.get("pixel_fraction", 1.0), "fit.pixel_fraction", hi=1.0),
                    _float(fd.get("kernel_reg", 0.0), "fit.kernel_reg", allow_zero=True, hi=MAX_KERNEL_REG),
                    _choice(fd.get("lm_damping", "trust_region"), "fit.lm_damping", LM_DAMPINGS))
    if fit.kernel_reg > 0 and not tensors:
        raise ValueError(f"config: fit.kernel_reg: {fit.kernel_reg:g} > 0 penalises a fitted kernel or weights, but "
                         f"fit.params = {list(params)} has neither; add 'kernel'/'weights' or set kernel_reg = 0")
    if fit.pixel_fraction < 1.0:
        why = ("fit.optimizer = {!r}: LBFGS's line search and the optimistix solvers need a deterministic "
               "objective; use 'adam'".format(opt) if opt != "adam" else
               "fit.loss = 'ssim': its window needs whole images; use 'l1' or 'l2'" if loss == "ssim" else
               "ssao.method = 'gtao': row bands need the classic estimator" if is_gtao else None)
        if why:
            raise ValueError(f"config: fit.pixel_fraction: {fit.pixel_fraction:g} < 1 (row bands) is not available "
                             f"with {why}, or set pixel_fraction = 1")

    if fit.residual_dtype == "float32" and fit.rtol < FLOAT32_MIN_RTOL:
        raise ValueError(f"config: fit.rtol: {fit.rtol:g} is below what a float32 residual can resolve "
                         f"({FLOAT32_MIN_RTOL:g}) with fit.residual_dtype = 'float32'; use 'float64' or 'auto'")

    nm = d.get("name", name if name is not None else "experiment")
    check_stem(_str(nm, "name"), "config: name")  # run names go into file names
    return ExperimentConfig(nm, _int(d.get("seed", 0), "seed", lo=0, below=SEED_BELOW), data, ref, ssao, fit, source,
                            gtao)


def load_config(path_or_name) -> ExperimentConfig:
    """Read and validate an experiment config.

    Args:
        path_or_name: a TOML file path, or the stem of a bundled config in ``configs/``
            (``"demo"`` → ``configs/demo.toml``).

    Raises:
        FileNotFoundError: no such file or bundled config.
        ValueError: not UTF-8, invalid TOML, an unknown key or a bad value (the message names the
            file or the key).
    """
    if isinstance(path_or_name, ExperimentConfig):
        return path_or_name
    p = Path(path_or_name)
    if not p.is_file():
        # a bundled config is named by its bare stem ("../x" never reaches outside configs/)
        avail = sorted(x.stem for x in CONFIG_DIR.glob("*.toml")) if CONFIG_DIR.is_dir() else []
        if str(path_or_name) in avail:
            p = CONFIG_DIR / f"{path_or_name}.toml"
        else:
            what = "a folder" if p.is_dir() else "neither a file nor a bundled config"
            raise FileNotFoundError(f"config: {str(path_or_name)!r} is {what} (expected a TOML file or a "
                                    f"bundled config: {avail})")
    raw = read_toml(p, f"config: {p}")
    return config_from_dict(raw, base_dir=p.parent, source=str(p.resolve()), name=p.stem)
