r"""Ship the fitted constants: a self-contained GLSL shader, a C/C++ header, and a check on a real driver.

:func:`export_run` turns a run folder (``params.json`` of :func:`ssao_torch.fit.run_fit`) into an
export folder; :func:`export_shader` does the same for any settings object; :func:`verify_export`
runs the exported shaders on a real OpenGL 3.3 context (:mod:`ssao_torch.gl`: moderngl, headless
EGL) over a G-buffer and compares them with :func:`ssao_torch.ssao.ssao` at ``tau = 0`` with the
nearest lookup (then the blur and the strength), as the fit evaluated them.

The export folder holds:

* ``ssao.frag`` — GLSL 330 core, LearnOpenGL's structure and names. Inputs: ``in vec2 TexCoords``
  (the pixel centre), ``uniform sampler2D gPosition`` and ``gNormal`` (view-space RGB32F,
  ``GL_NEAREST``, ``CLAMP_TO_EDGE``), ``uniform mat4 projection``; output ``out float FragColor``.
  Everything else is baked in as constants: ``kernelSize`` (S), the kernel ``samples[S]``, the
  4×4 rotation tile ``noise[16]`` indexed by ``ivec2(gl_FragCoord.xy) % 4``, ``radius``, ``bias``,
  ``power``, ``strength`` and the range check. ``#define SSAO_DEPTH_ONLY`` (a commented line right
  after ``#version``) switches to a depth-only G-buffer: ``uniform sampler2D gDepth`` (linear view
  depth ``−z``, R32F, 0 = background) replaces ``gPosition`` and the fragment's position is rebuilt
  through ``inverse(projection)`` exactly as :func:`ssao_torch.ssao.position_from_depth` does.
* ``ssao_blur.frag`` — the blur the run was fitted with (``uniform sampler2D ssaoInput``, the SSAO
  pass's output): LearnOpenGL's 4×4 box (its ``ssao_blur.fs`` loop verbatim), the report's 4-tap, or
  the depth/normal cross-bilateral (it also reads ``gPosition``/``gDepth`` and ``gNormal``). Not
  written when the run used no blur. The strength ``ao' = 1 − k (1 − ao)`` is applied by the last
  pass (the blur if there is one, else the SSAO pass), where the fit applied it.
* ``ssao_constants.h`` — the same constants as ``constexpr`` arrays (C++; ``static const`` in C).

**Learned kernels and per-sample weights.** The kernel is baked as it is (a run that fitted
``"kernel"`` exports its learned offsets: ``fitted.kernel`` in ``params.json``, checked to be
``(S, 3)``, inside the unit ball and, for a hemisphere run, ``z >= 0``). Per-sample weights (a run
that fitted ``"weights"``, or ``SSAOSettings.weights``) become a second constant array
``weights[kernelSize]`` and the constant ``weightSum`` (their float32 sum); the loop accumulates
``occlusion += weights[i] * (...) * rangeCheck`` and ``occlusion = 1.0 - occlusion / weightSum``,
i.e. ``AO = (1 − Σ w_k occ_k / Σ w_k)^power`` as :func:`ssao_torch.ssao.ssao` computes it. Without
weights the shader is exactly the unweighted one.
* ``settings.json`` — the full settings (kernel and tile included, as exact float32 values) and
  the provenance (run, scenes, d, fitted MAE, package version).
* ``README.md`` — how to wire it into a deferred renderer.

**Exactness.** Every float is written as the shortest decimal that parses back to the *same*
float32 both when a compiler rounds it straight to float32 and when it goes through double, so
the constants are bit-identical to the tensors that were fitted. What the shader computes follows
:mod:`ssao_torch.ssao`'s documented deviations from the literal LearnOpenGL GLSL (a background
texel never occludes, the ``w`` guard, the Gram–Schmidt fallback, ``pow`` guarded at 0), so it
equals the torch model up to float rounding: a sample whose depth test or range check sits on a
tie can flip, which moves a pixel by at most ``1/S`` (before the power).

**Noise rows.** Torch pixel ``(i, j)`` (row ``i`` from the top) uses ``tile[i % 4, j % 4]``. GL
counts rows from the bottom (``y = H − 1 − i``), so the shader's ``noise`` array is laid out in GL
row order for a framebuffer height that is a multiple of 4 (``noise[4·(y % 4) + x % 4] =
tile[(3 − y % 4) % 4, x % 4]``, i.e. :func:`ssao_torch.kernel.noise_texture_for_gl` with height 4)
and shifted by ``H % 4`` rows for other heights (one line in the shader, ``H`` from
``textureSize``).

The exporter takes an :class:`ExportSettings` (or any object with its attributes, e.g. the
``SSAOSettings`` of the settings refactor: :func:`as_export_settings` is the one converter).
"""
from __future__ import annotations

import json
import math
import os
import shutil
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

__all__ = [
    "ExportSettings",
    "as_export_settings",
    "load_params",
    "settings_from_params",
    "export_shader",
    "export_run",
    "export_summary",
    "load_export",
    "torch_reference",
    "verify_export",
    "verify_scene",
    "VerifyReport",
    "ViewCheck",
    "GLUnavailableError",
    "glsl_float",
    "EXPORT_BLURS",
    "EXPORT_RANGE_CHECKS",
    "BILATERAL",
    "PARAMS_ESTIMATOR",
    "PARAMS_FORMAT_VERSIONS",
    "EXPORT_FORMAT_VERSION",
]

from ._checks import check_choice  # noqa: E402
from .blur import BILATERAL as _BLUR_BILATERAL  # noqa: E402
from .blur import BLUR_NAMES  # noqa: E402
from .gl import GLUnavailableError  # noqa: E402  (re-exported: the one error for "no GL context")

EXPORT_BLURS = BLUR_NAMES
EXPORT_RANGE_CHECKS = ("none", "hard", "smooth")
EXPORT_KERNEL_SHAPES = ("hemisphere", "sphere", "explicit")
#: ``ExportSettings.kernel_pattern`` (documentation): the generated patterns, a fitted kernel, a given one
EXPORT_KERNEL_PATTERNS = ("random", "fibonacci", "fibonacci_cosine", "hammersley", "learned", "explicit")
#: the cross-bilateral's settings (the defaults of :func:`ssao_torch.blur.bilateral_blur`, which is
#: what the fitter's ``blur = "bilateral"`` runs)
BILATERAL = _BLUR_BILATERAL  # ssao_torch.blur.BILATERAL: the parameters the bilateral pass bakes in
#: ``params.json`` files this exporter reads: the classic SSAO estimator, format version 1 (a file
#: without these keys is the current run_fit format, i.e. "ssao", version 1)
PARAMS_ESTIMATOR = "ssao"
#: ``params.json`` of a GTAO run (``[ssao] method = "gtao"``): exported by
#: :func:`ssao_torch.gtao_glsl.export_gtao_shader` (:func:`export_run` dispatches on ``"estimator"``)
GTAO_ESTIMATOR = "gtao"
PARAMS_FORMAT_VERSIONS = (1,)
#: version of ``settings.json`` in an export folder
EXPORT_FORMAT_VERSION = 1
_EXPORT_FORMAT = "ssao_torch.export"

_W_EPS = 1e-6            # = ssao._W_EPS (the eye-plane guard)
_GS_EPS2 = 1e-10         # = ssao._GS_EPS2 (Gram–Schmidt fallback threshold)
_POW_EPS2 = float(np.finfo(np.float32).eps) ** 2   # = ssao._safe_pow's eps² in float32

FILES = {"ssao": "ssao.frag", "blur": "ssao_blur.frag", "header": "ssao_constants.h",
         "settings": "settings.json", "readme": "README.md"}


# ------------------------------------------------------------------------------------- literals
def glsl_float(x) -> str:
    """An exact float32 literal for GLSL/C: the shortest decimal of ``float32(x)`` as a double.

    That decimal lies within half a double ulp of the float32 value, so it rounds back to the same
    float32 whether a compiler parses it straight to float32 or to double first (no double-rounding
    case exists: the float32 rounding midpoints are 2^29 double ulps away).

    >>> glsl_float(0.1), glsl_float(1), glsl_float(-2.5e-7)
    ('0.10000000149011612', '1.0', '-2.499999993688107e-07')
    """
    f = np.float32(x)
    if not np.isfinite(f):
        raise ValueError(f"value: expected a finite float32, got {x!r}")
    s = repr(float(f))
    if "e" not in s and "." not in s:
        s += ".0"
    return s


def _c_float(x) -> str:
    return glsl_float(x) + "f"


# ------------------------------------------------------------------------------------- settings
def _real(x, name: str) -> float:
    if isinstance(x, torch.Tensor):
        if x.numel() != 1:
            raise ValueError(f"{name}: expected a scalar, got a tensor of shape {tuple(x.shape)}")
        x = float(x.detach())
    if isinstance(x, bool) or not isinstance(x, (int, float, np.floating, np.integer)):
        raise ValueError(f"{name}: expected a number, got {type(x).__name__}")
    x = float(x)
    if not math.isfinite(x):
        raise ValueError(f"{name}: expected a finite number, got {x}")
    return x


def _f32(x: float) -> float:
    return float(np.float32(x))


def _check_export_weights(w, samples: int, name: str = "weights") -> torch.Tensor:
    """``(S,)`` per-sample weights → float32 CPU tensor: finite, ``>= 0``, not all zero, float32 sum
    finite and ``> 0`` (what the shader divides by). ``ValueError`` naming ``name``."""
    if not isinstance(w, torch.Tensor):
        try:
            w = torch.as_tensor(np.asarray(w, dtype=np.float64))
        except (TypeError, ValueError) as e:
            raise ValueError(f"{name}: expected an array of shape ({samples},), got {type(w).__name__}") from e
    if w.is_complex() or w.dtype == torch.bool:
        raise ValueError(f"{name}: expected real numbers, got dtype {w.dtype}")
    if tuple(w.shape) != (samples,):
        raise ValueError(f"{name}: expected shape ({samples},) (one weight per kernel sample), got {tuple(w.shape)}")
    w32 = w.detach().to("cpu", torch.float32).contiguous()
    if not bool(torch.isfinite(w32).all()):
        raise ValueError(f"{name}: expected finite float32 values")
    if bool((w32 < 0).any()):
        raise ValueError(f"{name}: expected weights >= 0, got min {float(w32.min()):.6g}")
    if not bool((w32 > 0).any()):
        raise ValueError(f"{name}: expected at least one weight > 0, got all zero")
    if not math.isfinite(_weight_sum(w32)):
        raise ValueError(f"{name}: their float32 sum overflows")
    return w32


