"""The exporter and its verifier, on the REAL OpenGL driver (moderngl, headless EGL; Mesa llvmpipe here).

No mock context and no skip: if no GL context can be created the tests fail with
:class:`ssao_torch.gl.GLUnavailableError`'s one-line message naming what to install.
"""
from __future__ import annotations

import ctypes
import json
import math
import re
import shutil
import subprocess
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch

import ssao_torch as st
from ssao_torch import export as ex
from ssao_torch.camera import Camera
from ssao_torch.conventions import perspective
from ssao_torch.gbuffer import GBuffer
from ssao_torch.gl import GLUnavailableError, create_context
from ssao_torch.kernel import make_kernel, noise_texture_for_gl, noise_tile

THRESHOLD = 0.999


# ------------------------------------------------------------------------------------------ fixtures
@pytest.fixture(scope="module")
def runner(gl_runner):
    return gl_runner  # conftest: the real driver; GLUnavailableError (test error, not skip) without one


def _synthetic_gbuffer(H: int = 30, W: int = 37) -> GBuffer:
    """An analytic view-space scene (floor, back wall, a sphere, a box; background above and beside it),
    two views (the sphere moves), H not a multiple of 4 (exercises the noise row shift)."""
    fov = 60.0
    proj = perspective(torch.tensor([fov, fov], dtype=torch.float64), W / H, 0.1, 20.0)
    th = math.tan(math.radians(fov) / 2)
    j = torch.arange(W, dtype=torch.float64)
    i = torch.arange(H, dtype=torch.float64)
    nx = (2 * (j + 0.5) / W - 1)[None, :].expand(H, W)
    ny = (1 - 2 * (i + 0.5) / H)[:, None].expand(H, W)
    dvec = torch.stack((nx * th * W / H, ny * th, -torch.ones_like(nx)), 0)       # (3, H, W), z = -1
    pos_v, nrm_v = [], []
    for centre in ((0.5, -0.4, -3.5), (-0.8, -0.3, -4.0)):
        inf = torch.full((H, W), math.inf, dtype=torch.float64)
        best_t, best_n = inf.clone(), torch.zeros(3, H, W, dtype=torch.float64)

        def take(t, ok, n):
            nonlocal best_t, best_n
            upd = ok & (t > 0) & (t < best_t)
            best_t = torch.where(upd, t, best_t)
            best_n = torch.where(upd[None], n, best_n)

        t_floor = torch.where(dvec[1] < 0, -1.0 / dvec[1], inf)
        p = dvec * t_floor
        take(t_floor, (p[0].abs() <= 3) & (p[2] >= -6) & (p[2] <= -1.5),
             torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64).view(3, 1, 1).expand(3, H, W))
        t_wall = torch.full((H, W), 6.0, dtype=torch.float64)
        p = dvec * t_wall
        take(t_wall, (p[0].abs() <= 3) & (p[1] >= -1) & (p[1] <= 2),
             torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64).view(3, 1, 1).expand(3, H, W))
        c = torch.tensor(centre, dtype=torch.float64).view(3, 1, 1)
        a = (dvec * dvec).sum(0)
        b = -2 * (dvec * c).sum(0)
        cc = (c * c).sum() - 0.6 ** 2
        disc = b * b - 4 * a * cc
        t_s = torch.where(disc >= 0, (-b - torch.sqrt(disc.clamp_min(0))) / (2 * a), inf)
        ps = dvec * t_s
        take(t_s, disc >= 0, (ps - c) / 0.6)
        lo = torch.tensor([-1.9, -1.0, -3.0], dtype=torch.float64).view(3, 1, 1)   # a box on the floor
        hi = torch.tensor([-0.9, 0.3, -2.2], dtype=torch.float64).view(3, 1, 1)
        with torch.no_grad():
            t1, t2 = lo / dvec, hi / dvec
        tmin, tmax = torch.minimum(t1, t2), torch.maximum(t1, t2)
        t_near, axis = tmin.max(0)
        t_far = tmax.min(0).values
        n_box = -torch.nn.functional.one_hot(axis, 3).permute(2, 0, 1).double() * torch.sign(dvec)
        take(t_near, (t_near <= t_far), n_box)
        hit = torch.isfinite(best_t)
        pos_v.append(torch.where(hit[None], dvec * best_t, torch.zeros(())))
        nrm_v.append(torch.where(hit[None], best_n, torch.zeros(())))
    pos = (torch.stack(pos_v) * 0.25).float()   # room ~1.5 units deep: radius 0.25 spans a few pixels
    nrm = torch.stack(nrm_v).float()
    mask = pos[:, 2:3] < 0
    cam = Camera(torch.eye(4, dtype=torch.float32).expand(2, 4, 4).clone(), proj.float(), W, H)
    return GBuffer(position=pos, normal=nrm, depth=torch.where(mask, -pos[:, 2:3], torch.zeros(())), mask=mask,
                   face_id=torch.where(mask, 0, -1), bary=torch.zeros_like(pos), camera=cam)


@pytest.fixture(scope="module")
def gbuffers():
    sc = st.load_scene("cornell_box")
    cornell = st.rasterize(sc.mesh, sc.camera(64, 48, views=[0]))
    return {"cornell_box": cornell, "synthetic": _synthetic_gbuffer()}


