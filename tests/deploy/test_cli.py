"""The command line's own checks, in process: what it refuses, and how it says so."""

from __future__ import annotations

from pathlib import Path

import pytest

from formation.deploy.cli import main
from formation.deploy.scenario import bundled


@pytest.mark.parametrize(
    ("words", "written"),
    [
        (["scenario", "--shape", "wedge", "--spacing", "10", "--robots", "3", "--out", "{file}/s.toml"], "s.toml"),
        (["certs", "--out", "{file}/certs"], "certs"),
        (["sweep", "column", "--trials", "1", "--vary", "loss.p=0,0.1", "--out", "{file}/h.png"], "h.png"),
        (["plot", "{log}", "--out", "{file}/plots"], "plots"),
    ],
)
def test_an_output_that_cannot_be_written_is_one_line_and_exit_1(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch, words: list[str], written: str
) -> None:
    """A folder that is a file: the machine's refusal, named by path, before any work (the sweep's trials too)."""

    def no_trials(*args: object, **kwargs: object) -> None:
        raise AssertionError("the sweep ran before its --out was checked")

    monkeypatch.setattr("formation.deploy.sweep.sweep", no_trials)
    blocked = tmp_path / "a-file"
    blocked.write_text("")
    log = tmp_path / "never-read.mcap"  # plot makes its folder before it reads the log
    assert main([w.replace("{file}", str(blocked)).replace("{log}", str(log)) for w in words]) == 1
    assert capsys.readouterr().err == f"formation: error: {blocked / written}: Not a directory\n"


def test_a_negative_sweep_seed_is_one_line_and_exit_2(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["sweep", "column", "--trials", "1", "--seed", "-1"]) == 2
    assert capsys.readouterr().err == "formation: error: --seed: SEED: must be >= 0, got -1\n"


@pytest.mark.parametrize("command", [["agent", "--id", "F9"], ["world", "--set", "robots.F9.pose=[0,0,0]"]])
def test_the_processes_take_a_bundled_scenario_by_name(capsys: pytest.CaptureFixture[str], command: list[str]) -> None:
    """As simulate and run do: the name is the installation's file (here refused for a robot it lacks, before Zenoh)."""
    assert main([*command, "--scenario", "column"]) == 2
    assert capsys.readouterr().err.startswith(f"formation: error: {bundled('column')}: ")


def test_a_run_too_long_to_hold_is_refused_before_it_starts(capsys: pytest.CaptureFixture[str]) -> None:
    """1e8 s of the column is 3e10 robot-ticks: refused at once, the window checked without an array of them all."""
    assert main(["simulate", "--set", "run.duration=1e8", "--window", "300", "400", "--engine", "python"]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"formation: error: {bundled('column')}: run.duration: 1e+08 s at dt = 0.01 s is 3e+10 ")
    assert "robot-ticks, whose ground truth (about 600 B each) would not fit in this machine" in err, err


def test_a_scenario_neither_a_file_nor_bundled_names_the_bundled_ones(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["simulate", "colum"]) == 2
    bundled_ones = "column, grid100, grid9, line, robustness, wedge30"
    assert (
        capsys.readouterr().err
        == f"formation: error: colum: <file>: no such file, nor a bundled scenario ({bundled_ones})\n"
    )


@pytest.mark.parametrize("until", ["-5", "nan", "inf"])
def test_plot_refuses_an_until_that_is_no_time_of_a_run(capsys: pytest.CaptureFixture[str], until: str) -> None:
    assert main(["plot", "never-read.mcap", "--out", "never-made", "--until", until]) == 2
    assert capsys.readouterr().err == f"formation: error: --until: T: must be a time >= 0 (s), got {float(until):g}\n"


def test_plot_refuses_a_gif_of_no_frames(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["plot", "never-read.mcap", "--out", "never-made", "--gif", "--frames", "0"]) == 2
    assert capsys.readouterr().err == "formation: error: --frames: N: must be a number of frames >= 1, got 0\n"


def test_main_called_with_argv_never_swaps_its_callers_modules_for_a_build(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    """With a build cached, the program runs itself again on it; a caller's main(argv) (this test) must not."""
    import sys

    import formation.deploy.cli as cli
    from formation.deploy.compiled import engine

    if engine() == "compiled":
        pytest.skip("the suite itself runs compiled (a build on PYTHONPATH)")

    monkeypatch.setattr("formation.deploy.compiled.build_for", lambda wanted: tmp_path)  # "a build is cached"
    assert main(["simulate", "--set", "run.duration=0.5", "--json"]) == 0
    assert sys.modules["formation.deploy.cli"] is cli and str(tmp_path) not in sys.path
    capsys.readouterr()
    assert main(["simulate", "--set", "run.duration=0.5", "--engine", "compiled"]) == 1
    assert "called as main(argv), it runs the engine its caller imported" in capsys.readouterr().err


def test_a_build_that_loaded_interpreted_says_so(monkeypatch: pytest.MonkeyPatch) -> None:
    from formation.deploy.cli import SWITCHED, _on_engine
    from formation.deploy.compiled import CompileError, engine

    if engine() == "compiled":
        pytest.skip("the suite itself runs compiled (a build on PYTHONPATH)")
    monkeypatch.setenv(SWITCHED, "/the/installation")  # as if run again on a build, which loaded interpreted
    with pytest.raises(CompileError, match=r"not the compiled one it was given \(its build did not load compiled\)"):
        _on_engine(None, "simulate", None)


def test_a_simulation_refused_for_its_length_leaves_no_log(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    log = tmp_path / "kept.mcap"
    log.write_bytes(b"a file the user had")
    assert main(["simulate", "--set", "run.duration=1e8", "--out", str(log), "--engine", "python"]) == 2
    assert "would not fit in this machine" in capsys.readouterr().err and log.read_bytes() == b"a file the user had"


def test_plot_refuses_a_window_outside_a_log_before_any_figure(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    log, out = tmp_path / "short.mcap", tmp_path / "figures"
    assert main(["simulate", "line", "--set", "run.duration=2", "--out", str(log), "--engine", "python"]) == 0
    assert main(["plot", str(log), "--out", str(out), "--window", "10", "20"]) == 2
    assert capsys.readouterr().err.endswith("--window 10 20: holds no tick of the run (its ticks: from 0 to 1.99 s)\n")
    assert list(out.iterdir()) == []


def test_checking_an_output_leaves_what_is_there_and_a_dangling_link_alone(tmp_path: Path) -> None:
    from formation.deploy.cli import _can_write

    _can_write(tmp_path / "new" / "log.mcap")
    assert (tmp_path / "new").is_dir() and not (tmp_path / "new" / "log.mcap").exists()
    kept = tmp_path / "kept.mcap"
    kept.write_bytes(b"data")
    _can_write(kept)
    assert kept.read_bytes() == b"data"
    link = tmp_path / "link.mcap"
    link.symlink_to(tmp_path / "target.mcap")
    _can_write(link)
    assert link.is_symlink() and not (tmp_path / "target.mcap").exists()
