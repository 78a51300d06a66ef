"""The package's layering, checked on the source (``ast``; nothing is imported or run).

* **Core ops do no file I/O and read no config.** The core op modules (:data:`CORE_OPS`) and every
  package module they import, directly or lazily inside a function (their helpers), import none of
  the I/O or fitting-side modules (:data:`BANNED_MODULES`, :data:`FIT_SIDE`) nor ``pathlib`` /
  ``tempfile`` / ``shutil``, and call no file reader or writer (:data:`BANNED_CALLS`,
  :data:`BANNED_METHODS`). Input modules (:data:`INPUT`: ``mesh.load_mesh`` reads a mesh file by
  design) may be imported for their types but are not held to the I/O rule themselves.
* **Import direction.** Following imports from any core op never reaches the fitting side,
  whether ``ssao_torch.fit`` is one module (``fit.py``) or a package (``fit/``, any submodule).

The package root ``ssao_torch/__init__.py`` (the public facade, which imports everything) is not
followed: importing ``ssao_torch.x`` from inside the package does not add edges.
"""
from __future__ import annotations

import ast
from pathlib import Path

import pytest

PKG = "ssao_torch"
ROOT = Path(__file__).resolve().parents[1] / PKG

#: The pipeline's operators: pure functions of tensors (and of a mesh).
CORE_OPS = ("raster", "ssao", "gtao", "raymarch", "guard", "blur", "shading", "reference", "kernel", "conventions", "camera",
            "gbuffer")
#: Input: read files by design (mesh files); importable by core ops, not checked for I/O.
INPUT = ("mesh",)
#: The fitting side: today's modules and the ``ssao_torch.fit`` subpackage (module or package).
FIT_SIDE = ("fit", "config", "dataset", "bridge", "report", "metrics")
#: I/O, presentation and entry points that no core op may import.
BANNED_MODULES = FIT_SIDE + ("cache", "_io", "images", "figures", "cli", "export")
BANNED_STDLIB = ("pathlib", "tempfile", "shutil")
#: Fully qualified calls that read or write files (aliases such as ``np`` are resolved).
BANNED_CALLS = frozenset({
    "open", "builtins.open", "io.open", "os.open", "os.fdopen", "importlib.import_module", "__import__",
    "numpy.save", "numpy.savez", "numpy.savez_compressed", "numpy.savetxt", "numpy.load", "numpy.loadtxt",
    "numpy.genfromtxt", "numpy.fromfile", "numpy.memmap", "torch.save", "torch.load",
})
#: Method names that read or write files whatever the receiver (``Path.write_text``, ...).
BANNED_METHODS = frozenset({"write_text", "write_bytes", "read_text", "read_bytes", "tofile"})


