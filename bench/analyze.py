"""`formation analyze` on a log of over a million messages, against the rate at which mcap alone reads it.

    python bench/analyze.py [--duration 600] [--repeat 3] [--log FILE.mcap]

Writes (once) the wedge30 scenario's log with `formation simulate --out` (30 robots, 91 samples a tick),
then times in the same run: the mcap library iterating every message of the file (the ceiling: no
decoding, no work, garbage collector off as in analyze), and `analysis.report.analyze` producing the full
document. Reports both rates and
their ratio (target >= 0.8).
"""

from __future__ import annotations

import argparse
import gc
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from mcap.reader import make_reader


def mcap_alone(path: Path) -> int:
    """Iterate every message with the garbage collector off, as analyze reads (the fastest the library goes)."""
    n = 0
    gc.disable()
    try:
        with open(path, "rb") as f:
            for _ in make_reader(f).iter_messages(log_time_order=False):
                n += 1
    finally:
        gc.enable()
    return n


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument(
        "--duration", type=float, default=600.0, help="simulated seconds of wedge30 (600: 1.1 M messages)"
    )
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--log", help="use this log instead of writing one")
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
        ceilings, rates = [], []
        for _ in range(args.repeat):
            started = time.perf_counter()
            n = mcap_alone(path)
            ceilings.append(n / (time.perf_counter() - started))
            started = time.perf_counter()
            doc = analyze(path)
            rates.append(doc["log"]["messages"] / (time.perf_counter() - started))
            print(f"mcap alone {ceilings[-1]:9,.0f} msg/s   analyze {rates[-1]:9,.0f} msg/s", flush=True)
    print(f"log: {n:,} messages, {doc['ticks']} ticks, {len(doc['robots'])} robots")
    print(f"mcap iteration alone: {max(ceilings):,.0f} messages/s (best of {args.repeat})")
    print(f"formation analyze:    {max(rates):,.0f} messages/s (best of {args.repeat})")
    paired = sorted(r / c for r, c in zip(rates, ceilings, strict=True))
    print(
        f"ratio of the bests {max(rates) / max(ceilings):.2f}; median of the {args.repeat} back-to-back pairs "
        f"{paired[len(paired) // 2]:.2f} (target >= 0.8); this machine's run-to-run spread is large"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
