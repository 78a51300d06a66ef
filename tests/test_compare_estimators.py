"""experiments/compare_estimators.py (issue 13's comparison) on tiny images: every estimator row
with consistent metrics, the fitter's guarantee (a tuned estimator is never worse than its start on
the training views), the joint case's bunny test split, --resume, --table and one-line CLI errors."""
from __future__ import annotations

import importlib.util
import json
import math
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[1] / "experiments" / "compare_estimators.py"


@pytest.fixture(scope="module")
def ce():
    spec = importlib.util.spec_from_file_location("compare_estimators", SCRIPT)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


TINY = ["--threads", "1", "--size", "16", "12", "--spp", "4", "--ssao-steps", "2", "--learn-steps", "2",
        "--gtao-steps", "2", "--grid-steps", "2", "--grid-passes", "1", "--rays", "2"]


@pytest.fixture(scope="module")
def cornell_run(ce, tmp_path_factory):
    tmp = tmp_path_factory.mktemp("cmp")
    out, result = tmp / "run", tmp / "copy.json"
    rc = ce.main(["--out", str(out), "--scenes", "cornell_box", "--rel", "0.1", "--cache-dir", str(tmp / "cache"),
                  "--result", str(result), *TINY])
    assert rc == 0
    return out, result, json.loads((out / "results.json").read_text())


def test_every_estimator_with_consistent_metrics(ce, cornell_run):
    out, result, doc = cornell_run
    assert json.loads(result.read_text()) == doc
    (row,) = doc["results"]
    assert row["complete"] and row["case"] == "cornell_box" and row["rel"] == 0.1
    assert set(row["estimators"]) == set(ce.ESTIMATORS)
    assert row["test_views"]["test"] == [["cornell_box", 3]]  # the config's held-out view
    assert [v for _, v in row["train_views"]] == [0, 1, 2]
    for key, e in row["estimators"].items():
        for split in ("train", "test"):
            m = e[split]
            assert 0 <= m["mae"] <= m["rmse"] <= 1, key
            assert m["psnr"] == pytest.approx(-10 * math.log10(m["rmse"] ** 2)), key
    assert (out / "cornell_box_long.png").is_file()
    assert "**Targets**" in (out / "table.md").read_text()


def test_tuned_never_worse_than_its_start_on_train(cornell_run):
    e = cornell_run[2]["results"][0]["estimators"]
    # the fitter selects by the hard training loss among candidates that include its start
    assert e["ssao_tuned"]["train"]["mae"] <= e["ssao_baseline"]["train"]["mae"] + 1e-6
    assert e["gtao_tuned"]["train"]["mae"] <= e["gtao_default"]["train"]["mae"] + 1e-6
    assert e["ssao_tuned"]["fit_evals"] >= 48  # the configs' start grid ran
    # the guard band changes the G-buffer the estimator sees
    assert e["gtao_default_guard"]["test"]["mae"] != e["gtao_default"]["test"]["mae"]


def test_resume_skips_finished_cases(ce, cornell_run, monkeypatch, capsys):
    out = cornell_run[0]
    before = (out / "results.json").read_text()

    def boom(*a, **k):
        raise AssertionError("a finished case was recomputed")

    monkeypatch.setattr(ce, "run_case", boom)
    assert ce.main(["--out", str(out), "--scenes", "cornell_box", "--rel", "0.1", "--resume", *TINY]) == 0
    assert json.loads((out / "results.json").read_text())["results"] == json.loads(before)["results"]
    capsys.readouterr()
    assert ce.main(["--table", str(out / "results.json")]) == 0
    assert "| gtao_tuned |" in capsys.readouterr().out


