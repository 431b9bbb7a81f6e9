"""The compiled engine: the same source of the pure core, compiled to C extensions by mypyc.

Nothing here is a second copy of a law. `build` copies this installation's `formation` sources into a
cache directory, compiles the per-tick modules (CORE) with mypyc from exactly those files, and returns a
directory to put first on PYTHONPATH: every `formation.*` import then resolves there, compiled where CORE
says and interpreted elsewhere. The directory's name is a hash of the sources, the Python, the mypy version,
the C flags and the setup script (BUILD_SETUP), so an edit to any source builds a new one and a stale build is
never used.

Floating point: the C compiler is told not to contract a * b + c into a fused multiply-add (it would on
CPUs that have one), so the compiled modules compute the same doubles as CPython. tests/deploy/test_compiled.py
checks that a sweep gives the same document both ways.
"""

from __future__ import annotations

import contextlib
import functools
import importlib
import os
import sys
from pathlib import Path
from typing import Any

from formation.protocol.errors import FormationError

SUBPACKAGES = ("protocol", "agents", "world", "analysis", "deploy")
CORE = (
    "protocol/unicycle.py",
    "protocol/body.py",
    "protocol/messages.py",
    "protocol/wire.py",
    "protocol/spatial.py",
    "agents/geometry.py",
    "agents/laws.py",
    "agents/progress.py",
    "agents/supervisor.py",
    "agents/safety.py",
    "agents/agent.py",
    "world/faults.py",
    "world/model.py",
    "deploy/simulate.py",
)
"""What one tick runs (the world's tick, every robot's step and the wire codec they speak), compiled; the rest stays
interpreted. The codec's tests run against the build (tests/deploy/test_compiled.py): compiled, it checks types at run
time, and a decoder must still raise nothing but DecodeError."""
STALE_BUILD = 3600.0
"""Seconds after which a leftover `.build-*` directory (a failed or killed build) is removed by the next build."""
UNUSED_BUILD = 30 * 86400.0
"""Seconds after which a complete build that no process has started from is removed by the next new build:
without it the cache keeps one build per source version ever run, about 3 MB each."""
KEY_LENGTH = 20
"""Hex digits of a build's name (`build_key`)."""
DONE = "complete"
"""Written last into a finished build: a directory without it is an interrupted build, never used."""
ENGINES = ("python", "compiled")
BUILD_SETUP = """\
import os
import sys
from concurrent.futures import ThreadPoolExecutor

from setuptools import setup
from mypyc.build import mypycify
import distutils.ccompiler


def compile_in_parallel(self, sources, output_dir=None, macros=None, include_dirs=None, debug=0, extra_preargs=None,
                        extra_postargs=None, depends=None):
    macros, objects, extra_postargs, pp_opts, build = self._setup_compile(
        output_dir, macros, include_dirs, sources, depends, extra_postargs)
    cc_args = self._get_cc_args(pp_opts, debug, extra_preargs)

    def one(obj):
        source, ext = build[obj]
        self._compile(obj, source, ext, cc_args, extra_postargs, pp_opts)

    with ThreadPoolExecutor(int(os.environ["FORMATION_BUILD_JOBS"])) as pool:
        list(pool.map(one, objects))
    return objects


if all(hasattr(distutils.ccompiler.CCompiler, name) for name in ("_setup_compile", "_get_cc_args", "_compile")):
    distutils.ccompiler.CCompiler.compile = compile_in_parallel  # else one file after another, as setuptools does
setup(name="formation-compiled", ext_modules=mypycify(sys.argv.pop(1).split(","), multi_file=True))
"""
"""The build's setup script. One C file per module (mypyc's multi_file), compiled on every core at once: a build took
38 s on one core, most of it one 5.4 MB C file. Calls between the modules stay native; the C compiler no longer inlines
across them (bench/build.py compares the two)."""


class CompileError(FormationError, RuntimeError):
    """The compiled engine cannot be built here (mypyc missing, or the C build failed)."""


def cache_root() -> Path:
    """$FORMATION_CACHE, else $XDG_CACHE_HOME/formation, else ~/.cache/formation; builds go under compiled/."""
    base = os.environ.get("FORMATION_CACHE") or os.path.join(
        os.environ.get("XDG_CACHE_HOME") or os.path.expanduser("~/.cache"), "formation"
    )
    return Path(base) / "compiled"


def _sources() -> dict[str, bytes]:
    """Every file of this installation's formation package that a build needs, by path under formation/."""
    files: dict[str, bytes] = {}
    for sub in SUBPACKAGES:
        package = importlib.import_module(f"formation.{sub}")
        for folder in package.__path__:
            base = Path(folder)
            for path in sorted(base.rglob("*")):
                if "__pycache__" in path.parts or not path.is_file():
                    continue
                if path.suffix in (".py", ".toml") or path.name == "py.typed":
                    files[f"{sub}/{path.relative_to(base).as_posix()}"] = path.read_bytes()
    return files


