"""The paper's tracking law (19) with its disturbance observer (14), and its named variants.

Law: v = -h^-1(e_used) (lambda e + T r_D_dot + d_hat), solved in closed form: with
u = lambda e + T r_D_dot + d_hat, the body command is omega = u2 / e1_used and
speed = u1 + e2 omega, then wheels = ((speed +- b omega) / r).

Singularity (section 3.4): det h = -r^2 e1 / (2b) vanishes at e1 = 0, so inside the band
|e1| <= delta the law replaces e1 in h. Inside the band e1 has no grip on e2 any more; what
steers e2 is the heading: d(T r_D_dot)_2/dt = -omega w1 (w1 = (T r_D_dot)_1, D's forward
speed in the robot frame). With omega = u2 / e1_used the heading loop has gain w1 / e1_used,
which must be positive. ``delta_mode``:

- ``"reference"`` (default): e1_used = delta / s with s = clip(w1 / (|r_D_dot|/2), -1, 1), i.e.
  delta times the sign of w1, softened so the heading loop's gain falls smoothly to zero where
  w1 = 0 (the reference moving sideways, e.g. under lateral slip faster than the reference)
  instead of flipping sign. Inside the band the reference's own yaw rate is fed forward,
  blended to zero at the band edge: it is the steady part of the term (e1_used - e1) omega
  that h(e1_used) misses, which would otherwise leave an offset delta omega / lambda2 in e2.
- ``"hysteresis"``: sign(e1) kept from the last time |e1| was outside the band (what the
  project notes first tried). Smooth while that sign matches w1's; unstable heading if not.
- ``"sign"``: the printed rule e1_used = delta sign(e1), sign(0) = +1. Each zero crossing of
  e1 flips row 2 of h^-1 and with it the sign of the heading loop: the command chatters.

The observer never inverts h, so it always uses the measured e1: it estimates the true d of
eq (8) (plus model and inner-loop errors), not an artefact of the band.

Observer, discretised for a sample time dt that may vary from step to step (``observer``):

- ``"exact"`` (default): d_meas = (e_k - e_{k-1})/dt - mean(T r_D_dot + h v_{k-1}) over the
  interval (trapezoid), d_hat_k = a d_hat_{k-1} + (1 - a) d_meas, a = exp(-L dt). This is the
  exact discretisation of d_hat' = L(d - d_hat) for piecewise-constant d: stable for any L dt;
  for a constant disturbance the bias is only the trapezoid's O(dt^2) error on h(e(t)) v while
  e still turns, zero once e settles.
- ``"euler"``: forward Euler of eq (14) as printed, i.e. the same with a = 1 - L dt and the
  rectangle rule. Unstable once L dt > 2 (L = 100 at 30 Hz gives 3.3); kept to show that.
- ``"off"``: d_hat = 0 (the ``nodob`` controller).

d_hat(0) = 0, which is eq (14) initialised with z(0) = -L e(0). The observer is fed the wheel
speeds measured over the interval when the caller has them (``wheels``: the encoders' mean
speed between the two poses), otherwise the command after clamping to the wheel-speed limit,
i.e. what was sent to the wheels. Measured speeds keep the inner loop's lag, a load on the
wheels and the camera's latency from being read as disturbance.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any, NamedTuple

from wmr.controllers.base import ControllerStatus, clamp_wheels, inputs_finite
from wmr.errors import ConfigError, require_positive
from wmr.model import h_matrix, tracking_error
from wmr.params import DEFAULT_ROBOT
from wmr.types import Pose, RefSample, WheelCommand

DELTA_MODES = ("hysteresis", "sign", "reference")
MIN_DT = 1e-6  #: s; samples closer than this to the last one are treated as repeats
OBSERVERS = ("exact", "euler", "off")


@dataclass(frozen=True)
class DobParams:
    """Gains and options of the DOB tracking law. Defaults: the paper's lambda and L."""

    lambda1: float = 2.0  #: 1/s
    lambda2: float = 2.0  #: 1/s
    L1: float = 100.0  #: observer rate, 1/s
    L2: float = 100.0
    delta: float = 0.01  #: half-width of the band around e1 = 0 where e1 is replaced, m
    delta_mode: str = "reference"
    observer: str = "exact"
    r: float = DEFAULT_ROBOT.r  #: wheel radius the law assumes, m
    b: float = DEFAULT_ROBOT.b  #: half track the law assumes, m
    wheel_speed_limit: float = DEFAULT_ROBOT.wheel_speed_limit  #: rad/s

    def __post_init__(self) -> None:
        for name in ("lambda1", "lambda2", "L1", "L2", "delta", "r", "b", "wheel_speed_limit"):
            require_positive(name, getattr(self, name))
        if self.delta_mode not in DELTA_MODES:
            raise ConfigError(f"delta_mode must be one of {DELTA_MODES}, got {self.delta_mode!r}")
        if self.observer not in OBSERVERS:
            raise ConfigError(f"observer must be one of {OBSERVERS}, got {self.observer!r}")


