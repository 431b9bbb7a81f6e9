"""The log tools on real logs: analyze, verify, repair, compare, plot, export, replay, and an outside checker."""

from __future__ import annotations

import contextlib
import json
import subprocess
import sys
import tempfile
from collections.abc import Iterator
from pathlib import Path

import jsonschema
import PIL.Image
import pytest
from mcap.reader import make_reader
from mcap.records import Attachment, Metadata

from formation.analysis.foxglove import LOG_SCHEMA, LOG_TOPIC, SCENE_PERIOD, SCENE_SCHEMA, SCENE_TOPIC
from formation.analysis.log import LogRecords, LogWriter, read_run, segment_path
from formation.analysis.report import analyze
from formation.deploy.scenario import bundled
from formation.deploy.simulate import simulate
from formation.protocol.wire import encode_map
from tests.conftest import CLI, Fleet, scenario

pytestmark = pytest.mark.process
COLUMN = str(bundled("column"))
DURATION = 30.0
SHORT = ("--set", f"run.duration={DURATION:g}")
TICKS = round(DURATION / scenario("column").run.dt)


def cli(*args: str, timeout: float = 300) -> subprocess.CompletedProcess[str]:
    return subprocess.run([*CLI, *args], capture_output=True, text=True, timeout=timeout)


def at_once(*argvs: list[str], timeout: float = 300) -> list[subprocess.CompletedProcess[str]]:
    """Run the commands side by side (2 cores); each one's stdout and stderr together, as its stdout."""
    with contextlib.ExitStack() as stack:
        started = []
        for argv in argvs:
            out = stack.enter_context(tempfile.TemporaryFile("w+"))
            started.append((subprocess.Popen(argv, stdout=out, stderr=subprocess.STDOUT, text=True), out))
            stack.callback(started[-1][0].wait)
            stack.callback(started[-1][0].kill)  # runs first: one still running when a wait fails is ended
        done = []
        for proc, out in started:
            code = proc.wait(timeout)
            out.seek(0)
            done.append(subprocess.CompletedProcess(proc.args, code, out.read(), ""))
    return done


def doctors(*paths: object) -> list[subprocess.CompletedProcess[str]]:
    """pymcap-cli's `doctor`, an MCAP checker nobody here wrote, on every file at once (9 s for a 30 s log)."""
    exe = Path(sys.executable).parent / "pymcap-cli"
    return at_once(*([str(exe) if exe.exists() else "pymcap-cli", "doctor", str(path)] for path in paths))


def without_wall_time(doc: dict[str, object]) -> dict[str, object]:
    return {k: v for k, v in doc.items() if k != "wall_time"}


@pytest.fixture(scope="module")
def logs(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, object]]:
    """A simulate --out log and a lockstep run --out log of the same 30 s column run, and simulate's summary."""
    tmp = tmp_path_factory.mktemp("logs")
    sim = cli("simulate", COLUMN, *SHORT, "--json", "--out", str(tmp / "sim.mcap"))
    assert sim.returncode == 0, sim.stderr
    fleet = Fleet("treport" + str(abs(hash(str(tmp))) % 10**6))
    try:
        run = fleet.cli(
            "run", COLUMN, *SHORT, "--json", "--quiet", "--out", str(tmp / "run.mcap"), "--fleet", fleet.name
        )
        _, err = run.communicate(timeout=300)
        assert run.returncode == 0, err
    finally:
        fleet.cleanup()
    yield {"dir": tmp, "sim": tmp / "sim.mcap", "run": tmp / "run.mcap", "summary": json.loads(sim.stdout)}