def _mypy_version() -> str:
    """mypy's version.py as written (its `__version__ = "..."`), found without importing mypy, which costs 17 ms of
    every simulate that looks for its cached build."""
    import importlib.util

    spec = importlib.util.find_spec("mypy")
    if spec is not None and spec.origin:
        with contextlib.suppress(OSError):
            return Path(spec.origin).with_name("version.py").read_text()
    raise CompileError("the compiled engine needs mypyc, which comes with mypy: pip install 'formation[compiled]'")


def _cflags() -> str:
    # No fused multiply-add: the compiled modules then round as CPython does (the user's own flags come first).
    return f"{os.environ.get('CFLAGS', '')} -ffp-contract=off".strip()


def native_inits(source: str) -> str:
    """The module's source with an explicit `__init__` written into each frozen dataclass, for mypyc to compile.

    mypyc compiles the methods a class's source holds; the `__init__` that `dataclasses` generates at import is
    interpreted, and it was about half of a compiled tick (0.3-1.2 us a construction, against 0.03 compiled).
    The `__init__` written here takes the dataclass's own parameters in its order, with its defaults, and stores
    each field natively; `dataclasses` keeps an `__init__` the class defines. A default_factory runs when its
    parameter is left out, for which None stands (so an explicit None, a type error for such a field, gets the
    factory's value here and None interpreted). Only a plain case is rewritten: a class with bases, decorator
    options beyond frozen/slots/eq/repr/order/unsafe_hash/match_args, ClassVar, InitVar or KW_ONLY annotations,
    `field()` options beyond default and default_factory, an optional factory field, a default that names
    anything the class body binds, or its own `__init__` or `__post_init__`, is left as it is. Only the copy in
    a build is rewritten; `tests/deploy/test_compiled.py` checks each class's signature against the
    dataclass's."""
    import ast

    tree = ast.parse(source)
    lines = source.splitlines(keepends=True)
    for node in sorted(_frozen_dataclasses(tree), key=lambda n: -(n.end_lineno or 0)):
        init = _init_source(source, node)
        if init is not None:
            indent = " " * node.body[0].col_offset
            at = node.end_lineno or 0
            lines[at:at] = [f"{indent}{line}\n" if line else "\n" for line in ["", *init]]
    return "".join(lines)


_PLAIN_OPTIONS = {"frozen", "slots", "eq", "repr", "order", "unsafe_hash", "match_args"}
"""Decorator options that leave the generated `__init__`'s signature as the fields in order."""


def _named(node: object, name: str) -> bool:
    """Whether an expression is `name` or `module.name`."""
    import ast

    return (isinstance(node, ast.Name) and node.id == name) or (isinstance(node, ast.Attribute) and node.attr == name)


def _frozen_dataclasses(tree: object) -> list[Any]:
    """The classes decorated @dataclass(frozen=True, ...) with only _PLAIN_OPTIONS, no bases and a body of lines."""
    import ast

    found = []
    for node in ast.walk(tree):  # type: ignore[arg-type]
        if not isinstance(node, ast.ClassDef) or node.bases or node.keywords or node.body[0].lineno == node.lineno:
            continue
        for decorator in node.decorator_list:
            if not (isinstance(decorator, ast.Call) and _named(decorator.func, "dataclass")) or decorator.args:
                continue
            options = {k.arg: k.value for k in decorator.keywords}
            frozen = options.get("frozen")
            if set(options) <= _PLAIN_OPTIONS and isinstance(frozen, ast.Constant) and frozen.value is True:
                found.append(node)
    return found


