"""The `formation` command line."""

from __future__ import annotations

import argparse
import json
import math
import signal
import sys
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

from formation.protocol.errors import FormationError, Interrupted, ScenarioError
from formation.protocol.stop import STOP, follow_parent

if TYPE_CHECKING:
    from pathlib import Path


def _window(values: Sequence[float] | None) -> tuple[float, float] | None:
    if values is None:
        return None
    lo, hi = float(values[0]), float(values[1])
    if not (math.isfinite(lo) and math.isfinite(hi)) or hi <= lo:
        raise ScenarioError("--window", "T0 T1", f"needs finite T0 < T1, got {lo:g} {hi:g}")
    return lo, hi


def _run_window(values: Sequence[float] | None, ticks: int, dt: float) -> tuple[float, float] | None:
    """`--window` for a run not made yet: it must hold one of the run's ticks, said before the run, not after."""
    window = _window(values)
    if window is not None:
        import numpy as np

        from formation.analysis.metrics import window_ticks

        # The ticks nearest its start, and the run's first and last, decide it (no array of every tick's time).
        first = math.ceil(window[0] / dt)
        near = {min(max(k, 0), ticks - 1) for k in (0, ticks - 1, first - 1, first, first + 1)}
        window_ticks(np.array(sorted(near), dtype=np.float64) * dt, window)  # times as a Trajectory's are
    return window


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
    pair = doc["min_separation_pair"]
    separation = (
        f"{doc['min_separation']:.3f} m ({'-'.join(pair)} at t = {doc['min_separation_time']:.2f} s)" if pair else "-"
    )
    from formation.deploy.scenario import RunParams

    cut = doc["ticks"] < RunParams(doc["duration"], doc["dt"], 0).ticks  # an interrupted run's log
    simulated = f"{doc['ticks'] * doc['dt']:.6g} of " if cut else ""
    lines = [
        f"scenario {doc['scenario']}  controller {doc['controller']}  {simulated}{doc['duration']:g} s simulated "
        f"in {doc['ticks']} ticks of {doc['dt']:g} s, "
        + ("wall time not in the log" if doc["wall_time"] is None else f"{doc['wall_time']:.2f} s wall"),
        f"min separation {separation}  contacts {doc['contacts']}  unsafe {doc['unsafe_time']:.2f} s  "
        f"converged {'yes' if doc['converged'] else 'NO'}",
        "",
        f"{'robot':<8}{'status':<10}{'final err':>11}{'settled':>10}{'switches':>10}{'saturated':>11}  modes used",
    ]
    for rid, r in doc["robots"].items():
        settled = "-" if r["settling_time"] is None else f"{r['settling_time']:.2f}"
        lines.append(
            f"{rid:<8}{r['status']:<10}{r['final_error']:>11.4f}{settled:>10}{r['mode_switches']:>10}"
            f"{r.get('saturated_ticks', 0):>11}  " + ", ".join(r["modes_used"])
        )
    if "missed_ticks" in doc:
        lines.append(_timing_line(doc))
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


def _timing_line(doc: dict[str, Any]) -> str:
    """How the run kept time: its latency, the robot-ticks without their command, the world's late starts."""
    latency, late, lateness = doc["latency"], doc.get("late_latency"), doc.get("publish_lateness")
    line = (
        f"latency p50 {_ms(latency['p50'])}, p99 {_ms(latency['p99'])}  missed robot-ticks {doc['missed_ticks']} "
        f"({doc['missed_on_time']} in ticks started on time, {doc['missed_answered_late']} answered late)  "
        f"late commands {doc['late_commands']}"
    )
    if late:
        line += f" (at most {_ms(late['max'])} after their observation)"
    if lateness:
        line += (
            f"\nworld overruns {doc['overruns']}; observations out after their slot began: p50 "
            f"{_ms(lateness['p50'])}, p99 {_ms(lateness['p99'])}, max {_ms(lateness['max'])}"
        )
    return line


def _print_summary(doc: dict[str, Any], as_json: bool) -> None:
    if as_json:
        print(json.dumps(_jsonable(doc)))
    else:
        print(format_summary(doc))


def _scenario_path(args: argparse.Namespace, installed: str | None = None) -> str:
    """The scenario argument: a file, or the name of a bundled scenario (default: column), found in the
    `installed` copy of formation.deploy if given (the installation a compiled build was restarted from)."""
    from pathlib import Path

    from formation.deploy.scenario import SCENARIO_DIR, bundled, bundled_names

    name = args.scenario if args.scenario is not None else "column"
    if not Path(name).exists():
        names = bundled_names()
        if name in names:
            shipped = Path(installed, SCENARIO_DIR, f"{name}.toml") if installed else None
            return str(shipped if shipped is not None and shipped.is_file() else bundled(name))
        raise ScenarioError(name, "<file>", f"no such file, nor a bundled scenario ({', '.join(names)})")
    return str(name)


def _cmd_simulate(args: argparse.Namespace) -> int:
    installed = _on_engine(args.engine, "simulate", args.argv)  # before the scenario's imports: may run the build
    from formation.deploy.scenario import load_scenario
    from formation.deploy.simulate import refuse_beyond_memory, simulate
    from formation.world.faults import refuse_process_faults

    path = _scenario_path(args, installed)
    scenario = load_scenario(path, args.set or (), args.controller, args.fault or ())
    window = _run_window(args.window, scenario.run.ticks, scenario.run.dt)
    refuse_process_faults(scenario.faults, "simulate")
    refuse_beyond_memory(scenario)  # before --out's log is made (simulate checks it too)
    result = simulate(scenario) if args.out is None else _simulate_to_log(scenario, path, args)
    _print_summary(result.summary(window), args.json)
    return 0


