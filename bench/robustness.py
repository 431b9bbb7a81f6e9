"""Section 5.2 (Figs. 10-12): VSS against the FL baseline under the perturbation (40), over FL gains.

    python bench/robustness.py [--window 100 200] [--gains 0.5 1.0 1.5 2.0]

The paper gives no gain for its feedback-linearization baseline; the comparison depends on it, so this
prints the steady-state means and peak-to-peak amplitudes of dx, dy, dtheta for each FL gain k,
plus the split of (40) into its position and heading parts at the default k. It also measures how much
of the window the VSS law's sliding functions spend outside their boundary layer |S| < epsilon: there
the law's slope is K (0.5), inside it K + Q/epsilon (1.5), so it tells which FL gain is the fair match.
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

from formation.agents.agent import peers_now
from formation.agents.laws import sliding_surface
from formation.deploy.scenario import bundled, load_scenario
from formation.deploy.simulate import simulate
from formation.protocol.wire import decode_observation


def outside_boundary_layer(window: tuple[float, float]) -> tuple[float, float]:
    """Fraction of F1's ticks in the window with |S_1| >= epsilon, and with |S_2| >= epsilon, where S is
    computed exactly as the VSS law sees it: its own pose and R's perturbed broadcast, predicted to now."""
    sc = load_scenario(bundled("robustness"), (), "vss")
    r, l = sc.robot("F1").offset
    surfaces = []

    def sink(key: str, data: bytes, t: float) -> None:
        if key.endswith("/world/F1/obs") and window[0] <= t <= window[1]:
            obs = decode_observation(data)
            (ref,) = [p for p in peers_now(obs.neighbours, obs.t) if p.id == "R"]
            surfaces.append(sliding_surface(obs.pose, (ref.x, ref.y, ref.theta), r, l))

    simulate(sc, sink)
    s = np.abs(np.array(surfaces))
    eps = sc.vss.epsilon
    return float(np.mean(s[:, 0] >= eps)), float(np.mean(s[:, 1] >= eps))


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
    s1, s2 = outside_boundary_layer(window)
    print()
    print(f"VSS sliding functions outside the boundary layer |S| >= epsilon over the window: S1 {s1:.0%}, S2 {s2:.0%}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
