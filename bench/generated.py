"""Fleets none of the bundled scenarios resemble: every shape, size, spacing, speed, limit, range and law
drawn at random, each trial a scenario written by `formation scenario` and run in process.

    python bench/generated.py [--trials 200] [--first-seed 0] [--jobs 2] [--set KEY=VALUE] [--fault SPEC] [--json OUT]

Trial k draws, from a generator seeded by k: the shape (column, line, wedge, grid, circle), 2-12 robots, a
spacing of 8.5-25 m (the generator refuses slots within 2(D + d) = 8 m), a lead speed of 0.5-4 m/s, v_max
1.5-3 x the lead speed, omega_max 0.5-2 rad/s, an unlimited range (40 %) or 3-8 spacings, starts matched to
slots by least cost (70 %) or as drawn, and FL followers in 30 % of the shapes whose slots all have l != 0
(column, wedge, circle; FL VR tracking needs l != 0), VSS otherwise; 600 s each. A trial passes when it is
contact-free (no pair ever closer than 2D) and converged (every follower within the tolerance of its slot
at the end). A trial in which some robot starts with no chain of neighbours within range to the leader
(`deploy.generate.out_of_reach`) is counted apart: nothing can tell that robot where the reference is. Every
failure is printed with the commands that reproduce it, and with the robots still holding at the end (the
reference lost: a fleet that split by range while forming).

With --turning the leader also turns, at a rate drawn (last, so the other draws stay those of the same seed)
uniformly within +-omega_f: the largest rate at most omega_max / 2 at which every slot moves within 0.9 v_max.
With --parked the leader stands still (the motors as drawn for the drawn lead speed): every slot stands still
and the followers park there (`laws.park`).

With --given-slots the slots are no shape's: each is drawn (after the other draws) uniformly in r within
+-3 spacings and l within -1.5 to 4 spacings, ahead of the leader too, redrawn while it is within 8.5 m of
the leader or of a slot drawn before it, or breaks the law's rule (|r| + l > 0 for VSS); they are ordered by
distance from the leader, and FL takes 30 % of the sets whose every l > 0 (`formation scenario --slot R L ...`
writes them), and the turn of --turning after them, so a seed has the same slots with and without it. A
trial the loader refuses (any rule: a range
that leaves some slot with no chain of slots to the leader's, a slot whose heading the tick overshoots) is
counted apart, as refused, with its seed.

With --scale F the robots are F times the paper's size (D = 3F, d = F, delta = 0.3F) and every length and speed
drawn is F times as large (spacing, lead speed and so v_max, range, the slots, the tolerance 0.5F), the rates
(omega_max, the lead turn) unchanged: the same fleets at another size, which the scenario's default margins
follow (`Body.scale`). The failure lines print `--body` and `--tolerance` then.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).parent))
import numpy as np
from trials import finish, outcome, run_trials

from formation.deploy.generate import SHAPES

FL_SHAPES = ("column", "wedge", "circle")
"""The shapes whose every slot has l != 0."""


def turn_bound(offsets: list[tuple[float, float]], lead: float, v_max: float, omega_max: float) -> float:
    """The largest turn rate (either way, at most omega_max / 2) at which every slot moves within 0.9 v_max."""
    from formation.agents.geometry import slot_speed

    def fits(w: float) -> bool:
        return all(slot_speed(lead, s * w, *o) <= 0.9 * v_max for o in offsets for s in (1, -1))

    low, high = 0.0, 0.5 * omega_max
    if fits(high):
        return high
    for _ in range(40):
        low, high = (0.5 * (low + high), high) if fits(0.5 * (low + high)) else (low, 0.5 * (low + high))
    return low


def given_slots(
    rng: np.random.Generator, followers: int, spacing: float, apart: float = 8.5
) -> list[tuple[float, float]]:
    """Random slots, ahead of the leader too, none within `apart` m of the leader or of another, |r| + l > 0."""
    drawn: list[tuple[float, float]] = []
    while len(drawn) < followers:
        r, l = float(rng.uniform(-3.0, 3.0)) * spacing, float(rng.uniform(-1.5, 4.0)) * spacing
        r, l = round(r, 3), round(l, 3)
        if abs(r) + l > 0.0 and all(math.dist((r, l), p) > apart for p in [(0.0, 0.0), *drawn]):
            drawn.append((r, l))
    return sorted(drawn, key=lambda p: (math.hypot(*p), p))


def trial(job: tuple[Any, ...]) -> dict[str, Any]:
    """One trial: job = (seed, overrides, faults, turning, parked[, given slots[, scale]])."""
    from formation.deploy.generate import GIVEN_SLOTS, FleetSpec, out_of_reach, scenario_toml, slots
    from formation.deploy.scenario import scenario_from_text
    from formation.deploy.simulate import simulate
    from formation.protocol.body import Body
    from formation.protocol.errors import ScenarioError
    from formation.protocol.messages import MODES

    seed, overrides, faults, turning, parked = job[:5]
    given = len(job) > 5 and bool(job[5])
    scale = float(job[6]) if len(job) > 6 else 1.0  # every length and speed drawn, times this; rates unchanged
    rng = np.random.default_rng(np.random.SeedSequence([2026, seed]))
    shape = SHAPES[int(rng.integers(len(SHAPES)))]
    robots = int(rng.integers(2, 13))
    spacing = float(rng.uniform(8.5, 25.0)) * scale
    lead = float(rng.uniform(0.5, 4.0)) * scale
    v_max = float(rng.uniform(1.5, 3.0)) * lead
    omega_max = float(rng.uniform(0.5, 2.0))
    comm_range = math.inf if rng.random() < 0.4 else float(rng.uniform(3.0, 8.0)) * spacing
    assign = "random" if rng.random() < 0.3 else "nearest"
    controller = "fl" if rng.random() < 0.3 and shape in FL_SHAPES else "vss"
    offsets: tuple[tuple[float, float], ...] = ()
    if given:  # drawn where a shape's turn would be: a seed's slots are the same with --turning and without
        offsets = tuple(given_slots(rng, robots - 1, spacing, 8.5 * scale))
        shape = GIVEN_SLOTS
        controller = "fl" if rng.random() < 0.3 and all(l > 0.0 for _, l in offsets) else "vss"
    turn = 0.0
    if turning:
        bound = turn_bound(list(offsets) if given else slots(shape, robots - 1, spacing), lead, v_max, omega_max)
        turn = round(float(rng.uniform(-1.0, 1.0)) * bound, 4)
    spec = FleetSpec(
        shape, robots, spacing, None, seed, v_max=v_max, omega_max=omega_max, lead_speed=0.0 if parked else lead,
        range=comm_range, duration=600.0, assign=assign, lead_turn=turn, offsets=offsets,
        body=Body(3.0 * scale, 1.0 * scale, 0.3 * scale), tolerance=0.5 * scale,
    )  # fmt: skip
    try:
        scenario = scenario_from_text(scenario_toml(spec), f"generated#{seed}", shape, overrides, controller, faults)
    except ScenarioError as error:
        return {"seed": seed, "command": f"formation scenario {spec.command}", "controller": controller,
                "refused": str(error)}  # fmt: skip
    result = simulate(scenario)
    return {
        "seed": seed,
        "command": f"formation scenario {spec.command}",
        "controller": controller,
        "robots": robots,
        "lead_turn": turn,
        "out_of_reach": out_of_reach(scenario),
        "holding_at_end": [
            rid
            for rid, code in zip(result.trajectory.ids, result.trajectory.modes[-1], strict=True)
            if MODES[code] == "hold"
        ],
        **outcome(result, result.summary()),
        "v_max": v_max,
        "wall_time": result.wall_time,
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--trials", type=int, default=200)
    parser.add_argument("--first-seed", type=int, default=0)
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--set", action="append", default=[], help="scenario override for every trial")
    parser.add_argument("--fault", action="append", default=[], help="channel fault for every trial")
    parser.add_argument("--json", help="write every trial's result here")
    parser.add_argument("--turning", action="store_true", help="the leader turns too (see above)")
    parser.add_argument("--parked", action="store_true", help="the leader stands still (see above)")
    parser.add_argument("--given-slots", action="store_true", help="random slots, no shape's (see above)")
    parser.add_argument("--scale", type=float, default=1.0, help="robots of another size (see above)")
    args = parser.parse_args()
    if not (args.scale > 0.0 and math.isfinite(args.scale)):
        parser.error(f"--scale: must be a positive number, got {args.scale:g}")
    if args.turning and args.parked:
        parser.error("--turning and --parked: a leader that turns on the spot is neither")
    started = time.perf_counter()
    jobs = [
        (seed, args.set, args.fault, args.turning, args.parked, args.given_slots, args.scale)
        for seed in range(args.first_seed, args.first_seed + args.trials)
    ]
    results = run_trials(trial, jobs, args.jobs)
    refused = [r for r in results if "refused" in r]
    if refused:
        print(f"refused by the loader: {len(refused)} (seeds {', '.join(str(r['seed']) for r in refused)})")
    results = [r for r in results if "refused" not in r]
    for law in ("vss", "fl"):
        rows = [r for r in results if r["controller"] == law]
        if not rows:
            continue
        linked = [r for r in rows if not r["out_of_reach"]]
        good = sum(r["contacts"] == 0 and r["converged"] for r in linked)
        over = max(r["max_speed"] / r["v_max"] for r in rows)
        print(
            f"{law}: {len(rows)} trials, {len(rows) - len(linked)} with robots out of reach at the start; of the "
            f"{len(linked)} others {good} contact-free and converged ({good / max(1, len(linked)):.1%}); "
            f"contacts in {sum(r['contacts'] > 0 for r in rows)} of all; min separation "
            f"{min(r['min_separation'] for r in rows):.2f} m; worst |v| / v_max {over:.3f}"
        )
    for r in results:
        if r["contacts"] or not r["converged"]:
            off = ", ".join(f"{k} {v:.1f} m" for k, v in sorted(r["off_slot"].items())[:6])
            reach = f", out of reach at the start: {', '.join(r['out_of_reach'])}" if r["out_of_reach"] else ""
            if r["holding_at_end"] and not r["out_of_reach"]:
                reach = f", reference lost (holding at the end): {', '.join(r['holding_at_end'])}"
            print(
                f"  failed: {r['command']} --out t.toml && formation simulate t.toml --controller {r['controller']}: "
                f"contacts {r['contacts']}, off slot: {off}{reach}"
            )
    finish(results, started, args.jobs, args.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
