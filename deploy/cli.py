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


def _print_summary(doc: dict[str, Any], as_json: bool) -> None:
    if as_json:
        print(json.dumps(_jsonable(doc)))
    else:
        print(format_summary(doc))


def _scenario_path(args: argparse.Namespace) -> str:
    from deploy.scenario import bundled

    return str(args.scenario if args.scenario is not None else bundled("column"))


def _cmd_simulate(args: argparse.Namespace) -> int:
    from deploy.scenario import load_scenario
    from deploy.simulate import simulate

    window = _window(args.window)
    path = _scenario_path(args)
    scenario = load_scenario(path, args.set or (), args.controller, args.fault or ())
    result = simulate(scenario) if args.out is None else _simulate_to_log(scenario, path, args)
    _print_summary(result.summary(window), args.json)
    return 0


def _simulate_to_log(scenario: Any, path: str, args: argparse.Namespace) -> Any:
    import time
    from pathlib import Path

    from analysis.foxglove import ViewerTap
    from analysis.log import RUN_METADATA, SCENARIO_ATTACHMENT, LogWriter, run_metadata
    from deploy.simulate import simulate
    from protocol.keys import FleetKeys
    from protocol.wire import encode_map
    from world.model import LinkStats

    writer = LogWriter(Path(args.out))
    writer.attach(SCENARIO_ATTACHMENT, Path(path).read_bytes())
    metadata = run_metadata(
        path,
        list(args.set or ()),
        args.controller,
        fleet="default",
        clock="simulate",
        faults=json.dumps(args.fault or []),
    )
    writer.metadata(RUN_METADATA, metadata)
    tap = ViewerTap(writer, scenario.supervisor.D, scenario.supervisor.d)
    keys = FleetKeys()

    def sink(key: str, data: bytes, t: float) -> None:
        now = time.time_ns()
        writer.write(key, data, now, round(t * 1e9))
        tap.feed(key, data, now)

    try:
        result = simulate(scenario, sink, keys)
        stats = LinkStats("simulate", scenario.run.ticks, result.wall_time).as_map()
        writer.write(keys.stats, encode_map("stats", stats), time.time_ns(), round(scenario.run.duration * 1e9))
        return result
    finally:
        writer.finish()


def _cmd_run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from deploy.launch import Launch, default_log_path, run_launch
    from deploy.scenario import load_scenario

    window = _window(args.window)
    path = _scenario_path(args)
    scenario = load_scenario(path, args.set or (), args.controller, args.fault or ())
    out = Path(args.out) if args.out else default_log_path()
    launch = Launch(
        scenario,
        path,
        list(args.set or ()),
        list(args.fault or ()),
        args.controller,
        args.clock,
        out,
        listen=args.listen,
        fleet=args.fleet,
        progress=sys.stderr.isatty() and not args.quiet,
    )
    code, doc = run_launch(launch, window)
    if doc is not None:
        _print_summary(doc, args.json)
    failures = launch.failed_children()
    if failures:
        print(f"formation: error: process failed: {', '.join(failures)}", file=sys.stderr)
    if launch.interrupted:
        print(f"formation: interrupted by {launch.interrupted}; log: {out}", file=sys.stderr)
    elif not args.json:
        print(f"log: {out}")
    return code


def _cmd_agent(args: argparse.Namespace) -> int:
    from agents.node import run_agent
    from deploy.scenario import load_scenario

    scenario = load_scenario(args.scenario, args.set or (), args.controller, args.fault or ())
    scenario.robot(args.id)
    return run_agent(scenario, args.id, args)


def _cmd_world(args: argparse.Namespace) -> int:
    from deploy.scenario import load_scenario
    from world.node import run_world

    scenario = load_scenario(args.scenario, args.set or (), args.controller, args.fault or ())
    return run_world(scenario, args)


def _cmd_record(args: argparse.Namespace) -> int:
    from deploy.record import run_recorder

    if args.scenario is not None:
        from deploy.scenario import load_scenario

        load_scenario(args.scenario, args.set or (), args.controller, args.fault or ())
    return run_recorder(args)


def _ms(seconds: float | None) -> str:
    return "-" if seconds is None else f"{seconds * 1e3:.2f} ms"