def _modules() -> dict[str, Path]:
    """``{"ssao_torch.x": path}`` for every module of the package (subpackages included)."""
    out = {}
    for p in sorted(ROOT.rglob("*.py")):
        parts = list(p.relative_to(ROOT.parent).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = p
    return out


MODULES = _modules()


def _is_package(name: str) -> bool:
    return MODULES.get(name, Path()).name == "__init__.py"


def _imports(name: str, tree: ast.AST) -> list[tuple[int, str]]:
    """Every module an ``import`` / ``from ... import`` anywhere in ``tree`` may load: ``(line, module)``.

    ``from pkg import a`` yields ``pkg`` and ``pkg.a`` (``a`` may be a submodule); relative
    imports are resolved against ``name``'s package.
    """
    here = name if _is_package(name) else name.rpartition(".")[0]
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = here.split(".")[: len(here.split(".")) - (node.level - 1)]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            out.append((node.lineno, mod))
            out += [(node.lineno, f"{mod}.{a.name}") for a in node.names if a.name != "*"]
    return out


def _is_under(mod: str, names) -> str | None:
    for n in names:
        if mod == n or mod.startswith(n + "."):
            return n
    return None


def _package_targets(imports) -> set[str]:
    """The package modules among the imported names (a name's containing packages count too)."""
    out = set()
    for _, mod in imports:
        parts = mod.split(".")
        for k in range(2, len(parts) + 1):  # not the package root itself (the facade)
            m = ".".join(parts[:k])
            if m in MODULES:
                out.add(m)
    return out


def _tree(name: str) -> ast.AST:
    return ast.parse(MODULES[name].read_text(), filename=str(MODULES[name]))


def _closure(start: str) -> dict[str, list[str]]:
    """Package modules reachable from ``start`` by imports: ``{module: import path from start}``.

    Input and banned modules are included when reached but their own imports are not followed."""
    seen = {start: [start]}
    todo = [start]
    while todo:
        m = todo.pop()
        for t in sorted(_package_targets(_imports(m, _tree(m)))):
            if t not in seen:
                seen[t] = seen[m] + [t]
                if _is_under(t, [f"{PKG}.{n}" for n in INPUT + BANNED_MODULES]) is None:
                    todo.append(t)  # (input and banned modules are reached, not followed)
    return seen


def _qualified(func: ast.AST, aliases: dict[str, str]) -> str | None:
    """``np.savez`` → ``numpy.savez`` (through the module's import aliases); None if not a dotted name."""
    parts = []
    while isinstance(func, ast.Attribute):
        parts.append(func.attr)
        func = func.value
    if not isinstance(func, ast.Name):
        return None
    parts.append(aliases.get(func.id, func.id))
    return ".".join(reversed(parts))


def _aliases(tree: ast.AST) -> dict[str, str]:
    out = {}
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                out[a.asname or a.name.split(".")[0]] = a.name if a.asname else a.name.split(".")[0]
        elif isinstance(node, ast.ImportFrom) and not node.level and node.module:
            for a in node.names:
                out[a.asname or a.name] = f"{node.module}.{a.name}"
    return out


def _violations(name: str) -> list[str]:
    """The I/O-rule violations of one module's own source, as ``"path:line: what"``."""
    tree = _tree(name)
    path = MODULES[name]
    rel = path.relative_to(ROOT.parent) if path.is_relative_to(ROOT.parent) else path
    bad = []
    banned = [f"{PKG}.{n}" for n in BANNED_MODULES]
    for line, mod in _imports(name, tree):
        hit = _is_under(mod, banned) or _is_under(mod, BANNED_STDLIB)
        if hit:
            bad.append(f"{rel}:{line}: imports {hit} (I/O, config or the fitting side)")
    aliases = _aliases(tree)
    for node in ast.walk(tree):
        if not isinstance(node, ast.Call):
            continue
        q = _qualified(node.func, aliases)
        if q in BANNED_CALLS:
            bad.append(f"{rel}:{node.lineno}: calls {q}()")
        elif isinstance(node.func, ast.Attribute) and node.func.attr in BANNED_METHODS:
            bad.append(f"{rel}:{node.lineno}: calls .{node.func.attr}()")
    return sorted(set(bad))


def test_the_module_lists_name_real_modules():
    for n in CORE_OPS + INPUT:
        assert f"{PKG}.{n}" in MODULES, f"{n}: listed but ssao_torch/{n}.py does not exist"
    assert _violations(f"{PKG}.cache"), "the rule finds nothing in cache.py, which does file I/O: the checker is broken"


@pytest.mark.parametrize("op", CORE_OPS)
def test_core_ops_and_their_helpers_do_no_file_io(op):
    """No core op, nor a package module it imports (input modules aside), imports I/O or config
    modules or calls a file reader/writer."""
    bad = []
    for mod, path in _closure(f"{PKG}.{op}").items():
        if _is_under(mod, [f"{PKG}.{n}" for n in INPUT + BANNED_MODULES]) is None:
            bad += [f"{v}  (reached by {' -> '.join(path)})" for v in _violations(mod)]
    assert not bad, "core ops must do no file I/O and read no config:\n" + "\n".join(bad)


@pytest.mark.parametrize("op", CORE_OPS)
def test_core_ops_never_import_the_fitting_side(op):
    """The import direction: fit side → core ops, never back (``ssao_torch.fit`` as a module or a package)."""
    fit = [f"{PKG}.{n}" for n in FIT_SIDE]
    reach = {m: p for m, p in _closure(f"{PKG}.{op}").items() if _is_under(m, fit)}
    assert not reach, "core ops must not import the fitting side:\n" + "\n".join(
        " -> ".join(p) for p in reach.values())


def test_the_rules_catch_what_they_should(tmp_path):
    """The checker on synthetic sources: each forbidden form is found, the allowed ones are not."""
    cases = {
        "from .fit import model": True, "from .fit.model import run": True, "from . import fit": True,
        "import ssao_torch.fit.optim as o": True, "from ssao_torch import config": True,
        "from . import cache": True, "from ._io import atomic_write": True, "from .images import save_png": True,
        "import pathlib": True, "from tempfile import mkdtemp": True, "import shutil": True,
        "def f():\n    from . import dataset": True,
        "import numpy as np\nnp.savez('x', a=1)": True, "from numpy import load\nload('x')": True,
        "import torch\ntorch.save({}, 'x')": True, "open('x')": True, "p.write_text('x')": True,
        "x.read_bytes()": True, "import importlib\nimportlib.import_module('ssao_torch.cache')": True,
        "from .camera import Camera": False, "from .fitting_helpers import x": False,
        "import os\nos.environ.get('X')": False,
        "import numpy as np\nnp.asarray([1])": False, "import torch\ntorch.tensor(1)": False,
        "from ._checks import check_int": False,
    }
    fake = tmp_path / PKG
    fake.mkdir()
    (fake / "__init__.py").write_text("")
    for i, (src, forbidden) in enumerate(cases.items()):
        (fake / f"op{i}.py").write_text(src + "\n")
        MODULES[f"{PKG}.op{i}"] = fake / f"op{i}.py"
        try:
            got = bool(_violations(f"{PKG}.op{i}"))
        finally:
            del MODULES[f"{PKG}.op{i}"]
        assert got == forbidden, f"{src!r}: expected {'a violation' if forbidden else 'none'}"
    # the direction rule follows a helper to a fit-side package module
    (fake / "fit").mkdir()
    for name, src in {"fit/__init__.py": "", "fit/model.py": "", "helper.py": "from .fit.model import x\n",
                      "op.py": "def f():\n    from .helper import y\n"}.items():
        (fake / name).write_text(src)
    saved = dict(MODULES)
    MODULES.clear()
    MODULES.update({f"{PKG}.fit": fake / "fit/__init__.py", f"{PKG}.fit.model": fake / "fit/model.py",
                    f"{PKG}.helper": fake / "helper.py", f"{PKG}.op": fake / "op.py"})
    try:
        reach = _closure(f"{PKG}.op")
    finally:
        MODULES.clear()
        MODULES.update(saved)
    assert f"{PKG}.fit.model" in reach and f"{PKG}.fit" in reach
    assert reach[f"{PKG}.fit.model"] == [f"{PKG}.op", f"{PKG}.helper", f"{PKG}.fit.model"]
