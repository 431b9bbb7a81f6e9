"""The compiled engine is the same source compiled: it must give the interpreted engine's numbers exactly."""

from __future__ import annotations

import ast
import dataclasses
import importlib
import json
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest

import formation.deploy.compiled as compiled
from formation.deploy.compiled import (
    CORE,
    DONE,
    KEY_LENGTH,
    UNUSED_BUILD,
    CompileError,
    _mypy_version,
    _sources,
    build,
    build_for,
    build_key,
    cached_build,
    engine,
    native_inits,
    prune_unused,
)
from formation.deploy.scenario import bundled
from formation.deploy.sweep import Job, trial
from tests.conftest import Cli, Fleet


def _without_wall_time(text: str) -> dict[str, Any]:
    doc: dict[str, Any] = json.loads(text)
    doc.pop("wall_time")
    return doc


@pytest.mark.process
def test_a_robot_or_world_given_another_engine_than_it_runs_refuses_to_start(cli: Cli) -> None:
    column = str(bundled("column"))
    for argv in (["agent", "--id", "F1"], ["world"]):
        done = cli(*argv, "--scenario", column, "--engine", "compiled", "--connect", "tcp/127.0.0.1:1")
        assert done.returncode == 1 and "runs the python engine, not the compiled one" in done.stderr, done.stderr


def test_a_worker_on_the_wrong_engine_refuses_the_job() -> None:
    path = bundled("column")
    job = Job(path.read_text(), str(path), ("run.duration=1",), (), 0, 0, engine="compiled")
    assert engine() == "python"
    with pytest.raises(CompileError, match="runs the python engine, not the compiled one"):
        trial(job)


def test_the_build_key_follows_every_source_byte_the_cflags_and_the_setup(monkeypatch: pytest.MonkeyPatch) -> None:
    files = {"agents/laws.py": b"x = 1\n", "deploy/scenarios/column.toml": b"[run]\n"}
    monkeypatch.delenv("CFLAGS", raising=False)
    key = build_key(files)
    assert key == build_key(dict(reversed(files.items())))
    assert key != build_key({**files, "agents/laws.py": b"x = 2\n"})
    assert key != build_key({**files, "agents/extra.py": b""})
    monkeypatch.setenv("CFLAGS", "-O1")
    assert build_key(files) != key
    flags_key = build_key(files)
    monkeypatch.setattr(compiled, "BUILD_SETUP", compiled.BUILD_SETUP.replace("multi_file=True", "multi_file=False"))
    assert build_key(files) != flags_key  # another recipe is another build


def test_each_frozen_dataclass_of_the_core_gets_an_init_with_the_dataclass_parameters() -> None:
    written = 0
    for path in CORE:
        module = importlib.import_module("formation." + path[:-3].replace("/", "."))
        tree = ast.parse(native_inits(Path(str(module.__file__)).read_text()))
        for node in ast.walk(tree):
            cls = getattr(module, node.name, None) if isinstance(node, ast.ClassDef) else None
            if cls is None or not dataclasses.is_dataclass(cls) or not cls.__dataclass_params__.frozen:  # type: ignore[attr-defined]
                continue
            init = next(f for f in node.body if isinstance(f, ast.FunctionDef) and f.name == "__init__")
            args = init.args.args[1:]
            defaults = [None] * (len(args) - len(init.args.defaults)) + list(init.args.defaults)
            fields = dataclasses.fields(cls)
            assert [a.arg for a in args] == [f.name for f in fields], cls
            for f, default in zip(fields, defaults, strict=True):
                if f.default_factory is not dataclasses.MISSING:
                    assert isinstance(default, ast.Constant) and default.value is None, (cls, f.name)
                elif f.default is dataclasses.MISSING:
                    assert default is None, (cls, f.name)
                else:
                    assert default is not None, (cls, f.name)
                    value = eval(ast.unparse(default), vars(module))
                    assert value is f.default or value == f.default, (cls, f.name)  # `is`: math.nan
            written += 1
    assert written >= 25  # every frozen dataclass of the core: none has a field the transform cannot write


