"""pytest plugin of ``benchmarks/gpu.sh``: keep only the device-parametrised tests (those that use
the ``device`` fixture of ``tests/conftest.py``), the ones ``pytest --device cuda`` moves to the GPU.

    python -m pytest -p benchmarks.gpu_select --device cuda tests [--gpu-select-max N]

``--gpu-select-max N`` keeps the first N of them (the dry run's quick check of the flow).
"""
from __future__ import annotations


def pytest_addoption(parser):
    parser.addoption("--gpu-select-max", type=int, default=0,
                     help="keep at most this many device-parametrised tests (0: all)")


def pytest_collection_modifyitems(config, items):
    keep = [it for it in items if "device" in getattr(it, "fixturenames", ())]
    n = config.getoption("--gpu-select-max")
    if n > 0:
        keep = keep[:n]
    kept = {id(it) for it in keep}
    drop = [it for it in items if id(it) not in kept]
    if drop:
        config.hook.pytest_deselected(items=drop)
    items[:] = keep
