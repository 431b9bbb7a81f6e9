"""The log tools on real logs: analyze, verify, repair, compare, plot, export, replay, and an outside checker."""

from __future__ import annotations

import json
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import jsonschema
import pytest
from mcap.reader import make_reader

from analysis.foxglove import LOG_SCHEMA, LOG_TOPIC, SCENE_SCHEMA, SCENE_TOPIC
from analysis.log import LogWriter, read_run
from analysis.report import analyze
from deploy.scenario import bundled
from deploy.simulate import simulate
from tests.conftest import Fleet, scenario

COLUMN = str(bundled("column"))
SHORT = ("--set", "run.duration=30")


def cli(*args: str, timeout: float = 300) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "deploy.cli", *args], capture_output=True, text=True, timeout=timeout)


def doctor(path: object) -> subprocess.CompletedProcess[str]:
    """pymcap-cli's `doctor`: an MCAP checker nobody here wrote."""
    exe = Path(sys.executable).parent / "pymcap-cli"
    return subprocess.run(
        [str(exe) if exe.exists() else "pymcap-cli", "doctor", str(path)], capture_output=True, text=True, timeout=300
    )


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
    assert len(truth_topics) == 1 and doc["channels"][truth_topics[0]]["messages"] == 3000
    assert [s["mode"] for s in doc["modes"]["F2"]] == ["hold", "ll_follower", "vr"]
    assert doc["links"]["F1"]["unanswered_observations"] == 0 and doc["links"]["F1"]["latency"]["p50"] >= 0


def test_analyze_lists_each_unsafe_and_contact_entry_with_the_modes(tmp_path: Path) -> None:
    path = tmp_path / "rules.mcap"
    # The paper's rules alone bring F2 within 2(D + d) of F1 (README, column run).
    done = cli("simulate", COLUMN, *SHORT, "--set", "supervisor.lookahead=0", "--set", "supervisor.min_dwell=0",
               "--out", str(path))  # fmt: skip
    assert done.returncode == 0, done.stderr
    doc = analyze(path)
    unsafe = [e for e in doc["events"] if e["kind"] == "unsafe"]
    assert unsafe and unsafe[0]["pair"] == ["F1", "F2"] and unsafe[0]["distance"] < 8.0
    assert unsafe[0]["modes"]["F2"] in ("vr", "ll_follower")
    assert doc["contacts"] == len([e for e in doc["events"] if e["kind"] == "contact"]) == 0
    logged = [e for e in read_run(path).events if e.kind == "unsafe"]
    assert len(logged) == len(unsafe) and logged[0].t == unsafe[0]["time"]


@pytest.mark.parametrize("which", ["sim", "run"])
def test_verify_recomputes_every_command_and_names_the_first_divergence(logs: dict[str, object], which: str) -> None:
    ok = cli("verify", str(logs[which]))
    assert ok.returncode == 0, ok.stderr
    assert "R 3000, F1 3000, F2 3000" in ok.stdout
    changed = cli("verify", str(logs[which]), "--set", "gains.vss.K=[0.6, 0.5]")
    assert changed.returncode == 1
    assert "DIVERGED at F1 tick 1: cmd.v" in changed.stderr


def test_independent_mcap_checker_accepts_our_logs(logs: dict[str, object]) -> None:
    for which in ("sim", "run"):
        done = doctor(logs[which])
        assert done.returncode == 0, done.stdout + done.stderr
        assert "passed MCAP doctor checks" in " ".join(done.stdout.split())


@pytest.mark.parametrize("fraction", [0.31, 0.64, 0.97])
def test_a_truncated_log_is_analysed_and_repaired(logs: dict[str, object], tmp_path: Path, fraction: float) -> None:
    data = Path(logs["run"]).read_bytes()  # type: ignore[arg-type]
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * fraction)])
    done = cli("analyze", str(cut), "--json")
    assert done.returncode == 0, done.stderr
    assert "warning: unfinished log" in done.stderr
    doc = json.loads(done.stdout)
    assert not doc["log"]["complete"] and 0 < doc["ticks"] < 3000
    fixed = tmp_path / "fixed.mcap"
    assert cli("repair", str(cut), "-o", str(fixed)).returncode == 0
    log = read_run(fixed)
    assert log.complete and len(log.truths) == doc["ticks"]
    assert log.scenario_text is not None and log.run["clock"] == "lockstep"
    checked = doctor(fixed)
    assert checked.returncode == 0, checked.stdout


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
    assert len(scenes) == 300 and len(logs_) >= 4
    for doc in scenes[:5] + scenes[-5:]:
        jsonschema.validate(doc, SCENE_SCHEMA)
    for doc in logs_:
        jsonschema.validate(doc, LOG_SCHEMA)
    labels = [e["texts"][0]["text"] for e in scenes[50]["entities"]]
    assert labels == ["R lead", "F1 vr", "F2 vr"]


