"""The `formation` command line."""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Sequence
from typing import Any

from protocol.errors import FormationError, ScenarioError


def _window(values: Sequence[float] | None) -> tuple[float, float] | None:
    if values is None:
        return None
    lo, hi = float(values[0]), float(values[1])
    if not (math.isfinite(lo) and math.isfinite(hi)) or hi <= lo:
        raise ScenarioError("--window", "T0 T1", f"needs finite T0 < T1, got {lo:g} {hi:g}")
    return lo, hi


def _jsonable(value: Any) -> Any:
    """JSON has no inf/nan: write them as null so every consumer can parse the document."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    return value


def format_summary(doc: dict[str, Any]) -> str:
    """The human summary table printed by simulate, run and analyze."""
    lines = [
        f"scenario {doc['scenario']}  controller {doc['controller']}  {doc['duration']:g} s simulated "
        f"in {doc['ticks']} ticks of {doc['dt']:g} s, {doc['wall_time']:.2f} s wall",
        f"min separation {doc['min_separation']:.3f} m ({'-'.join(doc['min_separation_pair'])} at "
        f"t = {doc['min_separation_time']:.2f} s)  contacts {doc['contacts']}  unsafe {doc['unsafe_time']:.2f} s  "
        f"converged {'yes' if doc['converged'] else 'NO'}",
        "",
        f"{'robot':<8}{'status':<8}{'final err':>11}{'settled':>10}{'switches':>10}  modes used",
    ]
    for rid, r in doc["robots"].items():
        settled = "-" if r["settling_time"] is None else f"{r['settling_time']:.2f}"
        lines.append(
            f"{rid:<8}{r['status']:<8}{r['final_error']:>11.4f}{settled:>10}{r['mode_switches']:>10}  "
            + ", ".join(r["modes_used"])
        )
    if doc.get("steady"):
        lines += [
            "",
            f"{'steady':<8}{'dx mean':>10}{'dx amp':>9}{'dy mean':>10}{'dy amp':>9}{'dth mean':>10}{'dth amp':>9}",
        ]
        for rid, s in doc["steady"].items():
            lines.append(
                f"{rid:<8}{s['dx']['mean']:>10.4f}{s['dx']['amplitude']:>9.4f}{s['dy']['mean']:>10.4f}"
                f"{s['dy']['amplitude']:>9.4f}{s['dtheta']['mean']:>10.4f}{s['dtheta']['amplitude']:>9.4f}"
            )
    return "\n".join(lines)


def _cmd_simulate(args: argparse.Namespace) -> int:
    from deploy.scenario import bundled, load_scenario
    from deploy.simulate import simulate

    window = _window(args.window)
    path = args.scenario if args.scenario is not None else bundled("column")
    scenario = load_scenario(path, args.set or (), args.controller)
    result = simulate(scenario)
    doc = result.summary(window)
    if args.json:
        print(json.dumps(_jsonable(doc)))
    else:
        print(format_summary(doc))
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="formation", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    sim = sub.add_parser("simulate", help="run a scenario in this process and print its summary")
    sim.add_argument("scenario", nargs="?", help="scenario TOML file (default: the bundled column scenario)")
    sim.add_argument("--controller", choices=("vss", "fl"), help="use this law family for every follower")
    sim.add_argument("--json", action="store_true", help="print the summary as one JSON document")
    sim.add_argument("--window", nargs=2, type=float, metavar=("T0", "T1"), help="steady-state window (s)")
    sim.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a dotted scenario key")
    sim.set_defaults(handler=_cmd_simulate)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        code: int = args.handler(args)
    except FormationError as exc:
        print(f"formation: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:
        # The reader went away (formation simulate | head): not an error of ours.
        sys.stderr.close()
        return 0
    return code


if __name__ == "__main__":
    sys.exit(main())
