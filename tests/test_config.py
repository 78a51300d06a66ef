"""Experiment configs: parsing, defaults, strict validation, the bundled configs."""
import pytest

from ssao_torch.fit.config import (CONFIG_DIR, ExperimentConfig, OPTIMIZERS, config_from_dict, load_config)
from ssao_torch.scenes import load_scene


def _minimal(**over):
    d = {"data": {"width": 32, "height": 24, "scenes": [{"scene": "cornell_box"}]}}
    d.update(over)
    return d


def test_defaults_and_roundtrip():
    cfg = config_from_dict(_minimal())
    assert isinstance(cfg, ExperimentConfig)
    assert cfg.fit.optimizer == "adam" and cfg.fit.loss == "l2"
    assert cfg.fit.params == ("radius", "bias", "power")
    assert cfg.ssao.eval_lookup == "nearest" and cfg.ssao.range_check == "hard"
    # to_dict -> config_from_dict is the identity
    again = config_from_dict(cfg.to_dict())
    assert again.to_dict() == cfg.to_dict()


def test_lr_default_depends_on_optimizer():
    assert config_from_dict(_minimal(fit={"optimizer": "lbfgs"})).fit.lr == 1.0
    assert config_from_dict(_minimal(fit={"optimizer": "adam"})).fit.lr == 0.1
    assert config_from_dict(_minimal(fit={"optimizer": "adam", "lr": 0.3})).fit.lr == 0.3


def test_params_canonical_order_and_replace():
    cfg = config_from_dict(_minimal(fit={"params": ["power", "radius", "strength"]}))
    assert cfg.fit.params == ("radius", "power", "strength")
    c2 = cfg.replace(fit={"optimizer": "levenberg_marquardt"})
    assert c2.fit.optimizer == "levenberg_marquardt" and c2.fit.params == cfg.fit.params


@pytest.mark.parametrize("section,bad,needle", [
    ("top", {"optimiser": 1}, "unknown key(s) ['optimiser']"),
    ("fit", {"optimizer": "adamw"}, "fit.optimizer"),
    ("fit", {"lr": -1.0}, "fit.lr"),
    ("fit", {"lr": True}, "fit.lr"),
    ("fit", {"steps": 0}, "fit.steps"),
    ("fit", {"loss": "huber"}, "fit.loss"),
    ("fit", {"params": ["radius", "gamma"]}, "fit.params[1]"),
    ("fit", {"params": []}, "fit.params"),
    ("fit", {"tau_start": 0.01, "tau_end": 0.1}, "fit.tau_end"),
    ("fit", {"tau_start": 0.1, "tau_end": 0.0}, "fit.tau_end"),
    ("fit", {"init": {"radius": 0.0}}, "fit.init.radius"),
    ("fit", {"init": {"sharpness": 1.0}}, "[fit.init]"),
    ("fit", {"optimizer": "levenberg_marquardt", "loss": "ssim"}, "fit.loss"),
    ("fit", {"tau_schedule": "cosine"}, "fit.tau_schedule"),
    ("fit", {"init_grid": 1}, "fit.init_grid"),
    ("fit", {"residual_dtype": "float16"}, "fit.residual_dtype"),
    ("fit", {"lm_damping": "marquardt"}, "fit.lm_damping"),
    ("fit", {"lm_damping": 1e-3}, "fit.lm_damping"),
    ("fit", {"residual_dtype": "float32", "rtol": 1e-8}, "fit.rtol"),
    ("ssao", {"samples": 0}, "ssao.samples"),
    ("ssao", {"blur": "gauss"}, "ssao.blur"),
    ("ssao", {"range_check": "soft"}, "ssao.range_check"),
    ("ssao", {"kernel_shape": "cube"}, "ssao.kernel_shape"),
    ("ssao", {"eval_lookup": "cubic"}, "ssao.eval_lookup"),
    ("ssao", {"radius": 1.0}, "[ssao]: unknown key(s) ['radius']"),
    ("reference", {"distance": 0.0}, "reference.distance"),
    ("reference", {"distance": float("nan")}, "reference.distance"),
    ("reference", {"spp": 1}, "reference.spp"),
    ("reference", {"max_distance": 1.0}, "[reference]: unknown key(s)"),
    ("data", {"width": 2}, "data.width"),
    ("data", {"height": 1.5}, "data.height"),
    ("data", {"scenes": []}, "data.scenes"),
    ("data", {"scenes": [{"scene": "sponza", "views": [0]}]}, "data.scenes[0]: unknown key(s) ['views']"),
    ("data", {"scenes": [{"train_views": [0]}]}, "data.scenes[0]: missing key 'scene'"),
    ("data", {"scenes": [{"scene": "sponza", "train_views": [0, 1], "test_views": [1]}]}, "overlap"),
    ("data", {"scenes": [{"scene": "sponza", "train_views": [0, 0]}]}, "distinct"),
    ("data", {"scenes": [{"scene": "sponza", "train_views": [-1]}]}, "train_views[0]"),
    ("data", {"scenes": [{"scene": "sponza"}], "test_scenes": ["sponza"]}, "listed twice"),
])
def test_bad_values_name_the_key(section, bad, needle):
    d = _minimal()
    if section == "top":
        d.update(bad)
    else:
        d.setdefault(section, {})
        d[section] = {**d[section], **bad}
    with pytest.raises(ValueError) as e:
        config_from_dict(d)
    assert needle in str(e.value)


