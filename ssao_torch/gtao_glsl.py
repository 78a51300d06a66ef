"""A self-contained GLSL 330 port of XeGTAO's main pass (:func:`ssao_torch.gtao.gtao`), and its check
on a real OpenGL driver (Mesa llvmpipe through EGL on a CPU machine; see :mod:`ssao_torch.gl`).

:func:`gtao_fragment_shader` bakes a :class:`~ssao_torch.gtao.GTAOSettings` (``lookup="nearest"``,
``tau = 0``: the shipped form) into one fragment shader: every setting is an exact float32
literal, the quality's loop counts are constants, the Hilbert/R2 noise is computed in the shader.

Shader interface (LearnOpenGL's screen quad, :data:`ssao_torch.gl.VERTEX_SHADER`):

* ``uniform sampler2D gDepth``: linear view depth ``−z`` (``R32F``, ``GL_NEAREST``,
  ``CLAMP_TO_EDGE``); background texels hold a far depth (any depth beyond the scene's farthest
  covered depth plus the effective radius, e.g. the far plane: such a sample has weight 0);
* ``uniform sampler2D gNormal``: view-space normals (OpenGL: camera looking down −Z), ``RGB32F``;
  a zero normal marks a background pixel (output 1), as the repository's G-buffer stores it;
* ``uniform mat4 projection``: the OpenGL perspective the G-buffer was rendered with;
* ``out float FragColor``: XeGTAO's working term (1 = unoccluded), ``[0.03, 1.5]``.

The fitted model blurs the GTAO term before comparing it with the reference (``[ssao] blur``, e.g.
LearnOpenGL's 4×4 box): :func:`export_gtao_shader` then also writes that second pass,
``gtao_blur.frag`` (:func:`ssao_torch.export.blur_fragment_source`: ``uniform sampler2D
ssaoInput`` = the first pass's R32F output, and for the bilateral blur ``gDepth``/``gNormal``), and
:func:`verify_gtao_glsl` checks both passes' outputs.

The shader works in XeGTAO's +Z-forward space with top-down pixel coordinates exactly as the torch
pass does (the normal's z is negated, rows are flipped once in ``fetch``); nearest sample offsets
are rounded with ``roundEven`` (HLSL ``round`` = round-half-even, as ``torch.round``).

:func:`verify_gtao_glsl` renders a G-buffer with the shader and compares it with ``gtao()`` at
``tau = 0`` (nearest): the fraction of covered pixels within ``tolerance`` (1e-3) must reach
``threshold`` (99.9 %).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from ._checks import check_choice
from .blur import BLUR_NAMES, apply_named_blur
from .export import glsl_float
from .gl import GLRunner
from .gtao import (_CENTER_Z_SCALE, _FAST_HALF_PI, _FAST_K, _FAST_PI, _MIN_VISIBILITY, _NOISE_TEMPORAL,
                   _PIXEL_TOO_CLOSE, _PROJ_NORMAL_FUDGE, _R1, _R2, _TERM_SCALE, GTAOSettings, _background_depth,
                   gtao)

__all__ = ["gtao_fragment_shader", "gtao_blur_shader", "verify_gtao_glsl", "GTAOCheck", "export_gtao_shader",
           "GTAO_FILES"]

#: what :func:`export_gtao_shader` writes (``blur`` only for a blur other than ``"none"``)
GTAO_FILES = {"shader": "gtao.frag", "settings": "settings.json", "blur": "gtao_blur.frag"}


def _scalar(v, name: str) -> float:
    if isinstance(v, torch.Tensor):
        if v.numel() != 1:
            raise ValueError(f"{name}: expected one value to bake into the shader, got a tensor of shape "
                             f"{tuple(v.shape)}")
        v = float(v.detach())
    return float(v)


def _f32(x) -> np.float32:
    return np.float32(x)


def gtao_fragment_shader(settings: GTAOSettings) -> str:
    """The GLSL 330 core fragment shader of ``settings`` (see the module docstring).

    Raises ``ValueError`` for settings the shader does not implement: ``lookup="bilinear"`` or
    ``tau > 0`` (training-time relaxations) and per-view tensors.
    """
    if not isinstance(settings, GTAOSettings):
        raise TypeError(f"settings: expected a GTAOSettings, got {type(settings).__name__}")
    if settings.lookup != "nearest":
        raise ValueError(f"lookup: the shader implements XeGTAO's 'nearest' lookup, got {settings.lookup!r}")
    if settings.tau != 0.0:
        raise ValueError(f"tau: the shader is the exact pass (tau = 0), got {settings.tau}")
    r = _f32(_scalar(settings.radius, "radius"))
    m = _f32(_scalar(settings.radius_multiplier, "radius_multiplier"))
    R = _f32(r * m)                                                   # as torch: radius · multiplier in float32
    fr = _f32(_scalar(settings.falloff_range, "falloff_range"))
    fr_abs = _f32(fr * R)
    inv_fr = _f32(_f32(1.0) / fr_abs) if fr_abs > 0 else _f32(0.0)
    sdp = _f32(_scalar(settings.sample_distribution_power, "sample_distribution_power"))
    tk = _f32(_f32(_scalar(settings.thin_occluder_compensation, "thin_occluder_compensation")) + _f32(1.0))
    fvp = _f32(_scalar(settings.final_value_power, "final_value_power"))
    g = glsl_float
    noise = settings.noise
    level = 6 if noise == "hilbert" else 2
    noise_code = ("    vec2 noise = vec2(0.0);\n" if noise == "none" else
                  f"    uint nidx = hilbertIndex(uint(pix.x), uint(pix.y)) + {_NOISE_TEMPORAL * settings.noise_index}u;\n"
                  f"    vec2 noise = fract(0.5 + float(nidx) * vec2({g(_R2[0])}, {g(_R2[1])}));\n")
    weight = ("clamp((EFFECT_RADIUS - fb) * INV_FALLOFF_RANGE, 0.0, 1.0)" if fr_abs > 0
              else "(fb < EFFECT_RADIUS ? 1.0 : 0.0)")
    return f"""#version 330 core