def format_analysis(doc: dict[str, Any]) -> str:
    lines = [
        format_summary(doc),
        "",
        f"log {doc['log']['path']}: {doc['log']['messages']} messages, "
        f"{'complete' if doc['log']['complete'] else 'UNFINISHED'}, {doc['log']['invalid']} invalid",
    ]
    lines += ["", f"{'channel':<44}{'messages':>10}"]
    lines += [f"{topic:<44}{c['messages']:>10}" for topic, c in doc["channels"].items()]
    if doc["links"]:
        lines += ["", f"{'robot':<8}{'no cmd':>8}{'latency p50':>14}{'p99':>10}  (observation -> command, log times)"]
        for rid, link in doc["links"].items():
            p50, p99 = link["latency"]["p50"], link["latency"]["p99"]
            lines.append(f"{rid:<8}{link['unanswered_observations']:>8}{_ms(p50):>14}{_ms(p99):>10}")
    lines += ["", "mode timeline"]
    for rid, spans in doc["modes"].items():
        lines.append(f"  {rid:<6} " + ", ".join(f"{s['mode']} {s['from']:.2f}-{s['to']:.2f}" for s in spans))
    lines += ["", f"events ({len(doc['events'])})"]
    for e in doc["events"]:
        a, b = e["pair"]
        lines.append(
            f"  t = {e['time']:8.2f} s  {e['kind']:<8}{a}-{b} at {e['distance']:.2f} m  "
            f"({a}: {e['modes'][a]}, {b}: {e['modes'][b]})"
        )
    return "\n".join(lines)


def _cmd_analyze(args: argparse.Namespace) -> int:
    from analysis.report import analyze

    doc = analyze(args.log, _window(args.window))
    if doc["log"]["warning"]:
        print(f"formation: warning: {doc['log']['warning']}", file=sys.stderr)
    print(json.dumps(_jsonable(doc)) if args.json else format_analysis(doc))
    return 0


def _cmd_plot(args: argparse.Namespace) -> int:
    from pathlib import Path

    from analysis import plot
    from analysis.log import read_run
    from analysis.report import scenario_from_log, trajectory

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    runs = []
    for path in [args.log, *args.more]:
        log = read_run(path)
        scenario = scenario_from_log(log)
        runs.append((Path(path).stem, trajectory(log, scenario), scenario))
    name, traj, scenario = runs[0]
    D, d = scenario.supervisor.D, scenario.supervisor.d
    if args.until is not None:
        traj = traj.until(args.until)
    written = [
        plot.trajectories(traj, D, d, out, f"{scenario.name} ({name})"),
        plot.errors([(n, t) for n, t, _ in runs], _window(args.window), out),
        plot.distances(traj, D, d, out),
        plot.modes(traj, out),
    ]
    if args.gif:
        written.append(plot.animation(traj, D, out))
    for path in written:
        print(path)
    return 0


def _cmd_compare(args: argparse.Namespace) -> int:
    from analysis.report import compare

    doc = compare(args.a, args.b, _window(args.window))
    if args.json:
        print(json.dumps(_jsonable(doc)))
        return 0
    a, b = doc["logs"]
    print(f"A = {a}\nB = {b}\n")
    print(
        f"{'robot':<6}{'axis':<8}{'ideal':>9}{'mean A':>10}{'mean B':>10}{'|err| A/B':>11}"
        f"{'amp A':>9}{'amp B':>9}{'amp A/B':>9}"
    )
    for r in doc["rows"]:
        print(
            f"{r['robot']:<6}{r['axis']:<8}{r['ideal']:>9.3f}{r['mean'][0]:>10.3f}{r['mean'][1]:>10.3f}"
            f" {r['mean_error_ratio']:>10.3g}{r['amplitude'][0]:>9.3f}{r['amplitude'][1]:>9.3f}"
            f" {r['amplitude_ratio']:>8.3g}"
        )
    return 0


def _cmd_verify(args: argparse.Namespace) -> int:
    from analysis.verify import verify

    verdict = verify(args.log, args.set or ())
    checked = ", ".join(f"{rid} {n}" for rid, n in verdict.robots.items())
    if verdict.divergence is not None:
        print(f"verify: DIVERGED at {verdict.divergence}", file=sys.stderr)
        return 1
    if not any(verdict.robots.values()):
        print("verify: nothing to check (no observations with commands in the log)", file=sys.stderr)
        return 1
    skipped = sum(verdict.missing.values())
    print(f"verify: ok, every recorded command recomputed exactly (ticks checked: {checked}; {skipped} unanswered)")
    return 0


