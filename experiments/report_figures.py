"""Re-render the source report's figures on the bundled Sponza (see :mod:`ssao_torch.figures`).

    python experiments/report_figures.py --out out/figures [--width 512 --height 384] [--scene sponza]
"""
from ssao_torch.figures import main

if __name__ == "__main__":
    main()