def _init_source(source: str, cls: Any) -> list[str] | None:
    """The lines of the class's `__init__`, or None when it cannot be written exactly (see native_inits)."""
    import ast

    bound = {t.id for s in cls.body if isinstance(s, ast.Assign | ast.AnnAssign)
             for t in (s.targets if isinstance(s, ast.Assign) else [s.target]) if isinstance(t, ast.Name)}  # fmt: skip
    bound |= {s.name for s in cls.body if isinstance(s, ast.FunctionDef | ast.AsyncFunctionDef | ast.ClassDef)}
    if {"__init__", "__post_init__"} & bound:
        return None
    params, body = ["self"], []
    for statement in cls.body:
        if not isinstance(statement, ast.AnnAssign):
            continue
        if not isinstance(statement.target, ast.Name):
            return None
        name, annotation = statement.target.id, ast.get_source_segment(source, statement.annotation) or ""
        if any(word in annotation for word in ("ClassVar", "InitVar", "KW_ONLY")):
            return None
        value = statement.value
        if value is not None and {n.id for n in ast.walk(value) if isinstance(n, ast.Name)} & bound:
            return None  # evaluated at the end of the class body, it could name something else than at the field
        if isinstance(value, ast.Call) and _named(value.func, "field"):
            keywords = {k.arg: k.value for k in value.keywords}
            if value.args or set(keywords) - {"default", "default_factory"}:
                return None
            if "default_factory" in keywords:
                if any(word in annotation for word in ("None", "Optional", "Any")):
                    return None  # None already means something for this field
                factory = ast.get_source_segment(source, keywords["default_factory"])
                params.append(f"{name}: {annotation} | None = None")
                body.append(f"self.{name} = ({factory})() if {name} is None else {name}  # type: ignore")
                continue
            value = keywords.get("default")
        default = "" if value is None else f" = {ast.get_source_segment(source, value)}"
        params.append(f"{name}: {annotation}{default}")
        body.append(f"self.{name} = {name}  # type: ignore")
    if len(params) == 1:
        return None
    return [f"def __init__({', '.join(params)}) -> None:", *(f"    {line}" for line in body)]


def build_key(files: dict[str, bytes]) -> str:
    import hashlib

    digest = hashlib.sha256()
    digest.update(f"{sys.version}|{sys.platform}|{_mypy_version()}|{_cflags()}|{'|'.join(CORE)}|{BUILD_SETUP}".encode())
    for name in sorted(files):
        digest.update(name.encode() + b"\0" + hashlib.sha256(files[name]).digest())
    return digest.hexdigest()[:KEY_LENGTH]


def build(root: Path | None = None, quiet: bool = True) -> Path:
    """The directory of a compiled build of this installation's sources, built now if the cache lacks it."""
    try:
        return _build(root, quiet)
    except OSError as exc:  # an unwritable cache, a file where the cache should be, a full disk
        where = exc.filename or (root or cache_root())
        raise CompileError(f"cannot build the compiled engine in {where}: {exc.strerror or exc}") from None


def _build(root: Path | None, quiet: bool) -> Path:
    import shutil
    import subprocess
    import tempfile
    import time

    files = _sources()
    target = (root or cache_root()) / build_key(files)
    try:
        os.utime(target / DONE)  # marks it used: see prune_unused
        return target
    except FileNotFoundError:
        pass  # not built yet (or just pruned): build it
    except OSError:  # a cache this user may read but not write: used, not marked
        if (target / DONE).exists():
            return target
    target.parent.mkdir(parents=True, exist_ok=True)
    prune_unused(target.parent, time.time())
    for old in target.parent.glob(".build-*"):
        with contextlib.suppress(OSError):  # another process may be removing it too
            if time.time() - old.stat().st_mtime > STALE_BUILD:
                shutil.rmtree(old, ignore_errors=True)
    if not quiet:
        print(f"building the compiled engine into {target} (once per source version)", file=sys.stderr)
    work = Path(tempfile.mkdtemp(prefix=".build-", dir=target.parent))
    keep = False
    try:
        for name, data in files.items():
            path = work / "formation" / name
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_bytes(native_inits(data.decode()).encode() if name in CORE else data)
        # mypyc names modules by their paths: formation/ must be a regular package in the build.
        (work / "formation" / "__init__.py").write_text('"""formation, compiled by mypyc (deploy/compiled.py)."""\n')
        # Third-party modules without type information (msgpack, zenoh, mcap) are Any to mypyc.
        (work / "mypy.ini").write_text("[mypy]\nignore_missing_imports = True\n")
        env = {**os.environ, "CFLAGS": _cflags()}
        env.pop("MYPYPATH", None)
        cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
        env["FORMATION_BUILD_JOBS"] = str(cores or 1)
        log = work / "mypyc.log"
        (work / "setup.py").write_text(BUILD_SETUP)
        modules = ",".join(f"formation/{m}" for m in CORE)
        with log.open("wb") as out:
            done = subprocess.run(
                [sys.executable, "setup.py", modules, "build_ext", "--inplace"],
                cwd=work, env=env, stdout=out, stderr=subprocess.STDOUT, check=False,
            )  # fmt: skip
        if done.returncode != 0:
            keep = True
            lines = log.read_text(errors="replace").strip().splitlines()
            first = next((line for line in lines if "error" in line), lines[-1] if lines else "no output")
            raise CompileError(f"mypyc could not build the compiled engine ({first}); full log in {log}")
        for scratch in ("build", ".mypy_cache"):  # 12 of a build's 15 MB, and nothing imports them
            shutil.rmtree(work / scratch, ignore_errors=True)
        (work / "setup.py").unlink()
        (work / DONE).write_text(" ".join(CORE) + "\n")
        (work / DONE).chmod(0o666)  # every user of a shared cache marks the build used
        work.chmod(0o755)  # mkdtemp made it private; a shared cache is read by others
        if target.exists() and not (target / DONE).exists():
            shutil.rmtree(target)  # what is left of a build someone deleted in part: never used, replaced
        try:
            os.replace(work, target)
        except OSError:
            # Another process finished the same build first: its copy is identical.
            if not (target / DONE).exists():
                raise
    finally:
        if not keep:
            shutil.rmtree(work, ignore_errors=True)
    return target