def test_load_config_file_and_errors(tmp_path):
    p = tmp_path / "x.toml"
    p.write_text('[data]\nwidth = 32\nheight = 24\n[[data.scenes]]\nscene = "bunny"\n[fit]\nsteps = 3\n')
    cfg = load_config(p)
    assert cfg.name == "x" and cfg.fit.steps == 3 and cfg.source == str(p.resolve())
    bad = tmp_path / "bad.toml"
    bad.write_text("[fit\n")
    with pytest.raises(ValueError, match="invalid TOML"):
        load_config(bad)
    typo = tmp_path / "typo.toml"
    typo.write_text('[fit]\nstep = 3\n')
    with pytest.raises(ValueError, match=r"\[fit\]: unknown key\(s\) \['step'\]"):
        load_config(typo)
    with pytest.raises(FileNotFoundError, match="neither a file nor a bundled config"):
        load_config(tmp_path / "missing.toml")


def test_relative_scene_path_resolved_against_config(tmp_path):
    import shutil
    from ssao_torch.scenes import SCENE_DIR

    (tmp_path / "scenes").mkdir()
    for f in ("cornell_box.toml", "cornell_box_original.ply"):
        shutil.copy(SCENE_DIR / f, tmp_path / "scenes" / f)
    p = tmp_path / "e.toml"
    p.write_text('[[data.scenes]]\nscene = "scenes/cornell_box.toml"\n')
    cfg = load_config(p)
    assert cfg.data.scenes[0].scene == str((tmp_path / "scenes" / "cornell_box.toml").resolve())


BUNDLED = sorted(CONFIG_DIR.glob("*.toml"))


@pytest.mark.parametrize("path", BUNDLED, ids=[p.stem for p in BUNDLED])
def test_bundled_configs_are_valid(path):
    cfg = load_config(path)
    assert cfg.fit.optimizer in OPTIMIZERS
    for i, s in enumerate(cfg.data.scenes):
        scene = load_scene(s.scene)
        n = len(scene.cameras)
        assert n >= 4, "at least 4 cameras per scene"
        for v in (s.train_views or ()) + (s.test_views or ()):
            assert 0 <= v < n
    for s in cfg.data.test_scenes:
        load_scene(s)


def test_bundled_demo_by_name():
    cfg = load_config("demo")
    assert cfg.name == "demo" and cfg.data.scenes[0].scene == "sponza"
    assert cfg.data.width * cfg.data.height <= 160 * 120  # a few minutes on 2 cores


# ------------------------------------------------------------------------------ reliability (#9)
@pytest.mark.parametrize("name", ["../../evil", "/abs/evil", "a/b", "..", "", ".hidden", "a\nb", 3])
def test_name_must_be_a_file_name_stem(name):
    with pytest.raises((ValueError, TypeError), match="name"):
        config_from_dict(_minimal(name=name))
    assert config_from_dict(_minimal(name="sponza short-2")).name == "sponza short-2"


