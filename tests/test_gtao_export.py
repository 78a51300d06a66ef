"""The GTAO export ships the fitted model's blur too: ``gtao.frag`` then ``gtao_blur.frag`` on the real
OpenGL driver (Mesa llvmpipe through EGL; no mock) against ``gtao()`` blurred as the fitter blurs it
(:func:`ssao_torch.fit.model.apply_blur`), for every blur; a wrong blur shader fails the check; bad
blur names are refused naming ``blur``; a GTAO run fitted with a blur exports and verifies through
the CLI. Small G-buffers (Sponza 48×36)."""
from __future__ import annotations

import json

import pytest
import torch

import ssao_torch as st
from ssao_torch.gtao import GTAOSettings

BLURS = ["box4x4", "4tap", "bilateral"]


@pytest.mark.parametrize("blur", BLURS)
def test_blurred_gtao_export_equals_the_fitted_model_on_the_real_driver(tmp_path, gl_runner, gl_gbuffers, blur):
    from ssao_torch.export import _load_gtao_export, _verify_gtao
    from ssao_torch.fit.config import config_from_dict
    from ssao_torch.blur import apply_named_blur
    from ssao_torch.fit.model import apply_blur
    from ssao_torch.gtao_glsl import export_gtao_shader, verify_gtao_glsl

    gb, d = gl_gbuffers
    s = GTAOSettings.scaled(d, quality="medium")
    paths = export_gtao_shader(s, tmp_path / "ship", blur=blur)
    assert set(paths) == {"shader", "settings", "blur"} and paths["blur"].name == "gtao_blur.frag"
    meta = json.loads(paths["settings"].read_text())
    assert meta["blur"] == blur
    # the torch side of the check is the fitter's own blur: one dispatch (ssao_torch.blur)
    cfg = config_from_dict({"ssao": {"method": "gtao", "blur": blur}})
    assert torch.equal(apply_blur(st.gtao(gb, s), cfg.ssao.blur, gb), apply_named_blur(st.gtao(gb, s), blur, gb))
    checks, ok = verify_gtao_glsl(gb, s, runner=gl_runner, blur=blur, blur_source=paths["blur"].read_text())
    assert ok, checks
    for c in checks:
        assert c.covered > 100 and c.within >= 0.999 and c.background_ok
        assert c.pass_within is not None and c.pass_within >= 0.999
    # the export folder round-trips to the same check (what `ssao-torch verify` runs)
    g = _load_gtao_export(tmp_path / "ship")
    assert g[3] == blur and g[4] == paths["blur"].read_text()
    rep = _verify_gtao(tmp_path / "ship", g, gb, threshold=0.999, runner=gl_runner, depth_only=False,
                       names=["a", "b"])
    assert rep.passed and "before the blur" in rep.lines()[0]


def test_a_wrong_blur_shader_fails_the_check(gl_runner, gl_gbuffers):
    from ssao_torch.gtao_glsl import gtao_blur_shader, verify_gtao_glsl

    gb, d = gl_gbuffers
    s = GTAOSettings.scaled(d, quality="low")
    src = gtao_blur_shader("box4x4")
    wrong = src.replace("result = result / (4.0 * 4.0);", "result = result / 15.0;")
    assert wrong != src
    checks, ok = verify_gtao_glsl(gb, s, runner=gl_runner, blur="box4x4", blur_source=wrong)
    assert not ok and max(c.max_abs for c in checks) > 1e-2
    # the GTAO pass itself was right: only the blur is blamed
    assert all(c.pass_within >= 0.999 for c in checks)


def test_blur_none_writes_no_second_pass_and_old_exports_load(tmp_path):
    from ssao_torch.export import _load_gtao_export
    from ssao_torch.gtao_glsl import export_gtao_shader

    s = GTAOSettings.scaled(0.5)
    paths = export_gtao_shader(s, tmp_path / "a")
    assert set(paths) == {"shader", "settings"} and not (tmp_path / "a" / "gtao_blur.frag").exists()
    meta = json.loads(paths["settings"].read_text())
    del meta["blur"]  # an export written before the blur pass existed
    paths["settings"].write_text(json.dumps(meta))
    assert _load_gtao_export(tmp_path / "a")[3:] == ("none", None)