def _settings(range_check="hard", kernel_shape="hemisphere", samples=32, blur="box4x4", seed=0, radius=0.35,
              bias=0.02, power=2.5, strength=1.0):
    return ex.ExportSettings(radius=radius, bias=bias, power=power, strength=strength,
                             kernel=make_kernel(samples, seed, kernel_shape, dtype=torch.float64),
                             noise=noise_tile(seed, dtype=torch.float64), kernel_shape=kernel_shape,
                             range_check=range_check, blur=blur, kernel_seed=seed)


def _check(report, record_property, tag):
    lines = report.lines()
    print(f"\n[{tag}] {report.summary()}\n  " + "\n  ".join(lines))
    record_property(tag, json.dumps([{k: v for k, v in vars(x).items() if k != "diff_image"} for x in report.views]))
    for v in report.views:
        assert v.covered > 0
        assert v.within >= THRESHOLD, lines
        assert v.ssao_within >= THRESHOLD, lines
    assert report.passed


# ------------------------------------------------------------------------------- shader == ssao()
@pytest.mark.parametrize("range_check", ["hard", "smooth"])
@pytest.mark.parametrize("kernel_shape", ["hemisphere", "sphere"])
@pytest.mark.parametrize("samples", [16, 32, 64])
@pytest.mark.parametrize("blur", ["none", "box4x4", "4tap"])
def test_shader_equals_ssao(tmp_path, runner, gbuffers, record_property, range_check, kernel_shape, samples, blur):
    s = _settings(range_check, kernel_shape, samples, blur, seed=samples % 5, radius=0.25, bias=0.012)
    ex.export_shader(s, tmp_path / "exp")
    for name, gb in gbuffers.items():
        rep = ex.verify_export(tmp_path / "exp", gb, runner=runner)
        _check(rep, record_property, f"{name}-{range_check}-{kernel_shape}-S{samples}-{blur}")


@pytest.mark.parametrize("range_check", ["hard", "smooth", "none"])
def test_bilateral_and_depth_only(tmp_path, runner, gbuffers, record_property, range_check):
    for blur in ("bilateral", "box4x4"):
        s = _settings(range_check, "hemisphere", 16, blur, seed=1, radius=0.3, bias=0.015, power=1.7, strength=0.8)
        d = tmp_path / blur
        ex.export_shader(s, d)
        for name, gb in gbuffers.items():
            for depth_only in (False, True):
                rep = ex.verify_export(d, gb, runner=runner, depth_only=depth_only)
                assert rep.depth_only is depth_only
                _check(rep, record_property, f"{name}-{range_check}-{blur}-depth_only={depth_only}")


@pytest.mark.parametrize("power", [0.0, 1.0, 4.0])
def test_power_edge_cases(tmp_path, runner, gbuffers, record_property, power):
    s = _settings("hard", "sphere", 16, "none", power=power, strength=1.3)
    ex.export_shader(s, tmp_path / "e")
    rep = ex.verify_export(tmp_path / "e", gbuffers["synthetic"], runner=runner)
    _check(rep, record_property, f"power={power}")
    if power == 0.0:  # ao = 1 everywhere, then the strength: exactly the same number
        assert all(v.exact == 1.0 for v in rep.views)


def test_diff_image_and_report(tmp_path, runner, gbuffers):
    ex.export_shader(_settings(), tmp_path / "e")
    rep = ex.verify_export(tmp_path / "e", gbuffers["cornell_box"], runner=runner, diff_dir=tmp_path / "diff",
                           names=["a"])
    assert [v.view for v in rep.views] == ["a"]
    for v in rep.views:
        assert Path(v.diff_image).is_file() and v.diff_image.endswith("a_diff.png") or v.view == "b"
    assert sorted(p.name for p in (tmp_path / "diff").iterdir()) == \
        sorted(f"{n}_{k}.png" for n in "a" for k in ("diff", "gl", "torch"))
    d = rep.to_dict()
    assert d["passed"] is True and d["tolerance"] == 1 / 32 and len(d["views"]) == 1
    assert "llvmpipe" in rep.renderer or rep.renderer
    assert rep.summary().startswith("verify PASSED")


def test_verify_detects_a_wrong_shader(tmp_path, runner, gbuffers):
    """A shader that is not the fitted one fails (the comparison is not vacuous)."""
    ex.export_shader(_settings("hard", samples=16, blur="none"), tmp_path / "e")
    f = tmp_path / "e" / "ssao.frag"
    f.write_text(f.read_text().replace("const float bias = ", "const float bias = 0.2 + "))
    rep = ex.verify_export(tmp_path / "e", gbuffers["synthetic"], runner=runner)
    assert not rep.passed and rep.summary().startswith("verify FAILED")


def test_noise_row_order_on_gl(runner):
    """GL pixel (x, y) gets the vector torch pixel (row H-1-y, col x) gets, for every H % 4."""
    noise = noise_tile(3)
    src = ex._ssao_frag(_settings(seed=3), ["t"])
    const = re.search(r"const vec3 noise\[16\] = vec3\[16\]\((.*?)\);", src, re.S).group(0)
    idx = "\n".join(l for l in src.splitlines() if "noiseIndex" in l and "randomVec" not in l)
    for H in (28, 29, 30, 31):
        for c in range(2):
            frag = (f"#version 330 core\nout float FragColor;\nin vec2 TexCoords;\nuniform sampler2D gPosition;\n{const}\n"
                    f"void main() {{\n    ivec2 size = textureSize(gPosition, 0);\n{idx}\n"
                    f"    FragColor = noise[4 * noiseIndex.y + noiseIndex.x][{c}];\n}}\n")
            out = runner.run(frag, {"gPosition": np.zeros((H, 9, 3), np.float32)})
            want = np.array([[float(noise[i % 4, j % 4, c]) for j in range(9)] for i in range(H)], np.float32)
            assert np.array_equal(out, want), H


