"""The one output-path rule and atomic writes, shared by every writer (CLI, run folders, reports).

* Names that come from scene files or configs (scene names, run names, view stems) are *stems*:
  :func:`check_stem` refuses empty names, path separators, ``..``, absolute paths, control
  characters and names longer than 128 characters.
* Every file is placed with :func:`path_under` (the resolved path must stay inside the output
  folder, symlinks included) and written with :func:`atomic_write` (a temporary file in the same
  folder, then ``os.replace``), so an interrupted write never leaves a half file.
"""
from __future__ import annotations

import os
import re
import tempfile
from collections.abc import Callable
from pathlib import Path

__all__ = ["check_stem", "path_under", "atomic_write", "atomic_write_bytes", "atomic_write_text", "read_toml"]

_STEM_MAX = 128
_BAD_CHARS = re.compile(r"[/\\\x00-\x1f\x7f:]")


def check_stem(name, what: str) -> str:
    """Return ``name`` if it is a safe file-name stem, else raise ``ValueError`` naming ``what``.

    A stem is a non-empty ``str`` of at most 128 characters without ``/``, ``\\``, ``:``, control
    characters, leading/trailing whitespace or a leading ``.`` (so no ``..``, no hidden files and no
    absolute or drive paths).

    >>> check_stem("sponza_view0", "scene name")
    'sponza_view0'
    """
    if not isinstance(name, str):
        raise TypeError(f"{what}: expected a file-name stem (str), got {type(name).__name__}")
    if (not name or len(name) > _STEM_MAX or _BAD_CHARS.search(name) or name.startswith(".")
            or name != name.strip()):
        raise ValueError(f"{what}: expected a file-name stem (1–{_STEM_MAX} characters, no path separators, "
                         f"no leading '.', no control characters), got {name!r}")
    return name


def path_under(root, *parts: str) -> Path:
    """``root / parts...``, refused (``ValueError``) unless it resolves inside ``root``.

    Each part may be a relative sub-path (``"views/train_a.png"``); absolute parts and any ``..``
    that leaves ``root`` are refused, symlinks are resolved before the check.
    """
    root_r = Path(root).resolve()
    p = Path(root)
    for part in parts:
        if Path(part).is_absolute():
            raise ValueError(f"output path: expected a path relative to {root}, got {part!r}")
        p = p / part
    pr = p.resolve()
    if pr != root_r and root_r not in pr.parents:
        raise ValueError(f"output path: {str(p)!r} would be written outside the output folder {str(root)!r}")
    return p


def atomic_write(path, write: Callable[[Path], None]) -> Path:
    """Call ``write(tmp_path)`` on a temporary file beside ``path``, then rename it to ``path``.

    The temporary file keeps ``path``'s suffix (writers that pick the format from it work) and is
    removed if ``write`` raises (``KeyboardInterrupt`` included).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=f".tmp{path.suffix}")
    os.close(fd)
    try:
        write(Path(tmp))
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise
    return path


def atomic_write_bytes(path, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically (see :func:`atomic_write`)."""
    return atomic_write(path, lambda p: p.write_bytes(data))


def atomic_write_text(path, text: str) -> Path:
    """Write ``text`` (UTF-8) to ``path`` atomically (see :func:`atomic_write`)."""
    return atomic_write(path, lambda p: p.write_text(text, encoding="utf-8"))


def read_toml(path, what: str) -> dict:
    """Parse the TOML file ``path``; a non-UTF-8 or invalid file is a one-line ``ValueError``
    starting with ``what`` (e.g. ``"config: configs/x.toml"``). TOML is data only: nothing in it
    can execute code."""
    import tomllib

    with open(path, "rb") as fh:
        try:
            return tomllib.load(fh)
        except UnicodeDecodeError as e:
            raise ValueError(f"{what}: not a UTF-8 text file (TOML expected): {e}") from e
        except tomllib.TOMLDecodeError as e:
            raise ValueError(f"{what}: invalid TOML: {e}") from e