class DobState(NamedTuple):
    t: float  #: time of the last step, NaN before the first
    e1: float
    e2: float
    w1: float  #: T r_D_dot at the last step
    w2: float
    hv1: float  #: h(e_{k-1}) v_{k-1}
    hv2: float
    v_r: float  #: last command as sent (clamped), rad/s
    v_l: float
    dhat1: float
    dhat2: float
    sign: float  #: sign used for e1 inside the band


def _sign_of(x: float) -> float:
    return 1.0 if x >= 0.0 else -1.0


class DobLaw:
    """Eq (19) with observer (14); see the module docstring for the variants."""

    def __init__(self, p: DobParams | None = None, name: str = "dob") -> None:
        self.p = p or DobParams()
        self.name = name

    def params(self) -> dict[str, Any]:
        return {"name": self.name, **asdict(self.p)}

    def initial_state(self) -> DobState:
        nan = math.nan
        return DobState(nan, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0)

    def e1_used(
        self, e1: float, prev_sign: float, first: bool, w1: float = 0.0, ref_speed: float = 0.0
    ) -> tuple[float, float]:
        """(e1 that enters h, sign carried to the next step)."""
        p = self.p
        if abs(e1) > p.delta:
            return e1, _sign_of(e1)
        if p.delta_mode == "reference":
            # Sign of D's forward velocity in the robot frame, softened so the heading loop's
            # gain (w1 / e1_used) goes smoothly to zero where w1 = 0 instead of flipping sign.
            soft = max(-1.0, min(1.0, w1 / (0.5 * ref_speed + 1e-3)))
            if abs(soft) < 1e-3:
                soft = 1e-3 if soft >= 0.0 else -1e-3
            return p.delta / soft, prev_sign
        s = _sign_of(e1) if p.delta_mode == "sign" or first else prev_sign
        return s * p.delta, s

    def feeds_forward(self) -> bool:
        """Whether the reference yaw rate is fed forward inside the band."""
        return self.p.delta_mode == "reference"

    def update(
        self, st: DobState, t: float, pose: Pose, ref: RefSample, wheels: WheelCommand | None = None
    ) -> tuple[DobState, WheelCommand, ControllerStatus]:
        p = self.p
        if wheels is not None and not (math.isfinite(wheels[0]) and math.isfinite(wheels[1])):
            wheels = None
        if not inputs_finite(t, pose, ref):
            # The wheels now get (0, 0), not st.v_r/v_l: the observer cannot account for the
            # switch, so the next valid sample restarts its interval (t = NaN), keeping d_hat.
            return (
                st._replace(t=math.nan),
                WheelCommand(0.0, 0.0),
                ControllerStatus(math.nan, math.nan, math.nan, st.dhat1, st.dhat2, True, "invalid-input"),
            )
        e1, e2, w1, w2 = tracking_error(pose, ref)
        first = math.isnan(st.t)
        e1u, sgn = self.e1_used(e1, st.sign, first, w1, math.hypot(ref.vx, ref.vy))
        # The observer never inverts h, so it uses the measured e1 (see the module docstring).
        o11, o12, o21, o22 = h_matrix(e1, e2, p.r, p.b)
        dhat1, dhat2, mode = st.dhat1, st.dhat2, "track"
        dt = 0.0 if first else t - st.t
        if first:
            mode = "init"
        elif dt < MIN_DT:
            # Same (or older) timestamp again: nothing new to learn, repeat the last command.
            status = ControllerStatus(e1, e2, e1u, dhat1, dhat2, False, "hold")
            return st, WheelCommand(st.v_r, st.v_l), status
        elif p.observer != "off":
            if wheels is None:
                # h(e_k) applied to the command that was held over the interval.
                hv1_now = o11 * st.v_r + o12 * st.v_l
                hv2_now = o21 * st.v_r + o22 * st.v_l
                hv1_prev, hv2_prev = st.hv1, st.hv2
            else:
                # The wheels as measured over the interval: inner-loop lag, load and latency
                # then stay out of d_hat, which sees only what the wheels did not explain.
                wr, wl = wheels
                hv1_now, hv2_now = o11 * wr + o12 * wl, o21 * wr + o22 * wl
                q11, q12, q21, q22 = h_matrix(st.e1, st.e2, p.r, p.b)
                hv1_prev, hv2_prev = q11 * wr + q12 * wl, q21 * wr + q22 * wl
            de1, de2 = (e1 - st.e1) / dt, (e2 - st.e2) / dt
            if p.observer == "exact":
                m1 = de1 - 0.5 * (st.w1 + w1) - 0.5 * (hv1_prev + hv1_now)
                m2 = de2 - 0.5 * (st.w2 + w2) - 0.5 * (hv2_prev + hv2_now)
                a1, a2 = math.exp(-p.L1 * dt), math.exp(-p.L2 * dt)
            else:
                m1 = de1 - st.w1 - hv1_prev
                m2 = de2 - st.w2 - hv2_prev
                a1, a2 = 1.0 - p.L1 * dt, 1.0 - p.L2 * dt
            dhat1 = a1 * dhat1 + (1.0 - a1) * m1
            dhat2 = a2 * dhat2 + (1.0 - a2) * m2
        u1 = p.lambda1 * e1 + w1 + dhat1
        u2 = p.lambda2 * e2 + w2 + dhat2
        # Solve h(e1u, e2) v = -u for the body command: row 2 gives yaw, row 1 the speed.
        yaw = u2 / e1u
        speed = u1 + e2 * yaw
        if self.feeds_forward() and abs(e1) < p.delta:
            # Inside the band, h(e1_used) misses the term (e1_used - e1) * omega; at the
            # reference's own yaw rate that is a steady offset, so feed that rate forward,
            # blended to zero at the band's edge to keep the command continuous.
            yaw_ff = (ref.vx * ref.ay - ref.vy * ref.ax) / max(ref.vx**2 + ref.vy**2, 1e-6)
            blend = 1.0 - abs(e1) / p.delta
            yaw += blend * yaw_ff
            speed += blend * e2 * yaw_ff
        right, left, sat = clamp_wheels((speed + p.b * yaw) / p.r, (speed - p.b * yaw) / p.r, p.wheel_speed_limit)
        if not (math.isfinite(dhat1) and math.isfinite(dhat2)):
            # A diverged observer (only the euler variant can) must not reach the wheels.
            right, left, sat, mode = 0.0, 0.0, True, "invalid-input"
        new = DobState(
            t,
            e1,
            e2,
            w1,
            w2,
            o11 * right + o12 * left,
            o21 * right + o22 * left,
            right,
            left,
            dhat1,
            dhat2,
            sgn,
        )
        return new, WheelCommand(right, left), ControllerStatus(e1, e2, e1u, dhat1, dhat2, sat, mode)


class SwitchingLaw(DobLaw):
    """A reconstruction of the comparison controller [33], which we do not have.

    The paper blames [33]'s behaviour on "the discontinuous transition in the matrix h(.) when
    e_p -> 0". We reproduce that mechanism, not [33] itself: outside the band |e1| <= delta the
    law inverts the exact h(e); inside it, h switches to a fixed regularised matrix
    h(+delta, e2), whatever the sign of e1 and of D's motion, with no feed-forward. h jumps
    where e1 crosses -delta, and inside the band the heading loop's gain w1 / delta changes
    sign whenever D's forward speed in the robot frame does. Same observer as ``dob``.
    """

    def e1_used(
        self, e1: float, prev_sign: float, first: bool, w1: float = 0.0, ref_speed: float = 0.0
    ) -> tuple[float, float]:
        if abs(e1) > self.p.delta:
            return e1, _sign_of(e1)
        return self.p.delta, 1.0

    def feeds_forward(self) -> bool:
        return False