SWITCHED = "FORMATION_SWITCHED_ENGINE"
"""Set in the environment of a command that `_on_engine` runs again on a build: it must then run compiled. Its
value is the folder of the installation's formation.deploy, whose bundled scenarios the command names."""


def _on_engine(wanted: str | None, who: str, argv: Sequence[str] | None) -> str | None:
    """Make this process run the wanted engine: asked for the compiled one while interpreted, it runs the same
    command (`argv`) again on the build (built now if the cache lacks it; `_rerun_from`), once; otherwise it must be
    running it already. Asked for none, it runs compiled if this version's build is cached (`cached_build`),
    interpreted if not: the two give the same numbers, so only the speed depends on the cache. Called as
    `main(argv)` (argv None here), it never switches: the caller's modules stay. Returns the installation's
    formation.deploy folder if this process was run again on a build, else None."""
    import os

    from formation.deploy.compiled import build_for, require_engine

    installed = os.environ.get(SWITCHED)
    # Only the program itself switches: a caller's main(argv) keeps its own modules, and runs the engine it has.
    target = None if installed is not None or argv is None else build_for(wanted)
    if target is not None and argv is not None:
        sys.exit(_rerun_from(target, argv))
    if wanted is None and installed is None:
        return None  # the default: compiled already, or interpreted with no build cached
    hint = (
        "PYTHONPATH holds a compiled build"
        if wanted == "python"
        else "its build did not load compiled"
        if installed is not None
        else "called as main(argv), it runs the engine its caller imported"
    )
    require_engine(wanted or "compiled", who, hint)
    os.environ.pop(SWITCHED, None)  # done: nothing this process starts inherits it
    return installed or None


def _rerun_from(build: Path, argv: Sequence[str]) -> int:
    """This command again, in this process, on the build: every formation module imported so far is forgotten (none
    of the build's was imported yet), the build goes first on the import path, and the build's own `main` runs.
    Restarting the interpreter instead (exec) cost a start-up and the imports again: 0.15-0.2 s of a simulate."""
    import importlib
    import os

    os.environ[SWITCHED] = os.path.dirname(os.path.abspath(__file__))  # the installation's formation.deploy
    for name in [m for m in sys.modules if m == "formation" or m.startswith("formation.")]:
        del sys.modules[name]
    sys.path.insert(0, str(build))
    importlib.invalidate_caches()
    rerun: Any = importlib.import_module("formation.deploy.cli")
    rerun.STOP.install()  # the build's flag takes the signals from here; one that came during the swap is kept:
    rerun.STOP.reason = rerun.STOP.reason or STOP.reason
    return int(rerun.main(argv))


def _simulate_to_log(scenario: Any, path: str, args: argparse.Namespace) -> Any:
    import time
    from pathlib import Path

    from formation.analysis.foxglove import ViewerTap
    from formation.analysis.log import RUN_METADATA, SCENARIO_ATTACHMENT, LogWriter, run_metadata
    from formation.deploy.simulate import simulate
    from formation.protocol.keys import FleetKeys
    from formation.protocol.wire import encode_map
    from formation.world.model import LinkStats

    with LogWriter(Path(args.out)) as writer:
        writer.attach(SCENARIO_ATTACHMENT, Path(path).read_bytes())
        metadata = run_metadata(
            path, list(args.set or ()), args.controller, fleet="default", clock="simulate", faults=args.fault or ()
        )
        writer.metadata(RUN_METADATA, metadata)
        tap = ViewerTap(writer, scenario.body)
        keys = FleetKeys()

        def sink(key: str, data: bytes, t: float) -> None:
            # The signal's flag, not only its Interrupted, ends the run: once in the suite a SIGINT left this loop
            # running (cause not found; Python drops an exception raised where it cannot propagate, a finalizer).
            STOP.check()
            now = time.time_ns()
            writer.write(key, data, now, round(t * 1e9))
            tap.feed(key, data, now)

        result = simulate(scenario, sink, keys)
        stats = LinkStats("simulate", scenario.run.ticks, result.wall_time).as_map()
        writer.write(keys.stats, encode_map("stats", stats), time.time_ns(), round(scenario.run.duration * 1e9))
        return result


def _cmd_run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from formation.deploy.launch import Launch, default_log_path, run_launch
    from formation.deploy.scenario import load_scenario
    from formation.protocol.keys import FleetKeys

    FleetKeys(args.fleet)  # a bad fleet name is bad input, said once, before any process starts
    path = _scenario_path(args)
    scenario = load_scenario(path, args.set or (), args.controller, args.fault or ())
    window = _run_window(args.window, scenario.run.ticks, scenario.run.dt)
    out = Path(args.out) if args.out else default_log_path()
    netns = _namespaces(args, scenario)
    _check_profile(args, scenario.ids)
    _can_write(out)  # the recorder's file, said before any process starts (after the input: it may make a folder)
    compiled = None
    if args.engine == "compiled":
        from formation.deploy.compiled import build

        compiled = build(quiet=False)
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
        profile=args.profile,
        certs=args.certs,
        connect=tuple(args.connect or ()),
        netns=netns,
        build=compiled,
    )
    code, doc = run_launch(launch, window)
    if doc is not None:
        _print_summary(doc, args.json)
    failures = launch.failed_children()
    if failures:
        print(f"formation: error: process failed: {', '.join(failures)}", file=sys.stderr)
    elif doc is None and not STOP:
        print(f"formation: error: {out}: the log holds no ground truth (world/truth): no summary", file=sys.stderr)
    if launch.monitor_error:
        print(f"formation: error: the launcher could not watch the run: {launch.monitor_error}", file=sys.stderr)
    if STOP:
        print(f"formation: interrupted by {STOP.reason}; log: {out}", file=sys.stderr)
    elif not args.json:
        print(f"log: {out}")
    return code