def test_export_adds_viewer_channels_to_a_plain_log(tmp_path: Path) -> None:
    plain = tmp_path / "plain.mcap"
    writer = LogWriter(plain)
    sc = scenario("column", "run.duration=5")
    writer.attach("scenario.toml", Path(COLUMN).read_bytes())
    writer.metadata("run", {"scenario_source": COLUMN, "overrides": '["run.duration=5"]', "controller": ""})
    simulate(sc, lambda key, data, t: writer.write(key, data, round(t * 1e9) + 1, round(t * 1e9)))
    writer.finish()
    out = tmp_path / "viewer.mcap"
    done = cli("export", str(plain), "--foxglove", "-o", str(out))
    assert done.returncode == 0, done.stderr
    counts = read_run(out).counts
    assert counts[SCENE_TOPIC] == 50 and counts["formation/default/world/truth"] == 500
    assert analyze(out)["ticks"] == 500


def test_compare_prints_the_robustness_table(tmp_path: Path) -> None:
    paths = []
    for law in ("vss", "fl"):
        path = tmp_path / f"{law}.mcap"
        done = cli("simulate", str(bundled("robustness")), "--controller", law, "--out", str(path))
        assert done.returncode == 0, done.stderr
        paths.append(str(path))
    done = cli("compare", *paths, "--window", "100", "200", "--json")
    rows = {r["axis"]: r for r in json.loads(done.stdout)["rows"]}
    # bench/robustness.py: at the default FL gain VSS fluctuates less on every axis, but its dx mean is farther.
    assert all(rows[a]["amplitude_ratio"] < 1.0 for a in ("dx", "dy", "dtheta"))
    assert rows["dx"]["ideal"] == pytest.approx(15.0) and rows["dy"]["ideal"] == pytest.approx(10.0)
    assert rows["dx"]["mean_error_ratio"] > 1.0
    table = cli("compare", *paths, "--window", "100", "200").stdout
    assert "amp A/B" in table and "F1    dx" in table


def test_plot_writes_every_figure(logs: dict[str, object], tmp_path: Path) -> None:
    done = cli("plot", str(logs["run"]), str(logs["sim"]), "--out", str(tmp_path), "--gif", "--until", "10")
    assert done.returncode == 0, done.stderr
    for name in ("trajectories.png", "errors.png", "distances.png", "modes.png"):
        assert (tmp_path / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert (tmp_path / "formation.gif").read_bytes()[:6] == b"GIF89a"


REPLAY_LISTENER = """
import json, sys, time, zenoh
cfg = zenoh.Config()
cfg.insert_json5("scouting/multicast/enabled", "false")
cfg.insert_json5("listen/endpoints", json.dumps([sys.argv[1]]))
n = 0
with zenoh.open(cfg) as session:
    sub = session.declare_subscriber("formation/**", zenoh.handlers.FifoChannel(1 << 18))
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
    from protocol.transport import free_port

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    script = tmp_path / "listen.py"
    script.write_text(REPLAY_LISTENER)
    listener = subprocess.Popen([sys.executable, str(script), endpoint, fleet.name], stdout=subprocess.PIPE, text=True)
    fleet.started.append(listener)
    assert listener.stdout is not None and listener.stdout.readline().strip() == "ready"
    replay = fleet.cli("replay", str(logs["sim"]), "--speed", "20", "--connect", endpoint, "--fleet", fleet.name)
    out, err = replay.communicate(timeout=120)
    assert replay.returncode == 0, err
    expected = sum(n for topic, n in read_run(logs["sim"]).counts.items() if topic.startswith("formation/"))  # type: ignore[arg-type]
    assert f"published {expected} samples" in out
    got, _ = listener.communicate(timeout=90)
    assert int(got.strip()) == expected