UNUSUAL = """
import dataclasses
from dataclasses import dataclass, field
from typing import Any, Optional

inf = 1.0

@dataclass(frozen=True, init=False)
class NoInit:
    x: int = 0

@dataclass(frozen=True, kw_only=True)
class KeywordOnly:
    x: int = 0
    y: int

@dataclass(frozen=True)
class Base:
    x: int = 0

@dataclass(frozen=True)
class Derived(Base):
    y: int = 0

@dataclass(frozen=True)
class ModuleField:
    x: int = dataclasses.field(default=0, repr=False)

@dataclass(frozen=True)
class OptionalFactory:
    x: Optional[list[int]] = field(default_factory=list)

@dataclass(frozen=True)
class Shadowed:
    x: float = inf

    @property
    def inf(self) -> float:
        return 2.0

@dataclass(frozen=True)
class OneLine: x: int = 0

@dataclass(frozen=True)
class Lambda:
    x: list[int] = field(default_factory=lambda: [1])
"""


def test_native_inits_leaves_every_unusual_class_alone_and_parenthesizes_a_lambda_factory() -> None:
    rewritten = ast.parse(native_inits(UNUSUAL))
    with_init = {
        node.name
        for node in ast.walk(rewritten)
        if isinstance(node, ast.ClassDef)
        and any(isinstance(f, ast.FunctionDef) and f.name == "__init__" for f in node.body)
    }
    assert with_init == {"Base", "Lambda"}
    assert "self.x = (lambda: [1])() if x is None else x" in native_inits(UNUSUAL)


def _complete(folder: Path, last_used: float) -> Path:
    folder.mkdir()
    (folder / DONE).write_text("")
    os.utime(folder / DONE, (last_used, last_used))
    return folder