def _namespaces(args: argparse.Namespace, scenario: Any) -> Any:
    """The run's network namespaces (--netns), after checking they can be made; None without the flag."""
    from formation.deploy.netns import Namespaces

    link_down = [f for f in scenario.faults if f.kind == "link-down"]
    if not args.netns:
        if link_down:
            raise ScenarioError("--fault", "link-down", "acts on a namespace's link: it needs --netns")
        return None
    if args.profile == "secure" or args.connect or args.listen:
        raise ScenarioError(
            "--netns", "", "runs its own router on the namespaces' subnet, in the local or hosts profile"
        )
    Namespaces.check()
    return Namespaces()


def _check_profile(args: argparse.Namespace, robots: Sequence[str]) -> None:
    """Bad profile input is said once, before any process starts: every certificate the run needs is checked."""
    from formation.protocol.security import SERVICE_NAMES, load_identity
    from formation.protocol.transport import ZenohOptions

    if args.profile == "local" and args.connect:
        raise ScenarioError("--connect", args.connect[0], "routers are given in the hosts and secure profiles")
    if args.profile != "secure":
        if args.certs:
            raise ScenarioError("--certs", args.certs, "only the secure profile uses certificates")
        return
    if not args.certs:
        raise ScenarioError("--certs", "", "the secure profile needs --certs DIR (write it with formation certs)")
    options = ZenohOptions(profile="secure", certs=args.certs)
    options.endpoints([*(args.connect or ()), *([args.listen] if args.listen else [])], [])
    for name in [*SERVICE_NAMES, *robots]:
        load_identity(args.certs, name)


def _require_engine(args: argparse.Namespace, who: str) -> None:
    if args.engine is not None:
        from formation.deploy.compiled import require_engine

        require_engine(args.engine, who, "formation run --engine starts the world and every robot on the same one")


def _cmd_agent(args: argparse.Namespace) -> int:
    from formation.agents.node import AgentOptions, run_agent
    from formation.deploy.scenario import load_scenario
    from formation.protocol.transport import ZenohOptions

    _require_engine(args, f"robot {args.id}")
    scenario = load_scenario(_scenario_path(args), args.set or (), args.controller)
    options = AgentOptions(
        ZenohOptions.from_args(args, args.id), tuple(args.await_service or ()), args.start_timeout, args.world_timeout
    )
    return run_agent(scenario.agent_config(args.id), options)


def _cmd_world(args: argparse.Namespace) -> int:
    from formation.deploy.scenario import load_scenario
    from formation.protocol.transport import ZenohOptions
    from formation.world.faults import refuse_process_faults
    from formation.world.node import WorldOptions, run_world

    _require_engine(args, "the world")
    scenario = load_scenario(_scenario_path(args), args.set or (), None, args.fault or ())
    # Process faults of the scenario file are the launcher's; given here by flag they could do nothing.
    refuse_process_faults(
        scenario.flag_faults, "world", "takes channel faults only (the launcher acts on the processes)", flagged=True
    )
    options = WorldOptions(
        ZenohOptions.from_args(args, "world"),
        args.clock,
        tuple(args.await_service or ()),
        args.start_timeout,
        args.command_timeout,
        tuple(_held_fault(spec, scenario.ids) for spec in args.hold_fault or ()),
    )
    return run_world(scenario.world_config(), options)


def _held_fault(spec: str, ids: Sequence[str]) -> Any:
    from formation.world.faults import parse_fault_text

    fault = parse_fault_text(spec, "--hold-fault", ids)
    if not fault.holds_lockstep:
        raise ScenarioError("--hold-fault", fault.kind, "is not a process fault a lockstep world waits for")
    return fault


def _cmd_router(args: argparse.Namespace) -> int:
    from formation.deploy.router import run_router
    from formation.protocol.transport import DEFAULT_ENDPOINT, ZenohOptions

    options = ZenohOptions.from_args(args, args.name)
    if options.mode != "router":
        raise ScenarioError("--mode", options.mode, "a router runs in zenoh's router mode (leave --mode out)")
    return run_router(options, args.name, DEFAULT_ENDPOINT)


def _cmd_record(args: argparse.Namespace) -> int:
    from pathlib import Path

    from formation.analysis.log import run_metadata
    from formation.deploy.record import RecordConfig, run_recorder
    from formation.protocol.transport import ZenohOptions

    text, body, path = None, None, ""
    robots: tuple[str, ...] = ()
    if args.scenario is not None:
        from formation.deploy.scenario import load_scenario

        path = _scenario_path(args)
        scenario = load_scenario(path, args.set or (), args.controller, args.fault or ())
        body, robots = scenario.body, scenario.ids
        text = Path(path).read_bytes()
    metadata = run_metadata(
        path, list(args.set or ()), args.controller, fleet=args.fleet, clock=args.clock or "",
        faults=args.fault or (),
    )  # fmt: skip
    config = RecordConfig(Path(args.out), text, metadata, body, robots)
    return run_recorder(config, ZenohOptions.from_args(args, "recorder"))


def _ms(seconds: float | None) -> str:
    return "-" if seconds is None else f"{seconds * 1e3:.2f} ms"


