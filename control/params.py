"""Controller parameters: the paper's gains, the identified model, estimator and avoidance.

One block of constants with units; the defaults are the paper's second experiment. These are
msgspec Structs so a scenario or a fleet config can override any of them by name, with
unknown keys rejected and ranges checked at load time.
"""

from __future__ import annotations

from typing import Annotated

import msgspec

Pos = Annotated[float, msgspec.Meta(gt=0.0, le=1e6)]
NonNeg = Annotated[float, msgspec.Meta(ge=0.0, le=1e6)]


class Gains(msgspec.Struct, forbid_unknown_fields=True, frozen=True):
    """Design constants of (3.2), (3.18), (3.25)."""

    k1: Pos = 2.0  # speed loop, 1/s
    k2: Pos = 5.0  # heading damping, 1/s
    k3: Pos = 8.0  # heading stiffness, 1/s²
    k: Pos = 70.0  # saturation of the position correction, px/s
    a: Pos = 50.0  # px at which the position gain halves
    adapt: bool = True  # False: the Jacobians stay at their initial guess


class Model(msgspec.Struct, forbid_unknown_fields=True, frozen=True):
    """Identified model (2.2) with K_v = K_omega = 1: the gains fold into the Jacobians."""

    T_v: Pos = 0.3  # s, linear time constant
    T_w: Pos = 0.2  # s, rotational time constant
    jv0: Pos = 60.0  # initial guess of Ĵ_v·K_v, px/s per unit of u_+
    jw0: Pos = 4.0  # initial guess of Ĵ_omega·K_omega, rad/s per unit of u_-
    u_max: Annotated[float, msgspec.Meta(gt=0.0, le=1.0)] = 1.0  # wheel command limit


class JacobianEstimator(msgspec.Struct, forbid_unknown_fields=True, frozen=True):
    """Normalised-gradient update of (3.15)/(3.17) with excitation gate and bounds."""

    alpha_v: Annotated[float, msgspec.Meta(gt=0.0, le=1.0)] = 0.08
    alpha_w: Annotated[float, msgspec.Meta(gt=0.0, le=1.0)] = 0.08
    eps_v: Pos = 0.01  # (unit u)² regulariser of the normalisation
    eps_w: Pos = 0.01
    excite_v: NonNeg = 0.05  # |v_w| below which Ĵ_v is not updated (model units)
    excite_w: NonNeg = 0.05  # |omega_w| below which Ĵ_omega is not updated
    jv_min: Pos = 1.0
    jv_max: Pos = 2000.0
    jw_min: Pos = 0.05
    jw_max: Pos = 20.0


class Avoidance(msgspec.Struct, forbid_unknown_fields=True, frozen=True):
    """Visual impedance (3.34)–(3.38): force law, impedance and the rotation it drives."""

    enabled: bool = True
    d_min: Pos = 18.0  # px, obstacle edge to robot centre: never closer
    d_max: Pos = 70.0  # px, the repulsive zone starts here
    n: Pos = 2.0  # exponent of the force law
    force_a: Pos = 2.0  # force at d_min (3.35); b follows from (3.36)
    inertia: Pos = 0.3  # I of (3.34)
    damping: Pos = 1.0  # B
    stiffness: Pos = 1.5  # K
    psi_max: Annotated[float, msgspec.Meta(gt=0.0, le=3.2)] = 1.2  # rad, rotation limit
    return_rate: Pos = 1.0  # 1/s, how fast the avoidance offset decays once clear
    return_speed_ratio: Pos = 0.8  # cap of the return speed, fraction of the travel speed ...
    return_speed_clear: NonNeg = 20.0  # ... or at least this (px/s) beyond every d_max
    robot_d_min: Pos = 1.6  # robot sizes, centre to centre, for other robots
    robot_d_max: Pos = 4.0  # robot sizes


class Safety(msgspec.Struct, forbid_unknown_fields=True, frozen=True):
    """The barrier under every command (control/safety.py): gaps that are never closed."""

    enabled: bool = True
    robot_gap: Pos = 1.7  # robot sizes, centre to centre (bodies touch at 1.25 sizes, up to
    # 1.5 across a 45° tilt; goals are at least 2 apart, so a robot can always reach its own)
    obstacle_margin_px: NonNeg = 4.0  # px between an obstacle's edge and a robot's body ...
    obstacle_sizes: NonNeg = 1.0  # ... beyond this many robot sizes from the robot's centre
    # (its body reaches 0.625, and its marker, seen above the floor, sits off its footprint)
    edge_sizes: NonNeg = 0.5  # robot sizes (and obstacle_margin_px) its centre keeps inside
    # the picture's edges: the whole marker stays in view
    stale_margin: NonNeg = 1.0  # robot sizes added around a robot whose pose is stale
    gamma: Pos = 1.5  # 1/s, how fast a gap may close: h' >= -gamma h
    lead_s: NonNeg = 0.3  # s, the gap is judged this far ahead at the present closing rate
    follow_credit: Annotated[float, msgspec.Meta(ge=0.0, le=1.0)] = 0.8  # part of a
    # leaving robot's speed the one behind may follow it at
    horizon: Pos = 6.0  # robot sizes of gap beyond which a body is not considered
    priority_split: Annotated[float, msgspec.Meta(ge=0.0, lt=0.5)] = 0.25  # share moved to
    # the lower-ranked robot of a pair (0.5 +- this)
    detour_min_ratio: Annotated[float, msgspec.Meta(ge=0.0, le=1.0)] = 0.3  # a way is open
    # when the barrier allows this fraction of the desired speed along it ...
    detour_min_speed: NonNeg = 3.0  # ... or at least this (px/s)
    detour_decay: NonNeg = 0.5  # rad/s a right turn is undone once the way ahead is open
    detour_max: Annotated[float, msgspec.Meta(ge=0.0, le=3.2)] = 2.1  # rad: never turn back


class ControllerParams(msgspec.Struct, forbid_unknown_fields=True, frozen=True):
    gains: Gains = Gains()
    model: Model = Model()
    estimator: JacobianEstimator = JacobianEstimator()
    avoidance: Avoidance = Avoidance()
    safety: Safety = Safety()
    v_r_min: NonNeg = 0.5  # px/s below which the reference heading is held
    phi_dd_tau: Pos = 0.15  # s, time constant of the filtered derivative giving phi_r''
    phi_r_rate_max: Pos = 3.0  # rad/s clamp of the reference heading rate
