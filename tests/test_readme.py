"""The README's Python example runs as written (keeps the documentation true)."""
import re
from pathlib import Path

import torch

README = Path(__file__).resolve().parents[1] / "README.md"


def test_readme_python_example_runs(tmp_path, monkeypatch):
    blocks = re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.S)
    assert blocks, "README has no python example"
    monkeypatch.chdir(tmp_path)
    ns: dict = {}
    exec(compile(blocks[0], "README.md", "exec"), ns)
    assert ns["ao"].shape == (2, 1, 96, 128) and ns["ref"].shape == (2, 1, 96, 128)
    assert torch.isfinite(ns["radius"].grad) and float(ns["radius"].grad) != 0.0
    # the pixel-subset line: those pixels of the shipped estimator
    sh, idx, some = ns["shipped"], ns["idx"], ns["some"]
    assert some.shape == (2, 1, 4096)
    torch.testing.assert_close(some, sh.flatten(2).gather(2, idx[:, None]), rtol=0, atol=1e-6)