@pytest.mark.parametrize("which", ["sim", "run"])
def test_analyze_gives_simulate_metrics_from_the_log_alone(logs: dict[str, object], which: str) -> None:
    doc = analyze(logs[which])  # type: ignore[arg-type]
    expected = without_wall_time(logs["summary"])  # type: ignore[arg-type]
    assert {k: doc[k] for k in expected} == expected
    assert doc["log"]["complete"] and doc["log"]["truth_ticks_missing"] == 0
    truth_topics = [t for t in doc["channels"] if t.endswith("/world/truth")]
    assert len(truth_topics) == 1 and doc["channels"][truth_topics[0]]["messages"] == TICKS
    # Each robot's mode timeline is the run of its own mode-switch events, one span more than switches.
    switches = [e for e in read_run(logs[which]).events if e.kind == "mode"]  # type: ignore[arg-type]
    for rid, spans in doc["modes"].items():
        assert len(spans) == doc["robots"][rid]["mode_switches"] + 1
        starts = [e.t for e in switches if e.robot == rid and not e.detail.startswith("hold -> hold")]
        assert [s["from"] for s in spans[1:]] == pytest.approx(starts[: len(spans) - 1]), rid
    link = doc["links"]["F1"]
    assert link["unanswered_observations"] == 0
    if which == "run":  # latency is the world's own measure; an in-process run has none
        assert 0.0 < link["latency"]["p50"] <= link["latency"]["p99"]
    else:
        assert link["latency"] == {"p50": None, "p99": None}


@pytest.mark.parametrize(
    "junk",
    [
        {"latency": [1, 2], "late_latency": "x", "publish_lateness": {"p50": "x", "p99": True, "max": None}},
        {"latency": {"p50": "fast"}, "missed_ticks": -3, "late_commands": 1.5, "wall_time": "long"},
    ],
)
def test_a_malformed_stats_sample_reads_as_no_figures_never_a_crash(
    logs: dict[str, object], tmp_path: Path, junk: dict[str, object]
) -> None:
    import shutil

    run = tmp_path / "run.mcap"
    shutil.copy(logs["run"], run)  # type: ignore[arg-type]
    with LogWriter(segment_path(run, 1)) as writer:  # a later segment: its stats sample is the run's
        stats = {"clock": "realtime", "ticks": TICKS, **junk}
        writer.write("formation/default/world/stats", encode_map("stats", stats), 1, 0)
    doc = analyze(run)
    assert doc["latency"] == {"p50": None, "p99": None} and doc["late_latency"] is None
    assert doc["missed_ticks"] == doc["late_commands"] == 0 and doc["publish_lateness"] is None
    shown = cli("analyze", str(run))
    assert shown.returncode == 0 and "latency p50 -, p99 -" in shown.stdout, shown.stderr


def test_analyze_lists_each_unsafe_and_contact_entry_with_the_modes(tmp_path: Path) -> None:
    path = tmp_path / "rules.mcap"
    # The paper's rules alone bring F2 within 2(D + d) of F1 (README, column run).
    done = cli("simulate", COLUMN, *SHORT, "--set", "supervisor.lookahead=0", "--set", "supervisor.min_dwell=0",
               "--out", str(path))  # fmt: skip
    assert done.returncode == 0, done.stderr
    doc = analyze(path)
    unsafe = [e for e in doc["events"] if e["kind"] == "unsafe"]
    assert unsafe and unsafe[0]["pair"] == ["F1", "F2"] and unsafe[0]["distance"] <= 8.0
    assert unsafe[0]["modes"]["F2"] in ("vr", "ll_follower")
    assert doc["contacts"] == len([e for e in doc["events"] if e["kind"] == "contact"]) == 0
    logged = [e for e in read_run(path).events if e.kind == "unsafe"]
    assert len(logged) == len(unsafe) and logged[0].t == unsafe[0]["time"]


@pytest.mark.parametrize("which", ["sim", "run"])
def test_verify_recomputes_every_command_and_names_the_first_divergence(logs: dict[str, object], which: str) -> None:
    ok = cli("verify", str(logs[which]))
    assert ok.returncode == 0, ok.stderr
    assert f"R {TICKS}, F1 {TICKS}, F2 {TICKS}" in ok.stdout
    changed = cli("verify", str(logs[which]), "--set", "gains.vss.K=[0.6, 0.5]")
    assert changed.returncode == 1
    # F1 holds at tick 0 (nothing heard yet) and tracks under the VSS law from tick 1, where K first acts.
    assert "DIVERGED at F1 tick 1: cmd.v" in changed.stderr


