"""The run report's learned-kernel plot (issue 12): plot_kernel and write_markdown's kernel section."""
from __future__ import annotations

import pytest
import torch

from ssao_torch.fit.params import param_block
from ssao_torch.fit.report import KERNEL_PLOT, plot_kernel, start_kernel, write_markdown
from ssao_torch.kernel import make_kernel

F64 = torch.float64


def _info(fitted: dict, pattern="fibonacci_cosine"):
    m = {"mae": 0.05, "rmse": 0.07, "per_scene": {"room": {"mae": 0.05, "rmse": 0.07}}}
    return {"name": "k", "status": "completed", "fitted": fitted,
            "baseline": param_block({"radius": 1.0, "bias": 0.05, "power": 1.0, "strength": 1.0}),
            "fitted_absolute": {"room": {"d": 1.0, "radius": 1.2, "bias": 0.04}},
            "metrics": {"baseline": {"train": m}, "fitted": {"train": m}},
            "optimizer": {"name": "adam", "n_evals": 10, "wall_time_s": 1.0},
            "ssao": {"samples": 8, "kernel_seed": 0, "kernel_shape": "hemisphere", "range_check": "hard",
                     "blur": "box4x4", "eval_lookup": "nearest", "fit_lookup": "bilinear"},
            "fit": {"tau_start": 0.05, "tau_end": 0.005}, "config": {"ssao": {"kernel_pattern": pattern}}}


def _is_png(p):
    return p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_report_shows_the_learned_kernel_next_to_its_start(tmp_path):
    start = make_kernel(8, 0, pattern="fibonacci_cosine", dtype=F64)
    learned = (start * 0.8).tolist()
    w = [1.0, 2.0, 0.5, 1.0, 1.0, 0.0, 1.5, 1.0]
    info = _info(param_block({"radius": 1.2, "bias": 0.04, "power": 2.0, "strength": 1.0, "kernel": learned,
                              "weights": w}))
    assert torch.equal(start_kernel(info), start)
    rep = write_markdown(info, tmp_path / "report.md")
    text = rep.read_text()
    assert "## Learned kernel" in text and f"![learned kernel]({KERNEL_PLOT})" in text
    assert "fibonacci_cosine" in text and "effective sample count" in text
    assert _is_png(tmp_path / KERNEL_PLOT)
    # the mean lengths quoted are the kernels' (0.8 x the start's)
    mean = float(torch.tensor(learned).norm(dim=1).mean())
    assert f"mean length {mean:.3f} radii (start {float(start.norm(dim=1).mean()):.3f})" in text


def test_report_without_a_learned_kernel_has_no_plot(tmp_path):
    info = _info(param_block({"radius": 1.2, "bias": 0.04, "power": 2.0, "strength": 1.0}))
    text = write_markdown(info, tmp_path / "report.md").read_text()
    assert "Learned kernel" not in text and not (tmp_path / KERNEL_PLOT).exists()


def test_plot_kernel_bad_input(tmp_path):
    k = make_kernel(8, 0, dtype=F64)
    with pytest.raises(ValueError, match=r"kernel: expected shape \(S, 3\)"):
        plot_kernel(k[:, :2], tmp_path / "a.png")
    with pytest.raises(ValueError, match=r"start: expected shape \(8, 3\)"):
        plot_kernel(k, tmp_path / "a.png", start=k[:4])
    with pytest.raises(ValueError, match=r"weights: expected shape \(8,\)"):
        plot_kernel(k, tmp_path / "a.png", weights=torch.ones(3))
    assert not (tmp_path / "a.png").exists()
    assert _is_png(plot_kernel(make_kernel(16, 1, "sphere", dtype=F64), tmp_path / "s.png"))