def format_analysis(doc: dict[str, Any]) -> str:
    lines = [
        format_summary(doc),
        "",
        f"log {doc['log']['path']}: {doc['log']['messages']} messages, "
        f"{'complete' if doc['log']['complete'] else 'UNFINISHED'}, {doc['log']['invalid']} invalid"
        + (
            f", {doc['log']['damaged_chunks']} damaged chunks (their messages from the damage on are lost)"
            if doc["log"]["damaged_chunks"]
            else ""
        ),
    ]
    lines += ["", f"{'channel':<44}{'messages':>10}"]
    lines += [f"{topic:<44}{c['messages']:>10}" for topic, c in doc["channels"].items()]
    if doc["links"]:
        header = f"{'robot':<8}{'no cmd':>8}{'late':>6}{'latency p50':>14}{'p99':>10}"
        lines += ["", header + "  (observation published -> command received in its tick, on the world's clock)"]
        for rid, link in doc["links"].items():
            p50, p99 = link["latency"]["p50"], link["latency"]["p99"]
            late = link["late_answers"]
            lines.append(f"{rid:<8}{link['unanswered_observations']:>8}{late:>6}{_ms(p50):>14}{_ms(p99):>10}")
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
    from formation.analysis.report import analyze

    doc = analyze(args.log, _window(args.window))
    if doc["log"]["warning"]:
        print(f"formation: warning: {doc['log']['warning']}", file=sys.stderr)
    print(json.dumps(_jsonable(doc)) if args.json else format_analysis(doc))
    return 0


def _cmd_plot(args: argparse.Namespace) -> int:
    from pathlib import Path

    from formation.analysis import plot
    from formation.analysis.log import read_run
    from formation.analysis.metrics import window_ticks
    from formation.analysis.report import scenario_from_log, trajectory

    if args.until is not None and not (math.isfinite(args.until) and args.until >= 0.0):
        raise ScenarioError("--until", "T", f"must be a time >= 0 (s), got {args.until:g}")
    if args.frames < 1:
        raise ScenarioError("--frames", "N", f"must be a number of frames >= 1, got {args.frames}")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    runs = []
    for path in [args.log, *args.more]:
        log = read_run(path)
        scenario = scenario_from_log(log)
        runs.append((Path(path).stem, trajectory(log, scenario), scenario))
    window = _window(args.window)
    if window is not None:
        for _, run, _ in runs:
            window_ticks(run.times, window)  # every log's, before any figure is written
    name, traj, scenario = runs[0]
    if args.until is not None:
        traj = traj.until(args.until)
    written = [
        plot.trajectories(traj, scenario.body, out, f"{scenario.name} ({name})"),
        plot.errors([(n, t) for n, t, _ in runs], window, out),
        plot.distances(traj, scenario.body, out),
        plot.modes(traj, out),
    ]
    if args.gif:
        written.append(plot.animation(traj, scenario.body, out, args.frames))
    for path in written:
        print(path)
    return 0


def _cmd_compare(args: argparse.Namespace) -> int:
    from formation.analysis.report import compare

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
    from formation.analysis.verify import verify

    verdict = verify(args.log, args.set or ())
    checked = ", ".join(f"{rid} {n}" for rid, n in verdict.robots.items())
    if verdict.divergence is not None:
        print(f"verify: DIVERGED at {verdict.divergence}", file=sys.stderr)
        return 1
    bad = f"; {verdict.undecodable} robot samples did not decode" if verdict.undecodable else ""
    if not any(verdict.robots.values()):
        print(f"verify: nothing to check (no observations with commands in the log{bad})", file=sys.stderr)
        return 1
    skipped = sum(verdict.missing.values())
    counts = f"ticks checked: {checked}; {skipped} unanswered{bad}"
    print(f"verify: ok, every recorded command recomputed exactly ({counts})")
    return 0


def _cmd_repair(args: argparse.Namespace) -> int:
    from formation.analysis.log import repair

    copied, complete = repair(args.log, args.output)
    state = "was already complete" if complete else "was unfinished"
    print(f"repair: {args.log} {state}; wrote {copied} messages to {args.output}")
    return 0


def _cmd_export(args: argparse.Namespace) -> int:
    from formation.analysis.export import export_foxglove

    if not args.foxglove:
        raise ScenarioError("export", "--foxglove", "is the only export format; pass it")
    count = export_foxglove(args.log, args.output)
    print(f"export: {args.output}: the log plus {count} viewer messages (foxglove.SceneUpdate, foxglove.Log)")
    return 0


def _cmd_replay(args: argparse.Namespace) -> int:
    from pathlib import Path

    from formation.analysis.replay import replay
    from formation.protocol.keys import FleetKeys
    from formation.protocol.transport import ZenohOptions

    if not args.speed > 0:
        raise ScenarioError("--speed", "X", f"must be > 0, got {args.speed:g}")
    if args.fleet is not None:
        FleetKeys(args.fleet)
    options = ZenohOptions.from_args(args)
    n = replay(Path(args.log), args.speed, options, args.fleet, args.warmup)
    print(f"replay: published {n} samples")
    return 0


def _cmd_certs(args: argparse.Namespace) -> int:
    from pathlib import Path

    from formation.deploy.certs import write_certs
    from formation.deploy.scenario import load_scenario

    if not args.days > 0:
        raise ScenarioError("--days", str(args.days), "must be > 0")
    robots = load_scenario(_scenario_path(args)).ids
    names = write_certs(Path(args.out), robots, tuple(args.host or ("localhost", "127.0.0.1")), args.days)
    print(f"certs: {args.out}: ca.pem and {len(names)} certificates ({', '.join(names)}), {args.days:g} days")
    return 0