# ------------------------------------------------------------------------------- exact constants
_LIBC = ctypes.CDLL(None)
_LIBC.strtof.restype = ctypes.c_float
_LIBC.strtof.argtypes = [ctypes.c_char_p, ctypes.c_void_p]


def _bits(x) -> int:
    return int(np.float32(x).view(np.uint32))


def _parse_both(lit: str) -> tuple[int, int]:
    """The literal's float32 bits, parsed via double (then rounded) and straight to float32 (strtof)."""
    lit = lit.rstrip("fF")
    return _bits(np.float32(float(lit))), _bits(_LIBC.strtof(lit.encode(), None))


_NUM = r"[-+]?(?:\d+\.\d*|\.\d+|\d+)(?:[eE][-+]?\d+)?f?"


def test_glsl_float_roundtrip_is_bit_exact():
    rng = np.random.default_rng(0)
    vals = np.concatenate([rng.standard_normal(2000).astype(np.float32) * 10.0 ** rng.integers(-30, 30, 2000),
                           np.array([0.1, 1, 0, -0.0, 1e-38, 3.4e38, 1.4e-45, 2 ** -149, 0.3, 2.9406121321705845],
                                    dtype=np.float32)]).astype(np.float32)
    for v in vals:
        lit = ex.glsl_float(v)
        assert re.fullmatch(_NUM, lit) and ("." in lit or "e" in lit), lit
        assert _parse_both(lit) == (_bits(v), _bits(v)), (v, lit)
    with pytest.raises(ValueError):
        ex.glsl_float(float("nan"))


@pytest.mark.parametrize("kernel_shape,samples", [("hemisphere", 64), ("sphere", 16)])
def test_shader_literals_are_the_tensors(tmp_path, kernel_shape, samples):
    s = _settings(kernel_shape=kernel_shape, samples=samples, radius=1.7559291, bias=0.0770556, power=2.94061213,
                  strength=0.91)
    files = ex.export_shader(s, tmp_path / "e")
    src = files["ssao.frag"].read_text()
    body = re.search(r"const vec3 samples\[kernelSize\] = vec3\[kernelSize\]\((.*?)\n\);", src, re.S).group(1)
    lits = re.findall(_NUM, body.replace("vec3", ""))
    want = s.kernel.reshape(-1).numpy()
    assert len(lits) == want.size == samples * 3
    for lit, w in zip(lits, want):
        assert _parse_both(lit) == (_bits(w), _bits(w))
    body = re.search(r"const vec3 noise\[16\] = vec3\[16\]\((.*?)\n\);", src, re.S).group(1)
    lits = re.findall(_NUM, body.replace("vec3", ""))
    want = noise_texture_for_gl(s.noise, 4).reshape(-1).numpy()
    assert len(lits) == 48 and [_parse_both(l)[1] for l in lits] == [_bits(w) for w in want]
    for name in ("radius", "bias", "power", "strength"):
        lit = re.search(rf"const float {name} = ({_NUM});", src).group(1)
        assert _parse_both(lit) == (_bits(getattr(s, name)),) * 2
    assert f"const int kernelSize = {samples};" in src
    # and the kernel is bit-identical to what the fit used: float64 generator -> float32
    assert torch.equal(s.kernel, make_kernel(samples, 0, kernel_shape, dtype=torch.float64).float())


def _c_arrays(text: str) -> dict[str, list[str]]:
    out = {}
    for m in re.finditer(r"SSAO_TORCH_CONST float (\w+)(?:\[[^\]]*\])* = (\{.*?\});", text, re.S):
        out[m.group(1)] = re.findall(_NUM, m.group(2))
    for m in re.finditer(r"SSAO_TORCH_CONST float (\w+) = (" + _NUM + ");", text):
        out[m.group(1)] = [m.group(2)]
    return out


def test_c_header_is_bit_identical(tmp_path):
    s = _settings(kernel_shape="sphere", samples=32, strength=0.75, range_check="smooth", blur="4tap")
    text = ex.export_shader(s, tmp_path / "e")["ssao_constants.h"].read_text()
    arr = _c_arrays(text)
    want = {"ssao_kernel": s.kernel.reshape(-1), "ssao_noise": s.noise.reshape(-1),
            "ssao_noise_gl": noise_texture_for_gl(s.noise, 4).reshape(-1),
            "ssao_radius": torch.tensor([s.radius]), "ssao_bias": torch.tensor([s.bias]),
            "ssao_power": torch.tensor([s.power]), "ssao_strength": torch.tensor([s.strength])}
    assert set(want) <= set(arr)
    for name, w in want.items():
        w = w.float().numpy()
        assert len(arr[name]) == w.size, name
        assert all(l.endswith("f") for l in arr[name])
        assert [_parse_both(l) for l in arr[name]] == [(_bits(v), _bits(v)) for v in w], name
    assert "#define SSAO_KERNEL_SIZE 32" in text and "ssao_range_check = 2;" in text and "ssao_blur = 2;" in text


