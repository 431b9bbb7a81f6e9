"""`formation plot`: the figures a person wants to see after a run, from its log.

- trajectories.png: paths coloured by mode, robot discs (D) and safety circles (D + d) at snapshots,
  as the paper's Figs. 8 and 9;
- errors.png: dx, dy, dθ of each follower over a window, a second log overlaid (Figs. 10-12);
- distances.png: every pair's distance, with the 2D (contact) and 2(D + d) (unsafe) lines;
- modes.png: each robot's mode timeline;
- formation.gif (with --gif): the formation moving.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.collections import LineCollection
from matplotlib.patches import Circle, Patch

from formation.analysis.foxglove import MODE_COLOURS
from formation.analysis.metrics import Trajectory, pair_blocks, slot_errors, window_ticks
from formation.analysis.progress import Progress
from formation.protocol.body import Body
from formation.protocol.messages import MODES

SNAPSHOTS = 5
COLOURS = np.array([MODE_COLOURS[m] for m in MODES])


def _legend(ax: Any, codes: np.ndarray) -> None:
    used = sorted({int(c) for c in np.unique(codes)})
    ax.legend(handles=[Patch(color=COLOURS[c], label=MODES[c]) for c in used], loc="best", fontsize=8)


def trajectories(traj: Trajectory, body: Body, out: Path, title: str) -> Path:
    fig, ax = plt.subplots(figsize=(10, 6))
    n = len(traj.ticks)
    snaps = np.linspace(0, n - 1, SNAPSHOTS).round().astype(int)
    for k, rid in enumerate(traj.ids):
        xy = traj.poses[:, k, :2]
        segments = np.stack([xy[:-1], xy[1:]], axis=1)
        ax.add_collection(LineCollection(list(segments), colors=COLOURS[traj.modes[:-1, k]], linewidths=1.5))
        for s in snaps:
            x, y, th = traj.poses[s, k]
            ax.add_patch(Circle((x, y), body.D, fill=False, lw=1.0, color="black"))
            ax.add_patch(Circle((x, y), body.safety_radius, fill=False, lw=0.7, ls="--", color="grey"))
            ax.arrow(x, y, body.D * np.cos(th), body.D * np.sin(th), head_width=0.6, color="black", lw=0.8)
        x0, y0 = traj.poses[0, k, :2]
        ax.annotate(rid, (x0, y0), xytext=(4, 4), textcoords="offset points", fontsize=9)
    ax.autoscale()
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    times = ", ".join(f"{traj.times[s]:.0f}" for s in snaps)
    ax.set_title(f"{title}: paths coloured by mode; bodies (D) and safety circles (D + d) at t = {times} s")
    _legend(ax, traj.modes)
    return _save(fig, out / "trajectories.png")


def errors(runs: list[tuple[str, Trajectory]], window: tuple[float, float] | None, out: Path) -> Path:
    followers = list(runs[0][1].offsets)
    fig, axes = plt.subplots(3, 1, figsize=(10, 8), sharex=True)
    styles = ["-", "--", ":"]
    for n, (label, traj) in enumerate(runs):
        t = traj.times
        sel = window_ticks(t, window) if window is not None else np.ones(len(t), dtype=bool)
        for rid in followers:
            if rid not in traj.offsets:
                continue
            delta, _ = slot_errors(traj, rid)
            for a, ax in enumerate(axes):
                ax.plot(t[sel], delta[sel, a], styles[n % 3], lw=1.0, label=f"{label} {rid}")
    for ax, name in zip(axes, ("dx (m)", "dy (m)", "dθ (rad)"), strict=True):
        ax.set_ylabel(name)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8, loc="best")
    axes[-1].set_xlabel("t (s)")
    axes[0].set_title("reference pose minus follower pose: dx = x_r - x_i, dy = y_r - y_i, dθ = θ_r - θ_i")
    return _save(fig, out / "errors.png")


CLOSEST_PAIRS = 8
"""With more pairs than this, distances.png shows the closest distance of each tick and these closest pairs."""


def distances(traj: Trajectory, body: Body, out: Path) -> Path:
    fig, ax = plt.subplots(figsize=(10, 4))
    closest = np.full(len(traj.ticks), np.inf)
    per_pair: dict[tuple[int, int], float] = {}
    for start, dist, pairs in pair_blocks(traj.poses):
        if pairs:
            closest[start : start + len(dist)] = dist.min(axis=1)
            for p, pair in enumerate(pairs):
                per_pair[pair] = min(per_pair.get(pair, np.inf), float(dist[:, p].min()))
    shown = sorted(per_pair, key=per_pair.__getitem__)[:CLOSEST_PAIRS] if len(per_pair) > CLOSEST_PAIRS else per_pair
    idx = {pair: n for n, pair in enumerate(per_pair)}
    if len(per_pair) > CLOSEST_PAIRS:
        ax.plot(traj.times, closest, lw=1.2, color="black", label="closest pair at each tick")
    for start, dist, _ in pair_blocks(traj.poses):
        for pair in shown:
            i, j = pair
            label = f"{traj.ids[i]}-{traj.ids[j]}" if start == 0 else None
            ax.plot(
                traj.times[start : start + len(dist)],
                dist[:, idx[pair]],
                lw=1.0,
                color=f"C{list(shown).index(pair) % 10}",
                label=label,
            )
    contact, unsafe = body.contact_distance, body.unsafe_distance
    ax.axhline(contact, color="red", lw=1.0, ls="--", label=f"2D = {contact:g} m (contact below)")
    ax.axhline(unsafe, color="orange", lw=1.0, ls="--", label=f"2(D + d) = {unsafe:g} m (unsafe at and below)")
    ax.set_xlabel("t (s)")
    ax.set_ylabel("distance (m)")
    ax.set_yscale("log")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8, loc="best")
    return _save(fig, out / "distances.png")


def modes(traj: Trajectory, out: Path) -> Path:
    fig, ax = plt.subplots(figsize=(10, 0.6 * len(traj.ids) + 1.2))
    t = traj.times
    for k, _rid in enumerate(traj.ids):
        codes = traj.modes[:, k]
        starts = np.flatnonzero(np.r_[True, codes[1:] != codes[:-1]])
        ends = np.r_[starts[1:], len(codes)]
        spans = [(t[a], (t[b - 1] + traj.dt) - t[a]) for a, b in zip(starts, ends, strict=True)]
        ax.broken_barh(spans, (k - 0.4, 0.8), facecolors=[COLOURS[codes[a]] for a in starts])
    ax.set_yticks(range(len(traj.ids)), traj.ids)
    ax.set_xlabel("t (s)")
    ax.invert_yaxis()
    _legend(ax, traj.modes)
    return _save(fig, out / "modes.png")


def animation(traj: Trajectory, body: Body, out: Path, frames: int = 120) -> Path:
    from matplotlib.animation import FuncAnimation, PillowWriter

    fig, ax = plt.subplots(figsize=(8, 5))
    xy = traj.poses[:, :, :2]
    pad = 3 * body.D
    ax.set_xlim(xy[..., 0].min() - pad, xy[..., 0].max() + pad)
    ax.set_ylim(xy[..., 1].min() - pad, xy[..., 1].max() + pad)
    ax.set_aspect("equal")
    picks = np.linspace(0, len(traj.ticks) - 1, frames).round().astype(int)
    discs = [Circle((0.0, 0.0), body.D, color="grey") for _ in traj.ids]
    for disc in discs:
        ax.add_patch(disc)
    trails = [ax.plot([], [], lw=1.0)[0] for _ in traj.ids]
    label = ax.set_title("")
    progress = Progress("gif", frames)

    def draw(f: int) -> list[Any]:
        s = picks[f]
        for k in range(len(traj.ids)):
            discs[k].center = tuple(xy[s, k])
            discs[k].set_color(COLOURS[traj.modes[s, k]])
            trails[k].set_data(xy[: s + 1, k, 0], xy[: s + 1, k, 1])
        label.set_text(f"t = {traj.times[s]:.1f} s")
        progress.advance()
        return [*discs, *trails, label]

    anim = FuncAnimation(fig, draw, frames=frames, blit=False)
    path = out / "formation.gif"
    anim.save(path, writer=PillowWriter(fps=15))
    plt.close(fig)
    progress.done()
    return path


def _save(fig: Any, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