def _weight_sum(w32: torch.Tensor) -> float:
    """Σw in float32, accumulated in index order (as a GLSL loop would)."""
    acc = np.float32(0.0)
    with np.errstate(over="ignore"):
        for v in w32.numpy():
            acc = np.float32(acc + v)
    return float(acc)


@dataclass(frozen=True, eq=False)
class ExportSettings:
    """Exactly what the exported shader needs (the classic estimator at ``tau = 0``, nearest lookup).

    Attributes:
        radius: sampling radius, world units, ``> 0`` (stored as its float32 value).
        bias: depth bias, world units, finite.
        power: exponent on ``1 − occlusion``, ``>= 0``.
        kernel: ``(S, 3)`` float32 CPU tensor, tangent-space offsets in radii.
        noise: ``(4, 4, 3)`` float32 CPU tensor, the rotation tile (row 0 = top, as fitted).
        strength: ``ao' = 1 − strength · (1 − ao)`` after the blur (the fitter's strength), finite.
        kernel_shape: ``"hemisphere"``, ``"sphere"`` or ``"explicit"`` (documentation only: the
            kernel tensor is what is baked).
        range_check: ``"none"``, ``"hard"`` (v1) or ``"smooth"`` (v2).
        blur: ``"none"``, ``"box4x4"`` (LearnOpenGL), ``"4tap"`` (the report's) or ``"bilateral"``.
        kernel_seed: the seed the kernel and tile were generated from, or None (recorded only).
        weights: ``(S,)`` float32 CPU tensor of per-sample weights (finite, ``>= 0``, not all zero,
            float32 sum finite and ``> 0``), or ``None`` (all equal: the unweighted shader).
        kernel_pattern: how the kernel was made (documentation only): one of
            :data:`ssao_torch.kernel.KERNEL_PATTERNS`, ``"learned"`` (fitted) or ``"explicit"``.
    """

    radius: float
    bias: float
    power: float
    kernel: torch.Tensor
    noise: torch.Tensor
    strength: float = 1.0
    kernel_shape: str = "hemisphere"
    range_check: str = "hard"
    blur: str = "none"
    kernel_seed: int | None = None
    weights: torch.Tensor | None = None
    kernel_pattern: str = "random"

    def __post_init__(self):
        r = _real(self.radius, "radius")
        if not r > 0 or not np.float32(r) > 0:
            raise ValueError(f"radius: expected a finite number > 0, got {r}")
        p = _real(self.power, "power")
        if p < 0:
            raise ValueError(f"power: expected a finite number >= 0, got {p}")
        for name, v in (("radius", r), ("bias", _real(self.bias, "bias")), ("power", p),
                        ("strength", _real(self.strength, "strength"))):
            if not np.isfinite(np.float32(v)):
                raise ValueError(f"{name}: expected a value representable in float32, got {v}")
            object.__setattr__(self, name, _f32(v))
        for name, shape in (("kernel", ("S", 3)), ("noise", (4, 4, 3))):
            t = getattr(self, name)
            if not isinstance(t, torch.Tensor):
                try:
                    t = torch.as_tensor(np.asarray(t, dtype=np.float64))
                except (TypeError, ValueError) as e:
                    raise ValueError(f"{name}: expected a tensor of shape {shape}, got {type(t).__name__}") from e
            if not t.is_floating_point():
                t = t.double()
            want_ok = t.dim() == len(shape) and all(s == "S" or t.shape[k] == s for k, s in enumerate(shape))
            if not want_ok or t.numel() == 0:
                raise ValueError(f"{name}: expected shape {shape}, got {tuple(t.shape)}")
            t = t.detach().to("cpu", torch.float32).contiguous()
            if not bool(torch.isfinite(t).all()):
                raise ValueError(f"{name}: expected finite float32 values")
            object.__setattr__(self, name, t)
        for name, choices in (("kernel_shape", EXPORT_KERNEL_SHAPES), ("range_check", EXPORT_RANGE_CHECKS),
                              ("blur", EXPORT_BLURS)):
            v = getattr(self, name)
            if v not in choices:
                raise ValueError(f"{name}: expected one of {list(choices)}, got {v!r}")
        if self.kernel_seed is not None and (isinstance(self.kernel_seed, bool) or not isinstance(self.kernel_seed, int)):
            raise ValueError(f"kernel_seed: expected an int or None, got {self.kernel_seed!r}")
        if self.kernel_pattern not in EXPORT_KERNEL_PATTERNS:
            raise ValueError(f"kernel_pattern: expected one of {list(EXPORT_KERNEL_PATTERNS)}, got {self.kernel_pattern!r}")
        if self.weights is not None:
            object.__setattr__(self, "weights", _check_export_weights(self.weights, self.samples))

    @property
    def samples(self) -> int:
        """S, the number of kernel samples."""
        return int(self.kernel.shape[0])

    def to_dict(self) -> dict:
        """JSON-ready dict; floats are the exact float32 values (``float`` round-trips them)."""
        return {"estimator": PARAMS_ESTIMATOR, "radius": self.radius, "bias": self.bias, "power": self.power,
                "strength": self.strength, "samples": self.samples, "kernel_shape": self.kernel_shape,
                "kernel_seed": self.kernel_seed, "range_check": self.range_check, "blur": self.blur,
                "lookup": "nearest", "tau": 0.0,
                "bilateral": dict(BILATERAL) if self.blur == "bilateral" else None,
                "kernel": self.kernel.double().tolist(), "noise": self.noise.double().tolist(),
                "kernel_pattern": self.kernel_pattern,
                "weights": None if self.weights is None else self.weights.double().tolist()}

    @staticmethod
    def from_dict(d: dict) -> "ExportSettings":
        """Inverse of :meth:`to_dict` (``settings.json``'s ``"settings"``)."""
        if not isinstance(d, dict):
            raise ValueError(f"settings: expected a JSON object, got {type(d).__name__}")
        try:
            return ExportSettings(radius=d["radius"], bias=d["bias"], power=d["power"], strength=d["strength"],
                                  kernel=torch.tensor(d["kernel"], dtype=torch.float64),
                                  noise=torch.tensor(d["noise"], dtype=torch.float64),
                                  kernel_shape=d["kernel_shape"], range_check=d["range_check"], blur=d["blur"],
                                  kernel_seed=d.get("kernel_seed"), kernel_pattern=d.get("kernel_pattern", "random"),
                                  weights=None if d.get("weights") is None else
                                  torch.tensor(d["weights"], dtype=torch.float64))
        except KeyError as e:
            raise ValueError(f"settings: missing key {e.args[0]!r}") from None


def as_export_settings(obj, *, blur: str | None = None) -> ExportSettings:
    """Any settings object → :class:`ExportSettings` (the one converter; duck typing).

    ``obj`` needs ``radius``, ``bias``, ``power`` and either a ``kernel`` tensor or ``samples`` +
    ``kernel_seed`` (or ``seed``) + ``kernel_shape``; optional: ``noise`` (default the seed's tile),
    ``strength`` (1), ``range_check`` (``"smooth"``, :func:`ssao`'s default), ``blur`` (``"none"``).
    ``lookup`` and ``tau``, when present, must be ``"nearest"`` / 0 (what the shader computes) —
    otherwise ``ValueError``. ``blur=`` overrides the object's blur.
    """
    if isinstance(obj, ExportSettings):
        if blur is None or blur == obj.blur:
            return obj
        d = {f: getattr(obj, f) for f in ("radius", "bias", "power", "kernel", "noise", "strength",
                                          "kernel_shape", "range_check", "kernel_seed", "weights", "kernel_pattern")}
        return ExportSettings(**d, blur=blur)
    from .kernel import make_kernel, noise_tile

    for name in ("radius", "bias", "power"):
        if not hasattr(obj, name):
            raise ValueError(f"settings: expected an object with radius, bias and power, got {type(obj).__name__} "
                             f"without {name!r}")
    lookup = getattr(obj, "lookup", "nearest")
    if lookup != "nearest":
        raise ValueError(f"settings.lookup: the shader uses GL_NEAREST; expected 'nearest', got {lookup!r}")
    tau = getattr(obj, "tau", 0.0)
    if tau not in (0, 0.0, None):
        raise ValueError(f"settings.tau: the shader is the exact algorithm; expected 0, got {tau!r}")
    seed = getattr(obj, "kernel_seed", getattr(obj, "seed", None))
    shape = getattr(obj, "kernel_shape", "hemisphere")
    kernel = getattr(obj, "kernel", None)
    pattern = getattr(obj, "kernel_pattern", "random")
    if kernel is None:
        samples = getattr(obj, "samples", None)
        if samples is None or (seed is None and pattern == "random"):
            raise ValueError("settings.kernel: expected a kernel tensor or samples and kernel_seed")
        kernel = make_kernel(samples, 0 if seed is None else seed, shape, dtype=torch.float64, pattern=pattern)
    elif pattern == "random":
        pattern = "explicit"
    weights = getattr(obj, "weights", None)
    noise = getattr(obj, "noise", None)
    if noise is None:
        if seed is None:
            raise ValueError("settings.noise: expected a (4, 4, 3) tile or a kernel_seed to generate it")
        noise = noise_tile(seed, dtype=torch.float64)
    return ExportSettings(radius=obj.radius, bias=obj.bias, power=obj.power, kernel=kernel, noise=noise,
                          strength=getattr(obj, "strength", 1.0), kernel_shape=shape,
                          range_check=getattr(obj, "range_check", "smooth"),
                          blur=blur if blur is not None else getattr(obj, "blur", "none"), kernel_seed=seed,
                          weights=weights, kernel_pattern=pattern)


# ------------------------------------------------------------------------------------- params.json
def _get(d: dict, path: str):
    cur = d
    for k in path.split("."):
        if not isinstance(cur, dict) or k not in cur:
            raise ValueError(f"params: missing key {path!r} (not a run folder's params.json of ssao_torch.fit?)")
        cur = cur[k]
    return cur