def test_builds_unused_for_a_month_are_pruned_and_nothing_else(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    now = time.time()
    month = now - UNUSED_BUILD
    old = _complete(tmp_path / ("a" * KEY_LENGTH), month - 60.0)
    recent = _complete(tmp_path / ("b" * KEY_LENGTH), month + 60.0)
    running = _complete(tmp_path / ("c" * KEY_LENGTH), month - 60.0)  # this process imports from it
    in_flight = _complete(tmp_path / ".build-x", month - 60.0)  # `complete` is written before the rename
    foreign = _complete(tmp_path / "my-notes", month - 60.0)
    unfinished = tmp_path / ("d" * KEY_LENGTH)
    unfinished.mkdir()
    os.utime(unfinished, (month - 60.0, month - 60.0))
    monkeypatch.syspath_prepend(str(running))
    assert prune_unused(tmp_path, now) == [old]
    assert not old.exists() and not list(tmp_path.glob(".build-pruned-*"))
    assert all(p.exists() for p in (recent, running, in_flight, foreign, unfinished))


def _no_mypyc(*args: object, **kwargs: object) -> subprocess.CompletedProcess[bytes]:
    return subprocess.CompletedProcess([], 1)


def test_a_new_build_prunes_the_unused_ones(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    old = _complete(tmp_path / ("a" * KEY_LENGTH), time.time() - UNUSED_BUILD - 60.0)
    monkeypatch.setattr(subprocess, "run", _no_mypyc)  # the build then fails at once, after pruning
    with pytest.raises(CompileError, match="mypyc could not build"):
        build(tmp_path)
    assert not old.exists()


def test_using_a_build_marks_it_used(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    # A finished build of these very sources: build() only uses it (mypyc would fail the test).
    target = _complete(tmp_path / build_key(_sources()), time.time() - UNUSED_BUILD - 60.0)
    monkeypatch.setattr(subprocess, "run", _no_mypyc)
    assert build(tmp_path) == target
    assert time.time() - (target / DONE).stat().st_mtime < 60.0
    assert prune_unused(tmp_path, time.time()) == []


def test_a_cached_build_is_found_only_when_complete_and_never_built(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(subprocess, "run", _no_mypyc)
    assert cached_build(tmp_path) is None
    interrupted = tmp_path / build_key(_sources())
    interrupted.mkdir()
    assert cached_build(tmp_path) is None  # no DONE: an interrupted build is never used
    (interrupted / DONE).write_text("")
    long_ago = time.time() - UNUSED_BUILD - 60.0
    os.utime(interrupted / DONE, (long_ago, long_ago))
    assert cached_build(tmp_path) == interrupted
    assert time.time() - (interrupted / DONE).stat().st_mtime < 60.0  # marked used, like build()
    assert engine() == "python"  # this process runs interpreted: nothing imported from a build
    monkeypatch.setattr("formation.deploy.compiled.cache_root", lambda: tmp_path)
    assert build_for(None) == interrupted and build_for("python") is None  # no --engine: the cached build
    assert cached_build(tmp_path / ("a" * 300)) is None  # a cache it cannot read (here: a name too long) is none

    def no_mypy() -> str:
        raise CompileError("no mypyc")

    monkeypatch.setattr("formation.deploy.compiled._mypy_version", no_mypy)
    assert cached_build(tmp_path) is None  # without mypyc no build can be keyed: interpreted


def test_the_key_reads_mypys_version_file_and_without_mypy_says_what_to_install(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    import mypy.version

    assert f'"{mypy.version.__version__}"' in _mypy_version()  # the file itself, read without importing mypy
    monkeypatch.setattr("importlib.util.find_spec", lambda name, package=None: None)
    with pytest.raises(CompileError, match=r"needs mypyc, which comes with mypy: pip install 'formation\[compiled\]'"):
        _mypy_version()


@pytest.mark.process
def test_compiled_simulate_sweep_and_run_give_the_interpreted_numbers(cli: Cli, fleet: Fleet, tmp_path: Path) -> None:
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    env["FORMATION_CACHE"] = str(tmp_path / "cache")
    built = cli("compile", env=env, timeout=900)
    assert built.returncode == 0, built.stderr
    build = Path(built.stdout.strip())
    assert (build / "complete").exists()
    for module in CORE:
        assert list(build.glob(f"formation/{module[:-3]}.*.so")), module
    compiled_env = {**env, "PYTHONPATH": str(build)}
    long_ago = time.time() - UNUSED_BUILD
    os.utime(build / DONE, (long_ago, long_ago))
    which = subprocess.run(
        [sys.executable, "-c", "from formation.deploy.compiled import engine; from formation.protocol.messages import "
         "Broadcast; print(engine(), hasattr(Broadcast.__init__, '__code__'))"],
        env=compiled_env, capture_output=True, text=True, timeout=60, check=True,
    )  # fmt: skip
    assert which.stdout.split() == ["compiled", "False"]  # the messages' __init__ compiled too (native_inits)
    assert time.time() - (build / DONE).stat().st_mtime < 60.0  # a process started from it marks it used

    # Compiled, the codec checks types at run time: its tests (fuzzing included) run on the build, the .so.
    codec_tests = Path(__file__).parents[1] / "protocol" / "test_wire.py"
    run_tests = (
        "import sys, pytest, formation.protocol.wire as w; assert w.__file__.endswith('.so'), w.__file__; "
        f"sys.exit(pytest.main(['-q', '-p', 'no:cacheprovider', {str(codec_tests)!r}]))"
    )
    codec = subprocess.run(
        [sys.executable, "-c", run_tests],
        env=compiled_env, cwd=codec_tests.parents[2], capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert codec.returncode == 0, codec.stdout[-3000:] + codec.stderr[-2000:]
    assert " passed" in codec.stdout and "skipped" not in codec.stdout, codec.stdout[-500:]

    args = ("simulate", "column", "--set", "run.duration=60", "--json")
    interpreted = cli(*args, "--engine", "python", env=env)
    compiled = cli(*args, env=compiled_env)
    assert interpreted.returncode == 0 and compiled.returncode == 0, interpreted.stderr + compiled.stderr
    assert _without_wall_time(compiled.stdout) == _without_wall_time(interpreted.stdout)
    # Becomes the same command on the build (exec), which refuses to go on unless it runs compiled.
    switched = cli(*args, "--engine", "compiled", env=env)
    assert switched.returncode == 0 and "building" not in switched.stderr, switched.stderr
    assert _without_wall_time(switched.stdout) == _without_wall_time(interpreted.stdout)
    # With no --engine, the build of these sources in the cache is used: the same numbers, and it is marked used.
    os.utime(build / DONE, (long_ago, long_ago))
    default = cli(*args, env=env)
    assert default.returncode == 0 and "building" not in default.stderr, default.stderr
    assert _without_wall_time(default.stdout) == _without_wall_time(interpreted.stdout)
    assert time.time() - (build / DONE).stat().st_mtime < 60.0
    # A bundled scenario is named by the installation's file under every engine, never by the build's copy of it.
    bad = ("simulate", "column", "--set", "run.dt=0")
    named = [cli(*bad, *how, env=env) for how in ((), ("--engine", "python"), ("--engine", "compiled"))]
    assert [r.returncode for r in named] == [2, 2, 2] and len({r.stderr for r in named}) == 1, named
    assert named[0].stderr.startswith(f"formation: error: {bundled('column')}: run.dt: "), named[0].stderr
    refused = cli(*args, "--engine", "python", env=compiled_env)
    assert refused.returncode == 1 and refused.stderr.count("\n") == 1 and "compiled engine" in refused.stderr

    sweep = ("sweep", "column", "--trials", "4", "--seed", "3", "--set", "run.duration=40", "--json")
    python_doc = cli(*sweep, "--engine", "python", env=env)
    compiled_doc = cli(*sweep, "--engine", "compiled", env=env)  # builds nothing: the cache has it
    default_doc = cli(*sweep, env=env)  # the cached build too
    assert python_doc.returncode == 0 and compiled_doc.returncode == 0, python_doc.stderr + compiled_doc.stderr
    assert "building" not in compiled_doc.stderr + default_doc.stderr
    assert _without_wall_time(compiled_doc.stdout) == _without_wall_time(python_doc.stdout)
    assert _without_wall_time(default_doc.stdout) == _without_wall_time(python_doc.stdout)

    # The world and every robot as processes on the build (each refuses to start on another engine).
    run = fleet.cli(
        "run", "column", "--set", "run.duration=20", "--json", "--quiet", "--engine", "compiled",
        "--out", str(tmp_path / "run.mcap"), "--fleet", fleet.name, env=env,
    )  # fmt: skip
    out, err = run.communicate(timeout=300)
    assert run.returncode == 0 and "building" not in err, err
    alone = _without_wall_time(cli("simulate", "column", "--set", "run.duration=20", "--json", env=env).stdout)
    assert {k: v for k, v in _without_wall_time(out).items() if k in alone} == alone


@pytest.mark.process
def test_a_cache_that_cannot_be_written_is_one_line_and_exit_1(cli: Cli, tmp_path: Path) -> None:
    blocker = tmp_path / "cache"
    blocker.write_text("a file where the cache directory should be")
    done = cli("compile", env={**os.environ, "FORMATION_CACHE": str(blocker)})
    assert done.returncode == 1
    assert "cannot build the compiled engine" in done.stderr and "Traceback" not in done.stderr
    assert len(done.stderr.strip().splitlines()) == 1


@pytest.mark.process
def test_the_compiled_engine_is_refused_on_a_cluster(cli: Cli) -> None:
    done = cli("sweep", "column", "--trials", "1", "--engine", "compiled", "--scheduler", "tcp://127.0.0.1:1")
    assert done.returncode == 2
    assert "compiled" in done.stderr and "Traceback" not in done.stderr
