import json
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from PIL import Image

import ssao_torch
from ssao_torch import cli
from ssao_torch.cli import main
from ssao_torch.scenes import SCENE_DIR

SMALL = ["--scene", "cornell_box", "--width", "32", "--height", "24", "--views", "2"]


def test_gbuffer_ssao_reference_shade_write_their_files(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # the config's reference cache is relative to the working directory
    assert main(["gbuffer", *SMALL, "--out", "gb"]) == 0
    depth = np.asarray(Image.open(tmp_path / "gb" / "cornell_box_view2_depth.png"))
    assert depth.shape == (24, 32, 3) and depth.max() > depth.min()
    assert main(["ssao", *SMALL, "--preset", "long", "--out", "ao"]) == 0
    ao = np.asarray(Image.open(tmp_path / "ao" / "cornell_box_view2_ssao_long.png"))
    assert ao.shape == (24, 32) and ao.min() < 255  # the box's corners are occluded
    assert main(["reference", *SMALL, "--spp", "16", "--out", "ref"]) == 0
    assert (tmp_path / "ref" / "cornell_box_reference_view2.png").is_file()  # named by camera index
    npz = np.load(tmp_path / "ref" / "cornell_box_reference.npz")
    assert {"ao", "stderr"} <= set(npz.files)
    meta = json.loads((tmp_path / "ref" / "cornell_box_reference.json").read_text())
    assert meta["spp"] == 16
    assert main(["shade", *SMALL, "--lights", "8", "--out", "sh"]) == 0
    assert (tmp_path / "sh" / "cornell_box_view2_shaded.png").is_file()


def test_bad_input_is_an_error_exit_not_a_traceback(tmp_path, capsys):
    assert main(["gbuffer", "--scene", "no_such_scene", "--out", str(tmp_path)]) == 2
    assert main(["gbuffer", "--config", "no_such_config", "--out", str(tmp_path)]) == 2


def test_figures_subcommand_renders_every_figure(tmp_path):
    assert main(["figures", "--out", str(tmp_path), "--width", "64", "--height", "48"]) == 0
    names = {p.name for p in tmp_path.iterdir()}
    for stem in ("fig1_short_range", "fig2_medium_range", "fig3_long_range", "fig4_range_check_v1",
                 "fig5_range_check_v2", "fig6_shaded_128_lights", "kernel_hemisphere_vs_sphere", "blurs", "temporal"):
        assert f"{stem}.png" in names
    stats = json.loads((tmp_path / "figures.json").read_text())
    # the report's remark: sphere sampling leaves flat walls far more occluded than the hemisphere
    assert stats["mean_ao_flat_sphere_bias0"] < stats["mean_ao_flat_hemisphere_bias0"]


# ------------------------------------------------------------------------------ reliability (#9)
TINY = ["--width", "16", "--height", "12"]
CAMERA = "[[cameras]]\neye = [0.0, 1.0, 3.9]\ntarget = [0.0, 1.0, 0.0]\nup = [0.0, 1.0, 0.0]\nfov_y = 39.3\n"


def _scene_file(folder, name) -> str:
    """A two-view scene TOML on the bundled Cornell box mesh, with ``name`` as given."""
    p = folder / "scene.toml"
    p.write_text(f"name = {json.dumps(name)}\nmesh = {json.dumps(str(SCENE_DIR / 'cornell_box_original.ply'))}\n"
                 f'kind = "interior"\nscale = 1.99\nnear = 0.01\nfar = 20.0\n{CAMERA}{CAMERA}')
    return str(p)


def _config_file(folder, scene, name="tiny", extra="") -> str:
    """The fastest experiment config: 16×12, 2 spp, S = 4, one Adam step, no cache."""
    p = folder / "tiny.toml"
    p.write_text(f"name = {json.dumps(name)}\n[data]\nwidth = 16\nheight = 12\n[[data.scenes]]\n"
                 f"scene = {json.dumps(scene)}\n[reference]\nspp = 2\ncache_dir = \"\"\n{extra}"
                 "[ssao]\nsamples = 4\n[fit]\noptimizer = \"adam\"\nsteps = 1\ncheckpoint_every = 1\n")
    return str(p)


def _files(root):
    return {p for p in root.rglob("*") if p.is_file()}


def _error_line(err: str) -> str:
    """The one error line: stderr holds nothing else (no traceback, no second line)."""
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1, err
    assert lines[0].startswith("ssao-torch: error: "), err
    assert "Traceback" not in err
    return lines[0]


@pytest.fixture
def sandbox(tmp_path, monkeypatch):
    """``tmp_path/in`` (inputs), ``tmp_path/a/b/out`` (--out: ``../../x`` stays inside tmp_path), cwd
    ``tmp_path/cwd``; hostile absolute names point into ``tmp_path/abs``."""
    for d in ("in", "a/b", "cwd"):
        (tmp_path / d).mkdir(parents=True)
    monkeypatch.chdir(tmp_path / "cwd")
    return SimpleNamespace(root=tmp_path, inp=tmp_path / "in", out=tmp_path / "a" / "b" / "out")


HOSTILE = ["../../evil", "ABS", "a/b", "..", ""]
COMMANDS = {  # subcommand -> argv builder (scene file, config file, out)
    "gbuffer": lambda s, c, o: ["gbuffer", "--scene", s, *TINY, "--out", o],
    "ssao": lambda s, c, o: ["ssao", "--scene", s, *TINY, "--preset", "short", "--out", o],
    "reference": lambda s, c, o: ["reference", "--scene", s, *TINY, "--spp", "2", "--out", o],
    "shade": lambda s, c, o: ["shade", "--scene", s, *TINY, "--lights", "1", "--out", o],
    "figures": lambda s, c, o: ["figures", "--scene", s, *TINY, "--out", o],
    "fit": lambda s, c, o: ["fit", "--config", c, "--out", o],
    "demo": lambda s, c, o: ["demo", "--config", c, "--out", o],
}


@pytest.mark.parametrize("name", HOSTILE, ids=["dotdot", "absolute", "slash", "parent", "empty"])
@pytest.mark.parametrize("command", list(COMMANDS))
def test_hostile_scene_names_never_write_outside_out(sandbox, capsys, command, name):
    """A scene file's ``name`` goes into output file names: every subcommand refuses a name that
    is not a file-name stem (exit 2, one line naming the key) and writes nothing outside --out."""
    if name == "ABS":
        name = str(sandbox.root / "abs" / "evil")
    scene = _scene_file(sandbox.inp, name)
    config = _config_file(sandbox.inp, scene)
    before = _files(sandbox.root)
    assert main(COMMANDS[command](scene, config, str(sandbox.out))) == 2
    line = _error_line(capsys.readouterr().err)
    assert "name: expected a file-name stem" in line and repr(name) in line and "scene.toml" in line
    outside = [p for p in _files(sandbox.root) - before if sandbox.out not in p.parents]
    assert outside == []


@pytest.mark.parametrize("name", HOSTILE, ids=["dotdot", "absolute", "slash", "parent", "empty"])
@pytest.mark.parametrize("command", ["fit", "demo"])
def test_hostile_config_names_are_refused(sandbox, capsys, command, name):
    if name == "ABS":
        name = str(sandbox.root / "abs" / "evil")
    config = _config_file(sandbox.inp, "cornell_box", name=name)
    before = _files(sandbox.root)
    assert main(COMMANDS[command](None, config, str(sandbox.out))) == 2
    line = _error_line(capsys.readouterr().err)
    assert "config: name: expected a file-name stem" in line and repr(name) in line
    assert _files(sandbox.root) == before  # refused before anything is written


@pytest.mark.parametrize("command", ["gbuffer", "figures"])
@pytest.mark.parametrize("scene", ["../../evil", "../scenes/bunny", "/abs/evil", ""])
def test_hostile_scene_arguments_are_refused(sandbox, capsys, command, scene):
    """``--scene`` is a bundled *name* or a scene file: a path-like name never reaches outside the
    bundled scenes folder."""
    argv = [command, "--scene", scene, *TINY, "--out", str(sandbox.out)]
    assert main(argv) == 2
    line = _error_line(capsys.readouterr().err)
    assert "scene" in line and repr(scene) in line
    assert not sandbox.out.exists()


@pytest.mark.parametrize("argv,needle", [
    (["gbuffer", "--width", "0"], "argument --width: expected an integer >= 1, got '0'"),
    (["gbuffer", "--height", "0"], "argument --height: expected an integer >= 1, got '0'"),
    (["ssao", "--width", "-4"], "argument --width: expected an integer >= 1, got '-4'"),
    (["gbuffer", "--width", "wide"], "argument --width: expected an integer >= 1, got 'wide'"),
    (["gbuffer", "--views", "-1"], "argument --views: expected an integer >= 0, got '-1'"),
    (["reference", "--spp", "0"], "argument --spp: expected an integer >= 1, got '0'"),
    (["shade", "--lights", "0"], "argument --lights: expected an integer >= 1, got '0'"),
    (["shade", "--seed", "-1"], "argument --seed: expected an integer >= 0, got '-1'"),
    (["figures", "--width", "0"], "argument --width: expected an integer >= 1, got '0'"),
    (["figures", "--height", "0"], "argument --height: expected an integer >= 1, got '0'"),
])
def test_zero_and_negative_sizes_are_refused_not_ignored(sandbox, capsys, argv, needle):
    scene = [] if argv[0] == "figures" else ["--scene", "cornell_box"]
    assert main([*argv, *scene, "--out", str(sandbox.out)]) == 2
    err = capsys.readouterr().err
    assert needle in err and "Traceback" not in err
    assert not sandbox.out.exists()


def test_width_below_the_config_minimum_names_the_option(sandbox, capsys):
    assert main(["gbuffer", "--scene", "cornell_box", "--width", "2", "--out", str(sandbox.out)]) == 2
    assert "--width/--height: config: data.width" in _error_line(capsys.readouterr().err)


@pytest.mark.parametrize("content,needle", [
    (b"\x89PNG\r\n\x1a\n\x00\x00\x00\rIHDR\xff\xfe", "not a UTF-8 text file"),  # a binary file
    (b'name = "caf\xe9"\n', "not a UTF-8 text file"),                             # Latin-1, not UTF-8
    (b"[fit\nsteps = 3\n", "invalid TOML"),
    (b"\x00\x01\x02", "invalid TOML"),
])
def test_unreadable_config_files_are_one_line_errors_naming_the_file(sandbox, capsys, content, needle):
    cfg = sandbox.inp / "bad.toml"
    cfg.write_bytes(content)
    assert main(["gbuffer", "--config", str(cfg), "--scene", "cornell_box", *TINY, "--out", str(sandbox.out)]) == 2
    line = _error_line(capsys.readouterr().err)
    assert needle in line and str(cfg) in line
    assert not sandbox.out.exists()


@pytest.mark.parametrize("content,needle", [
    ("[reference]\ndistance = 1e300\n", "config: reference.distance: expected <= 100, got 1e+300"),
    ("[reference]\ndistance = inf\n", "config: reference.distance: expected a finite number"),
    ("[reference]\nspp = 100000000000\n", "config: reference.spp: expected an int >= 2 and < 1000000"),
    ("[data]\nwidth = 1000000\n", "config: data.width: expected an int >= 4 and < 32768"),
    ("seed = 99999999999999999999\n", "config: seed: expected an int >= 0"),
    ("[fit]\nlr = 1e300\n", "config: fit.lr: expected <= 1000"),
    ("[fit.init]\nradius = 1e300\n", "config: fit.init.radius: expected <= 100000"),
])
def test_out_of_range_config_numbers_are_one_line_errors(sandbox, capsys, content, needle):
    cfg = sandbox.inp / "big.toml"
    cfg.write_text(content)
    assert main(["gbuffer", "--config", str(cfg), "--scene", "cornell_box", *TINY, "--out", str(sandbox.out)]) == 2
    assert needle in _error_line(capsys.readouterr().err)
    assert not sandbox.out.exists()


def test_config_folder_is_an_error(sandbox, capsys):
    assert main(["gbuffer", "--config", str(sandbox.inp), "--out", str(sandbox.out)]) == 2
    assert "is a folder" in _error_line(capsys.readouterr().err)


@pytest.mark.parametrize("command", ["gbuffer", "figures", "fit", "demo"])
def test_out_naming_an_existing_file_is_an_error(sandbox, capsys, command):
    f = sandbox.inp / "taken.png"
    f.write_bytes(b"keep")
    extra = {"gbuffer": ["--scene", "cornell_box", *TINY], "figures": TINY, "fit": [], "demo": []}[command]
    for out in (f, f / "sub"):
        assert main([command, *extra, "--out", str(out)]) == 2
        line = _error_line(capsys.readouterr().err)
        assert "--out" in line and str(f) in line and "not a folder" in line
    assert f.read_bytes() == b"keep"


def test_permission_error_on_out_is_one_line(sandbox, capsys, monkeypatch):
    import ssao_torch.images

    def denied(img, path):
        raise PermissionError(13, "Permission denied", str(path))

    monkeypatch.setattr(ssao_torch.images, "save_png", denied)
    assert main(["gbuffer", "--scene", "cornell_box", *TINY, "--views", "0", "--out", str(sandbox.out)]) == 2
    line = _error_line(capsys.readouterr().err)
    assert "Permission denied" in line and str(sandbox.out / "cornell_box_view0_depth.png") in line


def _fake_run_fit(monkeypatch, *, status="completed", raises=None):
    import ssao_torch.fit

    calls = []

    def fake(config, out_dir, *, resume=False, overwrite=False, **kw):
        calls.append({"config": config, "out_dir": out_dir, "resume": resume, "overwrite": overwrite})
        if raises is not None:
            raise raises
        return SimpleNamespace(status=status, report_path=Path(out_dir) / "report.md")

    monkeypatch.setattr(ssao_torch.fit, "run_fit", fake)
    return calls


def test_library_value_errors_are_one_line(sandbox, capsys, monkeypatch):
    class RunFolderError(ValueError):
        pass

    _fake_run_fit(monkeypatch, raises=RunFolderError(f"run folder {sandbox.out} is not empty: "
                                                      "pass --resume or --overwrite"))
    assert main(["fit", "--config", "demo", "--out", str(sandbox.out)]) == 2
    assert "is not empty" in _error_line(capsys.readouterr().err)


def test_bugs_keep_their_traceback(sandbox, monkeypatch):
    _fake_run_fit(monkeypatch, raises=KeyError("a bug"))
    with pytest.raises(KeyError):
        main(["fit", "--config", "demo", "--out", str(sandbox.out)])


@pytest.mark.parametrize("flags,resume,overwrite", [([], False, False), (["--resume"], True, False),
                                                    (["--overwrite"], False, True)])
def test_fit_passes_resume_and_overwrite(sandbox, capsys, monkeypatch, flags, resume, overwrite):
    calls = _fake_run_fit(monkeypatch)
    assert main(["fit", "--config", "demo", "--out", str(sandbox.out), *flags]) == 0
    assert [(c["resume"], c["overwrite"]) for c in calls] == [(resume, overwrite)]
    assert f"fit finished: {sandbox.out / 'report.md'}" in capsys.readouterr().out


def test_fit_resume_and_overwrite_exclude_each_other(sandbox, capsys, monkeypatch):
    calls = _fake_run_fit(monkeypatch)
    assert main(["fit", "--config", "demo", "--out", str(sandbox.out), "--resume", "--overwrite"]) == 2
    assert "not allowed with argument" in capsys.readouterr().err and calls == []


def test_fit_into_a_non_empty_folder_needs_resume_or_overwrite(sandbox, capsys):
    """The real run_fit: a previous run is never silently mixed with a new one."""
    sandbox.out.mkdir(parents=True)
    (sandbox.out / "params.json").write_text("{}")
    config = _config_file(sandbox.inp, "cornell_box")
    assert main(["fit", "--config", config, "--out", str(sandbox.out)]) == 2
    line = _error_line(capsys.readouterr().err)
    assert str(sandbox.out) in line and "--resume" in line and "--overwrite" in line
    assert (sandbox.out / "params.json").read_text() == "{}"
    assert main(["fit", "--config", config, "--out", str(sandbox.out), "--overwrite"]) == 0
    assert f"fit finished: {sandbox.out / 'report.md'}" in capsys.readouterr().out
    assert json.loads((sandbox.out / "params.json").read_text())["status"] == "completed"


@pytest.mark.parametrize("how", ["status", "keyboard_interrupt"])
def test_interrupted_fit_prints_the_resume_command(sandbox, capsys, monkeypatch, how):
    if how == "status":
        _fake_run_fit(monkeypatch, status="interrupted")
    else:
        _fake_run_fit(monkeypatch, raises=KeyboardInterrupt())
    out = sandbox.root / "my run"
    assert main(["fit", "--config", "demo", "--out", str(out)]) == 130
    cap = capsys.readouterr()
    assert "fit finished" not in cap.out
    assert cap.err.strip() == f"interrupted, resume with: ssao-torch fit --config demo --out '{out}' --resume"


@pytest.mark.parametrize("command", ["gbuffer", "demo"])
def test_interrupted_commands_exit_130(sandbox, capsys, monkeypatch, command):
    def stop(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(cli, "_scene_and_gbuffer", stop)
    extra = ["--scene", "cornell_box", *TINY] if command == "gbuffer" else []
    assert main([command, *extra, "--out", str(sandbox.out)]) == 130
    cap = capsys.readouterr()
    assert cap.err.strip() == "interrupted" and "finished" not in cap.out


def test_version(capsys):
    assert main(["--version"]) == 0
    assert capsys.readouterr().out == f"ssao-torch {ssao_torch.__version__}\n"


def test_console_exit_statuses(tmp_path):
    """The real process: --version exits 0, a user mistake exits 2 with one line and no traceback."""
    run = lambda *a: subprocess.run([sys.executable, "-m", "ssao_torch.cli", *a], capture_output=True, text=True,
                                    cwd=tmp_path, timeout=120)
    r = run("--version")
    assert r.returncode == 0 and r.stdout.strip() == f"ssao-torch {ssao_torch.__version__}"
    bad = tmp_path / "bad.toml"
    bad.write_bytes(b"\xff\xfe\x00binary")
    r = run("gbuffer", "--config", str(bad), "--out", str(tmp_path / "out"))
    assert r.returncode == 2 and r.stdout == ""
    assert r.stderr.strip() == f"ssao-torch: error: config: {bad}: not a UTF-8 text file (TOML expected): " \
                               "'utf-8' codec can't decode byte 0xff in position 0: invalid start byte"
    r = run("gbuffer", "--width", "0")
    assert r.returncode == 2 and "argument --width: expected an integer >= 1, got '0'" in r.stderr


# ------------------------------------------------------------------------------ export / verify (#11)
def _tiny_run(tmp_path):
    """A real (tiny) fitted run folder: Cornell box 32×24, S = 8, 3 Adam steps."""
    from ssao_torch.fit.config import config_from_dict
    from ssao_torch.fit import run_fit

    cfg = config_from_dict({
        "name": "tiny",
        "data": {"width": 32, "height": 24, "scenes": [{"scene": "cornell_box", "train_views": [0], "test_views": [1]}]},
        "reference": {"distance": 0.1, "spp": 8, "cache_dir": str(tmp_path / "cache")},
        "ssao": {"samples": 8, "blur": "box4x4", "range_check": "hard"},
        "fit": {"optimizer": "adam", "steps": 3},
    })
    run = tmp_path / "run"
    run_fit(cfg, run, progress=False, panels=False, hard_trace_points=2)
    return run


def test_export_then_verify_on_the_real_driver(tmp_path, capsys):
    run = _tiny_run(tmp_path)
    exp = tmp_path / "export"
    assert main(["export", str(run), "--out", str(exp)]) == 0
    out = capsys.readouterr().out
    assert "exported from run 'tiny'" in out and "S = 8" in out
    for f in ("ssao.frag", "ssao_blur.frag", "ssao_constants.h", "settings.json", "README.md"):
        assert (exp / f).is_file(), f
    assert main(["verify", str(exp), "--scene", "cornell_box", "--views", "0", "1", "--width", "32",
                 "--height", "24"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert len(lines) == 3 and "cornell_box_view0" in lines[0]  # one line per view, then the summary
    # a second export into the same folder must be asked for
    assert main(["export", str(run), "--out", str(exp)]) == 2
    assert main(["export", str(run), "--out", str(exp), "--overwrite", "--scene", "cornell_box"]) == 0
    # an impossible threshold fails the check with exit 1 (the comparison can fail)
    assert main(["verify", str(exp), "--scene", "cornell_box", "--views", "0", "--width", "32", "--height", "24",
                 "--threshold", "1.5", "--quiet"]) in (1, 2)


@pytest.mark.parametrize("extra,needle", [
    (["--distance", "0"], "distance"), (["--distance", "nan"], "distance"), (["--distance", "-1"], "distance"),
    (["--scene", "no_such_scene"], "scene"),
])
def test_export_bad_input_is_one_line_and_leaves_nothing(tmp_path, capsys, extra, needle):
    run = _tiny_run(tmp_path)
    exp = tmp_path / "export"
    assert main(["export", str(run), "--out", str(exp), *extra]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("ssao-torch: error:") and needle in err[0]
    assert not exp.exists()


def test_export_without_params_is_one_line(tmp_path, capsys):
    (tmp_path / "run").mkdir()
    assert main(["export", str(tmp_path / "run"), "--out", str(tmp_path / "e")]) == 2
    err = capsys.readouterr().err.strip()
    assert "params.json" in err and "\n" not in err


def test_fitted_constants_on_any_scene_ssao_and_evaluate(tmp_path, capsys):
    """`ssao --params` renders a run's fitted constants on another scene; `evaluate --params`
    prints MAE/RMSE per view against the reference and writes the same numbers as JSON."""
    run = _tiny_run(tmp_path)
    capsys.readouterr()
    assert main(["ssao", "--params", str(run), "--scene", "bunny", "--views", "0", "--width", "32", "--height", "24",
                 "--out", str(tmp_path / "ao")]) == 0
    png = tmp_path / "ao" / "bunny_view0_ssao_fitted.png"
    assert png.is_file()
    assert main(["evaluate", "--params", str(run / "params.json"), "--scene", "cornell_box", "--views", "0", "1",
                 "--width", "32", "--height", "24", "--out", str(tmp_path / "ev")]) == 0
    out = capsys.readouterr().out.splitlines()
    assert any(l.startswith("cornell_box_view0") for l in out) and any(l.startswith("all views") for l in out)
    doc = json.loads((tmp_path / "ev" / "cornell_box_evaluate.json").read_text())
    assert [r["view"] for r in doc["views"]] == [0, 1]
    assert 0 < doc["all"]["mae"] < 1 and doc["all"]["rmse"] >= doc["all"]["mae"]
    # the run's own fitted test-view MAE is what `evaluate` reports on the same view/size/d
    info = json.loads((run / "params.json").read_text())
    assert doc["views"][1]["mae"] == pytest.approx(info["metrics"]["fitted"]["test"]["mae"], rel=1e-5)
    # bad input: one line, exit 2
    assert main(["evaluate", "--params", str(tmp_path / "nope"), "--scene", "cornell_box"]) == 2
    assert main(["evaluate", "--params", str(run), "--scene", "cornell_box", "--distance", "-1"]) == 2


def test_demo_runs_end_to_end_and_exports_a_verified_shader(tmp_path, monkeypatch, capsys):
    """`ssao-torch demo` (what `make demo` runs) at a tiny size: every stage, then the export of its
    fitted shader and the check on the real driver, each reporting one line."""
    monkeypatch.setattr(cli, "DEMO_IMAGE_SIZE", (32, 24))
    cfg = tmp_path / "tiny_demo.toml"
    cfg.write_text(
        'name = "tiny_demo"\n[data]\nwidth = 32\nheight = 24\n'
        '[[data.scenes]]\nscene = "cornell_box"\ntrain_views = [0]\ntest_views = [1]\n'
        f'[reference]\ndistance = 0.1\nspp = 8\ncache_dir = "{tmp_path / "cache"}"\n'
        '[ssao]\nsamples = 8\n[fit]\noptimizer = "adam"\nsteps = 3\n')
    out = tmp_path / "demo"
    assert main(["demo", "--config", str(cfg), "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "exported from run 'tiny_demo'" in printed
    assert "verify PASSED" in printed
    for sub in ("gbuffer", "ssao", "reference", "fit", "compare", "shade", "export"):
        assert (out / sub).is_dir(), sub
    assert (out / "export" / "ssao.frag").is_file() and (out / "fit" / "params.json").is_file()


def test_ssao_presets_use_the_config_kernel_pattern(sandbox):
    """``ssao`` renders the presets with the config's SSAOSettings (kernel_pattern included)."""
    scene = _scene_file(sandbox.inp, "box")
    imgs = {}
    for pattern in ("random", "fibonacci"):
        cfg = sandbox.inp / f"{pattern}.toml"
        cfg.write_text(f'name = "p"\n[data]\nwidth = 16\nheight = 12\n[[data.scenes]]\nscene = {json.dumps(scene)}\n'
                       f'[reference]\nspp = 2\ncache_dir = ""\n[ssao]\nsamples = 8\nkernel_pattern = "{pattern}"\n')
        out = sandbox.out / pattern
        assert main(["ssao", "--config", str(cfg), "--preset", "medium", "--views", "0", "--out", str(out)]) == 0
        (png,) = out.glob("*.png")
        imgs[pattern] = np.asarray(Image.open(png), dtype=np.float64)
    assert imgs["random"].shape == imgs["fibonacci"].shape
    assert np.abs(imgs["random"] - imgs["fibonacci"]).max() > 0