def _check_params(params) -> dict:
    if not isinstance(params, dict):
        raise ValueError(f"params: expected the params.json object (a dict), got {type(params).__name__}")
    est = params.get("estimator", PARAMS_ESTIMATOR)
    if est not in (PARAMS_ESTIMATOR, GTAO_ESTIMATOR):
        raise ValueError(f"params: estimator {est!r} is not supported by this exporter (expected {PARAMS_ESTIMATOR!r} "
                         f"or {GTAO_ESTIMATOR!r})")
    ver = params.get("format_version", 1)
    if isinstance(ver, bool) or ver not in PARAMS_FORMAT_VERSIONS:
        raise ValueError(f"params: format_version {ver!r} is not supported (expected one of {list(PARAMS_FORMAT_VERSIONS)})")
    if est == GTAO_ESTIMATOR:
        try:
            for k in ("fitted.radius_over_d", "fitted_absolute", "gtao", "distance_over_scale"):
                _get(params, k)
            if not isinstance(params["fitted_absolute"], dict) or not params["fitted_absolute"]:
                raise ValueError("params: fitted_absolute: expected a non-empty object {scene: {d, ...}}")
        except ValueError as e:
            raise ValueError(f"params: estimator 'gtao' (a GTAO run's params.json): {str(e).removeprefix('params: ')}") \
                from None
        return params
    for k in ("fitted.radius_over_d", "fitted.bias_over_d", "fitted.power", "fitted_absolute", "ssao.samples",
              "ssao.kernel_seed", "ssao.kernel_shape", "ssao.range_check", "ssao.blur"):
        _get(params, k)
    if not isinstance(params["fitted_absolute"], dict) or not params["fitted_absolute"]:
        raise ValueError("params: fitted_absolute: expected a non-empty object {scene: {d, ...}}")
    return params