def prune_unused(root: Path, now: float) -> list[Path]:
    """Remove the complete builds under `root` that no process has started from for UNUSED_BUILD seconds before
    `now` (each marks its build, in `build` and `engine`), except any on this process's path; returns them.
    Only directories named like a build key and marked complete are touched."""
    import shutil

    try:
        entries = sorted(root.iterdir())
    except OSError:  # a cache that can be written but not listed: nothing to prune
        return []
    on_path = {os.path.abspath(entry) for entry in sys.path}
    removed = []
    for build_dir in entries:
        name = build_dir.name
        if len(name) != KEY_LENGTH or name.strip("0123456789abcdef") or os.path.abspath(build_dir) in on_path:
            continue
        with contextlib.suppress(OSError):  # another process may be removing it too
            if now - (build_dir / DONE).stat().st_mtime > UNUSED_BUILD:
                # Renamed first, in one step: a build half removed is then a `.build-*` leftover, never used.
                doomed = root / f".build-pruned-{name}"
                os.replace(build_dir, doomed)
                removed.append(build_dir)
                shutil.rmtree(doomed, ignore_errors=True)
    return removed


def cached_build(root: Path | None = None) -> Path | None:
    """The complete build of this installation's sources, if one is in the cache already (`formation compile`, or
    an earlier `--engine compiled`); never builds. None without mypyc too: a build can only be keyed with it."""
    try:
        target = (root or cache_root()) / build_key(_sources())
        if not (target / DONE).is_file():
            return None
    except (CompileError, OSError):  # no mypyc, or a cache this user cannot read: interpreted, as without one
        return None
    _mark_used(target)
    return target


def build_for(wanted: str | None) -> Path | None:
    """The build a command given `wanted` (None: no --engine) starts from, or None to run as this process does:
    asked for the compiled engine while interpreted, this version's build (built now if the cache lacks it); asked
    for none while interpreted, the cached build if there is one."""
    if wanted == "python" or engine() == "compiled":
        return None
    return build(quiet=False) if wanted == "compiled" else cached_build()


def engine() -> str:
    """Which engine this process is running: "compiled" when the agent step comes from a mypyc build (whose use it
    then marks, as `build` does: a process started from PYTHONPATH never calls `build`). It asks the import system
    and imports nothing, so a command can tell before its imports whether to restart on a build."""
    import importlib.util

    spec = importlib.util.find_spec("formation.agents.agent")  # the imported module's own spec, once imported
    if spec is None or str(spec.origin).endswith(".py"):
        return "python"
    _mark_used(Path(str(spec.origin)).parents[2])
    return "compiled"


@functools.cache
def _mark_used(build_dir: Path) -> None:
    """Once per process (a sweep worker asks `engine` for every trial): this process started from the build."""
    with contextlib.suppress(OSError):
        os.utime(build_dir / DONE)


def require_engine(wanted: str, who: str, hint: str) -> None:
    """A process given an engine must be running it: a mismatch is an error, never a silent fallback."""
    running = engine()
    if running != wanted:
        raise CompileError(f"{who} runs the {running} engine, not the {wanted} one it was given ({hint})")


BOOTSTRAP = (
    "import runpy, sys; sys.path.insert(0, sys.argv.pop(1)); "
    "runpy.run_module(sys.argv.pop(1), run_name='__main__', alter_sys=True)"
)
"""`-c BOOTSTRAP BUILD MODULE ARGS...` runs MODULE with BUILD first on sys.path, even under -E (no PYTHONPATH)."""


def child_command(
    build: Path | None, module: str = "formation.deploy.cli", environment: bool = False
) -> tuple[str, ...]:
    """How a launcher starts a child: `python -E -P` (no PYTHONPATH, no current directory on sys.path) running
    `module` from the installed package, or with the compiled `build` first on its path. With `environment` the
    PYTHON* variables apply (`-P` only): a command restarting itself on a build keeps the user's settings."""
    isolated = (sys.executable, "-P") if environment else (sys.executable, "-E", "-P")
    return (*isolated, "-m", module) if build is None else (*isolated, "-c", BOOTSTRAP, str(build), module)