def _cmd_scenario(args: argparse.Namespace) -> int:
    from pathlib import Path

    from formation.deploy.generate import (
        GIVEN_SLOTS,
        FleetSpec,
        given_slots_valid,
        out_of_reach,
        scenario_toml,
        slot_points,
    )
    from formation.deploy.scenario import scenario_from_text
    from formation.protocol.body import Body

    offsets = tuple((r, l) for r, l in args.slot or ())
    if (args.shape is None) == (not offsets):
        neither = "give a --shape or the slots one by one (--slot R L)"
        raise ScenarioError("--shape", "SHAPE", neither + (", not both" if offsets else ""))
    shape = args.shape or GIVEN_SLOTS
    robots = args.robots if args.robots is not None or not offsets else len(offsets) + 1
    if robots is None:
        raise ScenarioError("--robots", "N", f"is needed with --shape {shape}")
    if offsets:
        given_slots_valid(offsets, robots)  # before the spacing is made from them
    if not args.range > 0:
        raise ScenarioError("--range", "R", f"must be > 0, got {args.range:g}")
    if robots < 2:
        raise ScenarioError("--robots", "N", f"needs at least 2 robots (a leader and a follower), got {robots}")
    spacing = args.spacing
    if spacing is None and offsets:
        points = [(0.0, 0.0), *slot_points(offsets)]
        spacing = min(math.dist(p, q) for i, p in enumerate(points) for q in points[i + 1 :])
    if spacing is None:
        raise ScenarioError("--spacing", "S", f"is needed with --shape {shape}")
    if not (math.isfinite(spacing) and spacing > 0):
        raise ScenarioError("--spacing", "S", f"must be finite and > 0, got {spacing:g}")
    v_max, omega_max = args.limits if args.limits else (None, 1.0)
    if v_max is None and not args.lead_speed > 0:
        raise ScenarioError(
            "--limits", "V W", f"are needed with --lead-speed {args.lead_speed:g} (v_max defaults to twice it)"
        )
    body = Body()
    if args.body:
        D, d, delta = args.body
        if not (D > 0 and d >= 0 and delta >= 0):
            raise ScenarioError("--body", "D d DELTA", f"needs D > 0, d >= 0, DELTA >= 0, got {D:g} {d:g} {delta:g}")
        body = Body(D, d, delta)
    if not args.tolerance > 0:
        raise ScenarioError("--tolerance", "T", f"must be > 0, got {args.tolerance:g}")
    if args.limits and not (args.limits[0] > 0 and args.limits[1] > 0):
        raise ScenarioError("--limits", "V W", f"needs V > 0 and W > 0, got {args.limits[0]:g} {args.limits[1]:g}")
    for flag, metavar, value in (("--dt", "DT", args.dt), ("--duration", "DURATION", args.duration)):
        if not (math.isfinite(value) and value > 0):
            raise ScenarioError(flag, metavar, f"must be finite and > 0, got {value:g}")
    _seed_given(args.seed)
    if not math.isfinite(args.lead_turn):
        raise ScenarioError("--lead-turn", "W", f"must be finite, got {args.lead_turn:g}")
    spec = FleetSpec(
        shape, robots, spacing, tuple(args.scatter) if args.scatter else None, args.seed,
        v_max, omega_max, args.lead_speed, args.range, args.duration, args.dt, body, name=Path(args.out).stem,
        assign=args.assign, tolerance=args.tolerance, lead_turn=args.lead_turn, offsets=offsets,
    )  # fmt: skip
    text = scenario_toml(spec)
    written = scenario_from_text(text, args.out, Path(args.out).stem)  # what is written must load
    Path(args.out).write_text(text)
    print(f"scenario: {args.out}: {robots} robots {spec.description}")
    if unlinked := out_of_reach(written):
        print(
            f"scenario: {args.out}: note: {', '.join(unlinked)} start with no chain of neighbours within "
            f"{args.range:g} m linking them to the leader: they hold where they stand until a linked robot "
            "comes in range"
        )
    return 0


def _cmd_compile(args: argparse.Namespace) -> int:
    from formation.deploy.compiled import build

    print(build(quiet=False))
    return 0


def _seed_given(seed: int) -> None:
    if seed < 0:  # numpy's generators take none below 0
        raise ScenarioError("--seed", "SEED", f"must be >= 0, got {seed}")


def _can_write(path: Path) -> None:
    """Raise the OSError that writing `path` would, now: its folder is made, and the file made and removed again,
    or if something is there already (a dangling link too: the write makes its target), left as it is."""
    import os

    if not path.parent.exists():
        path.parent.mkdir(parents=True)
    try:
        made = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL)  # follows no link; fails on anything there
    except FileExistsError:
        if path.exists():  # a file (or a link to one): it must open for writing
            os.close(os.open(path, os.O_WRONLY | os.O_APPEND))
        return
    os.close(made)
    path.unlink()


