"""Paper-style figures of a run (Figs. 7–20): path, tracking error, velocities, Jacobians,
and the avoidance rotation angle and fictitious force when avoidance acted."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np


def write_plots(result, out: Path) -> list[Path]:
    """Writes the PNG figures of ``result`` (a ``RunResult``) into ``out``; returns paths."""
    out.mkdir(parents=True, exist_ok=True)
    h = result.history
    scn = result.scenario
    t = h["t"]
    ids = result.ids
    written: list[Path] = []

    def save(fig, name: str) -> None:
        path = out / name
        fig.tight_layout()
        fig.savefig(path, dpi=110)
        plt.close(fig)
        written.append(path)

    # Image-plane path with its reference (Figs. 7, 11, 15, 19).
    fig, ax = plt.subplots(figsize=(8, 8 * scn.camera.height / scn.camera.width + 0.5))
    for i, rid in enumerate(ids):
        line = ax.plot(h["true_pos"][:, i, 0], h["true_pos"][:, i, 1], lw=1.2, label=f"robot {rid}")
        ax.plot(
            h["ref_pos"][:, i, 0],
            h["ref_pos"][:, i, 1],
            "--",
            lw=0.9,
            color=line[0].get_color(),
            alpha=0.7,
        )
        ax.plot(*h["true_pos"][0, i], "o", color=line[0].get_color())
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
    ax.set_title(f"{scn.name}: image-plane path (dashed: reference)")
    ax.legend(loc="best", fontsize=8)
    save(fig, "path.png")

    # Tracking error (Figs. 8, 12, 16).
    err = np.linalg.norm(h["ref_pos"] - h["true_pos"], axis=2)
    fig, ax = plt.subplots(figsize=(8, 3.5))
    for i, rid in enumerate(ids):
        ax.plot(t, err[:, i], lw=1, label=f"robot {rid}")
    ax.axvline(scn.settle, color="grey", ls=":", lw=1)
    ax.set_xlabel("t (s)")
    ax.set_ylabel("|x_d - x_c| (px)")
    ax.set_yscale("symlog", linthresh=2.0)
    ax.set_title("tracking error (dotted: start of the metrics)")
    ax.legend(fontsize=8)
    save(fig, "error.png")

    # Linear and angular velocities on the image (Figs. 9, 13, 17).
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(8, 5), sharex=True)
    for i, rid in enumerate(ids):
        a1.plot(t, h["v_img"][:, i], lw=1, label=f"robot {rid}")
        a2.plot(t, h["w_img"][:, i], lw=1)
    a1.set_ylabel("v (px/s)")
    a2.set_ylabel("ω (rad/s)")
    a2.set_xlabel("t (s)")
    a1.legend(fontsize=8)
    a1.set_title("image-plane velocities")
    save(fig, "velocities.png")

    # Jacobian estimates against the (unknown to the controller) truth (Figs. 10, 14, 18).
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(8, 5), sharex=True)
    for i, _rid in enumerate(ids):
        line = a1.plot(t, h["jv"][:, i], lw=1.2)
        a1.plot(t, h["jv_true"][:, i], ":", color=line[0].get_color(), lw=1)
        line = a2.plot(t, h["jw"][:, i], lw=1.2)
        a2.plot(t, h["jw_true"][:, i], ":", color=line[0].get_color(), lw=1)
    a1.set_ylabel("Ĵ_v·K_v (px/s per u)")
    a2.set_ylabel("Ĵ_ω·K_ω")
    a2.set_xlabel("t (s)")
    a1.set_title("estimated Jacobians (dotted: local truth)")
    save(fig, "jacobians.png")

    # Avoidance: rotation angle and fictitious force (Fig. 20).
    if np.any(np.abs(h["psi"]) > 1e-3):
        fig, (a1, a2) = plt.subplots(2, 1, figsize=(8, 4.5), sharex=True)
        for i, rid in enumerate(ids):
            a1.plot(t, np.degrees(h["psi"][:, i]), lw=1, label=f"robot {rid}")
            a2.plot(t, h["force"][:, i], lw=1)
        a1.set_ylabel("ψ (deg)")
        a2.set_ylabel("fictitious force")
        a2.set_xlabel("t (s)")
        a1.set_title("obstacle avoidance")
        a1.legend(fontsize=8)
        save(fig, "avoidance.png")
    return written