def test_bad_blur_is_refused_naming_it(tmp_path):
    from ssao_torch.export import _load_gtao_export
    from ssao_torch.gtao_glsl import export_gtao_shader, gtao_blur_shader

    s = GTAOSettings.scaled(0.5)
    for bad in ("gauss", 3, None):
        with pytest.raises(ValueError, match="blur: expected one of"):
            export_gtao_shader(s, tmp_path / "x", blur=bad)
        with pytest.raises(ValueError, match="blur: expected one of"):
            gtao_blur_shader(bad)
    assert not (tmp_path / "x").exists()  # nothing written for a refused call
    paths = export_gtao_shader(s, tmp_path / "y", blur="box4x4")
    paths["blur"].unlink()
    with pytest.raises(ValueError, match="gtao_blur.frag.*missing"):
        _load_gtao_export(tmp_path / "y")
    meta = json.loads(paths["settings"].read_text())
    meta["blur"] = "median"
    paths["settings"].write_text(json.dumps(meta))
    with pytest.raises(ValueError, match="blur: expected one of"):
        _load_gtao_export(tmp_path / "y")
    with pytest.raises(ValueError, match="blur_source: given with blur 'none'"):
        from ssao_torch.gtao_glsl import verify_gtao_glsl

        verify_gtao_glsl(None, s, blur="none", blur_source="void main() {}")


def test_apply_named_blur_refuses_a_missing_guide():
    from ssao_torch.blur import apply_named_blur

    ao = torch.ones(1, 1, 4, 5)
    with pytest.raises(TypeError, match="gbuffer: expected a GBuffer"):
        apply_named_blur(ao, "bilateral", None)
    with pytest.raises(ValueError, match="blur: expected one of"):
        apply_named_blur(ao, "median", None)
    assert apply_named_blur(ao, "none", None) is ao


def test_reexport_replaces_the_whole_folder(tmp_path):
    """A GTAO export folder is replaced as a whole with overwrite (no stale blur pass left), is
    refused without it, a user's folder is never overwritten, and a mixed folder is refused on load."""
    from ssao_torch.export import _is_export, _load_gtao_export
    from ssao_torch.gtao_glsl import export_gtao_shader

    s = GTAOSettings.scaled(0.5)
    ex = tmp_path / "ex"
    export_gtao_shader(s, ex, blur="box4x4")
    assert _is_export(ex) and (ex / "gtao_blur.frag").is_file()
    with pytest.raises(ValueError, match="out_dir: .*not empty"):
        export_gtao_shader(s, ex, blur="none")
    export_gtao_shader(s, ex, blur="none", overwrite=True)
    assert sorted(p.name for p in ex.iterdir()) == ["gtao.frag", "settings.json"]
    assert not list(tmp_path.glob(".ex.*"))  # no temporary folder left beside it
    (ex / "gtao_blur.frag").write_text("// a stray file\n")
    with pytest.raises(ValueError, match="mixed folder"):
        _load_gtao_export(ex)
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "notes.txt").write_text("keep me")
    with pytest.raises(ValueError, match="not an ssao_torch export folder"):
        export_gtao_shader(s, mine, overwrite=True)
    assert (mine / "notes.txt").read_text() == "keep me"
    # an export written before GTAO exports carried "format" is still one
    old = tmp_path / "old"
    export_gtao_shader(s, old)
    meta = json.loads((old / "settings.json").read_text())
    del meta["format"], meta["format_version"]
    (old / "settings.json").write_text(json.dumps(meta))
    export_gtao_shader(s.replace(quality="low"), old, overwrite=True)
    assert json.loads((old / "settings.json").read_text())["settings"]["slice_count"] == 1


def test_gtao_run_with_a_blur_exports_and_verifies_through_the_cli(tmp_path, capsys):
    from ssao_torch.cli import main

    cfg = tmp_path / "g.toml"
    cfg.write_text(
        'name = "gtao_blur"\nseed = 0\n[data]\nwidth = 32\nheight = 24\n[[data.scenes]]\nscene = "cornell_box"\n'
        'train_views = [0]\ntest_views = [3]\n'
        f'[reference]\ndistance = 0.1\nspp = 16\nseed = 0\ncache_dir = "{tmp_path / "cache"}"\n'
        '[ssao]\nmethod = "gtao"\nblur = "box4x4"\n[gtao]\nquality = "low"\n'
        '[fit]\noptimizer = "adam"\nsteps = 2\nloss = "l1"\nparams = ["radius"]\nlookup = "nearest"\n'
        'checkpoint_every = 100\n')
    run, exp = tmp_path / "run", tmp_path / "exp"
    assert main(["fit", "--config", str(cfg), "--out", str(run)]) == 0
    assert main(["export", str(run), "--out", str(exp)]) == 0
    assert main(["export", str(run), "--out", str(exp), "--overwrite"]) == 0  # a re-export replaces it
    assert (exp / "gtao_blur.frag").is_file()
    assert json.loads((exp / "settings.json").read_text())["blur"] == "box4x4"
    capsys.readouterr()
    rc = main(["verify", str(exp), "--scene", "cornell_box", "--views", "0", "3", "--width", "32", "--height", "24"])
    out = capsys.readouterr().out
    assert rc == 0 and "PASSED" in out and "before the blur" in out, out