def _cmd_repair(args: argparse.Namespace) -> int:
    from analysis.log import repair

    copied, complete = repair(args.log, args.output)
    state = "was already complete" if complete else "was unfinished"
    print(f"repair: {args.log} {state}; wrote {copied} messages to {args.output}")
    return 0


def _cmd_export(args: argparse.Namespace) -> int:
    from analysis.export import export_foxglove

    if not args.foxglove:
        raise ScenarioError("export", "--foxglove", "is the only export format; pass it")
    count = export_foxglove(args.log, args.output)
    print(f"export: {args.output}: the log plus {count} viewer messages (foxglove.SceneUpdate, foxglove.Log)")
    return 0


def _cmd_replay(args: argparse.Namespace) -> int:
    from pathlib import Path

    from analysis.replay import replay

    if not args.speed > 0:
        raise ScenarioError("--speed", "X", f"must be > 0, got {args.speed:g}")
    n = replay(Path(args.log), args.speed, args)
    print(f"replay: published {n} samples")
    return 0


def _cmd_sweep(args: argparse.Namespace) -> int:
    from pathlib import Path

    from deploy.scenario import load_scenario
    from deploy.sweep import heatmap, parse_axis, sweep

    axes = [parse_axis(v) for v in args.vary]
    if not 1 <= len(axes) <= 2:
        raise ScenarioError("--vary", "KIND.KEY", f"give one or two axes, got {len(axes)}")
    if args.trials < 1:
        raise ScenarioError("--trials", "N", f"must be at least 1, got {args.trials}")
    path = _scenario_path(args)
    load_scenario(path, args.set or ())
    doc = sweep(path, axes, args.trials, args.set or ())
    png = heatmap(doc, axes, Path(args.out))
    if args.json:
        print(json.dumps(_jsonable({**doc, "heatmap": str(png)})))
        return 0
    labels = [a.label for a in axes]
    print("".join(f"{label:>16}" for label in labels) + f"{'contact-free':>14}{'converged':>11}{'both':>7}")
    for r in doc["rows"]:
        cells = "".join(f"{r[label]:>16g}" for label in labels)
        print(f"{cells}{100 * r['contact_free']:>13.0f}%{100 * r['converged']:>10.0f}%{100 * r['both']:>6.0f}%")
    print(f"heatmap: {png}")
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
    sim.add_argument("--out", metavar="FILE.mcap", help="also write the run's messages to an MCAP log")
    sim.add_argument("--fault", action="append", metavar="'KIND key=value ...'", help="add a channel fault")
    sim.set_defaults(handler=_cmd_simulate)

    from protocol.transport import add_zenoh_flags

    run = sub.add_parser("run", help="launch recorder, world and one process per robot; print the summary")
    run.add_argument("scenario", nargs="?", help="scenario TOML file (default: the bundled column scenario)")
    run.add_argument("--clock", choices=("lockstep", "realtime"), default="lockstep", help="world clock (lockstep)")
    run.add_argument("--listen", metavar="ENDPOINT", help="the world's endpoint (default: a free loopback port)")
    run.add_argument("--out", metavar="FILE.mcap", help="log file (default: runs/<timestamp>.mcap)")
    run.add_argument("--json", action="store_true", help="print the summary as one JSON document")
    run.add_argument("--controller", choices=("vss", "fl"), help="use this law family for every follower")
    run.add_argument("--window", nargs=2, type=float, metavar=("T0", "T1"), help="steady-state window (s)")
    run.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a dotted scenario key")
    run.add_argument("--fleet", default="default", help="fleet name: keys live under formation/<fleet>")
    run.add_argument("--quiet", action="store_true", help="no live progress line")
    run.add_argument("--fault", action="append", metavar="'KIND key=value ...'", help="add a fault (repeatable)")
    run.set_defaults(handler=_cmd_run)

    swp = sub.add_parser("sweep", help="contact-free and converged rates over a grid of channel faults")
    swp.add_argument("scenario", nargs="?", help="scenario TOML file (default: the bundled column scenario)")
    swp.add_argument("--vary", action="append", required=True, metavar="KIND.KEY=V1,V2,...", help="a grid axis")
    swp.add_argument("--trials", type=int, default=5, help="seeds per grid point (5)")
    swp.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a dotted scenario key")
    swp.add_argument("--out", default="sweep.png", metavar="PNG", help="heatmap file (sweep.png)")
    swp.add_argument("--json", action="store_true")
    swp.set_defaults(handler=_cmd_sweep)

    ana = sub.add_parser("analyze", help="the summary document of a run from its log, plus channels, modes, events")
    ana.add_argument("log", help="MCAP log of a run")
    ana.add_argument("--json", action="store_true", help="print one JSON document")
    ana.add_argument("--window", nargs=2, type=float, metavar=("T0", "T1"), help="steady-state window (s)")
    ana.set_defaults(handler=_cmd_analyze)

    plo = sub.add_parser("plot", help="write the PNGs of a run (and overlay a second log)")
    plo.add_argument("log", help="MCAP log of a run")
    plo.add_argument("more", nargs="*", help="more logs to overlay on the error plot")
    plo.add_argument("--out", required=True, metavar="DIR", help="directory for the PNGs")
    plo.add_argument("--window", nargs=2, type=float, metavar=("T0", "T1"), help="window of the error plot (s)")
    plo.add_argument("--gif", action="store_true", help="also write formation.gif")
    plo.add_argument("--until", type=float, metavar="T", help="draw paths, distances and modes up to T (s)")
    plo.set_defaults(handler=_cmd_plot)

    cmp_ = sub.add_parser("compare", help="Section 5.2's robustness comparison of two logs")
    cmp_.add_argument("a")
    cmp_.add_argument("b")
    cmp_.add_argument("--window", nargs=2, type=float, metavar=("T0", "T1"), help="steady-state window (s)")
    cmp_.add_argument("--json", action="store_true")
    cmp_.set_defaults(handler=_cmd_compare)

    ver = sub.add_parser("verify", help="re-run every robot's controller on its recorded observations")
    ver.add_argument("log")
    ver.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a scenario key first")
    ver.set_defaults(handler=_cmd_verify)

    rep = sub.add_parser("repair", help="write a finished copy of an unfinished (crashed) log")
    rep.add_argument("log")
    rep.add_argument("-o", "--output", required=True, metavar="FIXED.mcap")
    rep.set_defaults(handler=_cmd_repair)

    exp = sub.add_parser("export", help="add viewer channels (foxglove.SceneUpdate, foxglove.Log) to a log")
    exp.add_argument("log")
    exp.add_argument("--foxglove", action="store_true", help="json channels for Foxglove and Lichtblick")
    exp.add_argument("-o", "--output", required=True, metavar="OUT.mcap")
    exp.set_defaults(handler=_cmd_export)

    rpl = sub.add_parser("replay", help="re-publish a log's samples on their keys, with their timing scaled")
    rpl.add_argument("log")
    rpl.add_argument("--speed", type=float, default=1.0, help="time scale (2 = twice as fast)")
    rpl.add_argument("--warmup", type=float, default=0.5, help="seconds to let subscribers connect first")
    add_zenoh_flags(rpl)
    rpl.set_defaults(handler=_cmd_replay)

    for name, handler, text in (
        ("agent", _cmd_agent, "run one robot: observations in, command and broadcast out"),
        ("world", _cmd_world, "run the world: physics, channel model, ground truth"),
        ("record", _cmd_record, "record every sample of the fleet to MCAP"),
    ):
        p = sub.add_parser(name, help=text)
        if name == "agent":
            p.add_argument("--id", required=True, help="the robot's id in the scenario")
            p.add_argument(
                "--world-timeout", type=float, default=3.0, help="seconds without observations before stopping"
            )
        if name == "record":
            p.add_argument("--out", required=True, metavar="FILE.mcap", help="log file to write")
            p.add_argument("--scenario", help="scenario file to attach to the log")
            p.add_argument("--clock", default="", help="the world's clock, noted in the log's metadata")
        else:
            p.add_argument("--scenario", required=True, help="scenario TOML file")
            p.add_argument(
                "--await",
                dest="await_service",
                action="append",
                metavar="SERVICE",
                help="wait for this service (recorder) to be up before starting",
            )
            p.add_argument("--start-timeout", type=float, default=30.0, help="seconds to wait for the others")
        if name == "world":
            p.add_argument("--clock", choices=("lockstep", "realtime"), default="lockstep", help="lockstep")
            p.add_argument(
                "--command-timeout", type=float, default=2.0, help="seconds without a command before a robot is failed"
            )
        p.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a dotted scenario key")
        p.add_argument("--controller", choices=("vss", "fl"), help="use this law family for every follower")
        p.add_argument("--fault", action="append", metavar="'KIND key=value ...'", help="add a fault")
        add_zenoh_flags(p)
        p.set_defaults(handler=handler)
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