@pytest.mark.parametrize("compiler,lang", [("cc", "c"), ("c++", "c++")])
def test_c_header_compiles_to_the_same_bits(tmp_path, compiler, lang):
    """Compile the header as C and as C++ and print every value's bits from the binary."""
    if shutil.which(compiler) is None:
        pytest.skip(f"no {compiler} on this machine (the parse-back test above still checks the bits)")
    s = _settings(samples=16)
    ex.export_shader(s, tmp_path / "e")
    prog = tmp_path / f"main.{'c' if lang == 'c' else 'cpp'}"
    prog.write_text('#include <stdio.h>\n#include <string.h>\n#include "ssao_constants.h"\n'
                    "static void p(const float *a, int n) { for (int i = 0; i < n; ++i) { unsigned u; "
                    'memcpy(&u, &a[i], 4); printf("%08x\\n", u); } }\n'
                    "int main(void) { p(&ssao_kernel[0][0], SSAO_KERNEL_SIZE * 3); p(&ssao_noise[0][0][0], 48); "
                    "p(&ssao_radius, 1); p(&ssao_bias, 1); p(&ssao_power, 1); return 0; }\n")
    std = ["-std=c11"] if lang == "c" else ["-std=c++11"]
    subprocess.run([compiler, *std, "-Wall", "-Werror", "-I", str(tmp_path / "e"), str(prog), "-o",
                    str(tmp_path / "a.out")], check=True, capture_output=True)
    got = subprocess.run([str(tmp_path / "a.out")], check=True, capture_output=True, text=True).stdout.split()
    want = [f"{_bits(v):08x}" for v in torch.cat((s.kernel.reshape(-1), s.noise.reshape(-1),
                                                   torch.tensor([s.radius, s.bias, s.power]))).numpy()]
    assert got == want


# ------------------------------------------------------------------------------- run folders
def _params(d=1.656, scene="sponza", **over) -> dict:
    p = {"name": "demo", "status": "completed",
         "fitted": {"radius_over_d": 1.060343633199227, "bias_over_d": 0.04653117476006009,
                    "power": 2.9406121321705845, "strength": 1.0, "fitted_parameters": ["radius", "bias", "power"]},
         "fitted_absolute": {scene: {"d": d, "radius": 1.060343633199227 * d, "bias": 0.04653117476006009 * d,
                                     "power": 2.9406121321705845, "strength": 1.0},
                             "bunny": {"d": 0.05, "radius": 0.053, "bias": 0.002, "power": 2.94, "strength": 1.0}},
         "distance_over_scale": 0.1,
         "ssao": {"samples": 32, "kernel_seed": 0, "kernel_shape": "hemisphere", "range_check": "hard",
                  "blur": "box4x4", "eval_lookup": "nearest", "eval_tau": 0.0, "fit_lookup": "nearest"},
         "metrics": {"fitted": {"train": {"mae": 0.0813, "per_scene": {scene: {"mae": 0.0813}}},
                                "test": {"mae": 0.0796}}},
         "views": {"train": [f"{scene}:0"], "test": [f"{scene}:4"]}, "versions": {"ssao_torch": "0.1.0"}}
    p.update(over)
    return p


def _run_dir(tmp_path, params=None) -> Path:
    d = tmp_path / "run"
    d.mkdir(parents=True, exist_ok=True)
    (d / "params.json").write_text(json.dumps(_params() if params is None else params))
    return d


def test_settings_from_params_is_what_the_fit_rendered():
    p = _params()
    s = ex.settings_from_params(p)                       # default: the run's first scene (sponza, d = 1.656)
    d32 = torch.tensor(1.656, dtype=torch.float32)       # fit.render: d (float32) * value (float32)
    assert s.radius == float(d32 * torch.tensor(p["fitted"]["radius_over_d"], dtype=torch.float32))
    assert s.bias == float(d32 * torch.tensor(p["fitted"]["bias_over_d"], dtype=torch.float32))
    assert s.power == float(torch.tensor(p["fitted"]["power"], dtype=torch.float32))
    assert (s.samples, s.range_check, s.blur, s.kernel_shape) == (32, "hard", "box4x4", "hemisphere")
    assert torch.equal(s.kernel, make_kernel(32, 0, "hemisphere", dtype=torch.float64).float())
    assert torch.equal(s.noise, noise_tile(0, dtype=torch.float64).float())
    assert ex.settings_from_params(p, scene="bunny").radius == float(np.float32(0.05) * np.float32(1.060343633199227))
    assert ex.settings_from_params(p, distance=2.0).bias == float(np.float32(2.0) * np.float32(0.04653117476006009))
    # a bundled scene outside the run: d = distance_over_scale x its scale
    sc = st.load_scene("cornell_box")
    assert ex.settings_from_params(p, scene="cornell_box").radius == \
        float(np.float32(0.1 * sc.scale) * np.float32(1.060343633199227))


