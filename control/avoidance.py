"""Visual-impedance obstacle avoidance (paper §3.4, eqs. 3.34–3.38), vectorised over robots.

For every robot and every obstacle (static image-plane circles, and the other robots) the
fictitious force ``f = a - b (d - d_min)^n`` acts inside ``d_max`` (``b`` from 3.36). Its
component along the direction of travel drives the impedance ``I x_a'' + B x_a' + K x_a``;
the side it acts on picks the sign: ``psi = -x_a sign(f_r)`` turns the desired velocity away
from a static obstacle (``sign(0)`` is +1: head-on, it turns right as the picture is seen).
Other robots are always passed on the right, whichever side they are on: one passing side
for the whole fleet, so meetings of two or of many never mirror each other into a stall. The rotated desired velocity
is integrated into an offset of the reference, which decays once the robot is clear, so the
robot comes back to its trajectory after the obstacle.

Distances to other robots are measured in their apparent sizes, so the margin stays the same
physical distance across a tilted image.
"""

from __future__ import annotations

import numpy as np

from control.angles import heading_vector, rotate_image
from control.params import Avoidance


def force_law(d: np.ndarray, d_min: np.ndarray, d_max: np.ndarray, a: float, n: float):
    """(3.35) with (3.36): ``a`` at ``d_min`` and closer, 0 from ``d_max`` on."""
    b = a / np.power(d_max - d_min, n)
    inside = np.maximum(d - d_min, 0.0)  # np.clip's bounds, without its per-call overhead
    f = a - b * np.power(inside, n)
    return np.where(d < d_max, np.minimum(np.maximum(f, 0.0), a), 0.0)