def _cmd_sweep(args: argparse.Namespace) -> int:
    import time
    from pathlib import Path

    from formation.deploy.compiled import build_for, engine
    from formation.deploy.sweep import dask_executor, heatmap, local_executor, parse_axis, sweep

    axes = [parse_axis(v) for v in args.vary or ()]
    if len(axes) > 2:
        raise ScenarioError("--vary", "KIND.KEY", f"give at most two axes, got {len(axes)}")
    if args.trials < 1:
        raise ScenarioError("--trials", "N", f"must be at least 1, got {args.trials}")
    if args.workers < 1:
        raise ScenarioError("--workers", "N", f"must be at least 1, got {args.workers}")
    _seed_given(args.seed)
    path = _scenario_path(args)
    if axes:
        _can_write(Path(args.out))  # before the trials: a bad --out must not cost the sweep
    if args.scheduler:  # a cluster's workers run their own install, interpreted
        if args.engine == "compiled":
            raise ScenarioError("--engine", "compiled", "runs on local workers only (the cluster runs its own install)")
        chosen, executor = "python", dask_executor(args.scheduler)
    else:
        # By default the engine this process runs, or this version's cached build (the same numbers, faster).
        # Spawned workers inherit this process's path: one running compiled already passes its build on.
        workers_build = build_for(args.engine)
        chosen = args.engine or ("compiled" if workers_build is not None else engine())
        executor = local_executor(args.workers, workers_build)
    started = time.perf_counter()  # after the build: wall_time is the sweep's own
    doc = sweep(path, axes, args.trials, args.set or (), args.seed, executor, chosen, args.fault or ())
    doc["wall_time"] = time.perf_counter() - started
    png = heatmap(doc, axes, Path(args.out)) if axes else None
    if args.json:
        print(json.dumps(_jsonable({**doc, **({"heatmap": str(png)} if png else {})})))
        return 0
    labels = [a.label for a in axes]
    print("".join(f"{label:>16}" for label in labels) + f"{'contact-free':>22}{'converged':>22}{'both':>22}")
    for r in doc["rows"]:
        cells = "".join(f"{r[label]:>16g}" for label in labels)
        rates = "".join(
            f"{100 * r[key]:>7.1f}% [{100 * r[key + '_95'][0]:4.1f}, {100 * r[key + '_95'][1]:5.1f}]"
            for key in ("contact_free", "converged", "both")
        )
        print(cells + rates)
    print(
        f"{doc['trials']} random starts per row (seed {doc['seed']}), 95 % Wilson intervals, {doc['wall_time']:.1f} s"
    )
    if png:
        print(f"heatmap: {png}")
    return 0


def _parents() -> dict[str, argparse.ArgumentParser]:
    """Option groups shared by several commands, with their choices taken from the code's own constants."""
    from formation.agents.agent import CONTROLLERS
    from formation.protocol.messages import CLOCKS
    from formation.protocol.transport import SERVICES, add_zenoh_flags
    from formation.world.faults import KINDS

    def parent() -> argparse.ArgumentParser:
        return argparse.ArgumentParser(add_help=False)

    edits = parent()
    edits.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a dotted scenario key")
    controller = parent()
    controller.add_argument("--controller", choices=CONTROLLERS, help="use this law family for every follower")
    faults = parent()
    faults.add_argument(
        "--fault", action="append", metavar="'KIND key=value ...'", help=f"add a fault: {', '.join(KINDS)}"
    )
    summary = parent()
    summary.add_argument("--json", action="store_true", help="print one JSON document")
    summary.add_argument("--window", nargs=2, type=float, metavar=("T0", "T1"), help="steady-state window (s)")
    clock = parent()
    clock.add_argument("--clock", choices=CLOCKS, default=CLOCKS[0], help=f"world clock ({CLOCKS[0]})")
    start = parent()
    start.add_argument(
        "--await",
        dest="await_service",
        action="append",
        choices=SERVICES,
        metavar="SERVICE",
        help=f"wait for this service ({' or '.join(SERVICES)}) to be up before starting (repeatable)",
    )
    start.add_argument("--start-timeout", type=float, default=30.0, help="seconds to wait for the others (30)")
    zenoh = parent()
    add_zenoh_flags(zenoh)
    scenario_file = parent()
    scenario_file.add_argument("scenario", nargs="?", help="scenario TOML file (default: the bundled column scenario)")
    return {
        "edits": edits, "controller": controller, "faults": faults, "summary": summary, "clock": clock,
        "start": start, "zenoh": zenoh, "scenario": scenario_file,
    }  # fmt: skip
    # (argparse shares a parent's actions with every parser built from it: build_parser asks for a fresh set
    # per command, so that one command's set_defaults cannot change another's defaults.)