def test_verify_says_when_the_robots_samples_do_not_decode(logs: dict[str, object], tmp_path: Path) -> None:
    """A log whose pose and obs samples are of another wire version (here version 1's envelope)."""
    older, every = tmp_path / "older.mcap", LogRecords(Path(logs["sim"]))  # type: ignore[arg-type]
    with LogWriter(older) as writer:
        for record in every:
            if isinstance(record, Metadata):
                writer.metadata(record.name, dict(record.metadata))
            elif isinstance(record, Attachment):
                writer.attach(record.name, record.data, record.media_type, record.log_time)
            else:
                _, channel, message = record
                kind = channel.topic.rsplit("/", 1)[-1]
                data = encode_map(kind, {"id": "F1"}) if kind in ("obs", "pose") else message.data
                writer.write(channel.topic, data, message.log_time, message.publish_time)
    done = cli("verify", str(older))
    assert done.returncode == 1
    assert f"nothing to check (no observations with commands in the log; {2 * 3 * TICKS} robot samples" in done.stderr


# Cuts within the data: the last few per cent of a log are its summary and what follows the last ground truth.
CUTS = (0.31, 0.64, 0.9)


def test_independent_mcap_checker_accepts_our_logs_and_the_repaired_ones(
    logs: dict[str, object], tmp_path: Path
) -> None:
    data = Path(logs["run"]).read_bytes()  # type: ignore[arg-type]
    repaired = []
    for fraction in CUTS:
        cut, fixed = tmp_path / f"cut{fraction}.mcap", tmp_path / f"fixed{fraction}.mcap"
        cut.write_bytes(data[: int(len(data) * fraction)])
        assert cli("repair", str(cut), "-o", str(fixed)).returncode == 0
        repaired.append(fixed)
    for done in doctors(logs["sim"], logs["run"], *repaired):
        assert done.returncode == 0, done.stdout
        assert "passed MCAP doctor checks" in " ".join(done.stdout.split()), done.stdout


@pytest.mark.parametrize("fraction", CUTS)
def test_a_truncated_log_is_analysed_and_repaired(logs: dict[str, object], tmp_path: Path, fraction: float) -> None:
    data = Path(logs["run"]).read_bytes()  # type: ignore[arg-type]
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * fraction)])
    done = cli("analyze", str(cut), "--json")
    assert done.returncode == 0, done.stderr
    assert "warning: unfinished log" in done.stderr
    doc = json.loads(done.stdout)
    assert not doc["log"]["complete"] and 0 < doc["ticks"] < TICKS
    assert doc["wall_time"] is None  # the world's stats come at the end: not in a cut log, and not made up as 0
    table = cli("analyze", str(cut)).stdout.splitlines()[0]
    assert table.endswith(
        f"of {doc['duration']:g} s simulated in {doc['ticks']} ticks of 0.01 s, wall time not in the log"
    )
    fixed = tmp_path / "fixed.mcap"
    assert cli("repair", str(cut), "-o", str(fixed)).returncode == 0
    log = read_run(fixed)
    assert log.complete and len(log.truths) == doc["ticks"]
    assert log.scenario_text is not None and log.run["clock"] == "lockstep"  # pymcap-cli checks it: above


def test_viewer_channels_follow_foxglove_schemas(logs: dict[str, object]) -> None:
    with open(logs["run"], "rb") as f:  # type: ignore[call-overload]
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None
        names = {summary.channels[c].topic: summary.schemas[summary.channels[c].schema_id].name
                 for c in summary.channels if summary.channels[c].schema_id}  # fmt: skip
        assert names == {SCENE_TOPIC: "foxglove.SceneUpdate", LOG_TOPIC: "foxglove.Log"}
        scenes = [json.loads(m.data) for _, ch, m in reader.iter_messages(topics=[SCENE_TOPIC])]
        logs_ = [json.loads(m.data) for _, ch, m in reader.iter_messages(topics=[LOG_TOPIC])]
    run = read_run(logs["run"])  # type: ignore[arg-type]
    assert len(scenes) == round(DURATION / SCENE_PERIOD)
    assert len(logs_) == sum(1 for topic in run.counts if "/event/" in topic for _ in range(run.counts[topic]))
    for doc in scenes[:5] + scenes[-5:]:
        jsonschema.validate(doc, SCENE_SCHEMA)
    for doc in logs_:
        jsonschema.validate(doc, LOG_SCHEMA)
    # A scene's labels are each robot's id and the mode ground truth gives it at that instant.
    scene = scenes[50]
    stamp = scene["entities"][0]["timestamp"]
    t = stamp["sec"] + stamp["nsec"] / 1e9
    truth = next(g for g in run.truths if abs(g.t - t) < 1e-9)
    labels = [e["texts"][0]["text"] for e in scene["entities"] if e["texts"]]
    assert labels == [f"{rid} {mode}" for rid, mode in zip(truth.ids, truth.modes, strict=True)]
    # Each update adds one trail segment per robot, from its previous point, which the viewer keeps for 10 s.
    segments = [e for e in scene["entities"] if e["lines"]]
    assert [e["id"].split("/")[0] for e in segments] == list(truth.ids)
    assert all(e["lifetime"] == {"sec": 10, "nsec": 0} and len(e["lines"][0]["points"]) == 2 for e in segments)
    previous = {e["id"]: e for e in scenes[49]["entities"]}
    for e, rid in zip(segments, truth.ids, strict=True):
        x, y = (previous[rid]["cylinders"][0]["pose"]["position"][k] for k in "xy")
        assert e["lines"][0]["points"][0] == {"x": x, "y": y, "z": 0.0}


