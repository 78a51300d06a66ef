"""The suite compiles into its own caches (issue 9): inductor's cache directory is under pytest's
temporary directory for this session, not the shared default under the system temp dir."""
import os
from pathlib import Path


def test_inductor_cache_is_under_pytests_tmp(tmp_path_factory):
    from torch._inductor.runtime.cache_dir_utils import cache_dir

    base = Path(tmp_path_factory.getbasetemp()).resolve()
    got = Path(cache_dir()).resolve()
    assert base in got.parents, (got, base)
    assert Path(os.environ["TRITON_CACHE_DIR"]).resolve().is_relative_to(base)