def test_as_export_settings_duck_typing():
    obj = SimpleNamespace(radius=0.5, bias=0.025, power=1.0, samples=16, kernel_seed=2, kernel_shape="sphere",
                          range_check="smooth", lookup="nearest", tau=0.0, strength=1.0)
    s = ex.as_export_settings(obj, blur="4tap")
    assert s.samples == 16 and s.blur == "4tap" and s.kernel_shape == "sphere"
    assert torch.equal(s.kernel, make_kernel(16, 2, "sphere", dtype=torch.float64).float())
    with pytest.raises(ValueError, match="settings.lookup"):
        ex.as_export_settings(SimpleNamespace(**{**vars(obj), "lookup": "bilinear"}))
    with pytest.raises(ValueError, match="settings.tau"):
        ex.as_export_settings(SimpleNamespace(**{**vars(obj), "tau": 0.1}))
    assert ex.ExportSettings.from_dict(s.to_dict()).to_dict() == s.to_dict()


def test_export_run_writes_everything(tmp_path, runner):
    run = _run_dir(tmp_path)
    files = ex.export_run(run, tmp_path / "out", scene="bunny")
    assert sorted(files) == sorted(["ssao.frag", "ssao_blur.frag", "ssao_constants.h", "settings.json", "README.md"])
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == sorted(files)
    doc = json.loads(files["settings.json"].read_text())
    prov = doc["provenance"]
    assert prov["run_name"] == "demo" and prov["scenes"] == ["sponza", "bunny"] and prov["d"] == 0.05
    assert prov["fitted_mae"] == {"train": 0.0813, "test": 0.0796} and prov["package_version"] == st.__version__
    assert doc["settings"]["blur"] == "box4x4" and len(doc["settings"]["kernel"]) == 32
    assert "LearnOpenGL's SSAO blur" in files["ssao_blur.frag"].read_text()
    assert "ssao-torch verify" in files["README.md"].read_text()
    line = ex.export_summary(files)
    assert "\n" not in line and line.startswith("exported from run 'demo' to ") and "S = 32" in line and "d = 0.05" in line
    s, _ = ex.load_export(tmp_path / "out")
    assert s.radius == ex.settings_from_params(_params(), scene="bunny").radius
    # the default-d export verifies on a bundled scene (the CLI's verify path)
    ex.export_run(run, tmp_path / "out2", scene="cornell_box")
    rep = ex.verify_scene(tmp_path / "out2", "cornell_box", views=[0], width=48, height=36, runner=runner)
    assert rep.passed and rep.views[0].view == "cornell_box_view0"
    # blur "none": no blur file, the SSAO pass applies the strength
    run2 = _run_dir(tmp_path / "n", _params(ssao={**_params()["ssao"], "blur": "none"},
                                             fitted={**_params()["fitted"], "strength": 0.5}))
    files = ex.export_run(run2, tmp_path / "out3")
    assert "ssao_blur.frag" not in files and "1.0 - strength * (1.0 - ao)" in files["ssao.frag"].read_text()


# ------------------------------------------------------------------------------- bad input
def _no_leftovers(parent: Path, name: str):
    assert not (parent / name).exists()
    assert not [p for p in parent.iterdir() if p.name.startswith(f".{name}.")]


def test_bad_run_folder(tmp_path):
    (tmp_path / "empty").mkdir()
    for run, arg in ((tmp_path / "empty", "run_dir"), (tmp_path / "missing", "run_dir")):
        with pytest.raises(ValueError, match=rf"^{arg}:") as e:
            ex.export_run(run, tmp_path / "out")
        assert "\n" not in str(e.value)
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "params.json").write_text("{not json")
    with pytest.raises(ValueError, match=r"^run_dir:"):
        ex.export_run(tmp_path / "bad", tmp_path / "out")
    _no_leftovers(tmp_path, "out")


@pytest.mark.parametrize("over,match", [
    ({"estimator": "gtao"}, "params: estimator 'gtao'"),
    ({"format_version": 2}, "params: format_version 2"),
    ({"fitted": {"power": 1.0}}, "params: missing key 'fitted.radius_over_d'"),
    ({"ssao": {"samples": 32}}, "params: missing key 'ssao.kernel_seed'"),
])
def test_bad_params(tmp_path, over, match):
    run = _run_dir(tmp_path, _params(**over))
    with pytest.raises(ValueError, match=re.escape(match)):
        ex.export_run(run, tmp_path / "out")
    _no_leftovers(tmp_path, "out")


@pytest.mark.parametrize("distance", [0, -1.0, float("nan"), float("inf"), "2", True])
def test_bad_distance(tmp_path, distance):
    run = _run_dir(tmp_path)
    with pytest.raises(ValueError, match=r"^distance:") as e:
        ex.export_run(run, tmp_path / "out", distance=distance)
    assert "\n" not in str(e.value)
    _no_leftovers(tmp_path, "out")


def test_bad_scene_and_both(tmp_path):
    run = _run_dir(tmp_path)
    with pytest.raises(ValueError, match=r"^scene: unknown scene 'no_such_scene'") as e:
        ex.export_run(run, tmp_path / "out", scene="no_such_scene")
    assert "\n" not in str(e.value)
    with pytest.raises(ValueError, match=r"^distance: give either"):
        ex.export_run(run, tmp_path / "out", scene="sponza", distance=1.0)
    _no_leftovers(tmp_path, "out")