// XeGTAO main pass (GameTechDev/XeGTAO, XeGTAO.hlsli: XeGTAO_MainPass), ported by ssao_torch.gtao_glsl.
// Settings: radius {g(r)} x multiplier {g(m)}, falloff_range {g(fr)}, sample_distribution_power {g(sdp)},
// thin_occluder_compensation {g(tk - 1)}, final_value_power {g(fvp)}, {settings.slice_count} slices x
// {settings.steps_per_slice} steps, noise {noise} (index {settings.noise_index}); no depth MIPs, no denoiser.
out float FragColor;
in vec2 TexCoords;

uniform sampler2D gDepth;       // linear view depth (-z); background: a far depth
uniform sampler2D gNormal;      // view-space normal (OpenGL, -Z forward); 0 = background
uniform mat4 projection;        // OpenGL perspective

const float PI = 3.1415926535897932384626433832795;
const float PI_HALF = 1.5707963267948966192313216916398;
const int SLICE_COUNT = {settings.slice_count};
const int STEPS_PER_SLICE = {settings.steps_per_slice};
const float EFFECT_RADIUS = {g(R)};
const float INV_FALLOFF_RANGE = {g(inv_fr)};
const float SAMPLE_DISTRIBUTION_POWER = {g(sdp)};
const float THIN_OCCLUDER_SCALE = {g(tk)};      // 1 + ThinOccluderCompensation
const float FINAL_VALUE_POWER = {g(fvp)};

uint hilbertIndex(uint posX, uint posY)
{{
    const uint width = {1 << level}u;
    posX = posX % width;
    posY = posY % width;
    uint index = 0u;
    for (uint curLevel = width / 2u; curLevel > 0u; curLevel /= 2u)
    {{
        uint regionX = (posX & curLevel) > 0u ? 1u : 0u;
        uint regionY = (posY & curLevel) > 0u ? 1u : 0u;
        index += curLevel * curLevel * ((3u * regionX) ^ regionY);
        if (regionY == 0u)
        {{
            if (regionX == 1u)
            {{
                posX = width - 1u - posX;
                posY = width - 1u - posY;
            }}
            uint temp = posX;
            posX = posY;
            posY = temp;
        }}
    }}
    return index;
}}