def load_params(run_dir) -> dict:
    """Read and check ``RUN_DIR/params.json`` (``run_dir`` may also be the file itself).

    Raises ``ValueError`` naming ``run_dir`` (no such folder, no params.json, not JSON) or
    ``params`` (another estimator or format version, missing keys).
    """
    p = Path(run_dir)
    f = p / "params.json" if p.is_dir() else p
    if not p.exists():
        raise ValueError(f"run_dir: {str(p)!r} does not exist")
    if not f.is_file():
        raise ValueError(f"run_dir: {str(p)!r} has no params.json (not a run folder of ssao-torch fit)")
    try:
        params = json.loads(f.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ValueError(f"run_dir: {str(f)!r} is not valid JSON ({e})") from None
    return _check_params(params)


def _check_distance(distance) -> float:
    if isinstance(distance, bool) or not isinstance(distance, (int, float, np.floating, np.integer)):
        raise ValueError(f"distance: expected a finite number > 0 (world units), got {distance!r}")
    d = float(distance)
    if not (math.isfinite(d) and d > 0):
        raise ValueError(f"distance: expected a finite number > 0 (world units), got {d}")
    return d


def _resolve_distance(params: dict, distance, scene) -> dict:
    """``{"d": float, "source": "scene"|"distance", "scene": name|None}``."""
    absolute = params["fitted_absolute"]
    if distance is not None and scene is not None:
        raise ValueError("distance: give either distance or scene, not both")
    if distance is not None:
        return {"d": _check_distance(distance), "source": "distance", "scene": None}
    if scene is None:
        name = next(iter(absolute))
        return {"d": _check_distance(_real(absolute[name].get("d"), "params: fitted_absolute.d")),
                "source": "run's first scene", "scene": name}
    if not isinstance(scene, (str, os.PathLike)):
        raise ValueError(f"scene: expected a scene name or a scene TOML path, got {type(scene).__name__}")
    if str(scene) in absolute:
        d = absolute[str(scene)].get("d")
        return {"d": _check_distance(_real(d, "params: fitted_absolute.d")), "source": "run scene", "scene": str(scene)}
    from .scenes import load_scene

    try:
        sc = load_scene(scene)
    except (FileNotFoundError, ValueError, OSError) as e:
        msg = " ".join(str(e).split())
        raise ValueError(f"scene: unknown scene {str(scene)!r} (not one of the run's {list(absolute)}, "
                         f"nor a bundled scene or scene file: {msg})") from None
    dos = _real(_get(params, "distance_over_scale"), "params: distance_over_scale")
    return {"d": _check_distance(dos * sc.scale), "source": "scene scale x distance_over_scale", "scene": sc.name}


def settings_from_params(params: dict, *, distance=None, scene=None) -> ExportSettings:
    """The :class:`ExportSettings` of a run's ``params.json`` dict.

    radius / bias = the run's fitted multiples of d times ``d``, computed in float32 as the fitter
    does (``float32(d) · float32(radius/d)``), so at a run scene's own d the constants are exactly the
    ones the fit evaluated. ``d`` is ``distance`` (world units) if given, else the named scene's d (a
    run scene: its recorded d; any other bundled scene or scene TOML: the run's
    ``distance_over_scale`` × that scene's ``scale``), else the run's first scene's d. Kernel and tile
    are regenerated from ``ssao.samples`` / ``kernel_seed`` / ``kernel_shape`` / ``kernel_pattern``
    (``ssao.kernel_pattern``, else ``config.ssao.kernel_pattern``, else ``"random"``) exactly as the
    fit built them (float64 generator, then float32), or taken from ``ssao.kernel`` when the run
    recorded an explicit kernel. A learned kernel (``fitted.kernel``: ``S`` × 3, inside the unit
    ball, ``z >= 0`` for a hemisphere run) replaces it and learned weights (``fitted.weights``:
    ``S`` values ``>= 0``, not all zero) are baked as the second array; a bad one raises
    ``ValueError`` naming ``params: fitted.kernel`` / ``params: fitted.weights``.
    """
    from .fit.params import values_from_block
    from .kernel import make_kernel, noise_tile

    params = _check_params(params)
    where = _resolve_distance(params, distance, scene)
    d32 = np.float32(where["d"])
    fitted, s = params["fitted"], params["ssao"]
    r_over = np.float32(_real(fitted["radius_over_d"], "params: fitted.radius_over_d"))
    b_over = np.float32(_real(fitted["bias_over_d"], "params: fitted.bias_over_d"))
    seed, samples, shape = s["kernel_seed"], s["samples"], s["kernel_shape"]
    cfg_ssao = params.get("config", {}).get("ssao", {}) if isinstance(params.get("config"), dict) else {}
    pattern = s.get("kernel_pattern", cfg_ssao.get("kernel_pattern", "random") if isinstance(cfg_ssao, dict) else "random")
    try:
        if s.get("kernel") is not None:
            kernel, shape, pattern = torch.tensor(s["kernel"], dtype=torch.float64), "explicit", "explicit"
        else:
            kernel = make_kernel(samples, seed, shape, dtype=torch.float64, pattern=pattern)
        noise = torch.tensor(s["noise"], dtype=torch.float64) if s.get("noise") is not None \
            else noise_tile(seed, dtype=torch.float64)
    except (TypeError, ValueError) as e:
        raise ValueError(f"params: ssao: {e}") from None
    learned = values_from_block(fitted, name="params: fitted", kernel_shape=shape if shape != "explicit" else "sphere",
                                samples=int(kernel.shape[0]) if isinstance(samples, int) else None)
    weights = learned.get("weights")
    if "kernel" in learned:
        kernel, pattern = learned["kernel"], "learned"
    return ExportSettings(radius=float(d32 * r_over), bias=float(d32 * b_over),
                          power=_real(fitted["power"], "params: fitted.power"),
                          strength=_real(fitted.get("strength", 1.0), "params: fitted.strength"),
                          kernel=kernel, noise=noise, kernel_shape=shape, range_check=s["range_check"],
                          blur=s["blur"], kernel_seed=seed, weights=weights, kernel_pattern=pattern)


def _run_provenance(params: dict, run_dir, where: dict) -> dict:
    metrics = params.get("metrics", {}).get("fitted", {})
    mae = {split: m.get("mae") for split, m in metrics.items() if isinstance(m, dict)}
    per_scene = {}
    for split, m in metrics.items():
        if isinstance(m, dict) and isinstance(m.get("per_scene"), dict):
            per_scene[split] = {sc: v.get("mae") for sc, v in m["per_scene"].items()}
    fitted = params["fitted"]
    return {"run_name": params.get("name"), "run_dir": str(Path(run_dir).resolve()), "status": params.get("status"),
            "scenes": list(params["fitted_absolute"]), "views": params.get("views"),
            "d": where["d"], "d_source": where["source"], "d_scene": where["scene"],
            "radius_over_d": fitted["radius_over_d"], "bias_over_d": fitted["bias_over_d"],
            "distance_over_scale": params.get("distance_over_scale"),
            "fitted_mae": mae, "fitted_mae_per_scene": per_scene,
            "fit_ssao": params.get("ssao"),
            "fit_loss": params.get("fit", {}).get("loss"), "optimizer": params.get("optimizer", {}).get("name"),
            "fit_versions": params.get("versions")}


# ------------------------------------------------------------------------------------- GLSL
def _comment(text) -> str:
    return " ".join(str(text).split()).replace("*/", "* /")


def _vec3_list(rows, indent: str = "    ") -> str:
    return ",\n".join(f"{indent}vec3({', '.join(glsl_float(v) for v in r)})" for r in rows)


def _noise_gl(noise: torch.Tensor) -> torch.Tensor:
    """(4, 4, 3) in GL row order for a framebuffer height that is a multiple of 4: [y % 4][x % 4]."""
    from .kernel import noise_texture_for_gl

    return noise_texture_for_gl(noise, 4)


def _pow_glsl(var: str, s: ExportSettings) -> str:
    if s.power == 0.0:
        return "1.0"
    if s.power == 1.0:  # written out: drivers whose pow is exp2(log2(x)) would not return x exactly
        return f"({var} > 0.0 ? max({var}, POW_EPS2) : 0.0)"
    return f"({var} > 0.0 ? pow(max({var}, POW_EPS2), power) : 0.0)"


def _ssao_frag(s: ExportSettings, header: list[str]) -> str:
    S = s.samples
    if s.range_check == "hard":
        rc = "float rangeCheck = abs(fragPos.z - sampleDepth) < radius ? 1.0 : 0.0;   // range check v1 (hard)"
    elif s.range_check == "smooth":
        rc = ("float x = radius / max(abs(fragPos.z - sampleDepth), radius);          // = clamp(radius / |dz|, 0, 1)\n"
              "        float rangeCheck = x * x * (3.0 - 2.0 * x);                    // range check v2: smoothstep(0.0, 1.0, radius / |dz|)")
    else:
        rc = "float rangeCheck = 1.0;                                                  // no range check"
    last = s.blur == "none"
    if s.weights is None:
        wdecl = ""
        acc = "occlusion += (sampleDepth >= samplePos.z + bias ? 1.0 : 0.0) * rangeCheck;"
        fin = "occlusion = 1.0 - (occlusion / float(kernelSize));"
    else:
        wl = s.weights.tolist()
        rows = ",\n".join("    " + ", ".join(glsl_float(v) for v in wl[i:i + 8]) for i in range(0, len(wl), 8))
        wdecl = (f"\n// per-sample weights (AO = 1 - sum w_i occ_i / sum w_i) and their float32 sum\n"
                 f"const float weights[kernelSize] = float[kernelSize](\n{rows}\n);\n"
                 f"const float weightSum = {glsl_float(_weight_sum(s.weights))};\n")
        acc = "occlusion += weights[i] * ((sampleDepth >= samplePos.z + bias ? 1.0 : 0.0) * rangeCheck);"
        fin = "occlusion = 1.0 - (occlusion / weightSum);"
    out = ("    FragColor = 1.0 - strength * (1.0 - ao);   // strength (no blur pass follows)\n" if last else
           "    FragColor = ao;                           // strength is applied by ssao_blur.frag\n")
    hdr = "\n".join(f"// {_comment(h)}" for h in header)
    return f"""#version 330 core
// #define SSAO_DEPTH_ONLY
{hdr}
//
// LearnOpenGL's SSAO pass (John Chapman's normal-oriented hemisphere) with the fitted constants
// baked in, bit-identical float32 literals. Inputs: TexCoords (pixel centre, from the screen quad),
// gPosition / gNormal (view space, RGB32F, GL_NEAREST, CLAMP_TO_EDGE; background position z >= 0,
// e.g. cleared to 0) and projection. Depth-only G-buffers: uncomment SSAO_DEPTH_ONLY above and bind
// gDepth (linear view depth -z, R32F, 0 = background) instead of gPosition. Output: R32F ambient
// factor, 1 = unoccluded (background 1).
out float FragColor;

in vec2 TexCoords;

#ifdef SSAO_DEPTH_ONLY
uniform sampler2D gDepth;
#else
uniform sampler2D gPosition;
#endif
uniform sampler2D gNormal;

uniform mat4 projection;

const int kernelSize = {S};
const float radius = {glsl_float(s.radius)};
const float bias = {glsl_float(s.bias)};
const float power = {glsl_float(s.power)};
const float strength = {glsl_float(s.strength)};
const float POW_EPS2 = {glsl_float(_POW_EPS2)};   // float32 eps^2: pow's base is kept above it

// tangent-space kernel, in radii ({s.kernel_shape}, {s.kernel_pattern}, seed {s.kernel_seed})
const vec3 samples[kernelSize] = vec3[kernelSize](
{_vec3_list(s.kernel.tolist())}
);
{wdecl}
// 4x4 rotation tile in GL row order: noise[4 * (y % 4) + x % 4] for a framebuffer height H that is a
// multiple of 4 (other heights: the row shift in main); torch row i = H - 1 - y uses tile[i % 4].
const vec3 noise[16] = vec3[16](
{_vec3_list(_noise_gl(s.noise).reshape(16, 3).tolist())}
);

// the G-buffer's view-space z at uv (GL_NEAREST); background texels read z >= 0
float viewZ(vec2 uv)
{{
#ifdef SSAO_DEPTH_ONLY
    return -texture(gDepth, uv).r;
#else
    return texture(gPosition, uv).z;
#endif
}}

#ifdef SSAO_DEPTH_ONLY
// ssao_torch.position_from_depth: the pixel centre's ray unprojected at NDC z = -1 and z = +1, and
// the point at view z = -depth on it
vec3 positionFromDepth(float depth, vec2 size)
{{
    vec2 ndc = vec2(2.0 * gl_FragCoord.x / size.x - 1.0, 1.0 - 2.0 * (size.y - gl_FragCoord.y) / size.y);
    mat4 invProjection = inverse(projection);
    vec4 a = invProjection * vec4(ndc, -1.0, 1.0);
    vec4 e = invProjection * vec4(ndc, 1.0, 1.0);
    vec3 a3 = a.xyz / a.w;
    vec3 e3 = e.xyz / e.w;
    float t = (-depth - a3.z) / (e3.z - a3.z);
    return a3 + t * (e3 - a3);
}}
#endif

void main()
{{
    // get input for SSAO algorithm
#ifdef SSAO_DEPTH_ONLY
    ivec2 size = textureSize(gDepth, 0);
    float fragDepth = texture(gDepth, TexCoords).r;
    if (!(fragDepth > 0.0)) {{ FragColor = 1.0; return; }}          // background
    vec3 fragPos = positionFromDepth(fragDepth, vec2(size));
#else
    ivec2 size = textureSize(gPosition, 0);
    vec3 fragPos = texture(gPosition, TexCoords).xyz;
    if (!(fragPos.z < 0.0)) {{ FragColor = 1.0; return; }}          // background
#endif
    vec3 normal = texture(gNormal, TexCoords).rgb;
    normal = normal / sqrt(dot(normal, normal));
    ivec2 noiseIndex = ivec2(gl_FragCoord.xy) % 4;
    noiseIndex.y = (noiseIndex.y + 4 - size.y % 4) % 4;               // row shift when H % 4 != 0
    vec3 randomVec = noise[4 * noiseIndex.y + noiseIndex.x];
    float r2 = dot(randomVec, randomVec);
    if (r2 > 0.0) randomVec = randomVec / sqrt(r2);
    // create TBN change-of-basis matrix: from tangent-space to view-space (Gram-Schmidt, with a
    // fallback axis when the rotation vector is parallel to the normal)
    vec3 tangent = randomVec - normal * dot(randomVec, normal);
    float t2 = dot(tangent, tangent);
    if (t2 > {glsl_float(_GS_EPS2)}) {{
        tangent = tangent / sqrt(t2);
    }} else {{
        vec3 axis = abs(normal.x) < 0.9 ? vec3(1.0, 0.0, 0.0) : vec3(0.0, 1.0, 0.0);
        tangent = axis - normal * dot(axis, normal);
        tangent = tangent / sqrt(dot(tangent, tangent));
    }}
    vec3 bitangent = cross(normal, tangent);
    mat3 TBN = mat3(tangent, bitangent, normal);
    // iterate over the sample kernel and calculate occlusion factor
    float occlusion = 0.0;
    for (int i = 0; i < kernelSize; ++i)
    {{
        // get sample position
        vec3 samplePos = TBN * samples[i];   // from tangent to view-space
        samplePos = fragPos + samplePos * radius;

        // project sample position (to sample texture) (to get position on screen/texture)
        vec4 offset = vec4(samplePos, 1.0);
        offset = projection * offset;        // from view to clip-space
        offset.w = max(offset.w, {glsl_float(_W_EPS)});   // a sample behind the eye lands off-screen
        offset.xy /= offset.w;               // perspective divide
        offset.xy = offset.xy * 0.5 + 0.5;   // transform to range 0.0 - 1.0

        // get sample depth
        float sampleDepth = viewZ(offset.xy);   // get depth value of kernel sample
        if (!(sampleDepth < 0.0)) continue;     // a background texel never occludes

        // range check & accumulate
        {rc}
        {acc}
    }}
    {fin}
    float ao = {_pow_glsl("occlusion", s)};
{out}}}
"""


def _blur_frag(s: ExportSettings, header: list[str]) -> str | None:
    return blur_fragment_source(s.blur, header, strength=s.strength)


def blur_fragment_source(blur: str, header: list[str], *, strength: float | None = None,
                         gtao: bool = False) -> str | None:
    """The GLSL 330 blur pass that follows the AO pass (``None`` for ``blur = "none"``).

    ``blur``: one of :data:`EXPORT_BLURS`, exactly as :func:`ssao_torch.fit.model.apply_blur` computes it;
    ``header``: comment lines; ``strength``: the SSAO export's ``1 − k·(1 − ao)`` after the blur
    (``None``: written as the blurred value, as for GTAO). ``gtao``: the GTAO export's interface
    (:mod:`ssao_torch.gtao_glsl`): the bilateral blur reads ``gDepth`` (linear depth) and takes
    coverage from ``gNormal`` (a zero normal = background; ``gDepth`` holds a far depth there).
    """
    check_choice(blur, "blur", EXPORT_BLURS)
    hdr = "\n".join(f"// {_comment(h)}" for h in header)
    what = "GTAO" if gtao else "SSAO"
    if strength is None:
        tail = "    FragColor = result;\n"
        strength_decl = ""
    else:
        tail = "    FragColor = 1.0 - strength * (1.0 - result);   // strength, after the blur as fitted\n"
        strength_decl = f"\nconst float strength = {glsl_float(strength)};\n"
    common = f"""out float FragColor;

in vec2 TexCoords;

uniform sampler2D ssaoInput;   // the {what} pass's output (R32F, GL_NEAREST, CLAMP_TO_EDGE)
{strength_decl}"""
    if blur == "none":
        return None
    if blur == "box4x4":
        return f"""#version 330 core
{hdr}
//
// LearnOpenGL's SSAO blur (ssao_blur.fs), verbatim: a 4x4 box of 16 texel taps.
{common}
void main()
{{
    vec2 texelSize = 1.0 / vec2(textureSize(ssaoInput, 0));
    float result = 0.0;
    for (int x = -2; x < 2; ++x)
    {{
        for (int y = -2; y < 2; ++y)
        {{
            vec2 offset = vec2(float(x), float(y)) * texelSize;
            result += texture(ssaoInput, TexCoords + offset).r;
        }}
    }}
    result = result / (4.0 * 4.0);
{tail}}}
"""
    if blur == "4tap":
        return f"""#version 330 core
{hdr}
//
// The report's 4-tap blur: the mean of the 2x2 texels right of and below the fragment (GL y is up),
// i.e. one GL_LINEAR tap at TexCoords + vec2(0.5, -0.5) * texelSize; written as 4 GL_NEAREST taps so
// that every driver gives the same weights (a linear filter's weights have limited precision).
{common}
void main()
{{
    vec2 texelSize = 1.0 / vec2(textureSize(ssaoInput, 0));
    float result = 0.0;
    for (int x = 0; x < 2; ++x)
    {{
        for (int y = 0; y < 2; ++y)
        {{
            vec2 offset = vec2(float(x), -float(y)) * texelSize;
            result += texture(ssaoInput, TexCoords + offset).r;
        }}
    }}
    result = result / 4.0;
{tail}}}
"""
    # bilateral: ssao_torch.blur.bilateral_blur (kornia's joint bilateral, replicate border)
    from kornia.filters import get_gaussian_kernel2d

    k = BILATERAL["kernel_size"]
    sp = float(BILATERAL["sigma_space"])
    space = get_gaussian_kernel2d((k, k), (sp, sp), dtype=torch.float32)[0].reshape(-1).tolist()
    weights = ",\n".join("    " + ", ".join(glsl_float(v) for v in space[r * k:(r + 1) * k]) for r in range(k))
    if gtao:
        depth_decl = "uniform sampler2D gDepth;      // linear view depth (-z); background: a far depth\n"
        depth_fn = "    return texelFetch(gDepth, p, 0).r;\n"
        cover_fn = ("    vec3 n = texelFetch(gNormal, p, 0).rgb;   // a zero normal marks the background\n"
                    "    return !(dot(n, n) == 0.0);               // (gtao.frag's rule, NaN included)\n")
        switch = ""
    else:
        depth_decl = "#ifdef SSAO_DEPTH_ONLY\nuniform sampler2D gDepth;\n#else\nuniform sampler2D gPosition;\n#endif\n"
        depth_fn = ("#ifdef SSAO_DEPTH_ONLY\n    return texelFetch(gDepth, p, 0).r;\n#else\n"
                    "    return -texelFetch(gPosition, p, 0).z;\n#endif\n")
        cover_fn = "    return linearDepth(p) > 0.0;\n"
        switch = "// #define SSAO_DEPTH_ONLY\n"
    return f"""#version 330 core
{switch}{hdr}
//
// Depth- and normal-aware cross-bilateral blur (ssao_torch.blur.bilateral_blur on kornia's
// joint_bilateral_blur): a {k}x{k} window, CLAMP_TO_EDGE, weights
//   w = spatial gaussian (sigma {sp} px) * exp(-0.5 * |g(tap) - g(centre)|^2),
//   g = (log(depth) / sigma_depth, normal / sigma_normal); background pixels neither give nor
// receive weight (they keep their value). It also reads the G-buffer (same textures as {what.lower()}.frag).
{common}
{depth_decl}uniform sampler2D gNormal;

const int KERNEL_RADIUS = {k // 2};
const float SIGMA_DEPTH = {glsl_float(BILATERAL['sigma_depth'])};
const float SIGMA_NORMAL = {glsl_float(BILATERAL['sigma_normal'])};
// kornia.filters.get_gaussian_kernel2d(({k}, {k}), ({sp}, {sp})) in float32 (symmetric)
const float SPACE_WEIGHTS[{k * k}] = float[{k * k}](
{weights}
);

float linearDepth(ivec2 p)
{{
{depth_fn}}}

bool covered(ivec2 p)
{{
{cover_fn}}}

void main()
{{
    ivec2 size = textureSize(ssaoInput, 0);
    ivec2 c = ivec2(gl_FragCoord.xy);
    float result = texelFetch(ssaoInput, c, 0).r;
    float depth = linearDepth(c);
    if (covered(c))
    {{
        float gd = log(depth) / SIGMA_DEPTH;
        vec3 gn = texelFetch(gNormal, c, 0).rgb / SIGMA_NORMAL;
        float num = 0.0;
        float den = 0.0;
        for (int dy = -KERNEL_RADIUS; dy <= KERNEL_RADIUS; ++dy)
        {{
            for (int dx = -KERNEL_RADIUS; dx <= KERNEL_RADIUS; ++dx)
            {{
                ivec2 p = clamp(c + ivec2(dx, dy), ivec2(0), size - 1);
                if (!covered(p)) continue;           // background: weight 0
                float d = linearDepth(p);
                float ed = log(d) / SIGMA_DEPTH - gd;
                vec3 en = texelFetch(gNormal, p, 0).rgb / SIGMA_NORMAL - gn;
                float w = SPACE_WEIGHTS[(dy + KERNEL_RADIUS) * {k} + dx + KERNEL_RADIUS]
                          * exp(-0.5 * (ed * ed + dot(en, en)));
                num += w * texelFetch(ssaoInput, p, 0).r;
                den += w;
            }}
        }}
        result = num / den;
    }}
{tail}}}
"""


# ------------------------------------------------------------------------------------- C header
def _c_array(t: torch.Tensor, indent: str = "    ") -> str:
    a = t.tolist()

    def rec(x, depth):
        if not isinstance(x, list):
            return _c_float(x)
        inner = [rec(v, depth + 1) for v in x]
        if x and not isinstance(x[0], list):
            return "{" + ", ".join(inner) + "}"
        sep = ",\n" + indent * (depth + 1)
        return "{\n" + indent * (depth + 1) + sep.join(inner) + "\n" + indent * depth + "}"

    return rec(a, 0)


def _c_weights(s: ExportSettings) -> str:
    if s.weights is None:
        return ""
    return (f"\n/* per-sample weights: ao = 1 - sum(w_i occ_i) / ssao_weight_sum (before the power) */\n"
            f"#define SSAO_HAS_WEIGHTS 1\n"
            f"SSAO_TORCH_CONST float ssao_weights[SSAO_KERNEL_SIZE] = {_c_array(s.weights)};\n"
            f"SSAO_TORCH_CONST float ssao_weight_sum = {_c_float(_weight_sum(s.weights))};\n")


def _header(s: ExportSettings, header: list[str]) -> str:
    hdr = "\n".join(f" * {_comment(h)}" for h in header)
    rc = {"none": 0, "hard": 1, "smooth": 2}[s.range_check]
    bl = {"none": 0, "box4x4": 1, "4tap": 2, "bilateral": 3}[s.blur]
    return f"""/*
{hdr}
 *
 * The constants of ssao.frag as C/C++ arrays, bit-identical float32 values (constexpr in C++,
 * static const in C). Kernel: tangent space, in radii (z along the normal). Noise tile:
 * ssao_noise[row][col] with row 0 at the TOP (as fitted: pixel (row i, col j) uses
 * ssao_noise[i % 4][j % 4]); ssao_noise_gl[y % 4][x % 4] is the same tile in GL row order (y from
 * the bottom, gl_FragCoord) for a framebuffer height that is a multiple of 4 - upload it as the
 * rows of a 4x4 GL_REPEAT noise texture bottom row first; for other heights H use GL row
 * (y + 4 - H % 4) % 4.
 */
#ifndef SSAO_TORCH_CONSTANTS_H
#define SSAO_TORCH_CONSTANTS_H

#ifdef __cplusplus
#define SSAO_TORCH_CONST static constexpr
#else
#define SSAO_TORCH_CONST static const
#endif

#define SSAO_KERNEL_SIZE {s.samples}
#define SSAO_RANGE_CHECK_NONE 0
#define SSAO_RANGE_CHECK_HARD 1
#define SSAO_RANGE_CHECK_SMOOTH 2
#define SSAO_BLUR_NONE 0
#define SSAO_BLUR_BOX4X4 1
#define SSAO_BLUR_4TAP 2
#define SSAO_BLUR_BILATERAL 3

SSAO_TORCH_CONST int ssao_kernel_size = SSAO_KERNEL_SIZE;
SSAO_TORCH_CONST float ssao_radius = {_c_float(s.radius)};      /* world units */
SSAO_TORCH_CONST float ssao_bias = {_c_float(s.bias)};        /* world units */
SSAO_TORCH_CONST float ssao_power = {_c_float(s.power)};
SSAO_TORCH_CONST float ssao_strength = {_c_float(s.strength)};   /* ao' = 1 - strength (1 - ao), after the blur */
SSAO_TORCH_CONST int ssao_range_check = {rc};   /* SSAO_RANGE_CHECK_{s.range_check.upper()} */
SSAO_TORCH_CONST int ssao_blur = {bl};          /* SSAO_BLUR_{s.blur.upper()} */

SSAO_TORCH_CONST float ssao_kernel[SSAO_KERNEL_SIZE][3] = {_c_array(s.kernel)};
{_c_weights(s)}
SSAO_TORCH_CONST float ssao_noise[4][4][3] = {_c_array(s.noise)};

SSAO_TORCH_CONST float ssao_noise_gl[4][4][3] = {_c_array(_noise_gl(s.noise))};

#endif /* SSAO_TORCH_CONSTANTS_H */
"""


# ------------------------------------------------------------------------------------- README
def _readme(s: ExportSettings, prov: dict, files: list[str]) -> str:
    blur_line = {"none": "no blur pass (the run used none): `ssao.frag` writes the final factor.",
                 "box4x4": "`ssao_blur.frag`: LearnOpenGL's 4×4 box blur (verbatim), then the strength.",
                 "4tap": "`ssao_blur.frag`: the report's 4-tap blur (2×2 mean), then the strength.",
                 "bilateral": "`ssao_blur.frag`: the depth/normal cross-bilateral blur, then the strength; "
                              "it also reads `gPosition` (or `gDepth`) and `gNormal`."}[s.blur]
    run = prov.get("run_name")
    src = f"run `{run}`" if run else "the given settings"
    mae = prov.get("fitted_mae") or {}
    mae_s = ", ".join(f"{k} {v:.4f}" for k, v in mae.items() if isinstance(v, (int, float)))
    d = prov.get("d")
    return f"""# Fitted SSAO shader

Exported by ssao_torch {prov.get('package_version')} from {src}{f' (d = {d:.6g} world units)' if d else ''}.
S = {s.samples}, radius = {s.radius:.6g}, bias = {s.bias:.6g}, power = {s.power:.6g},
strength = {s.strength:.6g}, range check {s.range_check}, {s.kernel_shape} kernel ({s.kernel_pattern}){', per-sample weights' if s.weights is not None else ''}{f', fitted MAE {mae_s}' if mae_s else ''}.
Files: {', '.join(f'`{f}`' for f in files)}.

## Wiring it into a deferred renderer (LearnOpenGL's SSAO chapter)

1. **G-buffer**: view-space positions and normals, `GL_RGB32F` (16-bit floats lose the exactness),
   `GL_NEAREST`, `GL_CLAMP_TO_EDGE`; clear the position target to 0 (a background texel has
   `z >= 0` and never occludes). Depth-only G-buffer: uncomment `#define SSAO_DEPTH_ONLY` (the line
   after `#version`) in `ssao.frag`{' and `ssao_blur.frag`' if s.blur == 'bilateral' else ''} and bind the linear view depth
   (`-z`, `GL_R32F`, 0 = background) as `gDepth`; positions are rebuilt through
   `inverse(projection)`.
2. **SSAO pass**: draw the screen quad (`TexCoords` = the pixel centre, LearnOpenGL's `ssao.vs`)
   with `ssao.frag` into a `GL_R32F` target of the G-buffer's size. Set `gPosition` (or `gDepth`),
   `gNormal` and `projection` (the matrix the G-buffer was rendered with). No kernel uniforms and no
   noise texture: both are constants in the shader (the 4×4 rotation is indexed by
   `ivec2(gl_FragCoord.xy) % 4`, with the row order already matched to the fit).
3. **Blur**: {blur_line} Input `ssaoInput` = the SSAO target (`GL_NEAREST`, `GL_CLAMP_TO_EDGE`).
4. **Lighting**: multiply the ambient term by the result (1 = unoccluded), as LearnOpenGL does.

Engines that build their own shaders: `ssao_constants.h` has the same constants as `constexpr`
arrays (`ssao_noise` row 0 = top, as fitted; `ssao_noise_gl` in GL row order for a noise texture).
`settings.json` holds every setting and the provenance.

Radius and bias are in world units for d = {d if d else 'the given scale'}; for another scene scale
re-export with `--distance D` (the fitted multiples of d are in `settings.json`).
Check it on your own content before shipping: `ssao-torch verify DIR --scene NAME_OR_TOML`.
"""


# ------------------------------------------------------------------------------------- writing
def _package_version() -> str:
    from . import __version__

    return __version__


def _check_out_dir(out_dir, overwrite: bool) -> Path:
    if not isinstance(out_dir, (str, os.PathLike)):
        raise ValueError(f"out_dir: expected a folder path, got {type(out_dir).__name__}")
    out = Path(out_dir)
    res = out.resolve()
    cwd = Path.cwd().resolve()
    if res == cwd or res in cwd.parents or not res.name:
        raise ValueError(f"out_dir: {str(out)!r} is the current folder or one above it; give a new folder")
    if out.exists() or out.is_symlink():
        if not out.is_dir():
            raise ValueError(f"out_dir: {str(out)!r} exists and is not a folder")
        if any(out.iterdir()):
            if not overwrite:
                raise ValueError(f"out_dir: {str(out)!r} exists and is not empty (pass overwrite=True / --overwrite)")
            if not _is_export(out):
                raise ValueError(f"out_dir: {str(out)!r} is not empty and not an ssao_torch export folder; "
                                 "refusing to overwrite it")
    return out


def _is_export(p: Path) -> bool:
    try:
        doc = json.loads((p / FILES["settings"]).read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        return False
    if not isinstance(doc, dict):
        return False
    # GTAO exports written before they carried "format" are recognised by their estimator block
    return doc.get("format") == _EXPORT_FORMAT or (doc.get("estimator") == GTAO_ESTIMATOR
                                                   and isinstance(doc.get("settings"), dict))


def _umask() -> int:
    old = os.umask(0o022)
    os.umask(old)
    return old


def export_shader(settings, out_dir, *, provenance: dict | None = None, overwrite: bool = False) -> dict[str, Path]:
    """Write the export folder for ``settings`` (see the module docstring for the files).

    Args:
        settings: an :class:`ExportSettings` or any object :func:`as_export_settings` accepts.
        out_dir: the folder to create. The files are written into a temporary folder beside it,
            which is renamed to ``out_dir`` at the end: an error leaves no partial folder.
        provenance: extra JSON-ready facts for ``settings.json`` (run name, scenes, d, fitted MAE,
            ...); the package version is added.
        overwrite: replace an existing non-empty ``out_dir`` (else ``ValueError``).

    Returns:
        ``{file name: final path}`` of the files written.
    """
    s = as_export_settings(settings)
    out = _check_out_dir(out_dir, overwrite)
    prov = dict(provenance or {})
    prov.setdefault("package_version", _package_version())
    header = [f"Generated by ssao_torch {prov['package_version']} (ssao_torch.export) - do not edit by hand.",
              f"estimator ssao: S = {s.samples}, {s.kernel_shape} kernel ({s.kernel_pattern}, seed {s.kernel_seed})"
              f"{', per-sample weights' if s.weights is not None else ''}, range check "
              f"{s.range_check}, blur {s.blur}, radius {s.radius:.9g}, bias {s.bias:.9g}, power {s.power:.9g}, "
              f"strength {s.strength:.9g}"]
    if prov.get("run_name") is not None:
        header.append(f"run {prov['run_name']}: scenes {prov.get('scenes')}, d = {prov.get('d')} "
                      f"({prov.get('d_source')}), fitted MAE {prov.get('fitted_mae')}")
    texts = {FILES["ssao"]: _ssao_frag(s, header)}
    blur = _blur_frag(s, header)
    if blur is not None:
        texts[FILES["blur"]] = blur
    texts[FILES["header"]] = _header(s, header)
    names = list(texts) + [FILES["settings"], FILES["readme"]]
    doc = {"format": _EXPORT_FORMAT, "format_version": EXPORT_FORMAT_VERSION, "estimator": PARAMS_ESTIMATOR,
           "settings": s.to_dict(), "provenance": prov, "files": names,
           "textures": {"gPosition": "RGB32F view-space position, background z >= 0", "gNormal": "RGB32F view-space normal",
                        "gDepth": "R32F linear depth -z (SSAO_DEPTH_ONLY), background 0",
                        "ssaoInput": "R32F, the SSAO pass's output", "filter": "GL_NEAREST", "wrap": "GL_CLAMP_TO_EDGE"}}
    texts[FILES["settings"]] = json.dumps(doc, indent=2) + "\n"
    texts[FILES["readme"]] = _readme(s, prov, names)

    write_export_folder(out, texts)
    return {name: out / name for name in names}


def write_export_folder(out: Path, texts: dict[str, str]) -> None:
    """Write ``{file name: text}`` as the folder ``out`` (checked by :func:`_check_out_dir`): into a
    temporary folder beside it, renamed to ``out`` at the end, so that an error leaves no partial
    folder and a replaced export leaves none of its old files behind."""
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=out.parent, prefix=f".{out.name}.tmp-"))
    try:
        os.chmod(tmp, 0o777 & ~_umask())
        for name, text in texts.items():
            (tmp / name).write_text(text, encoding="utf-8")
        if out.exists() and any(out.iterdir()):
            old = Path(tempfile.mkdtemp(dir=out.parent, prefix=f".{out.name}.old-"))
            os.replace(out, old / "x")
            os.replace(tmp, out)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, out)  # also replaces an existing empty folder
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def export_run(run_dir, out_dir, *, distance=None, scene=None, overwrite: bool = False) -> dict[str, Path]:
    """Export a run folder: :func:`load_params` → :func:`settings_from_params` → :func:`export_shader`;
    a GTAO run (``"estimator": "gtao"``) → :func:`gtao_settings_from_params` →
    :func:`ssao_torch.gtao_glsl.export_gtao_shader` (``gtao.frag`` + ``settings.json``).

    ``distance`` (world units) or ``scene`` (a run scene, a bundled scene or a scene TOML) picks d;
    default the run's first scene. Bad input raises a one-line ``ValueError`` naming the argument
    (``run_dir``, ``params``, ``distance``, ``scene``, ``out_dir``) before anything is written.
    """
    params = load_params(run_dir)
    if isinstance(out_dir, (str, os.PathLike)):
        out_r, run_r = Path(out_dir).resolve(), Path(run_dir).resolve()
        if out_r == run_r or out_r in run_r.parents:
            raise ValueError(f"out_dir: {str(out_dir)!r} is the run folder or contains it; give a folder of its own")
    _check_out_dir(out_dir, overwrite)
    where = _resolve_distance(params, distance, scene)
    if params.get("estimator") == GTAO_ESTIMATOR:
        return _export_gtao_run(params, run_dir, out_dir, where, overwrite)
    s = settings_from_params(params, distance=distance, scene=scene)
    prov = _run_provenance(params, run_dir, where)
    return export_shader(s, out_dir, provenance=prov, overwrite=overwrite)