def test_bad_settings():
    for kw, arg in (({"radius": 0.0}, "radius"), ({"radius": float("nan")}, "radius"), ({"bias": float("inf")}, "bias"),
                    ({"power": -1.0}, "power"), ({"strength": float("nan")}, "strength")):
        with pytest.raises(ValueError, match=rf"^{arg}:"):
            ex.ExportSettings(**{**dict(radius=0.5, bias=0.0, power=1.0, kernel=torch.zeros(4, 3),
                                        noise=torch.zeros(4, 4, 3)), **kw})
    for kw, arg in (({"kernel": torch.zeros(4, 2)}, "kernel"), ({"kernel": torch.zeros(0, 3)}, "kernel"),
                    ({"noise": torch.zeros(4, 3, 3)}, "noise"), ({"kernel": torch.full((2, 3), math.nan)}, "kernel"),
                    ({"range_check": "soft"}, "range_check"), ({"blur": "gauss"}, "blur"),
                    ({"kernel_shape": "cube"}, "kernel_shape")):
        with pytest.raises(ValueError, match=rf"^{arg}:"):
            _ = ex.ExportSettings(**{**dict(radius=0.5, bias=0.0, power=1.0, kernel=torch.zeros(4, 3),
                                            noise=torch.zeros(4, 4, 3)), **kw})


def test_out_dir_rules_and_atomicity(tmp_path, monkeypatch):
    s = _settings(samples=16)
    out = tmp_path / "out"
    out.mkdir()
    ex.export_shader(s, out)                              # an empty folder is fine
    before = (out / "ssao.frag").read_text()
    with pytest.raises(ValueError, match=r"^out_dir: .* not empty"):
        ex.export_shader(_settings(samples=32), out)
    assert (out / "ssao.frag").read_text() == before     # untouched
    ex.export_shader(_settings(samples=32), out, overwrite=True)
    assert "kernelSize = 32;" in (out / "ssao.frag").read_text()
    (tmp_path / "file").write_text("x")
    with pytest.raises(ValueError, match=r"^out_dir: .* not a folder"):
        ex.export_shader(s, tmp_path / "file", overwrite=True)
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "notes.txt").write_text("keep me")
    with pytest.raises(ValueError, match=r"^out_dir: .* not an ssao_torch export folder"):
        ex.export_shader(s, tmp_path / "mine", overwrite=True)   # overwrite never deletes a foreign folder
    assert (tmp_path / "mine" / "notes.txt").read_text() == "keep me"
    monkeypatch.chdir(out)
    for bad in (".", ".."):
        with pytest.raises(ValueError, match=r"^out_dir: .* current folder"):
            ex.export_shader(s, bad, overwrite=True)
    monkeypatch.chdir(tmp_path)
    run = _run_dir(tmp_path / "r")
    for bad in (run, run.parent):
        with pytest.raises(ValueError, match=r"^out_dir: .* run folder"):
            ex.export_run(run, bad, overwrite=True)
    assert (run / "params.json").is_file()

    def boom(*a, **k):
        raise RuntimeError("disk full")

    monkeypatch.setattr(ex, "_readme", boom)
    with pytest.raises(RuntimeError, match="disk full"):
        ex.export_shader(s, tmp_path / "new")
    _no_leftovers(tmp_path, "new")
    with pytest.raises(RuntimeError, match="disk full"):
        ex.export_shader(_settings(samples=64), out, overwrite=True)
    assert "kernelSize = 32;" in (out / "ssao.frag").read_text()   # the old export survives a failed overwrite
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".out.")]


def test_verify_bad_input(tmp_path, runner, gbuffers):
    with pytest.raises(ValueError, match=r"^export_dir:"):
        ex.verify_export(tmp_path, gbuffers["synthetic"], runner=runner)
    ex.export_shader(_settings(samples=16), tmp_path / "e")
    with pytest.raises(ValueError, match=r"^gbuffer:"):
        ex.verify_export(tmp_path / "e", "not a gbuffer", runner=runner)
    g = gbuffers["synthetic"]
    bad_mask = GBuffer(**{**{k: getattr(g, k) for k in ("position", "normal", "depth", "face_id", "bary", "camera")},
                          "mask": torch.zeros_like(g.mask)})
    with pytest.raises(ValueError, match=r"^gbuffer: the shader reads coverage as position.z < 0"):
        ex.verify_export(tmp_path / "e", bad_mask, runner=runner)
    with pytest.raises(ValueError, match=r"^threshold:"):
        ex.verify_export(tmp_path / "e", gbuffers["synthetic"], runner=runner, threshold=2)
    with pytest.raises(ValueError, match=r"^scene:"):
        ex.verify_scene(tmp_path / "e", "no_such_scene", runner=runner)


# ------------------------------------------------------------------------------- no GL context
def test_no_gl_context_is_one_clear_line(monkeypatch):
    import moderngl

    def fail(**kw):
        raise Exception("eglGetDisplay failed\n(no display)")

    monkeypatch.setattr(moderngl, "create_standalone_context", fail)
    with pytest.raises(GLUnavailableError) as e:
        create_context()
    msg = str(e.value)
    assert isinstance(e.value, RuntimeError) and "\n" not in msg
    assert "eglGetDisplay failed" in msg and "libegl1 libgl1-mesa-dri libgles2" in msg and "moderngl" in msg
    monkeypatch.setitem(__import__("sys").modules, "moderngl", None)
    with pytest.raises(GLUnavailableError, match="moderngl is not installed"):
        create_context()


