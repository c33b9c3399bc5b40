"""Paper-style figures of a run (Figs. 7–20): path, tracking error, velocities, Jacobians,
the avoidance rotation angle and fictitious force when avoidance acted, and the fleet's
closest approaches (robot to robot, robot to obstacle) on the floor."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

LEGEND_MAX = 16  # robots; beyond this the path figure names robots at their start points
_QUALITATIVE = ("tab20", "tab20b", "tab20c")


def robot_colors(n: int) -> list[tuple]:
    """One distinct colour per robot from qualitative colormaps (tab10 for small fleets,
    then tab20, tab20b, tab20c: 60 colours before they repeat)."""
    if n <= 10:
        return [plt.get_cmap("tab10")(i) for i in range(n)]
    pool = [plt.get_cmap(name)(i) for name in _QUALITATIVE for i in range(20)]
    return [pool[i % len(pool)] for i in range(n)]


def min_pair_distance_series(xy: np.ndarray, chunk: int = 256) -> np.ndarray:
    """Closest centre-to-centre distance between any two robots at each step, (T,); NaN with
    fewer than two robots. Chunked over time so large fleets stay within memory."""
    T, n = xy.shape[:2]
    out = np.full(T, np.nan)
    if n < 2:
        return out
    iu = np.triu_indices(n, 1)
    for k in range(0, T, chunk):
        p = xy[k : k + chunk]
        d = np.linalg.norm(p[:, :, None, :] - p[:, None, :, :], axis=3)[:, iu[0], iu[1]]
        out[k : k + chunk] = d.min(axis=1)
    return out


def _legend(ax, n: int, **kw) -> None:
    if n <= LEGEND_MAX:
        ax.legend(fontsize=8, **kw)


def write_plots(result, out: Path) -> list[Path]:
    """Writes the PNG figures of ``result`` (a ``RunResult``) into ``out``; returns paths."""
    out.mkdir(parents=True, exist_ok=True)
    h = result.history
    scn = result.scenario
    t = h["t"]
    ids = result.ids
    n = len(ids)
    colors = robot_colors(n)
    written: list[Path] = []

    def save(fig, name: str) -> None:
        path = out / name
        fig.tight_layout()
        fig.savefig(path, dpi=110)
        plt.close(fig)
        written.append(path)

    # Image-plane path with its reference (Figs. 7, 11, 15, 19). References go underneath,
    # dashed and thin; true paths on top, earlier robots drawn thicker, so two robots on one
    # circle both stay visible.
    fig, ax = plt.subplots(figsize=(8, 8 * scn.camera.height / scn.camera.width + 0.5))
    robots_report = (result.report or {}).get("robots", {})
    for i, rid in enumerate(ids):
        c = colors[i]
        ax.plot(h["ref_pos"][:, i, 0], h["ref_pos"][:, i, 1], "--", lw=0.7, color=c,
                alpha=0.6, zorder=1)  # fmt: skip
        lw = max(1.2, 4.5 - 1.7 * i) if n <= 4 else 3.2 - 2.2 * i / (n - 1)
        ax.plot(h["true_pos"][:, i, 0], h["true_pos"][:, i, 1], lw=lw, color=c, alpha=0.75,
                zorder=2 + i / max(n, 1), label=f"robot {rid}")  # fmt: skip
        seen = np.flatnonzero(np.isfinite(h["true_pos"][:, i, 0]))  # a recording starts blind
        x0, y0 = h["true_pos"][seen[0] if len(seen) else 0, i]
        ax.plot(x0, y0, "o", ms=5, color=c, mec="black", mew=0.5, zorder=4)
        if n > LEGEND_MAX:
            ax.annotate(str(rid), (x0, y0), xytext=(3, 3), textcoords="offset points",
                        fontsize=6, color=c, zorder=5)  # fmt: skip
        ref = h["ref_pos"][:, i]
        finite = np.flatnonzero(np.isfinite(ref[:, 0]))
        if robots_report.get(str(rid), {}).get("arrived") is not None and len(finite):
            ax.plot(*ref[finite[-1]], "X", ms=7, color=c, mec="black", mew=0.5, zorder=4)
    for cx, cy, r in result.obstacles:
        ax.add_patch(plt.Circle((cx, cy), r, color="tab:red", alpha=0.35))
        ax.add_patch(
            plt.Circle((cx, cy), r + scn.avoidance.d_min, fill=False, ls=":", color="tab:red")
        )
    ax.set_xlim(0, scn.camera.width)
    ax.set_ylim(scn.camera.height, 0)
    ax.set_aspect("equal")
    ax.set_xlabel("x (px)")
    ax.set_ylabel("y (px)")
    ax.set_title(f"{scn.name}: image-plane path (dashed: reference, o: start, X: goal)")
    _legend(ax, n, loc="best")
    save(fig, "path.png")

    # Tracking error (Figs. 8, 12, 16): a distance, so the axis starts at 0.
    # A recording carries the controller's own error (states, 10 Hz): poses and references
    # arrive at different rates, their difference would saw-tooth.
    err = h["err_px"] if "err_px" in h else np.linalg.norm(h["ref_pos"] - h["true_pos"], axis=2)
    fig, ax = plt.subplots(figsize=(8, 3.5))
    for i, rid in enumerate(ids):
        ax.plot(t, err[:, i], lw=1, color=colors[i], label=f"robot {rid}")
    ax.axvline(scn.settle, color="grey", ls=":", lw=1)
    ax.set_xlabel("t (s)")
    ax.set_ylabel("|x_d - x_c| (px)")
    ax.set_yscale("symlog", linthresh=2.0)
    ax.set_ylim(bottom=0.0)
    ax.set_title("tracking error (dotted: start of the metrics)")
    _legend(ax, n)
    save(fig, "error.png")

    # Linear and angular velocities on the image (Figs. 9, 13, 17).
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(8, 5), sharex=True)
    for i, rid in enumerate(ids):
        a1.plot(t, h["v_img"][:, i], lw=1, color=colors[i], label=f"robot {rid}")
        a2.plot(t, h["w_img"][:, i], lw=1, color=colors[i])
    a1.set_ylabel("v (px/s)")
    a2.set_ylabel("ω (rad/s)")
    a2.set_xlabel("t (s)")
    _legend(a1, n)
    a1.set_title("image-plane velocities")
    save(fig, "velocities.png")

    # Jacobian estimates against the (unknown to the controller) truth (Figs. 10, 14, 18).
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(8, 5), sharex=True)
    for i, _rid in enumerate(ids):
        a1.plot(t, h["jv"][:, i], lw=1.2, color=colors[i])
        a1.plot(t, h["jv_true"][:, i], ":", color=colors[i], lw=1)
        a2.plot(t, h["jw"][:, i], lw=1.2, color=colors[i])
        a2.plot(t, h["jw_true"][:, i], ":", color=colors[i], lw=1)
    a1.set_ylabel("Ĵ_v·K_v (px/s per u)")
    a2.set_ylabel("Ĵ_ω·K_ω")
    a2.set_xlabel("t (s)")
    truth = np.isfinite(h["jv_true"]).any()  # a recording of the bus has none
    a1.set_title("estimated Jacobians" + (" (dotted: local truth)" if truth else ""))
    save(fig, "jacobians.png")

    # Avoidance: rotation angle and fictitious force (Fig. 20).
    if np.any(np.abs(h["psi"]) > 1e-3):
        fig, (a1, a2) = plt.subplots(2, 1, figsize=(8, 4.5), sharex=True)
        for i, rid in enumerate(ids):
            a1.plot(t, np.degrees(h["psi"][:, i]), lw=1, color=colors[i], label=f"robot {rid}")
            a2.plot(t, h["force"][:, i], lw=1, color=colors[i])
        a1.set_ylabel("ψ (deg)")
        a2.set_ylabel("fictitious force")
        a2.set_xlabel("t (s)")
        a1.set_title("obstacle avoidance")
        _legend(a1, n)
        save(fig, "avoidance.png")

    # Closest approaches on the floor, from ground truth: what "collisions" counts.
    panels = []  # none without ground truth (a recording of the bus: fleet/recording.py)
    if n >= 2 and "floor_xy" in h:
        panels.append("pairs")
    if len(result.obstacles) and "floor_xy" in h:
        panels.append("obstacles")
    if panels:
        from sim.report import obstacle_clearance_m

        fig, axes = plt.subplots(len(panels), 1, figsize=(8, 2.6 * len(panels) + 0.6),
                                 sharex=True, squeeze=False)  # fmt: skip
        body = scn.dynamics.body_radius
        for ax, panel in zip(axes[:, 0], panels, strict=True):
            if panel == "pairs":
                ax.plot(t, min_pair_distance_series(h["floor_xy"]), lw=1.2, color="tab:blue")
                ax.axhline(2.0 * body, color="tab:red", ls="--", lw=1,
                           label=f"contact: 2 × body radius = {2.0 * body:.2f} m")  # fmt: skip
                ax.set_ylabel("closest robots,\ncentre to centre (m)")
            else:
                clear = obstacle_clearance_m(scn, h["floor_xy"], result.obstacles)
                series = clear.reshape(len(t), -1).min(axis=1)
                ax.plot(t, np.where(np.isfinite(series), series, np.nan), lw=1.2,
                        color="tab:green")  # fmt: skip
                ax.axhline(0.0, color="tab:red", ls="--", lw=1, label="contact")
                ax.set_ylabel("closest obstacle,\nbody edge to edge (m)")
            ax.set_ylim(bottom=min(0.0, ax.get_ylim()[0]))
            ax.legend(fontsize=8, loc="upper right")
        axes[-1, 0].set_xlabel("t (s)")
        axes[0, 0].set_title(f"{scn.name}: closest approaches on the floor (ground truth)")
        save(fig, "distance.png")
    return written