class ImpedanceAvoidance:
    """State of the avoidance impedance for N robots."""

    def __init__(self, n: int, params: Avoidance) -> None:
        self.p = params
        self.x_a = np.zeros(n)
        self.x_a_dot = np.zeros(n)
        self.offset = np.zeros((n, 2))
        self.psi = np.zeros(n)
        self.force = np.zeros(n)
        self.clearance = np.full(n, np.inf)  # px, nearest static obstacle edge

    def step(
        self,
        pos: np.ndarray,
        phi: np.ndarray,
        size: np.ndarray,
        v_d: np.ndarray,
        active: np.ndarray,
        obstacles: np.ndarray,
        dt: float,
        vel: np.ndarray | None = None,
        ignore: np.ndarray | None = None,
        heading: np.ndarray | None = None,
        near: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Returns the reference offset (N, 2) and its rate (N, 2) for this step.

        ``pos`` (N, 2) measured positions, ``phi`` headings, ``size`` apparent robot sizes
        (px), ``v_d`` desired velocities (N, 2), ``active`` robots present in the picture,
        ``obstacles`` (M, 3) static circles ``(cx, cy, r)``, ``vel`` (N, 2) the robots'
        measured velocities (the others' motion: without it they count as standing);
        ``ignore`` (N, N + M): pairs left out of the impedance, the other robots' columns
        first, then the obstacles' (at a narrow gate, control.passage); the safety layer
        still keeps them apart. ``heading``: ``heading_vector(phi)`` where the caller has it.
        ``near``: ``(dx, dy, d2)`` (N, N + K + M), robot minus body, to the fleet's robots
        first and to ``obstacles`` last (``SafetyLayer.prepare`` works them out anyway).
        """
        p = self.p
        n = len(pos)
        vx, vy = v_d[:, 0], v_d[:, 1]
        speed = np.sqrt(vx * vx + vy * vy)  # |v_d| (np.linalg.norm's sum, without its overhead)
        travel = np.where(
            (speed > 1e-6)[:, None], v_d / np.maximum(speed, 1e-9)[:, None],
            heading_vector(phi) if heading is None else heading,
        )  # fmt: skip
        total_t = np.zeros(n)
        total_r = np.zeros(n)
        self.clearance = np.full(n, np.inf)
        if p.enabled and len(obstacles):
            m = len(obstacles)
            if near is None:
                rx = obstacles[None, :, 0] - pos[:, None, 0]  # (N, M) from robot to obstacle
                ry = obstacles[None, :, 1] - pos[:, None, 1]
                centre = np.sqrt(rx * rx + ry * ry)
            else:  # the same numbers: -(p - o) is o - p, and (p - o)² is (o - p)²
                rx, ry, centre = -near[0][:, -m:], -near[1][:, -m:], np.sqrt(near[2][:, -m:])
            dist = centre - obstacles[None, :, 2]
            self.clearance = dist.min(axis=1)
            if (dist < p.d_max).any():  # beyond d_max every force is 0: nothing to add
                f = force_law(dist, np.float64(p.d_min), np.float64(p.d_max), p.force_a, p.n)
                if ignore is not None:
                    f = np.where(ignore[:, n:], 0.0, f)
                ft, fr = self._components(f, rx, ry, centre, travel)
                total_t += ft
                total_r += fr
        static_t = total_t
        if p.enabled and n > 1:
            # pairs within the repulsive zone only: the cost follows the crowding
            scale = np.maximum(size, 1.0)
            reach = p.robot_d_max * scale[:, None]
            if near is None:
                dx = pos[None, :, 0] - pos[:, None, 0]  # from robot i to robot j
                dy = pos[None, :, 1] - pos[:, None, 1]
                cand = dx * dx + dy * dy < reach * reach
            else:
                cand = near[2][:, :n] < reach * reach
            if not active.all():  # (all present is the common case: two passes saved)
                cand &= active[:, None] & active[None, :]
            cand.reshape(-1)[:: n + 1] = False  # not oneself
            if ignore is not None:
                cand &= ~ignore[:, :n]
            ii, jj = np.divmod(np.flatnonzero(cand), n)  # np.nonzero, faster: rows in order
            if len(ii):
                px, py = pos[:, 0], pos[:, 1]
                ux, uy = px.take(jj) - px.take(ii), py.take(jj) - py.take(ii)  # i to j
                dist = np.maximum(np.sqrt(ux * ux + uy * uy), 1e-9)
                f = force_law(dist, p.robot_d_min * scale[ii], p.robot_d_max * scale[ii],
                              p.force_a, p.n)  # fmt: skip
                # What pushes is how fast i closes on j, against i's own speed: a robot
                # ahead going the same way at the same speed does not push at all, a
                # standing one pushes as the paper's static obstacle does (cos of bearing).
                rel_x = v_d[ii, 0] - (0.0 if vel is None else vel[jj, 0])
                rel_y = v_d[ii, 1] - (0.0 if vel is None else vel[jj, 1])
                closing = (rel_x * ux + rel_y * uy) / dist
                weight = np.minimum(np.maximum(closing / np.maximum(speed[ii], 1e-6), 0.0), 1.0)
                # other robots are always passed on the right: no lateral side to pick
                total_t = total_t + np.bincount(ii, f * weight, minlength=n)
        total_t = np.where(active, total_t, 0.0)
        # Impedance (3.34) driven by the approaching component, semi-implicit Euler.
        acc = (total_t - p.damping * self.x_a_dot - p.stiffness * self.x_a) / p.inertia
        self.x_a_dot += acc * dt
        self.x_a += self.x_a_dot * dt
        self.x_a = np.minimum(np.maximum(self.x_a, 0.0), p.psi_max)
        self.x_a_dot = np.where(self.x_a <= 0.0, np.maximum(self.x_a_dot, 0.0), self.x_a_dot)
        side = np.where(total_r < 0.0, -1.0, 1.0)  # sign(f_r) with sign(0) = +1
        # Hold the side while the rotation lasts, so noise cannot flip it mid-manoeuvre.
        keep = (self.x_a > 1e-3) & (self.psi != 0.0)  # sign(psi) != 0
        side = np.where(keep & (total_r == 0.0), -np.sign(self.psi), side)
        self.psi = -self.x_a * side
        self.force = total_t
        rotated = rotate_image(v_d, self.psi)
        # Once no static obstacle is ahead, the offset decays back to the trajectory, at a
        # lateral speed capped below the travel speed so the robot never cuts back into what
        # it passed. Other robots move on and the safety layer keeps the gaps, so an offset
        # they caused never holds a robot away from its path for good.
        clear = static_t <= 0.0
        ox, oy = self.offset[:, 0], self.offset[:, 1]
        mag = np.sqrt(ox * ox + oy * oy)
        cap = p.return_speed_ratio * speed + 2.0
        # Out of every static obstacle's repulsive zone there is nothing to cut back into:
        # the offset may go at ``return_speed_clear`` however slowly the reference moves.
        cap = np.where(self.clearance > p.d_max, np.maximum(cap, p.return_speed_clear), cap)
        back = np.minimum(p.return_rate * mag, cap)
        back_vel = -self.offset * (back / np.maximum(mag, 1e-9))[:, None]
        rate = rotated - v_d + np.where(clear[:, None], back_vel, 0.0)
        rate = np.where(active[:, None], rate, 0.0)
        self.offset += rate * dt
        return self.offset, rate

    @staticmethod
    def _components(f: np.ndarray, rx: np.ndarray, ry: np.ndarray, centre: np.ndarray,
                    travel: np.ndarray):  # fmt: skip
        """Tangential (approaching) and lateral parts of forces (N, M) on each robot. The
        lateral part, which picks the side, counts the obstacles ahead only, the ones that
        drive the turn: one being passed must not send the robot round the next one on its
        own side (in a field that leads into the pocket between two obstacles). ``rx, ry``
        (N, M): robot to obstacle centre, ``centre`` its length."""
        norm = np.maximum(centre, 1e-9)
        ux, uy = rx / norm, ry / norm
        hx, hy = travel[:, None, 0], travel[:, None, 1]
        cos_b = hx * ux + hy * uy
        sin_b = hy * ux - hx * uy  # counter-clockwise as seen (image y is down)
        ft = (f * np.maximum(cos_b, 0.0)).sum(axis=1)
        fr = (f * sin_b * (cos_b > 0.0)).sum(axis=1)
        return ft, fr