@pytest.mark.parametrize("section,bad,needle", [
    ("reference", {"distance": 1e300}, "config: reference.distance: expected <= 100"),
    ("reference", {"distance": float("inf")}, "config: reference.distance: expected a finite number"),
    ("reference", {"spp": 10 ** 12}, "config: reference.spp: expected an int >= 2 and < 1000000"),
    ("reference", {"seed": 2 ** 70}, "config: reference.seed: expected an int >= 0 and < "),
    ("data", {"width": 10 ** 9}, "config: data.width: expected an int >= 4 and < 32768"),
    ("ssao", {"samples": 10 ** 9}, "config: ssao.samples"),
    ("ssao", {"kernel_shape": ["hemisphere"]}, "config: ssao.kernel_shape: expected one of"),
    ("fit", {"steps": 10 ** 12}, "config: fit.steps"),
    ("fit", {"lr": 1e300}, "config: fit.lr: expected <= 1000"),
    ("fit", {"lr": 10 ** 400}, "config: fit.lr: expected a finite number"),
    ("fit", {"rtol": 2.0}, "config: fit.rtol: expected < 1"),
    ("fit", {"tau_start": 1e300, "tau_end": 0.1}, "config: fit.tau_start: expected <= 10"),
    ("fit", {"init": {"radius": 1e300}}, "config: fit.init.radius: expected <= 100000"),
    ("fit", {"init": {"power": 1e-300}}, "config: fit.init.power: expected >= 1e-05"),
])
def test_config_numbers_have_sensible_ranges(section, bad, needle):
    d = _minimal()
    d[section] = {**d.get(section, {}), **bad}
    with pytest.raises(ValueError) as e:
        config_from_dict(d)
    assert needle in str(e.value)
    # the boundary values themselves are fine
    assert config_from_dict(_minimal(reference={"distance": 100.0, "spp": 999_999})).reference.distance == 100.0
    assert config_from_dict(_minimal(fit={"init": {"bias": 0.0}})).fit.init == {"bias": 0.0}


@pytest.mark.parametrize("content", [b"\x89PNG\r\n\x1a\n\x00\xff", b'name = "caf\xe9"\n'])
def test_non_utf8_config_is_a_value_error_naming_the_file(tmp_path, content):
    p = tmp_path / "bin.toml"
    p.write_bytes(content)
    with pytest.raises(ValueError, match="not a UTF-8 text file") as e:
        load_config(p)
    assert str(p) in str(e.value)