def test_export_adds_viewer_channels_to_a_plain_log(tmp_path: Path) -> None:
    plain = tmp_path / "plain.mcap"
    sc = scenario("column", "run.duration=5")
    with LogWriter(plain) as writer:
        writer.attach("scenario.toml", Path(COLUMN).read_bytes())
        writer.metadata("run", {"scenario_source": COLUMN, "overrides": '["run.duration=5"]', "controller": ""})
        simulate(sc, lambda key, data, t: writer.write(key, data, round(t * 1e9) + 1, round(t * 1e9)))
    out = tmp_path / "viewer.mcap"
    done = cli("export", str(plain), "--foxglove", "-o", str(out))
    assert done.returncode == 0, done.stderr
    counts = read_run(out).counts
    assert counts[SCENE_TOPIC] == round(sc.run.duration / SCENE_PERIOD)
    assert counts["formation/default/world/truth"] == sc.run.ticks
    assert analyze(out)["ticks"] == sc.run.ticks


def test_compare_prints_the_robustness_table(tmp_path: Path) -> None:
    paths = [str(tmp_path / f"{law}.mcap") for law in ("vss", "fl")]
    sims = at_once(  # both at once: each is a whole 200 s run
        *([*CLI, "simulate", str(bundled("robustness")), "--controller", law, "--out", path]
          for law, path in zip(("vss", "fl"), paths, strict=True))
    )  # fmt: skip
    for sim in sims:
        assert sim.returncode == 0, sim.stdout
    done = cli("compare", *paths, "--window", "100", "200", "--json")
    rows = {r["axis"]: r for r in json.loads(done.stdout)["rows"]}
    # bench/robustness.py: at the default FL gain VSS fluctuates less on every axis, but its dx mean is farther.
    assert all(rows[a]["amplitude_ratio"] < 1.0 for a in ("dx", "dy", "dtheta"))
    assert rows["dx"]["ideal"] == pytest.approx(15.0) and rows["dy"]["ideal"] == pytest.approx(10.0)
    assert rows["dx"]["mean_error_ratio"] > 1.0
    table = cli("compare", *paths, "--window", "100", "200").stdout
    assert "amp A/B" in table and "F1    dx" in table


def test_logs_without_a_follower_in_common_are_one_line_from_compare(tmp_path: Path) -> None:
    text = bundled("column").read_text()
    alone = tmp_path / "alone.toml"
    alone.write_text(text[: text.index('id = "F1"')].rsplit("[[robots]]", 1)[0])  # the leader alone
    log = tmp_path / "alone.mcap"
    done = cli("simulate", str(alone), "--set", "run.duration=2", "--out", str(log))
    assert done.returncode == 0, done.stderr
    assert analyze(log)["controller"] == "none"
    done = cli("compare", str(log), str(log))
    assert done.returncode == 2 and "no follower in common" in done.stderr and "Traceback" not in done.stderr