def gtao_settings_from_params(params: dict, *, distance=None, scene=None):
    """The :class:`~ssao_torch.gtao.GTAOSettings` of a GTAO run's ``params.json`` dict: the fixed
    fields of its ``"gtao"`` block, the fitted relative values (``fitted``, checked by
    :func:`~ssao_torch.fit.gtao_params.gtao_values_from_block`) with ``radius = radius_over_d × d``
    (world units; ``d`` as in :func:`settings_from_params`), ``lookup = "nearest"``, ``tau = 0``
    (the shipped form)."""
    from .fit.gtao_params import gtao_values_from_block
    from .gtao import GTAOSettings

    params = _check_params(params)
    if params.get("estimator") != GTAO_ESTIMATOR:
        raise ValueError(f"params: expected a GTAO run's params.json (estimator 'gtao'), got "
                         f"{params.get('estimator', PARAMS_ESTIMATOR)!r}")
    d = _resolve_distance(params, distance, scene)["d"]
    vals = gtao_values_from_block(params["fitted"], name="params: fitted")
    block = params["gtao"]
    if not isinstance(block, dict):
        raise ValueError(f"params: gtao: expected an object, got {type(block).__name__}")
    try:
        base = GTAOSettings.from_dict({k: v for k, v in block.items() if k != "estimator"})
    except (TypeError, ValueError) as e:
        raise ValueError(f"params: gtao: {' '.join(str(e).split())}") from None
    return base.replace(**{k: (v * d if k == "radius" else v) for k, v in vals.items()}, lookup="nearest", tau=0.0)


