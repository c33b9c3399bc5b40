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
physical distance across a tilted image. The loops over robots and pairs are compiled
(``control.kernels``).
"""

from __future__ import annotations

import numpy as np

from control import kernels
from control.angles import heading_vector
from control.params import Avoidance

_NONE2 = np.zeros((0, 2))  # stands in for an absent array (the kernel is told so)
_NO_IGNORE = np.zeros((0, 0), bool)


def force_law(d: np.ndarray, d_min: np.ndarray, d_max: np.ndarray, a: float, n: float):
    """(3.35) with (3.36): ``a`` at ``d_min`` and closer, 0 from ``d_max`` on (the
    impedance's kernel takes the same ``kernels.force1`` at every pair)."""
    d, d_min, d_max = np.broadcast_arrays(*(np.asarray(x, float) for x in (d, d_min, d_max)))
    flat = [np.ascontiguousarray(x).reshape(-1) for x in (d, d_min, d_max)]
    return kernels.forces(*flat, float(a), float(n)).reshape(d.shape)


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
        self._prm: np.ndarray | None = None  # the constants, as the kernel takes them
        kernels.warm_up()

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
        # Per robot (compiled, control.kernels): the travel direction (that of v_d, the
        # heading where v_d is 0); the static obstacles' forces (nothing beyond d_max) split
        # into the approaching part and the lateral part that picks the side (of the obstacles
        # ahead only, the ones that drive the turn: one being passed must not send the robot
        # round the next one on its own side, in a field that leads into the pocket between
        # two obstacles);
        # the other robots' forces within robot_d_max sizes, weighted by how fast i closes on
        # j against its own speed: a robot ahead going the same way at the same speed does
        # not push at all, a standing one pushes as the paper's static obstacle does (cos of
        # bearing); other robots are always passed on the right, so they add no lateral
        # part. Then the impedance (3.34) driven by the approaching part, semi-implicit
        # Euler; the side held while the rotation lasts, so noise cannot flip it
        # mid-manoeuvre; and the offset's rate. Once no static obstacle is ahead, the offset
        # decays back to the trajectory, at a lateral speed capped below the travel speed so
        # the robot never cuts back into what it passed (out of every static obstacle's
        # repulsive zone there is nothing to cut back into: the offset may go at
        # ``return_speed_clear`` however slowly the reference moves). Other robots move on
        # and the safety layer keeps the gaps, so an offset they caused never holds a robot
        # away from its path for good.
        if heading is None:
            heading = heading_vector(phi)
        f64, none2 = kernels.f64, _NONE2
        self.x_a, self.x_a_dot, self.psi, self.force, self.clearance, rate = kernels.impedance(
            f64(pos), f64(heading), f64(size), f64(v_d), kernels.flags(active),
            f64(obstacles).reshape(-1, 3), float(dt), none2 if vel is None else f64(vel),
            vel is not None, _NO_IGNORE if ignore is None else kernels.flags(ignore),
            ignore is not None, none2 if near is None else f64(near[2]), near is not None,
            self.x_a, self.x_a_dot, self.psi, self.offset, self.constants(),
        )  # fmt: skip
        return self.offset, rate

    def constants(self) -> np.ndarray:
        """The parameters as the impedance kernel takes them (built once)."""
        if self._prm is None:
            self._prm = kernels.impedance_params(self.p)
        return self._prm

    def keep(
        self,
        x_a: np.ndarray,
        x_a_dot: np.ndarray,
        psi: np.ndarray,
        force: np.ndarray,
        clearance: np.ndarray,
    ) -> None:
        """The state :meth:`step` leaves, from a step worked out in one kernel
        (``FleetController.step``, ``kernels.control_plan``: ``offset`` advanced in place)."""
        self.x_a, self.x_a_dot, self.psi, self.force, self.clearance = (
            x_a, x_a_dot, psi, force, clearance)  # fmt: skip
