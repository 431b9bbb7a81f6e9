"""Section 5.2 (Figs. 10-12): VSS against the FL baseline under the perturbation (40), over FL gains.

    python bench/robustness.py [--window 100 200] [--gains 0.5 1.0 1.5 2.0]

The paper gives no gain for its feedback-linearization baseline; the comparison depends on it, so this
prints the steady-state means and peak-to-peak amplitudes of dx, dy, dtheta for each FL gain k,
plus the split of (40) into its position and heading parts at the default k.
"""

from __future__ import annotations

import argparse
import sys

from deploy.scenario import bundled, load_scenario
from deploy.simulate import simulate

IDEAL = {"dx": 15.0, "dy": 10.0, "dtheta": 0.0}


def row(label: str, steady: dict[str, dict[str, float]]) -> str:
    cells = [f"{steady[a]['mean']:.3f} / {steady[a]['amplitude']:.3f}" for a in ("dx", "dy", "dtheta")]
    return f"| {label} | " + " | ".join(cells) + " |"


def run(controller: str, window: tuple[float, float], *overrides: str) -> dict[str, dict[str, float]]:
    sc = load_scenario(bundled("robustness"), overrides, controller)
    steady: dict[str, dict[str, float]] = simulate(sc).summary(window)["steady"]["F1"]
    return steady


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--window", nargs=2, type=float, default=(100.0, 200.0))
    parser.add_argument("--gains", nargs="+", type=float, default=[0.5, 1.0, 1.5, 2.0])
    args = parser.parse_args()
    window = (args.window[0], args.window[1])
    print("| law | dx mean / amplitude | dy mean / amplitude | dθ mean / amplitude |")
    print("|---|---|---|---|")
    print(row("vss (paper gains)", run("vss", window)))
    for k in args.gains:
        print(row(f"fl, k = {k:g}", run("fl", window, f"gains.fl.k=[{k}, {k}]")))
    print()
    print("| perturbation part | vss dx / dy / dθ amplitude | fl (k = 1.5) dx / dy / dθ amplitude |")
    print("|---|---|---|")
    for label, amp in (
        ("position only (0.5, 0.5, 0)", "[0.5, 0.5, 0.0]"),
        ("heading only (0, 0, 0.2)", "[0.0, 0.0, 0.2]"),
    ):
        v = run("vss", window, f"channel.perturbation.R.amplitude={amp}")
        f = run("fl", window, f"channel.perturbation.R.amplitude={amp}")
        fmt = lambda s: " / ".join(f"{s[a]['amplitude']:.3f}" for a in ("dx", "dy", "dtheta"))  # noqa: E731
        print(f"| {label} | {fmt(v)} | {fmt(f)} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