def _export_gtao_run(params: dict, run_dir, out_dir, where: dict, overwrite: bool) -> dict[str, Path]:
    from .gtao_glsl import export_gtao_shader

    s = gtao_settings_from_params(params, distance=where["d"])
    metrics = params.get("metrics", {}).get("fitted", {})
    prov = {"run_name": params.get("name"), "run_dir": str(Path(run_dir).resolve()), "status": params.get("status"),
            "scenes": list(params["fitted_absolute"]), "views": params.get("views"),
            "d": where["d"], "d_source": where["source"], "d_scene": where["scene"],
            "fitted": params["fitted"], "distance_over_scale": params.get("distance_over_scale"),
            "fitted_mae": {sp: m.get("mae") for sp, m in metrics.items() if isinstance(m, dict)},
            "fit_blur": params.get("ssao", {}).get("blur"), "fit_versions": params.get("versions"),
            "ssao_torch": _package_version()}
    blur = check_choice(params.get("ssao", {}).get("blur", "none"), "params: ssao.blur", EXPORT_BLURS)
    files = export_gtao_shader(s, out_dir, blur=blur, provenance=prov, overwrite=overwrite)
    return {k: Path(v) for k, v in files.items()}


def _load_gtao_export(export_dir):
    """``(GTAOSettings, settings.json dict, shader source, blur, blur shader source or None)`` of a
    GTAO export folder, or ``None`` when ``export_dir`` is not one."""
    from .gtao_glsl import GTAO_FILES

    p = Path(export_dir)
    f, src = p / GTAO_FILES["settings"], p / GTAO_FILES["shader"]
    if not f.is_file() or not src.is_file():
        return None
    try:
        doc = json.loads(f.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ValueError(f"export_dir: {str(f)!r} is not valid JSON ({e})") from None
    if not isinstance(doc, dict) or doc.get("estimator") != GTAO_ESTIMATOR or not isinstance(doc.get("settings"), dict):
        raise ValueError(f"export_dir: {str(f)!r} is not a GTAO export of ssao_torch (estimator 'gtao' + settings)")
    from .gtao import GTAOSettings

    try:
        s = GTAOSettings.from_dict(doc["settings"])
    except (TypeError, ValueError) as e:
        raise ValueError(f"export_dir: {str(f)!r}: settings: {' '.join(str(e).split())}") from None
    blur = check_choice(doc.get("blur", "none"), f"export_dir: {str(f)!r}: blur", EXPORT_BLURS)  # older: none
    bsrc = None
    bf = p / GTAO_FILES["blur"]
    if blur != "none":
        if not bf.is_file():
            raise ValueError(f"export_dir: {str(f)!r} names blur {blur!r} but {str(bf)!r} is missing")
        bsrc = bf.read_text(encoding="utf-8")
    elif bf.exists():
        raise ValueError(f"export_dir: {str(bf)!r} is there but {str(f)!r} names no blur: a mixed folder "
                         f"(export it again with overwrite)")
    return s, doc, src.read_text(encoding="utf-8"), blur, bsrc


def export_summary(files: dict) -> str:
    """One line describing what :func:`export_shader` / :func:`export_run` wrote (for the CLI)."""
    paths = list(files.values())
    folder = paths[0].parent if paths else Path(".")
    if {"shader", "settings"} <= set(files) <= {"shader", "settings", "blur"}:  # a GTAO export
        g = _load_gtao_export(folder)
        if g is not None:
            s, doc, _, blur, _ = g
            prov = doc.get("provenance", {})
            run = f" from run {prov['run_name']!r}" if prov.get("run_name") else ""
            return (f"exported GTAO{run} to {folder}: {', '.join(p.name for p in paths)} (quality {s.quality}, "
                    f"radius = {float(s.radius):.6g}, radius_multiplier = {float(s.radius_multiplier):.6g}, "
                    f"falloff_range = {float(s.falloff_range):.6g}, final_value_power = {float(s.final_value_power):.6g}, "
                    f"blur {blur})")
    s, doc = load_export(folder)
    prov = doc.get("provenance", {})
    run = f" from run {prov['run_name']!r}" if prov.get("run_name") else ""
    d = f", d = {prov['d']:.6g} ({prov.get('d_source')}{' ' + prov['d_scene'] if prov.get('d_scene') else ''})" \
        if isinstance(prov.get("d"), (int, float)) else ""
    return (f"exported{run} to {folder}: {', '.join(p.name for p in paths)} (S = {s.samples}, radius = {s.radius:.6g}, "
            f"bias = {s.bias:.6g}, power = {s.power:.6g}, strength = {s.strength:.6g}, {s.range_check} range check, "
            f"blur {s.blur}{d})")


def load_export(export_dir) -> tuple[ExportSettings, dict]:
    """``(settings, settings.json dict)`` of an export folder (``ValueError`` naming ``export_dir``)."""
    p = Path(export_dir)
    f = p / FILES["settings"]
    if not f.is_file() or not (p / FILES["ssao"]).is_file():
        raise ValueError(f"export_dir: {str(p)!r} is not an export folder (no {FILES['settings']} / {FILES['ssao']})")
    try:
        doc = json.loads(f.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ValueError(f"export_dir: {str(f)!r} is not valid JSON ({e})") from None
    if not isinstance(doc, dict) or doc.get("format") != _EXPORT_FORMAT or doc.get("format_version") != EXPORT_FORMAT_VERSION:
        raise ValueError(f"export_dir: {str(f)!r} is not a version-{EXPORT_FORMAT_VERSION} ssao_torch export")
    s = ExportSettings.from_dict(doc.get("settings"))
    if s.blur != "none" and not (p / FILES["blur"]).is_file():
        raise ValueError(f"export_dir: {str(p)!r} lacks {FILES['blur']} (blur {s.blur!r})")
    return s, doc


# ------------------------------------------------------------------------------------- verify
@dataclass
class ViewCheck:
    """One view's comparison (fractions over covered pixels).

    ``within``/``exact``/``max_abs_diff``: the final output (after the blur and the strength);
    ``ssao_*``: the SSAO pass alone (before the blur and the strength).
    """

    view: str
    covered: int
    within: float
    exact: float
    max_abs_diff: float
    ssao_within: float
    ssao_exact: float
    ssao_max_abs_diff: float
    diff_image: str | None = None

    def line(self, samples: int) -> str:
        return (f"{self.view}: {self.within * 100:.3f} % of {self.covered} covered pixels within 1/{samples}, "
                f"{self.exact * 100:.3f} % exact, max |diff| {self.max_abs_diff:.3g} "
                f"(SSAO pass: {self.ssao_within * 100:.3f} % / {self.ssao_exact * 100:.3f} % exact)")


@dataclass
class VerifyReport:
    """The result of :func:`verify_export`: per view :class:`ViewCheck`, and whether all pass."""

    export_dir: str
    samples: int
    threshold: float
    renderer: str
    depth_only: bool
    views: list = field(default_factory=list)

    @property
    def tolerance(self) -> float:
        return 1.0 / self.samples

    @property
    def passed(self) -> bool:
        """Every view has at least ``threshold`` of its covered pixels within 1/S (final and SSAO pass)."""
        return all(v.within >= self.threshold and v.ssao_within >= self.threshold for v in self.views)

    @property
    def min_within(self) -> float:
        return min((min(v.within, v.ssao_within) for v in self.views), default=1.0)

    def lines(self) -> list[str]:
        return [v.line(self.samples) for v in self.views]

    def summary(self) -> str:
        """One line: pass/fail, the worst view, the renderer."""
        worst = min(self.views, key=lambda v: min(v.within, v.ssao_within), default=None)
        tot = sum(v.covered for v in self.views)
        ex = sum(v.exact * v.covered for v in self.views) / max(tot, 1)
        return (f"verify {'PASSED' if self.passed else 'FAILED'}: {len(self.views)} view(s), worst "
                f"{self.min_within * 100:.3f} % within 1/{self.samples} "
                f"({worst.view if worst else '-'}; threshold {self.threshold * 100:.1f} %), "
                f"{ex * 100:.3f} % exact overall, on {self.renderer}{' (depth-only)' if self.depth_only else ''}")

    def to_dict(self) -> dict:
        return {"export_dir": self.export_dir, "samples": self.samples, "threshold": self.threshold,
                "tolerance": self.tolerance, "renderer": self.renderer, "depth_only": self.depth_only,
                "passed": self.passed, "views": [vars(v).copy() for v in self.views]}


def _enable_define(src: str, name: str) -> str:
    line = f"// #define {name}"
    if line not in src:
        raise ValueError(f"export_dir: the shader has no '{line}' switch")
    return src.replace(line, f"#define {name}", 1)


def torch_reference(settings: ExportSettings, gbuffer, *, depth_only: bool = False):
    """What the exported shaders must produce, by the torch model: ``(ssao pass, final)``, each
    ``(B, 1, H, W)`` float32 — :func:`ssao` at tau = 0, nearest lookup, then the blur and the strength
    (as the fitter renders it)."""
    from .blur import bilateral_blur, blur_4tap, box_blur_4x4
    from .ssao import position_from_depth, ssao

    from .settings import SSAOSettings

    s = as_export_settings(settings)
    g = gbuffer.to(dtype=torch.float32)
    proj = g.camera.proj
    dev = g.position.device
    st = SSAOSettings(radius=s.radius, bias=s.bias, power=s.power, kernel=s.kernel.to(dev), noise=s.noise.to(dev),
                      range_check=s.range_check, lookup="nearest", tau=0.0,
                      weights=None if s.weights is None else s.weights.to(dev))
    if depth_only:
        pos = position_from_depth(g.depth, proj, g.mask)
        raw = ssao(pos, g.normal, proj, settings=st, mask=g.mask, depth=g.depth)
    else:
        raw = ssao(g.position, g.normal, proj, settings=st, mask=g.mask)
    if s.blur == "none":
        ao = raw
    elif s.blur == "box4x4":
        ao = box_blur_4x4(raw)
    elif s.blur == "4tap":
        ao = blur_4tap(raw)
    else:
        ao = bilateral_blur(raw, g.depth, g.normal, mask=g.mask, **BILATERAL)
    k = torch.tensor(s.strength, dtype=ao.dtype, device=ao.device)
    return raw, 1.0 - k * (1.0 - ao)


def _check_gbuffer(gbuffer):
    from .gbuffer import GBuffer

    if not isinstance(gbuffer, GBuffer):
        raise ValueError(f"gbuffer: expected a GBuffer, got {type(gbuffer).__name__}")
    if gbuffer.camera is None:
        raise ValueError("gbuffer: expected a GBuffer with its camera (the projection), got camera None")
    cov_z = gbuffer.position[:, 2:3] < 0
    if not torch.equal(cov_z, gbuffer.mask.bool()):
        raise ValueError("gbuffer: the shader reads coverage as position.z < 0; this G-buffer's mask differs "
                         f"on {int((cov_z != gbuffer.mask.bool()).sum())} pixels")


def verify_export(export_dir, gbuffer, *, depth_only: bool = False, diff_dir=None, threshold: float = 0.999,
                  runner=None, names=None) -> VerifyReport:
    """Run the exported shaders on a real OpenGL driver over ``gbuffer`` and compare with torch.

    Args:
        export_dir: a folder written by :func:`export_shader` / :func:`export_run`.
        gbuffer: a :class:`~ssao_torch.gbuffer.GBuffer` with its camera (e.g. ``rasterize(...)``).
            Its positions, normals (and depth) are uploaded as 32-bit float textures.
        depth_only: run the ``SSAO_DEPTH_ONLY`` variant (``gDepth`` instead of ``gPosition``) and
            compare with ``ssao(position_from_depth(depth), ..., depth=depth)``.
        diff_dir: if given, write ``<name>_diff.png`` per view: ``|GL − torch| · S`` (white = 1/S
            or more), plus ``<name>_gl.png`` and ``<name>_torch.png``.
        threshold: the fraction of covered pixels that must be within 1/S for :attr:`VerifyReport.passed`.
        runner: a :class:`ssao_torch.gl.GLRunner` to reuse (default: a new context, released after).
        names: per-view names for the report (default ``view0``, ``view1``, ...).

    Returns:
        :class:`VerifyReport`. Raises :class:`GLUnavailableError` (a ``RuntimeError``) in one line
        when no GL context can be created.
    """
    from .gl import GLRunner

    s, _ = load_export(export_dir)
    _check_gbuffer(gbuffer)
    if isinstance(threshold, bool) or not isinstance(threshold, (int, float)) or not 0 <= threshold <= 1:
        raise ValueError(f"threshold: expected a fraction in [0, 1], got {threshold!r}")
    B = gbuffer.batch_size
    if names is None:
        names = [f"view{i}" for i in range(B)]
    elif len(names) != B:
        raise ValueError(f"names: expected {B} names, got {len(names)}")
    p = Path(export_dir)
    ssao_src = (p / FILES["ssao"]).read_text(encoding="utf-8")
    blur_src = (p / FILES["blur"]).read_text(encoding="utf-8") if s.blur != "none" else None
    if depth_only:
        ssao_src = _enable_define(ssao_src, "SSAO_DEPTH_ONLY")
        if s.blur == "bilateral":
            blur_src = _enable_define(blur_src, "SSAO_DEPTH_ONLY")
    with torch.no_grad():
        raw_t, fin_t = torch_reference(s, gbuffer, depth_only=depth_only)
    own = runner is None
    runner = GLRunner() if own else runner
    report = VerifyReport(str(p), s.samples, float(threshold), runner.renderer, depth_only)
    tol = 1.0 / s.samples
    try:
        g = gbuffer.to(device="cpu", dtype=torch.float32)
        for b in range(B):
            tex = {"gNormal": g.normal[b].permute(1, 2, 0).numpy()}
            if depth_only:
                tex["gDepth"] = g.depth[b, 0].numpy()
            else:
                tex["gPosition"] = g.position[b].permute(1, 2, 0).numpy()
            proj = g.camera.proj[b].numpy()
            raw = runner.run(ssao_src, tex, {"projection": proj})
            fin = raw if blur_src is None else runner.run(blur_src, {"ssaoInput": raw, **tex})
            m = g.mask[b, 0].numpy()
            n = int(m.sum())
            stats = []
            # without a blur the SSAO pass is the last one and applies the strength itself
            raw_ref = fin_t if blur_src is None else raw_t
            for gl_img, t_img in ((fin, fin_t[b, 0].cpu().numpy()), (raw, raw_ref[b, 0].cpu().numpy())):
                dif = np.abs(gl_img.astype(np.float64) - t_img.astype(np.float64))[m]
                ok = (~np.isfinite(dif)) | (dif > tol)
                stats.append(((1.0 - ok.mean()) if n else 1.0,
                              float((gl_img[m] == t_img[m]).mean()) if n else 1.0,
                              float(np.nan_to_num(dif, nan=np.inf).max()) if n else 0.0))
            vc = ViewCheck(names[b], n, float(stats[0][0]), stats[0][1], stats[0][2], float(stats[1][0]),
                           stats[1][1], stats[1][2])
            if diff_dir is not None:
                vc.diff_image = str(_write_diff(diff_dir, names[b], fin, fin_t[b, 0].cpu().numpy(), m, s.samples))
            report.views.append(vc)
    finally:
        if own:
            runner.release()
    return report


def _write_diff(diff_dir, name: str, gl_img: np.ndarray, t_img: np.ndarray, mask: np.ndarray, samples: int) -> Path:
    from ._io import check_stem, path_under
    from .images import save_png

    check_stem(name, "names")
    d = Path(diff_dir)
    d.mkdir(parents=True, exist_ok=True)
    dif = np.where(mask, np.abs(gl_img.astype(np.float64) - t_img) * samples, 0.0)
    dif = np.nan_to_num(dif, nan=1.0, posinf=1.0)
    path = path_under(d, f"{name}_diff.png")
    save_png(torch.from_numpy(np.clip(dif, 0, 1)).float(), path)
    save_png(torch.from_numpy(np.clip(np.nan_to_num(gl_img, nan=0.0), 0, 1)).float(), path_under(d, f"{name}_gl.png"))
    save_png(torch.from_numpy(np.clip(t_img, 0, 1)).float(), path_under(d, f"{name}_torch.png"))
    return path


def verify_scene(export_dir, scene, *, views=None, width: int = 256, height: int = 192, depth_only: bool = False,
                 diff_dir=None, threshold: float = 0.999, runner=None) -> VerifyReport:
    """:func:`verify_export` on views of a scene (a bundled name or a scene TOML) rasterized here.

    ``views``: camera indices (default all); ``width``/``height``: the G-buffer size.
    """
    from .raster import rasterize
    from .scenes import load_scene

    try:
        sc = load_scene(scene)
    except (FileNotFoundError, OSError) as e:
        raise ValueError(f"scene: unknown scene {str(scene)!r} ({' '.join(str(e).split())})") from None
    for v, n in ((width, "width"), (height, "height")):
        if isinstance(v, bool) or not isinstance(v, int) or v < 1:
            raise ValueError(f"{n}: expected an int >= 1, got {v!r}")
    idx = list(range(len(sc.cameras))) if views is None else list(views)
    cam = sc.camera(width, height, views=idx)
    gb = rasterize(sc.mesh, cam)
    g = _load_gtao_export(export_dir)
    if g is not None:  # a GTAO export: gtao.frag against gtao() (tau = 0, nearest), within 1e-3
        return _verify_gtao(export_dir, g, gb, threshold=threshold, runner=runner, depth_only=depth_only,
                            names=[f"{sc.name}_view{i}" for i in idx])
    return verify_export(export_dir, gb, depth_only=depth_only, diff_dir=diff_dir, threshold=threshold,
                         runner=runner, names=[f"{sc.name}_view{i}" for i in idx])


@dataclass
class GTAOVerifyReport:
    """:func:`verify_scene` on a GTAO export: per view :class:`ssao_torch.gtao_glsl.GTAOCheck`
    (with its name), the same ``passed`` / ``lines()`` / ``summary()`` as :class:`VerifyReport`;
    the tolerance is absolute (1e-3), the outputs are GTAO's working term (1 = unoccluded)."""

    export_dir: str
    threshold: float
    renderer: str
    names: list = field(default_factory=list)
    checks: list = field(default_factory=list)

    @property
    def passed(self) -> bool:
        return all(c.within >= self.threshold and c.background_ok for c in self.checks)

    @property
    def min_within(self) -> float:
        return min((c.within for c in self.checks), default=1.0)

    def lines(self) -> list[str]:
        return [f"{n}: {c.within * 100:.3f} % of {c.covered} covered pixels within {c.tolerance:g}, "
                f"{c.exact * 100:.3f} % exact, max |diff| {c.max_abs:.3g}, background "
                f"{'ok' if c.background_ok else 'NOT ok'}"
                + ("" if c.pass_within is None else
                   f"; GTAO pass before the blur: {c.pass_within * 100:.3f} % within, max |diff| {c.pass_max_abs:.3g}")
                for n, c in zip(self.names, self.checks)]

    def summary(self) -> str:
        tol = self.checks[0].tolerance if self.checks else 1e-3
        worst = min(range(len(self.checks)), key=lambda i: self.checks[i].within, default=None)
        return (f"verify {'PASSED' if self.passed else 'FAILED'} (GTAO): {len(self.checks)} view(s), worst "
                f"{self.min_within * 100:.3f} % within {tol:g} ({'-' if worst is None else self.names[worst]}; "
                f"threshold {self.threshold * 100:.1f} %), on {self.renderer}")


def _verify_gtao(export_dir, g, gbuffer, *, threshold: float, runner, depth_only: bool, names) -> GTAOVerifyReport:
    from .gl import GLRunner
    from .gtao_glsl import verify_gtao_glsl

    if depth_only:
        raise ValueError("depth_only: a GTAO export reads the depth only already (gDepth + gNormal); "
                         "there is no SSAO_DEPTH_ONLY variant")
    s, _, src, blur, bsrc = g
    own = runner is None
    runner = GLRunner() if own else runner
    try:
        checks, _ = verify_gtao_glsl(gbuffer, s, runner=runner, threshold=threshold, source=src, blur=blur,
                                     blur_source=bsrc)
        renderer = runner.renderer
    finally:
        if own:
            runner.release()
    return GTAOVerifyReport(str(export_dir), threshold, renderer, list(names), list(checks))
