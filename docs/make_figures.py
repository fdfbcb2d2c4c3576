"""Regenerate the figures under docs/figures/ for the three paper scenarios.

    python docs/make_figures.py

For each of missions/paper_scenario{1,2,3}.yaml: simulate Table 1's designs 1-4 and traditional
ILC (``gcs-ilc simulate --set ilc.compensator...``) into a temporary folder, then write

- ``scenarioN-error-norms.png``      the error norms of the five runs overlaid (the paper's Fig. 4)
- ``scenarioN-tracking-design1.png`` reference vs response with design 1 (Fig. 5)
- ``scenarioN-errors-design1.png``   the tracking error with design 1 (Fig. 6)
- ``scenarioN-spectrum-design1.png`` the error spectrum of the converged trials against Q

and, for scenario 1, the design's Bode plots ``bode-P-Q-L.png`` (Fig. 2) and
``bode-Lambda-Gamma-Omega.png`` (Fig. 7). Nothing but the PNGs is kept.
"""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

from gcs_ilc import plots
from gcs_ilc.cli import main
from gcs_ilc.mission import load_mission

ROOT = Path(__file__).resolve().parent.parent
OUT = ROOT / "docs" / "figures"
VARIANTS = {
    "design1": ["ilc.compensator.design=1"],
    "design2": ["ilc.compensator.design=2"],
    "design3": ["ilc.compensator.design=3"],
    "design4": ["ilc.compensator.design=4"],
    "TILC": ["ilc.compensator=none"],
}


def simulate(mission: Path, overrides: list[str], out: Path) -> Path:
    args = ["simulate", str(mission), "--out", str(out), "--quiet"]
    for o in overrides:
        args += ["--set", o]
    code = main(args)
    if code != 0:
        raise SystemExit(f"simulate {mission.name} {overrides}: exit {code}")
    return out


def make_figures(out: Path = OUT) -> list[Path]:
    out.mkdir(parents=True, exist_ok=True)
    written = []
    with tempfile.TemporaryDirectory(prefix="gcs-ilc-figures-") as tmp:
        for n in (1, 2, 3):
            mission = ROOT / "missions" / f"paper_scenario{n}.yaml"
            runs = {
                name: simulate(mission, sets, Path(tmp) / f"scenario{n}" / name)
                for name, sets in VARIANTS.items()
            }
            views = {name: plots.load_run(p) for name, p in runs.items()}
            d1 = views["design1"]
            figures = {
                f"scenario{n}-error-norms": plots.make_overlay_figure(views.values()),
                f"scenario{n}-tracking-design1": plots.make_tracking_figure(d1),
                f"scenario{n}-errors-design1": plots.make_error_figure(d1),
                f"scenario{n}-spectrum-design1": plots.make_spectrum_figure(d1),
            }
            for stem, fig in figures.items():
                written.append(plots.save_figure(fig, out / f"{stem}.png"))
        written += plots.design_bode_plots(
            load_mission(ROOT / "missions" / "paper_scenario1.yaml"), out
        )
    return written


if __name__ == "__main__":
    for p in make_figures():
        print(f"{p.relative_to(ROOT)}  {p.stat().st_size // 1024} KB")
    sys.exit(0)