def test_bundled_config_names_cannot_leave_the_configs_folder(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert load_config("demo").name == "demo"
    for name in ("../configs/demo", f"../{CONFIG_DIR.name}/demo", str(CONFIG_DIR / "demo")):
        with pytest.raises(FileNotFoundError, match="neither a file nor a bundled config"):
            load_config(name)
    with pytest.raises(FileNotFoundError, match="is a folder"):
        load_config(tmp_path)


# ----------------------------------------------------------------------------------------------
# kernel patterns and the learned kernel / weights (issue 12)

@pytest.mark.parametrize("pattern", ["random", "fibonacci", "fibonacci_cosine", "hammersley"])
def test_kernel_pattern_key(pattern):
    import torch

    from ssao_torch.kernel import make_kernel

    cfg = config_from_dict(_minimal(ssao={"kernel_pattern": pattern, "samples": 16}))
    assert cfg.ssao.kernel_pattern == pattern and cfg.ssao.settings.kernel_pattern == pattern
    assert cfg.to_dict()["ssao"]["kernel_pattern"] == pattern
    assert config_from_dict(cfg.to_dict()).to_dict() == cfg.to_dict()
    k = cfg.ssao.settings.kernel_tensor(dtype=torch.float64)
    assert torch.equal(k, make_kernel(16, 0, "hemisphere", pattern=pattern, dtype=torch.float64))


def test_kernel_pattern_default_and_bad_value():
    assert config_from_dict(_minimal()).ssao.kernel_pattern == "random"
    with pytest.raises(ValueError, match=r"ssao\.kernel_pattern"):
        config_from_dict(_minimal(ssao={"kernel_pattern": "sobol"}))


def test_tensor_params_accepted_in_canonical_order():
    cfg = config_from_dict(_minimal(fit={"params": ["weights", "power", "kernel", "radius"]}))
    assert cfg.fit.params == ("radius", "power", "kernel", "weights")
    cfg = config_from_dict(_minimal(fit={"optimizer": "lbfgs", "params": ["kernel"]}))
    assert cfg.fit.params == ("kernel",)


@pytest.mark.parametrize("opt", ["levenberg_marquardt", "gauss_newton", "bfgs"])
@pytest.mark.parametrize("tensor", ["kernel", "weights"])
def test_tensor_params_refused_with_the_solvers(opt, tensor):
    with pytest.raises(ValueError, match=r"^config: fit\.params: .*" + tensor):
        config_from_dict(_minimal(fit={"optimizer": opt, "params": ["radius", tensor]}))
    # and the scalars alone are fine with the same solver
    config_from_dict(_minimal(fit={"optimizer": opt, "params": ["radius"]}))


def test_tensor_params_refuse_init_grid_and_init():
    with pytest.raises(ValueError, match=r"fit\.init_grid"):
        config_from_dict(_minimal(fit={"params": ["radius", "kernel"], "init_grid": True}))
    with pytest.raises(ValueError, match=r"\[fit\.init\]: unknown key\(s\) \['kernel'\]"):
        config_from_dict(_minimal(fit={"params": ["kernel"], "init": {"kernel": 1.0}}))


# ---------------------------------------------------------------------------- GTAO ([ssao] method)
def _gtao_cfg(**fit):
    return config_from_dict({"data": {"width": 16, "height": 12, "scenes": [{"scene": "cornell_box"}]},
                             "reference": {"distance": 0.1, "spp": 8},
                             "ssao": {"method": "gtao"}, "gtao": {"quality": "medium", "noise": "tile4"},
                             "fit": fit})


def test_gtao_method_table_and_params():
    from ssao_torch.gtao import PARAM_NAMES

    cfg = _gtao_cfg()
    assert cfg.ssao.method == "gtao" and cfg.gtao.settings.slice_count == 2 and cfg.gtao.noise == "tile4"
    assert cfg.fit.params == PARAM_NAMES                       # default: all six, canonical order
    cfg2 = _gtao_cfg(params=["final_value_power", "radius"], init={"falloff_range": 0.3, "radius": 2.0})
    assert cfg2.fit.params == ("radius", "final_value_power") and cfg2.fit.init["falloff_range"] == 0.3
    back = config_from_dict(cfg2.to_dict())
    assert back.to_dict() == cfg2.to_dict() and back.gtao.quality == "medium"
    assert cfg2.replace(fit={"steps": 3}).ssao.method == "gtao"
    plain = config_from_dict({})
    assert plain.ssao.method == "ssao" and "gtao" not in plain.to_dict()
    assert config_from_dict(plain.to_dict()).to_dict() == plain.to_dict()


@pytest.mark.parametrize("d,needle", [
    ({"ssao": {"method": "hbao"}}, "ssao.method"),
    ({"gtao": {"quality": "high"}}, r"\[gtao\]: the table is read with \[ssao\] method = 'gtao' only"),
    ({"ssao": {"method": "gtao"}, "gtao": {"quality": "extreme"}}, "config: gtao.quality"),
    ({"ssao": {"method": "gtao"}, "gtao": {"radius": 1.0}}, r"\[gtao\]: unknown key"),
    ({"ssao": {"method": "gtao"}, "fit": {"params": ["bias"]}}, "fit.params\\[0\\]: 'bias' is a classic SSAO setting"),
    ({"ssao": {"method": "gtao"}, "fit": {"params": ["kernel"]}}, "fit.params\\[0\\]"),
    ({"ssao": {"method": "gtao"}, "fit": {"init": {"bias": 0.1}}}, r"\[fit.init\]: unknown key"),
    ({"ssao": {"method": "gtao"}, "fit": {"init": {"falloff_range": 1.5}}}, "fit.init.falloff_range"),
    ({"fit": {"params": ["falloff_range"]}}, "fit.params\\[0\\]"),
    ({"data": {"guard_band": -1}}, "data.guard_band"),
    ({"data": {"guard_band": 5.0}}, "data.guard_band"),
    ({"data": {"guard_band": "wide"}}, "data.guard_band"),
])
def test_gtao_bad_values_name_the_key(d, needle):
    with pytest.raises(ValueError, match=needle):
        config_from_dict(d)


def test_guard_band_key():
    assert config_from_dict({"data": {"guard_band": 0.25}}).data.guard_band == 0.25
    assert config_from_dict({"data": {"guard_band": 16}}).data.guard_band == 16
    assert config_from_dict({}).data.guard_band == 0


def test_gtao_model_renders_and_fits_downhill():
    """``model.render`` dispatches to gtao(); the GTAO parameter space's gradients lower the loss."""
    import torch

    from ssao_torch.fit.dataset import build_views, plan_views
    from ssao_torch.fit.gtao_params import GTAOParamSpace, space_from_config
    from ssao_torch.fit.model import fixed_settings, objective, render
    from ssao_torch.gtao import GTAOSettings, gtao

    cfg = _gtao_cfg(params=["radius", "radius_multiplier", "falloff_range", "final_value_power"], loss="l1")
    cfg = cfg.replace(reference={"cache_dir": ""}, ssao={"blur": "none"})
    plan = plan_views(cfg)
    views, _ = build_views(plan.train[:2], cfg, scenes=plan.scenes)
    space = space_from_config(cfg)
    assert isinstance(space, GTAOParamSpace) and isinstance(fixed_settings(cfg), GTAOSettings)
    th = space.theta0(torch.float32)
    ao = render(space.values(th), views, cfg, tau=0.0, lookup="nearest")
    d = views.distance
    direct = gtao(views.gbuffer, cfg.gtao.settings.replace(radius=d * 1.0))
    assert torch.equal(ao, direct)
    th = th.clone().requires_grad_(True)
    opt = torch.optim.Adam([th], lr=0.1)
    losses = []
    for _ in range(8):
        loss = objective(th, space, views, cfg, tau=0.01, lookup="bilinear")
        opt.zero_grad()
        loss.backward()
        assert bool(torch.isfinite(th.grad).all()) and bool((th.grad != 0).any())
        opt.step()
        losses.append(float(loss.detach()))
    assert min(losses[1:]) < losses[0]


def test_render_with_a_guard_band_crops_the_wide_estimate():
    """Views carrying a guard-band G-buffer (what the dataset builds for ``data.guard_band``) are
    rendered on the wide buffer and cropped before the blur, for both estimators."""
    from types import SimpleNamespace

    import torch

    import ssao_torch as st
    from ssao_torch.fit.gtao_params import space_from_config
    from ssao_torch.fit.model import render
    from ssao_torch.gtao import gtao
    from ssao_torch.guard import crop, crop_gbuffer, rasterize_guarded

    sc = st.load_scene("cornell_box")
    cam = sc.camera(16, 12, views=[0])
    wide, band = rasterize_guarded(sc.mesh, cam, 4)
    inner = crop_gbuffer(wide, band, cam)
    d = torch.tensor([0.1 * float(sc.scale)])
    views = SimpleNamespace(gbuffer=inner, distance=d, guard_gbuffer=wide, guard_band=band)
    for method in ("gtao", "ssao"):
        cfg = config_from_dict({"ssao": {"method": method, "blur": "none"}})
        space = space_from_config(cfg)
        ao = render(space.values(space.theta0(torch.float32)), views, cfg, tau=0.0, lookup="nearest")
        plain = render(space.values(space.theta0(torch.float32)), SimpleNamespace(gbuffer=inner, distance=d), cfg,
                       tau=0.0, lookup="nearest")
        on_wide = render(space.values(space.theta0(torch.float32)), SimpleNamespace(gbuffer=wide, distance=d), cfg,
                         tau=0.0, lookup="nearest")
        assert ao.shape == (1, 1, 12, 16) and torch.equal(ao, crop(on_wide, band))
        if method == "gtao":
            assert not torch.equal(ao, plain)      # GTAO's samples reach the band
            # the start values pass through exp/log in float32 (1.457 → 1.4569999...): close, not bitwise
            torch.testing.assert_close(ao, crop(gtao(wide, cfg.gtao.settings.replace(radius=d)), band), rtol=0,
                                       atol=1e-4)