def test_ssao_settings_export_and_verify(tmp_path, runner, gbuffers, record_property):
    """The settings object of the estimator (SSAOSettings) exports directly; its shader equals
    ssao(gbuffer, settings) on the real driver, and the baked kernel/tile are its tensors."""
    from ssao_torch.settings import SSAOSettings

    s = SSAOSettings(radius=0.3, bias=0.015, power=1.7, strength=0.8, samples=16, kernel_seed=3,
                     range_check="smooth", lookup="nearest")
    e = ex.as_export_settings(s, blur="box4x4")
    assert torch.equal(e.kernel, s.kernel_tensor(dtype=torch.float32))
    assert torch.equal(e.noise, s.noise_tensor(dtype=torch.float32))
    assert (e.radius, e.power, e.strength) == (np.float32(0.3), np.float32(1.7), np.float32(0.8))
    ex.export_shader(e, tmp_path / "exp")
    rep = ex.verify_export(tmp_path / "exp", gbuffers["cornell_box"], runner=runner)
    _check(rep, record_property, "ssao-settings")
    with pytest.raises(ValueError, match="settings.lookup"):
        ex.as_export_settings(s.replace(lookup="bilinear"))


# ------------------------------------------------------------------------------- learned kernel + weights (issue 12)
def _learned(samples=32, seed=0, zero_some=True):
    """A 'learned' kernel (anywhere in the upper unit ball) and non-negative weights (some zero)."""
    g = torch.Generator().manual_seed(100 + seed)
    d = torch.randn(samples, 3, generator=g, dtype=torch.float64)
    d[:, 2] = d[:, 2].abs() + 0.05
    k = d / d.norm(dim=1, keepdim=True) * (0.05 + 0.9 * torch.rand(samples, 1, generator=g, dtype=torch.float64))
    w = 0.2 + 2.0 * torch.rand(samples, generator=g, dtype=torch.float64)
    if zero_some:
        w[::7] = 0.0
    return k, w


@pytest.mark.parametrize("samples,blur,range_check", [(16, "none", "hard"), (32, "box4x4", "smooth"),
                                                      (32, "bilateral", "hard")])
def test_weighted_learned_shader_equals_ssao(tmp_path, runner, gbuffers, record_property, samples, blur, range_check):
    """A learned kernel and per-sample weights: the shader (weights[] array, occlusion / weightSum)
    equals ssao(gbuffer, SSAOSettings(kernel=..., weights=...)) on the real driver."""
    k, w = _learned(samples)
    s = ex.ExportSettings(radius=0.25, bias=0.012, power=2.2, strength=0.9, kernel=k, noise=noise_tile(1, dtype=torch.float64),
                          kernel_shape="hemisphere", range_check=range_check, blur=blur, kernel_seed=1, weights=w,
                          kernel_pattern="learned")
    files = ex.export_shader(s, tmp_path / "exp")
    src = files["ssao.frag"].read_text()
    assert "occlusion += weights[i] *" in src and "occlusion / weightSum" in src
    for name, gb in gbuffers.items():
        for depth_only in ((False, True) if blur == "none" else (False,)):
            rep = ex.verify_export(tmp_path / "exp", gb, runner=runner, depth_only=depth_only)
            _check(rep, record_property, f"weighted-{name}-S{samples}-{blur}-{range_check}-depth_only={depth_only}")
    # the weights matter: the same shader without them differs from the weighted torch model
    ref_w, _ = ex.torch_reference(s, gbuffers["cornell_box"])
    ref_u, _ = ex.torch_reference(ex.ExportSettings(**{**{f: getattr(s, f) for f in (
        "radius", "bias", "power", "strength", "kernel", "noise", "kernel_shape", "range_check", "blur")}}),
        gbuffers["cornell_box"])
    assert float((ref_w - ref_u).abs().max()) > 1.0 / samples


def test_weights_literals_are_the_tensors(tmp_path):
    k, w = _learned(16)
    s = ex.ExportSettings(radius=0.3, bias=0.01, power=1.5, kernel=k, noise=noise_tile(0, dtype=torch.float64), weights=w,
                          kernel_pattern="learned")
    files = ex.export_shader(s, tmp_path / "e")
    src = files["ssao.frag"].read_text()
    body = re.search(r"const float weights\[kernelSize\] = float\[kernelSize\]\((.*?)\n\);", src, re.S).group(1)
    lits = re.findall(_NUM, body)
    assert [_parse_both(l) for l in lits] == [(_bits(v), _bits(v)) for v in s.weights.numpy()]
    wsum = re.search(rf"const float weightSum = ({_NUM});", src).group(1)
    acc = np.float32(0)
    for v in s.weights.numpy():
        acc = np.float32(acc + v)
    assert _parse_both(wsum) == (_bits(acc),) * 2
    arr = _c_arrays(files["ssao_constants.h"].read_text())
    assert [_parse_both(l) for l in arr["ssao_weights"]] == [(_bits(v), _bits(v)) for v in s.weights.numpy()]
    assert _parse_both(arr["ssao_weight_sum"][0])[0] == _bits(acc)
    # learned kernel literals are the tensor's float32 values
    body = re.search(r"const vec3 samples\[kernelSize\] = vec3\[kernelSize\]\((.*?)\n\);", src, re.S).group(1)
    assert [_parse_both(l)[0] for l in re.findall(_NUM, body.replace("vec3", ""))] == \
        [_bits(v) for v in k.float().reshape(-1).numpy()]
    # settings.json keeps them; the unweighted shader has no weights at all
    s2, doc = ex.load_export(tmp_path / "e")
    assert torch.equal(s2.weights, s.weights) and torch.equal(s2.kernel, s.kernel) and s2.kernel_pattern == "learned"
    plain = ex.export_shader(_settings(samples=16), tmp_path / "p")["ssao.frag"].read_text()
    assert "weights" not in plain and "occlusion / float(kernelSize)" in plain