def test_update_recomputes_only_the_named_estimators(ce, cornell_run, tmp_path):
    out = tmp_path / "u"
    out.mkdir()
    doc = cornell_run[2]
    (out / "results.json").write_text(json.dumps(doc))
    args = ["--out", str(out), "--scenes", "cornell_box", "--rel", "0.1", "--cache-dir",
            str(Path(doc["args"]["cache_dir"])), "--update", "--estimators", "gtao_tuned", *TINY]
    assert ce.main([*args, "--gtao-toc0", "0.05"]) == 0
    new = json.loads((out / "results.json").read_text())
    (old_row,), (row,) = doc["results"], new["results"]
    assert row["complete"] and set(row["estimators"]) == set(old_row["estimators"])
    for k in ce.ESTIMATORS:
        if k != "gtao_tuned":
            assert row["estimators"][k] == old_row["estimators"][k], k
    assert row["estimators"]["gtao_tuned"]["recipe"]["toc0"] == 0.05
    assert new["updates"][-1]["update"] is True
    # an update at another size is refused, one line
    assert ce.main([*args[:-len(TINY)], *TINY, "--size", "20", "16"]) == 2


def test_joint_is_tested_on_the_bunny(ce, tmp_path):
    rc = ce.main(["--out", str(tmp_path / "j"), "--scenes", "--joint", "--rel", "0.1", "--cache-dir",
                  str(tmp_path / "cache"), "--estimators", "ssao_baseline", "gtao_default", *TINY[:-2], "--size",
                  "8", "6"])
    assert rc == 0
    (row,) = json.loads((tmp_path / "j" / "results.json").read_text())["results"]
    assert row["case"] == "joint"
    assert {s for s, _ in row["test_views"]["test"]} == {"bunny"}
    assert {s for s, _ in row["train_views"]} == {"sponza", "living_room", "cornell_box"}
    assert {s for s, _ in row["test_views"]["test_interiors"]} == {"sponza", "living_room", "cornell_box"}
    assert set(row["estimators"]) == {"ssao_baseline", "gtao_default"}
    assert "test_interiors" in row["estimators"]["gtao_default"]


@pytest.mark.parametrize("argv, needle", [
    (["--out", "x", "--size", "2", "2"], "--size"),
    (["--out", "x", "--spp", "0"], "--spp"),
    (["--out", "x", "--rel", "nan"], "--rel"),
    (["--out", "x", "--scenes", "kitchen"], "--scenes"),
    ([], "--out or --table"),
])
def test_cli_errors_are_one_line_exit_2(ce, argv, needle, capsys):
    with pytest.raises(SystemExit) as e:
        ce.main(argv)
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and needle in err


def test_table_of_a_missing_file_is_one_line_exit_2(ce, tmp_path, capsys):
    assert ce.main(["--table", str(tmp_path / "none.json")]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "--table" in err


def test_guard_fit_from_tuned_starts_at_the_plain_fit(ce, cornell_run, tmp_path):
    """--guard-fit-from tuned: the guard-band refits start at the plain fits' values (so they end no
    worse on the guard-band training views than those values), and the rows say how they were made."""
    doc = cornell_run[2]
    out = tmp_path / "warm"
    rc = ce.main(["--out", str(out), "--scenes", "cornell_box", "--rel", "0.1", "--cache-dir",
                  str(Path(doc["args"]["cache_dir"])), "--guard-fit-from", "tuned", "--estimators",
                  "gtao_tuned_guard", "gtao_tuned_guard_fit", "ssao_tuned_guard", "ssao_tuned_guard_fit", *TINY])
    assert rc == 0
    (row,) = json.loads((out / "results.json").read_text())["results"]
    e, old = row["estimators"], doc["results"][0]["estimators"]
    for p in ("gtao", "ssao"):
        g, gf = e[f"{p}_tuned_guard"], e[f"{p}_tuned_guard_fit"]
        assert gf["guard_fit_from"] == "tuned" and old[f"{p}_tuned_guard_fit"]["guard_fit_from"] == "defaults"
        assert gf["train"]["mae"] <= g["train"]["mae"] + 1e-6, p
        # the plain fit is the same as in the default run (only the guard refit's start changed)
        assert g["values"] == old[f"{p}_tuned_guard"]["values"], p
    # no start grid: the SSAO refit spends its evaluations on Adam steps only
    assert e["ssao_tuned_guard_fit"]["fit_evals"] < old["ssao_tuned_guard_fit"]["fit_evals"]
    assert json.loads((out / "results.json").read_text())["args"]["guard_fit_from"] == "tuned"