def build_parser() -> argparse.ArgumentParser:
    from formation.deploy.compiled import ENGINES
    from formation.protocol.messages import CLOCKS
    from formation.protocol.transport import add_fleet_flag, add_profile_flags

    parser = argparse.ArgumentParser(prog="formation", description=__doc__)
    # Commands that compute and may be abandoned at any point; the process commands manage their own waits.
    parser.set_defaults(interruptible=True)
    sub = parser.add_subparsers(dest="command", required=True)

    def command(name: str, help: str, *parents: str) -> argparse.ArgumentParser:
        fresh = _parents()
        return sub.add_parser(name, help=help, parents=[fresh[p] for p in parents])

    sim = command(
        "simulate", "run a scenario in this process and print its summary",
        "scenario", "controller", "summary", "edits", "faults",
    )  # fmt: skip
    sim.add_argument("--out", metavar="FILE.mcap", help="also write the run's messages to an MCAP log")
    sim.add_argument(
        "--engine", choices=ENGINES,
        help="compiled: the same core compiled by mypyc (built once into the cache); python: interpreted; default: "
        "compiled if `formation compile` has built these sources (or PYTHONPATH holds a build), else interpreted",
    )  # fmt: skip
    sim.set_defaults(handler=_cmd_simulate)

    run = command(
        "run", "launch recorder, world and one process per robot; print the summary",
        "scenario", "clock", "controller", "summary", "edits", "faults",
    )  # fmt: skip
    run.add_argument(
        "--listen",
        metavar="ENDPOINT",
        help="the router's endpoint, where outside clients connect (default: a free loopback port)",
    )
    run.add_argument(
        "--connect",
        action="append",
        metavar="ENDPOINT",
        help="use these routers instead of starting one (hosts, secure); clients fail over between them",
    )
    run.add_argument("--out", metavar="FILE.mcap", help="log file (default: runs/<timestamp>.mcap)")
    add_fleet_flag(run)
    add_profile_flags(run)
    run.add_argument("--quiet", action="store_true", help="no live progress line")
    run.add_argument(
        "--netns", action="store_true", help="every process in its own network namespace, linked by veths (root)"
    )
    run.add_argument(
        "--engine", choices=ENGINES, default="python",
        help="compiled: the world and the robots run the same core compiled by mypyc, built once into the cache "
        "(default: python, so that a run's timing does not depend on what the cache holds)",
    )  # fmt: skip
    run.set_defaults(handler=_cmd_run, interruptible=False)

    from formation.deploy.generate import SHAPES

    gen = sub.add_parser("scenario", help="write a complete scenario for a formation shape from random starts")
    gen.add_argument("--shape", choices=SHAPES, help="the slots' shape (or give them one by one with --slot)")
    gen.add_argument(
        "--slot", action="append", nargs=2, type=float, metavar=("R", "L"),
        help="a follower's slot (r to the right of the leader, l behind it), in priority order (repeatable)",
    )  # fmt: skip
    gen.add_argument("--robots", type=int, metavar="N", help="robots, the leader included (with --slot: slots + 1)")
    gen.add_argument(
        "--spacing", type=float, metavar="S",
        help="metres between neighbouring slots (with --slot it only sizes the start box: the slots' nearest pair)",
    )  # fmt: skip
    gen.add_argument("--scatter", nargs=2, type=float, metavar=("W", "H"), help="start box (m), centred on the slots")
    gen.add_argument("--seed", type=int, default=0, help="seed of the start poses (0)")
    gen.add_argument("--limits", nargs=2, type=float, metavar=("V", "W"), help="v_max, omega_max (2 x lead speed, 1)")
    gen.add_argument("--lead-speed", type=float, default=2.5, help="the leader's speed (2.5 m/s)")
    gen.add_argument(
        "--lead-turn", type=float, default=0.0, metavar="W", help="the leader's turn rate (rad/s; 0: a straight line)"
    )
    gen.add_argument("--range", type=float, default=math.inf, help="communication range (m; inf)")
    gen.add_argument("--duration", type=float, default=600.0, help="simulated seconds (600)")
    gen.add_argument("--dt", type=float, default=0.05, help="time step (0.05 s)")
    gen.add_argument(
        "--assign", choices=("nearest", "random"), default="nearest",
        help="starts to slots: least total squared distance (nearest), or as drawn (random)",
    )  # fmt: skip
    gen.add_argument(
        "--body", nargs=3, type=float, metavar=("D", "d", "DELTA"),
        help="body radius, clearance and l-l margin (m; the paper's 3 1 0.3)",
    )  # fmt: skip
    gen.add_argument("--tolerance", type=float, default=0.5, help="converged within this of the slot (0.5 m)")
    gen.add_argument("--out", required=True, metavar="FILE.toml")
    gen.set_defaults(handler=_cmd_scenario)

    crt = command("certs", "write a CA and a certificate per process of a fleet (secure profile)")
    crt.add_argument("--out", required=True, metavar="DIR", help="the certificate directory")
    crt.add_argument("--scenario", help="the fleet's scenario: one certificate per robot id (default: column)")
    crt.add_argument(
        "--host", action="append", metavar="NAME_OR_IP",
        help="a host name or address the processes are reached at (repeatable; default localhost and 127.0.0.1)",
    )  # fmt: skip
    crt.add_argument("--days", type=float, default=365.0, help="validity (365 days)")
    crt.set_defaults(handler=_cmd_certs)

    cmp = sub.add_parser(
        "compile",
        help="build the compiled engine (mypyc) once and print its directory, for PYTHONPATH",
        description="Builds the per-tick core (deploy/compiled.py: CORE) from this installation's own sources and "
        "prints the directory; `PYTHONPATH=$(formation compile) formation simulate` then runs it compiled.",
    )
    cmp.set_defaults(handler=_cmd_compile)

    swp = command(
        "sweep", "contact-free and converged rates from random starts, over a grid of faults",
        "scenario", "edits", "faults",
    )  # fmt: skip
    swp.add_argument("--vary", action="append", metavar="KIND.KEY=V1,V2,...", help="a grid axis (at most two)")
    swp.add_argument("--trials", type=int, default=20, help="random starts per grid point (20)")
    swp.add_argument("--seed", type=int, default=0, help="seed of the starts and of the runs (0)")
    swp.add_argument("--workers", type=int, default=2, help="local worker processes (2)")
    swp.add_argument("--scheduler", metavar="ADDRESS", help="run on a Dask cluster (tcp://HOST:8786)")
    swp.add_argument(
        "--engine", choices=ENGINES,
        help="compiled: the same core compiled by mypyc, built once into the cache (default: compiled if "
        "`formation compile` has built these sources or a build is on PYTHONPATH, else python; python on a cluster)",
    )  # fmt: skip
    swp.add_argument("--out", default="sweep.png", metavar="PNG", help="heatmap file, with --vary (sweep.png)")
    swp.add_argument("--json", action="store_true", help="print one JSON document")
    swp.set_defaults(handler=_cmd_sweep)

    ana = command("analyze", "the summary document of a run from its log, plus channels, modes, events", "summary")
    ana.add_argument("log", help="MCAP log of a run")
    ana.set_defaults(handler=_cmd_analyze)

    plo = sub.add_parser("plot", help="write the PNGs of a run (and overlay a second log)")
    plo.add_argument("log", help="MCAP log of a run")
    plo.add_argument("more", nargs="*", help="more logs to overlay on the error plot")
    plo.add_argument("--out", required=True, metavar="DIR", help="directory for the PNGs")
    plo.add_argument("--window", nargs=2, type=float, metavar=("T0", "T1"), help="window of the error plot (s)")
    plo.add_argument("--gif", action="store_true", help="also write formation.gif")
    plo.add_argument("--frames", type=int, default=120, metavar="N", help="frames of the gif, at 15 a second (120)")
    plo.add_argument("--until", type=float, metavar="T", help="draw paths, distances and modes up to T (s)")
    plo.set_defaults(handler=_cmd_plot)

    cmp_ = command("compare", "Section 5.2's robustness comparison of two logs", "summary")
    cmp_.add_argument("a")
    cmp_.add_argument("b")
    cmp_.set_defaults(handler=_cmd_compare)

    ver = command("verify", "re-run every robot's controller on its recorded observations", "edits")
    ver.add_argument("log")
    ver.set_defaults(handler=_cmd_verify)

    rep = sub.add_parser("repair", help="write a finished copy of an unfinished (crashed) log")
    rep.add_argument("log")
    rep.add_argument("-o", "--output", required=True, metavar="FIXED.mcap")
    rep.set_defaults(handler=_cmd_repair)

    exp = sub.add_parser("export", help="add viewer channels (foxglove.SceneUpdate, foxglove.Log) to a log")
    exp.add_argument("log")
    exp.add_argument("--foxglove", action="store_true", required=True, help="json channels for Foxglove/Lichtblick")
    exp.add_argument("-o", "--output", required=True, metavar="OUT.mcap")
    exp.set_defaults(handler=_cmd_export)

    rpl = command("replay", "re-publish a log's samples on their keys, with their timing scaled", "zenoh")
    rpl.add_argument("log")
    rpl.add_argument("--speed", type=float, default=1.0, help="time scale (2 = twice as fast)")
    rpl.add_argument("--warmup", type=float, default=0.5, help="seconds to let subscribers connect first")
    rpl.set_defaults(handler=_cmd_replay, fleet=None, interruptible=False)

    agent = command("agent", "run one robot: observations in, command and broadcast out", "edits", "controller",
                    "start", "zenoh")  # fmt: skip
    agent.add_argument("--id", required=True, help="the robot's id in the scenario")
    agent.add_argument("--scenario", required=True, help="scenario TOML file, or a bundled scenario's name")
    agent.add_argument("--world-timeout", type=float, default=3.0, help="seconds without observations before v = 0")
    agent.add_argument("--engine", choices=ENGINES, help="refuse to start unless running this engine")
    agent.set_defaults(handler=_cmd_agent, interruptible=False)

    world = command("world", "run the world: physics, channel model, ground truth", "edits", "faults", "clock",
                    "start", "zenoh")  # fmt: skip
    world.add_argument("--scenario", required=True, help="scenario TOML file, or a bundled scenario's name")
    world.add_argument(
        "--command-timeout", type=float, default=2.0, help="seconds without a command before a robot is failed"
    )
    world.add_argument("--engine", choices=ENGINES, help="refuse to start unless running this engine")
    world.add_argument(
        "--hold-fault",
        action="append",
        metavar="'KIND key=value ...'",
        help="lockstep: hold at this process fault's tick until the launcher's fault event says it is done",
    )
    world.set_defaults(handler=_cmd_world, interruptible=False)

    rec = command("record", "record every sample of the fleet to MCAP", "edits", "controller", "faults", "zenoh")
    rec.add_argument("--out", required=True, metavar="FILE.mcap", help="log file to write")
    rec.add_argument("--scenario", help="scenario file (or bundled scenario's name) to attach to the log")
    rec.add_argument("--clock", choices=CLOCKS, help="the world's clock, noted in the metadata")
    rec.set_defaults(handler=_cmd_record, interruptible=False)

    rtr = command("router", "a zenoh router: the hub the other processes connect to", "zenoh")
    rtr.add_argument("--name", default="router", help="its name in the roster (router)")
    rtr.set_defaults(handler=_cmd_router, interruptible=False, mode="router")
    return parser