def _learned_params(samples=32, **fitted):
    k, w = _learned(samples, zero_some=False)
    p = _params()
    p["fitted"] = {**p["fitted"], "kernel": k.tolist(), "weights": w.tolist(),
                   "fitted_parameters": ["radius", "bias", "power", "kernel", "weights"], **fitted}
    return p, k, w


def test_settings_from_params_learned_kernel_and_weights(tmp_path, runner, gbuffers, record_property):
    p, k, w = _learned_params()
    s = ex.settings_from_params(p)
    assert torch.equal(s.kernel, k.float()) and torch.equal(s.weights, w.float())
    assert s.kernel_pattern == "learned" and s.samples == 32
    files = ex.export_run(_run_dir(tmp_path, p), tmp_path / "exp")
    assert "weights[kernelSize]" in files["ssao.frag"].read_text()
    rep = ex.verify_export(tmp_path / "exp", gbuffers["synthetic"], runner=runner)
    _check(rep, record_property, "learned-from-params")
    # a run with a deterministic pattern regenerates it (from config.ssao.kernel_pattern or ssao.kernel_pattern)
    from ssao_torch.kernel import pattern_kernel

    q = _params(config={"ssao": {"kernel_pattern": "fibonacci_cosine"}})
    assert torch.equal(ex.settings_from_params(q).kernel, pattern_kernel(32, "fibonacci_cosine"))
    q = _params()
    q["ssao"] = {**q["ssao"], "kernel_pattern": "hammersley"}
    e = ex.settings_from_params(q)
    assert torch.equal(e.kernel, pattern_kernel(32, "hammersley")) and e.kernel_pattern == "hammersley"
    assert e.weights is None


@pytest.mark.parametrize("key,value,match", [
    ("kernel", [[0.0, 0.0, 0.5]] * 31, r"params: fitted\.kernel: expected S = 32"),
    ("kernel", [[0.0, 0.5]] * 32, r"params: fitted\.kernel: expected shape \(S, 3\)"),
    ("kernel", [[0.0, 0.0, 0.5]] * 31 + [[0.8, 0.8, 0.2]], r"params: fitted\.kernel: expected offsets inside the unit ball"),
    ("kernel", [[0.0, 0.0, 0.5]] * 31 + [[0.2, 0.0, -0.3]], r"params: fitted\.kernel: expected a hemisphere kernel"),
    ("kernel", [[0.0, 0.0, "x"]] * 32, r"params: fitted\.kernel: expected an \(S, 3\) array"),
    ("weights", [1.0] * 31 + [-0.5], r"params: fitted\.weights: expected weights >= 0"),
    ("weights", [0.0] * 32, r"params: fitted\.weights: expected at least one weight > 0"),
    ("weights", [1.0] * 16, r"params: fitted\.weights: expected one weight per sample"),
    ("weights", [1.0] * 31 + [float("nan")], r"params: fitted\.weights: expected finite"),
])
def test_bad_learned_params_name_the_key(tmp_path, key, value, match):
    p, _, _ = _learned_params(**{key: value})
    with pytest.raises(ValueError, match=match):
        ex.settings_from_params(p)
    run = _run_dir(tmp_path, p)
    with pytest.raises(ValueError, match=match):
        ex.export_run(run, tmp_path / "exp")
    assert not (tmp_path / "exp").exists()


@pytest.mark.parametrize("weights,match", [
    (torch.ones(15), r"weights: expected shape \(16,\)"),
    (torch.tensor([-1.0] + [1.0] * 15), "weights: expected weights >= 0"),
    (torch.zeros(16), "weights: expected at least one weight > 0"),
    (torch.tensor([math.inf] + [1.0] * 15), "weights: expected finite"),
    (torch.full((16,), 3e38), "weights: their float32 sum overflows"),
])
def test_bad_export_weights(weights, match):
    with pytest.raises(ValueError, match=match):
        _settings(samples=16).__class__(**{**{f: getattr(_settings(samples=16), f) for f in (
            "radius", "bias", "power", "kernel", "noise")}, "weights": weights})


def test_ssao_settings_with_pattern_and_weights_export(tmp_path, runner, gbuffers, record_property):
    from ssao_torch.settings import SSAOSettings

    w = torch.linspace(0.25, 2.0, 16, dtype=torch.float64)
    s = SSAOSettings(radius=0.3, bias=0.015, power=1.7, samples=16, kernel_pattern="fibonacci_cosine", weights=w,
                     range_check="hard", lookup="nearest")
    e = ex.as_export_settings(s, blur="none")
    assert torch.equal(e.kernel, s.kernel_tensor(dtype=torch.float32)) and e.kernel_pattern == "fibonacci_cosine"
    assert torch.equal(e.weights, w.float())
    ex.export_shader(e, tmp_path / "exp")
    rep = ex.verify_export(tmp_path / "exp", gbuffers["cornell_box"], runner=runner)
    _check(rep, record_property, "ssao-settings-pattern-weights")
