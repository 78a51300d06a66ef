"""experiments/kernel_variance.py (issue 12's measurement): recipes of the learned kernel, the
polish stage, the joint → held-out-scene rows and the skip-on-re-run bookkeeping, on tiny images."""
import importlib.util
import json
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def kv():
    spec = importlib.util.spec_from_file_location("kernel_variance", ROOT / "experiments" / "kernel_variance.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules["kernel_variance"] = mod
    spec.loader.exec_module(mod)
    return mod


def test_recipe_names_and_legacy_rows(kv):
    a = kv.recipe_name("fibonacci_cosine", 400, 0.02, "bilinear", (0.05, 0.005), 50)
    b = kv.recipe_name("fibonacci_cosine", 400, 0.02, "bilinear", (0.05, 0.005), 0)
    assert a != b and a.startswith(b) and a.endswith("+polish50")
    # row bands (fit.pixel_fraction) are part of the recipe; whole images keep the old names
    c = kv.recipe_name("fibonacci_cosine", 400, 0.02, "bilinear", (0.05, 0.005), 50, 0.25)
    assert c == a + "@rows0.25"
    assert kv.recipe_name("fibonacci_cosine", 400, 0.02, "bilinear", (0.05, 0.005), 50, 1.0) == a
    # a learned row written before rows carried their recipe reads as the recipe then in use
    legacy = {"kind": "learned", "learned_from": "random"}
    assert kv.row_recipe(legacy) == kv.recipe_name("random", 200, 0.05, "bilinear", (0.05, 0.005))
    assert kv.row_recipe({"kind": "random"}) is None


def test_joint_rows_expand_to_held_out_and_seen(kv, tmp_path):
    rows = [{"scene": "joint", "distance": "long", "S": 8, "kind": k, "seed": s, "mae_train": tr, "mae_test": 0.5,
             "mae_test_by_scene": {"sponza": 0.4, "bunny": bun}, "mae_test_seen": 0.4, "fit_wall_s": 1.0,
             "wall_s": 1.0, **({"recipe": "r"} if k == "learned" else {})}
            for k, s, tr, bun in (("random", 0, 0.2, 0.05), ("fibonacci_cosine", None, 0.19, 0.04),
                                  ("learned", None, 0.18, 0.06))]
    p = tmp_path / "r.jsonl"
    p.write_text("".join(json.dumps(r) + "\n" for r in rows))
    t = kv.table(p, "r").splitlines()
    bunny = [ln for ln in t if ln.startswith("| joint → bunny ")]
    seen = [ln for ln in t if ln.startswith("| joint (interiors' test views) ")]
    assert len(bunny) == 1 and len(seen) == 1
    # bunny: learned 0.06 / seed 0 0.05 = 1.2 (worse), interiors' test views: 0.4 / 0.4
    assert "1.200 (train 0.900)" in bunny[0] and "1.000 (train 0.900)" in seen[0]
    # another recipe name selects no learned row
    assert "1.200" not in [ln for ln in kv.table(p, "other").splitlines() if "bunny" in ln][0]


def test_smoke_run_polish_and_skip(kv, tmp_path):
    out = tmp_path / "kv.jsonl"
    args = ["--out", str(out), "--scenes", "cornell_box", "--distances", "long", "--samples", "4",
            "--learn-samples", "4", "--seeds", "2", "--patterns", "fibonacci_cosine", "--learn-from",
            "fibonacci_cosine", "--learn-steps", "2", "--learn-polish", "1", "--steps", "1", "--width", "24",
            "--height", "16", "--spp", "4", "--cache-dir", str(tmp_path / "cache"), "--threads", "1"]
    assert kv.main(args) == 0
    rows = kv.load_rows(out)
    assert [r["kind"] for r in rows] == ["random", "fibonacci_cosine", "learned", "random"]
    ln = rows[2]
    assert ln["recipe"].endswith("+polish1") and "before_polish" in ln
    assert len(ln["kernel"]) == 4 and all(k[2] >= 0 and sum(x * x for x in k) <= 1 + 1e-6 for k in ln["kernel"])
    # the selection keeps the best hard training loss: never worse on train than its start
    assert ln["mae_train"] <= rows[1]["mae_train"] + 1e-9
    assert kv.main(args) == 0  # a re-run skips everything that is done
    assert len(kv.load_rows(out)) == 4