def _early_build(words: Sequence[str]) -> Path | None:
    """The cached build a `simulate` given no engine runs on, found before the parser, whose imports of the
    interpreted core would be wasted on it; None unless the words are `simulate ...` with none that could name an
    engine (`--engine`, abbreviated or not) or ask for help. The parser's way (`_on_engine`) decides every other
    case, the same way."""
    if not words or words[0] != "simulate" or any(w.startswith(("--e", "-h", "--h")) for w in words[1:]):
        return None
    import os

    from formation.deploy.compiled import build_for

    return None if SWITCHED in os.environ else build_for(None)


def main(argv: Sequence[str] | None = None) -> int:
    STOP.install()
    words = list(sys.argv[1:] if argv is None else argv)
    early = _early_build(words) if argv is None else None  # a caller's main(argv) never switches: `_on_engine`
    if early is not None:
        return _rerun_from(early, words)
    parser = build_parser()
    args = parser.parse_args(argv)
    args.argv = words if argv is None else None  # what a command run again on a build runs; None: called, stays
    # Started by `formation run`: end with it. The recorder is asked to finish its file, the rest just stop.
    follow_parent(signal.SIGTERM if args.command == "record" else signal.SIGKILL)
    try:
        if args.interruptible:
            with STOP.interruptible():
                code: int = args.handler(args)
        else:
            code = args.handler(args)
    except FormationError as exc:
        print(f"formation: error: {exc}", file=sys.stderr)
        return exc.exit_code
    except Interrupted as exc:
        print(f"formation: interrupted by {exc}", file=sys.stderr)
        return Interrupted.exit_code
    except BrokenPipeError:
        # The reader went away (formation simulate | head): not an error of ours.
        sys.stderr.close()
        return 0
    except OSError as exc:  # the machine refused a file or folder (one that cannot be created, a full disk)
        print(f"formation: error: {f'{exc.filename}: ' if exc.filename else ''}{exc.strerror or exc}", file=sys.stderr)
        return 1
    return 130 if STOP else code


if __name__ == "__main__":
    sys.exit(main())
