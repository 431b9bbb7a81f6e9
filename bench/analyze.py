"""`formation analyze` on a log of over a million messages, against the rate at which mcap alone reads it.

    python bench/analyze.py [--duration 600] [--repeat 5] [--log FILE.mcap] [--against REV]

Writes (once) the wedge30 scenario's log with `formation simulate --out` (30 robots, 91 samples a tick),
then times in the same run: the mcap library iterating every message of the file (the ceiling: no
decoding, no work, garbage collector off as in analyze), analyze's own reader alone (mcap's decompression and
our chunk walk, yielding every message and doing nothing with it), and `analysis.report.analyze` producing the
full document. Reports the rates and analyze's ratio to the library's (target >= 0.8) and to its own reader's
(what its work costs on top of reading).

With `--against REV` it then times, in --repeat back-to-back triples of fresh processes (as the command
runs), mcap alone, the analyze of git revision REV of this repository (a temporary worktree put first on
PYTHONPATH) and the installed analyze (this tree, for an editable install): what a change gained, measured
in the same run.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from mcap.reader import make_reader
from mcap.records import Message
from mcap.stream_reader import StreamReader

from formation.analysis.log import LogRecords
from formation.protocol.collector import collector_paused


def mcap_alone(path: Path) -> int:
    """Iterate every message with the garbage collector off, as analyze reads, in file order one chunk at a time:
    the fastest the library goes (its seeking reader, asked for file order, decompresses the whole file first
    and was 15-25 % slower on a grid100 log)."""
    with collector_paused(), open(path, "rb") as f:
        return sum(type(record) is Message for record in StreamReader(f, skip_magic=False).records)


def our_reader(path: Path) -> int:
    """The messages as analyze's own reader yields them (`LogRecords.raw`: mcap's decompression, our chunk walk),
    with nothing done with them: what analyze's work costs on top of its reading."""
    with collector_paused():
        return sum(1 for _ in LogRecords(path).raw())


def mcap_seeking(path: Path) -> int:
    """The same through the library's usual call, `make_reader(f).iter_messages(log_time_order=False)`."""
    with collector_paused(), open(path, "rb") as f:
        return sum(1 for _ in make_reader(f).iter_messages(log_time_order=False))


FRESH = """
import sys, time
from pathlib import Path
sys.path.insert(0, sys.argv[3])
from analyze import mcap_alone
from formation.analysis.report import analyze
path = Path(sys.argv[2])
started = time.perf_counter()
mcap_alone(path) if sys.argv[1] == "mcap" else analyze(path)
print(time.perf_counter() - started)
"""
"""One timing in a fresh process: mcap alone, or analyze from whichever formation is first on the path."""


def against(rev: str, log: Path, repeat: int, tmp: Path) -> None:
    """Triples of fresh processes: mcap alone, REV's analyze, the installed analyze; ratios within each."""
    from formation.deploy.compiled import SUBPACKAGES

    repo, here = Path(__file__).resolve().parent.parent, str(Path(__file__).resolve().parent)
    tree, package = tmp / "tree", tmp / "old" / "formation"
    subprocess.run(["git", "-C", str(repo), "worktree", "add", "--detach", str(tree), rev], check=True)
    try:
        package.mkdir(parents=True)
        (package / "__init__.py").write_text("")
        for sub in SUBPACKAGES:
            (package / sub).symlink_to(tree / sub)
        plain = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
        runs = {"mcap": plain, rev: {**plain, "PYTHONPATH": str(package.parent)}, "installed": plain}
        times: dict[str, list[float]] = {name: [] for name in runs}
        for _ in range(repeat):
            for name, env in runs.items():
                argv = [sys.executable, "-c", FRESH, "mcap" if name == "mcap" else "analyze", str(log), here]
                times[name].append(
                    float(subprocess.run(argv, env=env, capture_output=True, text=True, check=True).stdout)
                )
            print("  ".join(f"{name} {times[name][-1]:.2f} s" for name in runs), flush=True)
    finally:
        subprocess.run(["git", "-C", str(repo), "worktree", "remove", "--force", str(tree)], check=False)
    best = {name: min(values) for name, values in times.items()}
    faster = sum(new < old for new, old in zip(times["installed"], times[rev], strict=True))
    print(
        f"fresh processes, ratio of the bests to mcap alone: {rev} {best['mcap'] / best[rev]:.2f}, installed "
        f"{best['mcap'] / best['installed']:.2f}; installed faster in {faster} of {repeat} triples"
    )


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument(
        "--duration", type=float, default=600.0, help="simulated seconds of wedge30 (600: 1.1 M messages)"
    )
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--log", help="use this log instead of writing one")
    parser.add_argument("--against", metavar="REV", help="also compare with the analyze of this git revision")
    args = parser.parse_args()
    from formation.analysis.report import analyze
    from formation.deploy.scenario import bundled

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(args.log) if args.log else Path(tmp) / "wedge30.mcap"
        if not args.log:
            started = time.perf_counter()
            subprocess.run(
                [sys.executable, "-m", "formation.deploy.cli", "simulate", str(bundled("wedge30")), "--set",
                 f"run.duration={args.duration}", "--out", str(path)],
                check=True, capture_output=True,
            )  # fmt: skip
            print(f"wrote {path.stat().st_size / 1e6:.0f} MB in {time.perf_counter() - started:.0f} s")
        ceilings, seeking, walks, rates = [], [], [], []
        for _ in range(args.repeat):
            started = time.perf_counter()
            n = mcap_alone(path)
            ceilings.append(n / (time.perf_counter() - started))
            started = time.perf_counter()
            seeking.append(mcap_seeking(path) / (time.perf_counter() - started))
            started = time.perf_counter()
            walks.append(our_reader(path) / (time.perf_counter() - started))
            started = time.perf_counter()
            doc = analyze(path)
            rates.append(doc["log"]["messages"] / (time.perf_counter() - started))
            print(
                f"mcap alone {ceilings[-1]:9,.0f} msg/s   (its seeking reader {seeking[-1]:9,.0f})   "
                f"analyze's reader alone {walks[-1]:9,.0f}   analyze {rates[-1]:9,.0f} msg/s",
                flush=True,
            )
        if args.against:
            against(args.against, path, args.repeat, Path(tmp))
    print(f"log: {n:,} messages, {doc['ticks']} ticks, {len(doc['robots'])} robots")
    print(f"mcap iteration alone: {max(ceilings):,.0f} messages/s (best of {args.repeat})")
    print(f"  through make_reader's iter_messages: {max(seeking):,.0f} messages/s (analyze / it: "
          f"{max(rates) / max(seeking):.2f})")  # fmt: skip
    print(f"analyze's own reader alone: {max(walks):,.0f} messages/s (analyze / it: {max(rates) / max(walks):.2f})")
    print(f"formation analyze:    {max(rates):,.0f} messages/s (best of {args.repeat})")
    paired = sorted(r / c for r, c in zip(rates, ceilings, strict=True))
    print(
        f"ratio of the bests {max(rates) / max(ceilings):.2f}; median of the {args.repeat} back-to-back pairs "
        f"{paired[len(paired) // 2]:.2f} (target >= 0.8); this machine's run-to-run spread is large"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
