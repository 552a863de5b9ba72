"""``plant-emulator figures``: the plant's own figure for the thesis' Section 2.4, from plant code only.

* Fig. 2.4 -- the thesis disturbance (2.46) at 25 % of state RPM (:class:`~plant_emulator.disturbance.
  ThesisDisturbance`).

Figs 2.2 and 2.3 compare the plant with the linear model under the TCU's PI slip loop, so they live above
both nodes: ``python -m tcc_tools.validation --out DIR`` (:mod:`tcc_tools.validation`) writes all three.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from plant_emulator.disturbance import ThesisDisturbance
from tcc_shared.units import RAD_S_PER_RPM, RPM_PER_RAD_S


def disturbance_series(
    level_pct: float = 25.0, rpm: tuple[float, float, float] = (1600.0, 1575.0, 1600.0), seed: int = 0, n: int = 10000
) -> tuple[np.ndarray, np.ndarray]:
    """``(t, d)``: ``n`` 1 ms samples (s) of the thesis disturbance (2.46) at ``level_pct`` % of the
    (pump, turbine, stator) operating point ``rpm``; ``d`` is (n, 3) in RPM/s."""
    op = (rpm[0] * RAD_S_PER_RPM, rpm[1] * RAD_S_PER_RPM, rpm[2] * RAD_S_PER_RPM)
    dist = ThesisDisturbance(level_pct, op, seed)
    d = np.array([dist.step(1e-3) for _ in range(n)]) * RPM_PER_RAD_S
    return np.arange(1, n + 1) * 1e-3, d


def save_figure(fig: Any, path: Path) -> Path:
    """Lay out, write (120 dpi) and close a matplotlib figure; returns ``path``."""
    import matplotlib.pyplot as plt

    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def write_disturbance_figure(out: Path, seed: int = 0) -> Path:
    """Write fig_2_4_disturbance.png into ``out``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out.mkdir(parents=True, exist_ok=True)
    t, d = disturbance_series(seed=seed)
    fig, ax = plt.subplots(figsize=(8, 4))
    for i, name in enumerate(("pump", "turbine", "stator")):
        ax.plot(t, d[:, i], lw=0.7, label=f"d_{name}")
    ax.axhline(0.25 * 1600, color="k", ls=":", lw=0.8, label="±25 % of 1600 RPM")
    ax.axhline(-0.25 * 1600, color="k", ls=":", lw=0.8)
    ax.set_xlabel("time [s]")
    ax.set_ylabel("disturbance [RPM/s]")
    ax.set_title("Fig. 2.4 equivalent: thesis disturbance (2.46) at 25 % of state RPM")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    return save_figure(fig, out / "fig_2_4_disturbance.png")


def figures_main(argv: Sequence[str]) -> int:
    p = argparse.ArgumentParser(
        prog="plant-emulator figures",
        description="Write a PNG equivalent to the thesis' Figure 2.4 (Figs 2.2-2.3: python -m tcc_tools.validation).",
    )
    p.add_argument("--out", required=True, metavar="DIR")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(list(argv))
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        print(f"plant-emulator: error: --out {out} is not a folder", file=sys.stderr)
        return 2
    print(write_disturbance_figure(out, args.seed))
    return 0