float fastACos(float inX)
{{
    float x = abs(inX);
    float res = {g(_FAST_K)} * x + {g(_FAST_HALF_PI)};
    res *= sqrt(max(1.0 - x, 0.0));
    return (inX >= 0.0) ? res : {g(_FAST_PI)} - res;
}}

ivec2 gSize;

float fetchDepth(ivec2 p)       // top-down pixel p, clamped (CLAMP_TO_EDGE)
{{
    p = clamp(p, ivec2(0), gSize - 1);
    return texelFetch(gDepth, ivec2(p.x, gSize.y - 1 - p.y), 0).r;
}}

void main()
{{
    gSize = textureSize(gDepth, 0);
    ivec2 pix = ivec2(int(gl_FragCoord.x), gSize.y - 1 - int(gl_FragCoord.y));   // XeGTAO's pixCoord (top-down)
    vec3 n = texelFetch(gNormal, ivec2(pix.x, gSize.y - 1 - pix.y), 0).xyz;
    if (dot(n, n) == 0.0) {{ FragColor = 1.0; return; }}
    vec3 viewspaceNormal = normalize(n) * vec3(1.0, 1.0, -1.0);                 // -> +Z forward
    vec2 pixelSize = 1.0 / vec2(gSize);
    vec2 normalizedScreenPos = (vec2(pix) + 0.5) * pixelSize;
    float P00 = projection[0][0], P11 = projection[1][1], P02 = projection[2][0], P12 = projection[2][1];
    vec2 ndcToViewMul = vec2(2.0 / P00, -2.0 / P11);
    vec2 ndcToViewAdd = vec2((P02 - 1.0) / P00, (1.0 + P12) / P11);

    float viewspaceZ = fetchDepth(pix) * {g(_CENTER_Z_SCALE)};
    vec3 pixCenterPos = vec3((ndcToViewMul * normalizedScreenPos + ndcToViewAdd) * viewspaceZ, viewspaceZ);
    vec3 viewVec = normalize(-pixCenterPos);

    float screenspaceRadius = EFFECT_RADIUS / (viewspaceZ * (ndcToViewMul.x * pixelSize.x));
    float visibility = clamp((10.0 - screenspaceRadius) / 100.0, 0.0, 1.0) * 0.5;
    float minS = {g(_PIXEL_TOO_CLOSE)} / screenspaceRadius;
{noise_code}
    for (int slice = 0; slice < SLICE_COUNT; slice++)
    {{
        float sliceK = (float(slice) + noise.x) / float(SLICE_COUNT);
        float phi = sliceK * PI;
        float cosPhi = cos(phi);
        float sinPhi = sin(phi);
        vec2 omega = vec2(cosPhi, -sinPhi) * screenspaceRadius;
        vec3 directionVec = vec3(cosPhi, sinPhi, 0.0);
        vec3 orthoDirectionVec = directionVec - dot(directionVec, viewVec) * viewVec;
        vec3 axisVec = normalize(cross(orthoDirectionVec, viewVec));
        vec3 projectedNormalVec = viewspaceNormal - axisVec * dot(viewspaceNormal, axisVec);
        float signNorm = sign(dot(orthoDirectionVec, projectedNormalVec));
        float projectedNormalVecLength = length(projectedNormalVec);
        float cosNorm = clamp(dot(projectedNormalVec, viewVec) / max(projectedNormalVecLength, 1e-30), 0.0, 1.0);
        float nAng = signNorm * fastACos(cosNorm);
        float lowHorizonCos0 = cos(nAng + PI_HALF);
        float lowHorizonCos1 = cos(nAng - PI_HALF);
        float horizonCos0 = lowHorizonCos0;
        float horizonCos1 = lowHorizonCos1;
        for (int step = 0; step < STEPS_PER_SLICE; step++)
        {{
            float stepBaseNoise = float(slice + step * STEPS_PER_SLICE) * {g(_R1)};
            float stepNoise = fract(noise.y + stepBaseNoise);
            float s = (float(step) + stepNoise) / float(STEPS_PER_SLICE);
            s = pow(s, SAMPLE_DISTRIBUTION_POWER);
            s += minS;
            vec2 sampleOffset = roundEven(s * omega);                 // whole pixels (XeGTAO's snap)
            ivec2 io = ivec2(sampleOffset);
            vec2 sampleScreenPos0 = normalizedScreenPos + sampleOffset * pixelSize;
            vec2 sampleScreenPos1 = normalizedScreenPos - sampleOffset * pixelSize;
            float SZ0 = fetchDepth(pix + io);
            float SZ1 = fetchDepth(pix - io);
            vec3 samplePos0 = vec3((ndcToViewMul * sampleScreenPos0 + ndcToViewAdd) * SZ0, SZ0);
            vec3 samplePos1 = vec3((ndcToViewMul * sampleScreenPos1 + ndcToViewAdd) * SZ1, SZ1);
            vec3 sampleDelta0 = samplePos0 - pixCenterPos;
            vec3 sampleDelta1 = samplePos1 - pixCenterPos;
            float sampleDist0 = length(sampleDelta0);
            float sampleDist1 = length(sampleDelta1);
            float shc0 = dot(sampleDelta0 / sampleDist0, viewVec);
            float shc1 = dot(sampleDelta1 / sampleDist1, viewVec);
            float fb = length(vec3(sampleDelta0.xy, sampleDelta0.z * THIN_OCCLUDER_SCALE));
            float weight0 = {weight};
            fb = length(vec3(sampleDelta1.xy, sampleDelta1.z * THIN_OCCLUDER_SCALE));
            float weight1 = {weight};
            shc0 = mix(lowHorizonCos0, shc0, weight0);
            shc1 = mix(lowHorizonCos1, shc1, weight1);
            horizonCos0 = max(horizonCos0, shc0);
            horizonCos1 = max(horizonCos1, shc1);
        }}
        projectedNormalVecLength = mix(projectedNormalVecLength, 1.0, {g(_PROJ_NORMAL_FUDGE)});
        float h0 = -fastACos(horizonCos1);
        float h1 = fastACos(horizonCos0);
        float iarc0 = (cosNorm + 2.0 * h0 * sin(nAng) - cos(2.0 * h0 - nAng)) / 4.0;
        float iarc1 = (cosNorm + 2.0 * h1 * sin(nAng) - cos(2.0 * h1 - nAng)) / 4.0;
        visibility += projectedNormalVecLength * (iarc0 + iarc1);
    }}
    visibility /= float(SLICE_COUNT);
    visibility = visibility > 0.0 ? pow(max(visibility, 1e-30), FINAL_VALUE_POWER)
                                  : (FINAL_VALUE_POWER == 0.0 ? 1.0 : 0.0);
    FragColor = clamp(visibility, {g(_MIN_VISIBILITY)}, {g(_TERM_SCALE)});
}}
"""


@dataclass(frozen=True)
class GTAOCheck:
    """One view's comparison of the shader with ``gtao()``.

    Attributes: ``covered`` (pixels compared), ``within`` (fraction within the tolerance),
    ``exact`` (fraction bit-equal), ``max_abs`` (largest difference), ``tolerance``,
    ``background_ok`` (every background pixel of the GTAO pass is exactly 1, and after a blur every
    background pixel is within the tolerance of torch's). These describe the shipped (last) pass;
    with a blur, ``pass_within``/``pass_max_abs`` describe the GTAO pass before it (``None``
    without a blur).
    """

    covered: int
    within: float
    exact: float
    max_abs: float
    tolerance: float
    background_ok: bool
    pass_within: float | None = None
    pass_max_abs: float | None = None


def gtao_blur_shader(blur: str, header: list[str] | None = None) -> str | None:
    """The blur pass after :func:`gtao_fragment_shader` for ``blur`` (``None`` for ``"none"``): the
    fitted model's blur, written as GLSL by :func:`ssao_torch.export.blur_fragment_source` with the
    GTAO interface (no strength; the bilateral reads ``gDepth``, coverage from ``gNormal``)."""
    from .export import blur_fragment_source

    return blur_fragment_source(blur, header or [f"GTAO blur pass ({blur}), ssao_torch"], gtao=True)  # checks blur


def verify_gtao_glsl(gbuffer, settings: GTAOSettings, *, runner: GLRunner | None = None, tolerance: float = 1e-3,
                     threshold: float = 0.999, source: str | None = None, blur: str = "none",
                     blur_source: str | None = None) -> tuple[list[GTAOCheck], bool]:
    """Run :func:`gtao_fragment_shader` (then the ``blur`` pass) on the real driver for every view of
    ``gbuffer`` and compare with ``gtao(gbuffer, settings)`` (float32, nearest, τ = 0), blurred as
    the fitted model blurs it.

    Args:
        gbuffer: a :class:`~ssao_torch.gbuffer.GBuffer` with a camera (its depth, normal, mask).
        settings: a :class:`~ssao_torch.gtao.GTAOSettings` (nearest, τ = 0, scalar settings).
        runner: a :class:`~ssao_torch.gl.GLRunner` (default: a new headless context; raises
            :class:`~ssao_torch.gl.GLUnavailableError` if none can be made).
        tolerance: absolute difference counted as equal (default 1e-3).
        threshold: the fraction of covered pixels within ``tolerance`` each view must reach.
        source: the shader to check (default: ``gtao_fragment_shader(settings)``), e.g. one
            written by an exporter.
        blur: the blur after the pass (``"none"``, ``"box4x4"``, ``"4tap"``, ``"bilateral"``).
        blur_source: its shader (default: ``gtao_blur_shader(blur)``).

    Returns:
        ``(checks, ok)``: one :class:`GTAOCheck` per view and whether every view passed.
    """
    from .gbuffer import GBuffer

    blur = check_choice(blur, "blur", BLUR_NAMES)
    if blur == "none" and blur_source is not None:
        raise ValueError("blur_source: given with blur 'none' (name the blur it implements)")
    if not isinstance(gbuffer, GBuffer) or gbuffer.camera is None:
        raise TypeError(f"gbuffer: expected a GBuffer with a camera, got {type(gbuffer).__name__}"
                        f"{' without a camera' if isinstance(gbuffer, GBuffer) else ''}")
    src = gtao_fragment_shader(settings) if source is None else source
    bsrc = (gtao_blur_shader(blur) if blur_source is None else blur_source) if blur != "none" else None
    gb = gbuffer.to(dtype=torch.float32)
    with torch.no_grad():
        ref = gtao(gb, settings)
        fin = apply_named_blur(ref, blur, gb)
    eff = torch.as_tensor(_scalar(settings.radius, "radius") * _scalar(settings.radius_multiplier,
                                                                       "radius_multiplier")).expand(gb.batch_size)
    z_bg = _background_depth(gb.depth, gb.mask, eff.to(gb.depth.dtype))
    own = runner is None
    runner = GLRunner() if own else runner
    checks = []
    try:
        for b in range(gb.batch_size):
            cov = gb.mask[b, 0]
            depth = torch.where(cov, gb.depth[b, 0], z_bg[b, 0]).numpy()
            nrm = torch.where(cov[None], gb.normal[b], torch.zeros(())).permute(1, 2, 0).contiguous().numpy()
            tex = {"gDepth": depth, "gNormal": nrm}
            raw = runner.run(src, tex, {"projection": gb.camera.proj[b].numpy()})
            c = cov.numpy()
            n = int(c.sum())
            raw_diff = np.abs(raw.astype(np.float64) - ref[b, 0].numpy().astype(np.float64))
            bg_ok = bool(np.all(raw[~c] == 1.0))
            if bsrc is None:
                out_diff, extra = raw_diff, {}
            else:
                out = runner.run(bsrc, {"ssaoInput": raw, **tex})
                out_diff = np.abs(out.astype(np.float64) - fin[b, 0].numpy().astype(np.float64))
                bg_ok = bg_ok and bool(np.all(out_diff[~c] <= tolerance))
                rd = np.nan_to_num(raw_diff[c], nan=np.inf)
                extra = {"pass_within": float((rd <= tolerance).mean()) if n else 1.0,
                         "pass_max_abs": float(rd.max()) if n else 0.0}
            diff = np.nan_to_num(out_diff[c], nan=np.inf)
            checks.append(GTAOCheck(covered=n, within=float((diff <= tolerance).mean()) if n else 1.0,
                                    exact=float((diff == 0).mean()) if n else 1.0,
                                    max_abs=float(diff.max()) if n else 0.0, tolerance=tolerance,
                                    background_ok=bg_ok, **extra))
    finally:
        if own:
            runner.release()
    return checks, all(ch.within >= threshold and ch.background_ok for ch in checks)


def export_gtao_shader(settings: GTAOSettings, out_dir, *, blur: str = "none", provenance: dict | None = None,
                       overwrite: bool = False) -> dict:
    """Write the GTAO export folder ``out_dir``: ``gtao.frag`` (:func:`gtao_fragment_shader`), for a
    ``blur`` other than ``"none"`` the second pass ``gtao_blur.frag`` (:func:`gtao_blur_shader`: the
    fitted model blurs the GTAO term before it is compared with the reference, so the shipped pixels
    need it), and ``settings.json`` (the settings' :meth:`~ssao_torch.gtao.GTAOSettings.to_dict`,
    ``blur``, ``provenance``, the export format).

    As :func:`ssao_torch.export.export_shader`: a non-empty ``out_dir`` is refused (``ValueError``
    naming it) unless ``overwrite``, and then only if it is an ssao_torch export folder; the files
    are written into a temporary folder renamed to ``out_dir`` at the end (no partial folder, no
    file of the replaced export left behind). Returns ``{"shader": path, "settings": path[,
    "blur": path]}``.
    """
    import json

    from .export import _EXPORT_FORMAT, EXPORT_FORMAT_VERSION, _check_out_dir, _package_version, write_export_folder

    blur = check_choice(blur, "blur", BLUR_NAMES)
    if not isinstance(settings, GTAOSettings):
        raise TypeError(f"settings: expected a GTAOSettings, got {type(settings).__name__}")
    prov = dict(provenance or {})
    prov.setdefault("package_version", _package_version())
    src = gtao_fragment_shader(settings)
    header = [f"Generated by ssao_torch {prov['package_version']} (ssao_torch.gtao_glsl) - do not edit by hand.",
              f"GTAO blur pass ({blur}) after gtao.frag, as the run was fitted"]
    bsrc = gtao_blur_shader(blur, header)
    out = _check_out_dir(out_dir, overwrite)
    texts = {GTAO_FILES["shader"]: src}
    if bsrc is not None:
        texts[GTAO_FILES["blur"]] = bsrc
    names = list(texts) + [GTAO_FILES["settings"]]
    meta = {"format": _EXPORT_FORMAT, "format_version": EXPORT_FORMAT_VERSION, "estimator": "gtao",
            "settings": settings.to_dict(), "blur": blur, "provenance": prov, "files": names,
            "interface": {"gDepth": "R32F linear view depth (-z); background: a far depth",
                          "gNormal": "RGB32F view-space normal (OpenGL); 0 = background",
                          "projection": "mat4 OpenGL perspective", "FragColor": "float visibility, 1 = unoccluded",
                          **({} if bsrc is None else {"ssaoInput": f"{GTAO_FILES['blur']}: gtao.frag's R32F output"})}}
    texts[GTAO_FILES["settings"]] = json.dumps(meta, indent=2) + "\n"
    write_export_folder(out, texts)
    return {k: out / v for k, v in GTAO_FILES.items() if v in texts}