def test_plot_writes_every_figure(logs: dict[str, object], tmp_path: Path) -> None:
    args = ("--out", str(tmp_path), "--gif", "--frames", "12", "--until", "10")
    done = cli("plot", str(logs["run"]), str(logs["sim"]), *args)
    assert done.returncode == 0, done.stderr
    for name in ("trajectories.png", "errors.png", "distances.png", "modes.png"):
        assert (tmp_path / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert (tmp_path / "formation.gif").read_bytes()[:6] == b"GIF89a"
    with PIL.Image.open(tmp_path / "formation.gif") as gif:
        assert gif.n_frames == 12


REPLAY_LISTENER = """
import json, sys, time, zenoh
cfg = zenoh.Config()
cfg.insert_json5("scouting/multicast/enabled", "false")
cfg.insert_json5("listen/endpoints", json.dumps([sys.argv[1]]))
n = 0
with zenoh.open(cfg) as session:
    sub = session.declare_subscriber(f"formation/{sys.argv[2]}/**", zenoh.handlers.FifoChannel(1 << 18))
    print("ready", flush=True)
    quiet = time.monotonic() + 60
    while time.monotonic() < quiet:
        if sub.try_recv() is None:
            time.sleep(0.01)
            continue
        n += 1
        quiet = time.monotonic() + 3
print(n, flush=True)
"""


def test_replay_republishes_every_sample(logs: dict[str, object], fleet: Fleet, tmp_path: Path) -> None:
    from formation.protocol.transport import free_port

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    script = tmp_path / "listen.py"
    script.write_text(REPLAY_LISTENER)
    listener = subprocess.Popen([sys.executable, str(script), endpoint, fleet.name], stdout=subprocess.PIPE, text=True)
    fleet.started.append(listener)
    assert listener.stdout is not None and listener.stdout.readline().strip() == "ready"
    replay = fleet.cli("replay", str(logs["sim"]), "--speed", "20", "--connect", endpoint, "--fleet", fleet.name)
    out, err = replay.communicate(timeout=120)
    assert replay.returncode == 0, err
    recorded = read_run(logs["sim"]).counts  # type: ignore[arg-type]
    expected = sum(n for topic, n in recorded.items() if topic.startswith("formation/"))
    assert f"published {expected} samples" in out
    got, _ = listener.communicate(timeout=90)
    # Recorded under formation/default/, replayed under the fleet given: the listener hears only that fleet.
    assert int(got.strip()) == expected


def test_link_latency_is_measured_at_its_source_and_is_never_negative_under_load(fleet: Fleet, tmp_path: Path) -> None:
    hog = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    fleet.started.append(hog)  # type: ignore[arg-type]
    log = tmp_path / "loaded.mcap"
    run = fleet.cli("run", COLUMN, *SHORT, "--json", "--quiet", "--out", str(log), "--fleet", fleet.name)
    _, err = run.communicate(timeout=300)
    assert run.returncode == 0, err
    # Both ends of each latency are the world's own clock (it publishes the observation, it receives the
    # command), so a loaded core can delay them but never reorder them.
    latencies = read_run(log).latencies
    assert set(latencies) == {"R", "F1", "F2"} and all(len(v) == TICKS for v in latencies.values())
    assert min(min(v) for v in latencies.values()) > 0.0
    links = analyze(log)["links"]
    assert all(0.0 < link["latency"]["p50"] <= link["latency"]["p99"] for link in links.values())


def test_a_log_recorded_before_the_formation_rule_still_analyses(tmp_path: Path) -> None:
    # Slots 7.5 m apart load no longer (docs/scenarios.md), but a run recorded with them stays readable.
    from formation.deploy.scenario import load_scenario, scenario_from_text
    from formation.protocol.errors import ScenarioError

    overrides = ["run.duration=2", "robots.F2.offset=[0.0, 22.5]"]
    with pytest.raises(ScenarioError):
        load_scenario(COLUMN, overrides)
    sc = scenario_from_text(Path(COLUMN).read_text(), COLUMN, "column", overrides, check_formation=False)
    path = tmp_path / "old.mcap"
    with LogWriter(path) as writer:
        writer.attach("scenario.toml", Path(COLUMN).read_bytes())
        writer.metadata("run", {"scenario_source": COLUMN, "overrides": json.dumps(overrides), "controller": ""})
        simulate(sc, lambda key, data, t: writer.write(key, data, round(t * 1e9) + 1, round(t * 1e9)))
    assert analyze(path)["ticks"] == sc.run.ticks
