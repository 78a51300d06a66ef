#!/usr/bin/env python
"""The GTAO export (main pass + the fitted model's blur) on the real OpenGL driver against the torch
model, on every view of the bundled scenes (d = 0.1 × scale), each quality and blur given::

    python experiments/verify_gtao_export.py [--size 128 96] [--qualities high ultra]
        [--blurs none box4x4 4tap bilateral] [--scenes sponza living_room cornell_box bunny]

Prints per scene/quality/blur: views, the worst view's fraction of covered pixels within 1e-3 of
``blur(gtao())``, the largest difference, the bit-exact fraction range and whether background
pixels match (:func:`ssao_torch.gtao_glsl.verify_gtao_glsl`).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import ssao_torch as st  # noqa: E402
from ssao_torch.gl import GLRunner  # noqa: E402
from ssao_torch.gtao import GTAOSettings  # noqa: E402
from ssao_torch.gtao_glsl import verify_gtao_glsl  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--size", nargs=2, type=int, default=[128, 96], metavar=("W", "H"))
    ap.add_argument("--qualities", nargs="+", default=["high", "ultra"])
    ap.add_argument("--blurs", nargs="+", default=["box4x4", "4tap", "bilateral"])
    ap.add_argument("--scenes", nargs="+", default=["sponza", "living_room", "cornell_box", "bunny"])
    a = ap.parse_args(argv)
    runner = GLRunner()
    print(f"renderer: {runner.renderer}; {a.size[0]}x{a.size[1]}, d = 0.1 x scale")
    ok_all = True
    try:
        for scene in a.scenes:
            sc = st.load_scene(scene)
            gb = st.rasterize(sc.mesh, sc.camera(*a.size))
            d = 0.1 * float(sc.scale)
            for q in a.qualities:
                for blur in a.blurs:
                    checks, ok = verify_gtao_glsl(gb, GTAOSettings.scaled(d, quality=q), runner=runner, blur=blur)
                    ok_all &= ok
                    ex = [c.exact * 100 for c in checks]
                    print(f"{scene:<12} {q:<6} {blur:<9} {'PASS' if ok else 'FAIL'}  views {len(checks)}  worst within "
                          f"{min(c.within for c in checks) * 100:.3f} %  max|diff| {max(c.max_abs for c in checks):.2g}  "
                          f"exact {min(ex):.1f}-{max(ex):.1f} %  background {'ok' if all(c.background_ok for c in checks) else 'NOT ok'}",
                          flush=True)
    finally:
        runner.release()
    return 0 if ok_all else 1


if __name__ == "__main__":
    raise SystemExit(main())
