"""The closed loop of :func:`wmr.sim.simulate`, compiled with numba: one run in one call.

This is a transcription of the reference step functions (``wmr.model.advance``,
``pi_update``, ``wheel_accel``, the laws in ``wmr.controllers``, ``wmr.estimator.WheelLog``,
``wmr.sensing.encoder_speeds`` and the loop in ``wmr.sim.simulate``) into numba's subset of
Python, operation for operation in the same order, so the two give the same numbers
(``tests/test_fast.py`` compares full time series). Change one, change the other.

Everything comes in as arrays prepared by :mod:`wmr.fast`; nothing here knows a config.
Import this module only through :mod:`wmr.fast` (importing it compiles nothing; the first
call does, once per machine: ``cache=True`` keeps the machine code next to this file).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from wmr import fast_ekf as fe

# Law kinds (LAW_*) and the layout of their parameter vector.
LAW_DOB = 0  # params: lambda1, lambda2, L1, L2, delta, delta_mode, observer, r, b, limit, switching
LAW_KANAYAMA = 1  # params: kx, ky, kth, r, b, limit
LAW_PURE_PURSUIT = 2  # params: lookahead_s, min_lookahead_m, k_speed, r, b, limit
DELTA_HYSTERESIS, DELTA_SIGN, DELTA_REFERENCE = 0, 1, 2
OBS_EXACT, OBS_EULER, OBS_OFF = 0, 1, 2
MIN_DT = 1e-6  # wmr.controllers.dob.MIN_DT

# Plant constant vector (wmr.model.PlantConsts, in its field order).
(C_R, C_B, C_I11, C_I12, C_J11, C_J12, C_C1, C_M, C_MGA, C_TG, C_DAMP, C_UMAX, C_KP, C_KI, C_DT, C_PI_EVERY) = range(16)
# Trajectory kinds.
TRAJ_CIRCLE, TRAJ_EIGHT, TRAJ_SQUARE, TRAJ_WAYPOINTS = 0, 1, 2, 3
N_COLUMNS = 42  # len(wmr.sim.COLUMNS)


# --- the plant (wmr.model) -------------------------------------------------------------------


@njit(cache=True)
def pi_update(err, integ, kp, ki, umax, dt):  # type: ignore[no-untyped-def]
    new_integ = integ + ki * err * dt
    if new_integ > umax:
        new_integ = umax
    elif new_integ < -umax:
        new_integ = -umax
    u = kp * err + new_integ
    if u > umax:
        u = umax
        if err > 0.0:
            new_integ = integ
    elif u < -umax:
        u = -umax
        if err < 0.0:
            new_integ = integ
    return u, new_integ


@njit(cache=True)
def wheel_accel(c, w_r, w_l, tau_r, tau_l, k_r, k_l, kd_r, kd_l, eta_dot, eta_ddot, td_r, td_l, k_eta, kd_eta):  # type: ignore[no-untyped-def]
    r, b = c[C_R], c[C_B]
    mga, m = c[C_MGA], c[C_M]
    speed = r * ((1.0 + k_r) * w_r + (1.0 + k_l) * w_l) / 2.0
    yaw = r * ((1.0 + k_r) * w_r - (1.0 + k_l) * w_l) / (2.0 * b)
    common = -mga * yaw * yaw - m * yaw * eta_dot
    n_r = 0.5 * r * (mga * yaw * speed / b + common)
    n_l = 0.5 * r * (-mga * yaw * speed / b + common)
    if kd_eta != 0.0:
        eta_ddot += kd_eta * r * (w_r + w_l) / 2.0
    c1, j11, j12, i11, i12 = c[C_C1], c[C_J11], c[C_J12], c[C_I11], c[C_I12]
    f_r = tau_r - td_r - n_r - c1 * eta_ddot - (j11 * kd_r * w_r + j12 * kd_l * w_l)
    f_l = tau_l - td_l - n_l + c1 * eta_ddot - (j12 * kd_r * w_r + j11 * kd_l * w_l)
    m11 = i11 + j11 * k_r
    m12 = i12 + j12 * k_l
    m21 = i12 + j12 * k_r
    m22 = i11 + j11 * k_l
    if k_eta != 0.0:
        lat = c1 * k_eta * r / 2.0
        m11 += lat
        m12 += lat
        m21 -= lat
        m22 -= lat
    det = m11 * m22 - m12 * m21
    return (m22 * f_r - m12 * f_l) / det, (m11 * f_l - m21 * f_r) / det


@njit(cache=True)
def advance(s, sp_r, sp_l, n, c, g, gi):  # type: ignore[no-untyped-def]
    """``wmr.model.advance`` on the state vector ``s`` (in place); ``g`` is the grid, 10 rows."""
    x, y, th, w_r, w_l, p_r, p_l, i_r, i_l, u_r, u_l, kf = (
        s[0],
        s[1],
        s[2],
        s[3],
        s[4],
        s[5],
        s[6],
        s[7],
        s[8],
        s[9],
        s[10],
        s[11],
    )
    k = int(kf)
    r, b, dt = c[C_R], c[C_B], c[C_DT]
    kp, ki, umax, tg, damp = c[C_KP], c[C_KI], c[C_UMAX], c[C_TG], c[C_DAMP]
    pi_every = int(c[C_PI_EVERY])
    pi_dt = dt * pi_every
    for j in range(gi, gi + n):
        if k % pi_every == 0:
            u_r, i_r = pi_update(sp_r - w_r, i_r, kp, ki, umax, pi_dt)
            u_l, i_l = pi_update(sp_l - w_l, i_l, kp, ki, umax, pi_dt)
        k_r, k_l, k_eta, eta = g[0, j], g[1, j], g[8, j], g[4, j]
        a_r, a_l = wheel_accel(
            c, w_r, w_l, tg * u_r - damp * w_r, tg * u_l - damp * w_l,
            k_r, k_l, g[2, j], g[3, j], eta + k_eta * r * (w_r + w_l) / 2.0 if k_eta != 0.0 else eta, g[5, j],
            g[6, j], g[7, j], k_eta, g[9, j],
        )  # fmt: skip
        w_r_new, w_l_new = w_r + a_r * dt, w_l + a_l * dt
        p_r += 0.5 * (w_r + w_r_new) * dt
        p_l += 0.5 * (w_l + w_l_new) * dt
        w_r, w_l = w_r_new, w_l_new
        speed = r * ((1.0 + k_r) * w_r + (1.0 + k_l) * w_l) / 2.0
        yaw = r * ((1.0 + k_r) * w_r - (1.0 + k_l) * w_l) / (2.0 * b)
        if k_eta != 0.0:
            eta += k_eta * r * (w_r + w_l) / 2.0
        th_mid = th + 0.5 * yaw * dt
        cm, sm = math.cos(th_mid), math.sin(th_mid)
        x += (speed * cm - eta * sm) * dt
        y += (speed * sm + eta * cm) * dt
        th += yaw * dt
        k += 1
    s[0], s[1], s[2], s[3], s[4], s[5], s[6], s[7], s[8], s[9], s[10], s[11] = (
        x, y, th, w_r, w_l, p_r, p_l, i_r, i_l, u_r, u_l, float(k),
    )  # fmt: skip


@njit(cache=True)
def h_matrix(e1, e2, r, b):  # type: ignore[no-untyped-def]
    return (e2 / b - 1.0) * r / 2.0, -(e2 / b + 1.0) * r / 2.0, -e1 * r / (2.0 * b), e1 * r / (2.0 * b)


@njit(cache=True)
def tracking_error(px, py, pth, rx, ry, rvx, rvy):  # type: ignore[no-untyped-def]
    c, s = math.cos(pth), math.sin(pth)
    dx, dy = rx - px, ry - py
    return c * dx + s * dy, -s * dx + c * dy, c * rvx + s * rvy, -s * rvx + c * rvy


# --- the reference (wmr.trajectories) ----------------------------------------------------------


@njit(cache=True)
def reference_table(kind, p, knots, coef, n, dt):  # type: ignore[no-untyped-def]
    """Samples (x, y, vx, vy, ax, ay) at t = j dt, j = 0 .. n-1, as the trajectory's ``sample``."""
    out = np.empty((n, 6))
    for j in range(n):
        t = j * dt
        if kind == TRAJ_CIRCLE:  # p: radius, omega, cx, cy, rw, rw2
            wt = p[1] * t
            c = math.cos(wt)
            s = math.sin(wt)
            out[j, 0] = p[2] + p[0] * c
            out[j, 1] = p[3] + p[0] * s
            out[j, 2] = -p[4] * s
            out[j, 3] = p[4] * c
            out[j, 4] = -p[5] * c
            out[j, 5] = -p[5] * s
        elif kind == TRAJ_EIGHT:  # p: amp_x, amp_y, omega, cx, cy, vx, vy, ax, ay
            wt = p[2] * t
            s1 = math.sin(wt)
            s2 = math.sin(2.0 * wt)
            out[j, 0] = p[3] + p[0] * s1
            out[j, 1] = p[4] + p[1] * s2
            out[j, 2] = p[5] * math.cos(wt)
            out[j, 3] = p[6] * math.cos(2.0 * wt)
            out[j, 4] = p[7] * s1
            out[j, 5] = p[8] * s2
        elif kind == TRAJ_SQUARE:
            # p: period, speed, piece, straight, r, acc, then per side k: dx, dy, start x, y, centre x, y
            d = (t % p[0]) * p[1]
            piece = p[2]
            k = int(d // piece)
            if k > 3:
                k = 3
            elif k < 0:
                k = 0
            u = d - k * piece
            o = 6 + 6 * k
            dx, dy = p[o], p[o + 1]
            v = p[1]
            straight = p[3]
            r = p[4]
            if u <= straight or r == 0.0:
                u = min(u, straight)
                out[j, 0] = p[o + 2] + u * dx
                out[j, 1] = p[o + 3] + u * dy
                out[j, 2] = v * dx
                out[j, 3] = v * dy
                out[j, 4] = 0.0
                out[j, 5] = 0.0
            else:
                alpha = (u - straight) / r
                ca = math.cos(alpha)
                sa = math.sin(alpha)
                nx, ny = dy, -dx
                ux = ca * nx + sa * dx
                uy = ca * ny + sa * dy
                a = p[5]
                out[j, 0] = p[o + 4] + r * ux
                out[j, 1] = p[o + 5] + r * uy
                out[j, 2] = v * (ca * dx - sa * nx)
                out[j, 3] = v * (ca * dy - sa * ny)
                out[j, 4] = -a * ux
                out[j, 5] = -a * uy
        else:  # waypoints: p = first x, y, last x, y; knots; coef rows x3 x2 x1 x0 y3 y2 y1 y0
            if t < knots[0]:
                out[j, 0], out[j, 1] = p[0], p[1]
                out[j, 2:] = 0.0
            elif t > knots[-1]:
                out[j, 0], out[j, 1] = p[2], p[3]
                out[j, 2:] = 0.0
            else:
                i = np.searchsorted(knots, t, side="right") - 1
                if i >= coef.shape[0]:
                    i = coef.shape[0] - 1
                x3, x2, x1, x0, y3, y2, y1, y0 = (
                    coef[i, 0],
                    coef[i, 1],
                    coef[i, 2],
                    coef[i, 3],
                    coef[i, 4],
                    coef[i, 5],
                    coef[i, 6],
                    coef[i, 7],
                )
                s = t - knots[i]
                out[j, 0] = ((x3 * s + x2) * s + x1) * s + x0
                out[j, 1] = ((y3 * s + y2) * s + y1) * s + y0
                out[j, 2] = (3.0 * x3 * s + 2.0 * x2) * s + x1
                out[j, 3] = (3.0 * y3 * s + 2.0 * y2) * s + y1
                out[j, 4] = 6.0 * x3 * s + 2.0 * x2
                out[j, 5] = 6.0 * y3 * s + 2.0 * y2
    return out


# --- the laws (wmr.controllers) ----------------------------------------------------------------


@njit(cache=True)
def clamp_wheels(right, left, limit):  # type: ignore[no-untyped-def]
    if not (math.isfinite(right) and math.isfinite(left)):
        return 0.0, 0.0, True
    peak = max(abs(right), abs(left))
    if peak <= limit:
        return right, left, False
    k = limit / peak
    return right * k, left * k, True


@njit(cache=True)
def sign_of(x):  # type: ignore[no-untyped-def]
    return 1.0 if x >= 0.0 else -1.0


@njit(cache=True)
def law_step(kind, p, st, out, t, px, py, pth, ref_t, ref, has_wheels, wr, wl):  # type: ignore[no-untyped-def]
    """One law step (``ControlLaw.update``): updates the state ``st`` in place; returns the command.

    ``out`` receives the status (e1, e2, e1_used, dhat1, dhat2, saturated).
    DOB state: t, e1, e2, w1, w2, hv1, hv2, v_r, v_l, dhat1, dhat2, sign. Kanayama: heading.
    """
    rx, ry, rvx, rvy, rax, ray = ref[0], ref[1], ref[2], ref[3], ref[4], ref[5]
    total = t + (((0.0 + px) + py) + pth) + ((((((0.0 + ref_t) + rx) + ry) + rvx) + rvy) + rax) + ray
    nan = math.nan
    if kind == LAW_DOB:
        if has_wheels and not (math.isfinite(wr) and math.isfinite(wl)):
            has_wheels = False
        if not math.isfinite(total):
            st[0] = nan
            out[0], out[1], out[2], out[3], out[4], out[5] = nan, nan, nan, st[9], st[10], 1.0
            return 0.0, 0.0
        lam1, lam2, big_l1, big_l2, delta = p[0], p[1], p[2], p[3], p[4]
        delta_mode, observer, lr, lb, limit, switching = int(p[5]), int(p[6]), p[7], p[8], p[9], p[10] != 0.0
        e1, e2, w1, w2 = tracking_error(px, py, pth, rx, ry, rvx, rvy)
        first = math.isnan(st[0])
        # e1_used
        if abs(e1) > delta:
            e1u, sgn = e1, sign_of(e1)
        elif switching:
            e1u, sgn = delta, 1.0
        elif delta_mode == DELTA_REFERENCE:
            soft = max(-1.0, min(1.0, w1 / (0.5 * ref[6] + 1e-3)))
            if abs(soft) < 1e-3:
                soft = 1e-3 if soft >= 0.0 else -1e-3
            e1u, sgn = delta / soft, st[11]
        else:
            s = sign_of(e1) if delta_mode == DELTA_SIGN or first else st[11]
            e1u, sgn = s * delta, s
        o11, o12, o21, o22 = h_matrix(e1, e2, lr, lb)
        dhat1, dhat2 = st[9], st[10]
        dt = 0.0 if first else t - st[0]
        if first:
            pass
        elif dt < MIN_DT:
            out[0], out[1], out[2], out[3], out[4], out[5] = e1, e2, e1u, dhat1, dhat2, 0.0
            return st[7], st[8]
        elif observer != OBS_OFF:
            if not has_wheels:
                hv1_now = o11 * st[7] + o12 * st[8]
                hv2_now = o21 * st[7] + o22 * st[8]
                hv1_prev, hv2_prev = st[5], st[6]
            else:
                hv1_now, hv2_now = o11 * wr + o12 * wl, o21 * wr + o22 * wl
                q11, q12, q21, q22 = h_matrix(st[1], st[2], lr, lb)
                hv1_prev, hv2_prev = q11 * wr + q12 * wl, q21 * wr + q22 * wl
            de1, de2 = (e1 - st[1]) / dt, (e2 - st[2]) / dt
            if observer == OBS_EXACT:
                m1 = de1 - 0.5 * (st[3] + w1) - 0.5 * (hv1_prev + hv1_now)
                m2 = de2 - 0.5 * (st[4] + w2) - 0.5 * (hv2_prev + hv2_now)
                a1, a2 = math.exp(-big_l1 * dt), math.exp(-big_l2 * dt)
            else:
                m1 = de1 - st[3] - hv1_prev
                m2 = de2 - st[4] - hv2_prev
                a1, a2 = 1.0 - big_l1 * dt, 1.0 - big_l2 * dt
            dhat1 = a1 * dhat1 + (1.0 - a1) * m1
            dhat2 = a2 * dhat2 + (1.0 - a2) * m2
        u1 = lam1 * e1 + w1 + dhat1
        u2 = lam2 * e2 + w2 + dhat2
        yaw = u2 / e1u
        speed = u1 + e2 * yaw
        if delta_mode == DELTA_REFERENCE and not switching and abs(e1) < delta:
            yaw_ff = (rvx * ray - rvy * rax) / max(rvx**2 + rvy**2, 1e-6)
            blend = 1.0 - abs(e1) / delta
            yaw += blend * yaw_ff
            speed += blend * e2 * yaw_ff
        right, left, sat = clamp_wheels((speed + lb * yaw) / lr, (speed - lb * yaw) / lr, limit)
        if not (math.isfinite(dhat1) and math.isfinite(dhat2)):
            right, left, sat = 0.0, 0.0, True
        st[0], st[1], st[2], st[3], st[4] = t, e1, e2, w1, w2
        st[5], st[6] = o11 * right + o12 * left, o21 * right + o22 * left
        st[7], st[8], st[9], st[10], st[11] = right, left, dhat1, dhat2, sgn
        out[0], out[1], out[2], out[3], out[4], out[5] = e1, e2, e1u, dhat1, dhat2, 1.0 if sat else 0.0
        return right, left
    # The kinematic laws.
    if not math.isfinite(total):
        out[0], out[1], out[2], out[3], out[4], out[5] = nan, nan, nan, 0.0, 0.0, 1.0
        return 0.0, 0.0
    e1, e2, _, _ = tracking_error(px, py, pth, rx, ry, rvx, rvy)
    if kind == LAW_KANAYAMA:
        kx, ky, kth, lr, lb, limit = p[0], p[1], p[2], p[3], p[4], p[5]
        vr = ref[6]
        if vr < 1e-6:
            heading, vr, wref = 0.0, 0.0, 0.0
        else:
            heading, wref = math.atan2(rvy, rvx), (rvx * ray - rvy * rax) / vr**2
        if vr == 0.0:
            heading = pth if math.isnan(st[0]) else st[0]
        eth = (heading - pth + math.pi) % (2.0 * math.pi) - math.pi
        speed = vr * math.cos(eth) + kx * e1
        yaw = wref + vr * (ky * e2 + kth * math.sin(eth))
        st[0] = heading
    else:
        tl, min_look, k_speed, lr, lb, limit = p[0], p[1], p[2], p[3], p[4], p[5]
        vr = ref[6]
        gx = rx + rvx * tl + 0.5 * rax * tl * tl
        gy = ry + rvy * tl + 0.5 * ray * tl * tl
        c, s = math.cos(pth), math.sin(pth)
        dx, dy = gx - px, gy - py
        xg, yg = c * dx + s * dy, -s * dx + c * dy
        dist2 = max(xg * xg + yg * yg, min_look**2)
        speed = vr + k_speed * e1
        yaw = speed * 2.0 * yg / dist2
    right, left, sat = clamp_wheels((speed + lb * yaw) / lr, (speed - lb * yaw) / lr, limit)
    out[0], out[1], out[2], out[3], out[4], out[5] = e1, e2, e1, 0.0, 0.0, 1.0 if sat else 0.0
    return right, left


@njit(cache=True)
def law_reset(kind, st):  # type: ignore[no-untyped-def]
    st[:] = 0.0
    st[0] = math.nan
    if kind == LAW_DOB:
        st[11] = 1.0


# --- the loop (wmr.sim.simulate with the estimator "none") -------------------------------------


@njit(cache=True)
def sense(camera, state, cnt, news, seen, pending, cam_lost, cam_noise, fb_step, dt, tick):  # type: ignore[no-untyped-def]
    """The next sensor sample on the plant's state: a camera frame (``camera``) or an encoder report.

    ``cnt``: next frame, next report, frames in flight, reports not yet given to the estimator;
    ``news``: those reports (t, w_r, w_l), then the encoder angles and time of the last report.
    """
    if camera:
        ci = cnt[0]
        if not cam_lost[ci]:
            seen[ci, 0] = state[0] + cam_noise[ci, 0]
            seen[ci, 1] = state[1] + cam_noise[ci, 1]
            seen[ci, 2] = state[2] + cam_noise[ci, 2]
            pending[cnt[2]] = ci
            cnt[2] += 1
        cnt[0] += 1
        return
    last = news.shape[0] - 1
    t_fb = fb_step[cnt[1]] * dt
    span = t_fb - news[last, 2]
    q = cnt[3]
    news[q, 0] = t_fb
    news[q, 1] = (math.floor(state[5] / tick) * tick - math.floor(news[last, 0] / tick) * tick) / span
    news[q, 2] = (math.floor(state[6] / tick) * tick - math.floor(news[last, 1] / tick) * tick) / span
    cnt[3] = q + 1
    news[last, 0], news[last, 1], news[last, 2] = state[5], state[6], t_fb
    cnt[1] += 1


@njit(cache=True)
def est_wheels(ekf, e, t, w_r, w_l):  # type: ignore[no-untyped-def]
    if ekf:
        fe.ekf_wheels(e, t, w_r, w_l)
    else:
        fe.log_add(e[10], e[11], e[12], e[13], t, w_r, w_l)


@njit(cache=True)
def run(  # type: ignore[no-untyped-def]
    state, consts, consts_of_step, payload_of_step, grid, ref,
    ctrl_i0, ctrl_i1, cam_step, cam_arrival, cam_lost, cam_noise, fb_step,
    law_kind, law_p, ramp_s, observer_wheels, control_hz, load_kg, tick, log_every, rows, ekf, e,
):  # fmt: skip
    """The whole run; fills ``rows`` (one per ``log_every`` control steps) and returns (rows, finite).

    ``ekf``: the estimator is the EKF whose state is ``e`` (see :mod:`wmr.fast_ekf`), else
    "none" (the newest frame at its capture time; only the wheel log of ``e`` is used).
    """
    n_ctrl = ctrl_i0.shape[0]
    c0 = consts[consts_of_step[0]]
    r, b, umax, dt = c0[C_R], c0[C_B], c0[C_UMAX], c0[C_DT]
    n_cam, n_fb = cam_step.shape[0], fb_step.shape[0]
    seen = np.empty((n_cam, 3))
    pending = np.empty(n_cam, dtype=np.int64)  # frames captured, not lost, not yet arrived
    news = np.zeros((n_fb + 1, 3))
    cnt = np.zeros(4, dtype=np.int64)
    lt, lwr, lwl, wc = e[10], e[11], e[12], e[13]
    have_newest = False
    newest_t, newest_x, newest_y, newest_th = math.nan, 0.0, 0.0, 0.0
    newest_step = 0
    start_x, start_y, start_th = state[0], state[1], state[2]
    law_st = np.empty(12)
    law_reset(law_kind, law_st)
    status = np.zeros(6)
    mean = np.empty(2)
    pose = np.empty(3)
    cmd_r = cmd_l = 0.0
    t_prev_used = math.nan
    t_first = math.nan
    n_rows = 0
    finite = True
    for k in range(n_ctrl):
        i0, i1 = ctrl_i0[k], ctrl_i1[k]
        t = i0 * dt
        c = consts[consts_of_step[k]]
        # Sensor samples at or before this step (camera first at a tie, as the reference sorts).
        while True:
            s_cam = cam_step[cnt[0]] if cnt[0] < n_cam else 1 << 62
            s_fb = fb_step[cnt[1]] if cnt[1] < n_fb else 1 << 62
            if min(s_cam, s_fb) > i0:
                break
            sense(s_cam <= s_fb, state, cnt, news, seen, pending, cam_lost, cam_noise, fb_step, dt, tick)
        # Deliver what has arrived by t in time order (arrival, then capture), each frame after
        # the encoder reports up to its arrival.
        fi = 0
        while True:
            best = -1
            for q in range(cnt[2]):
                j = pending[q]
                if cam_arrival[j] <= t + 0.5 * dt and (
                    best < 0
                    or cam_arrival[j] < cam_arrival[pending[best]]
                    or (cam_arrival[j] == cam_arrival[pending[best]] and j < pending[best])
                ):
                    best = q
            if best < 0:
                break
            j = pending[best]
            cnt[2] -= 1
            pending[best] = pending[cnt[2]]
            while fi < cnt[3] and news[fi, 0] <= cam_arrival[j]:
                est_wheels(ekf, e, news[fi, 0], news[fi, 1], news[fi, 2])
                fi += 1
            t_cap = cam_step[j] * dt
            if ekf:
                fe.ekf_camera(e, t_cap, seen[j, 0], seen[j, 1], seen[j, 2], cam_arrival[j])
            elif math.isfinite(seen[j, 0] + seen[j, 1] + seen[j, 2]) and (not have_newest or t_cap > newest_t):
                have_newest = True
                newest_t, newest_x, newest_y, newest_th = t_cap, seen[j, 0], seen[j, 1], seen[j, 2]
                newest_step = cam_step[j]
        while fi < cnt[3]:
            est_wheels(ekf, e, news[fi, 0], news[fi, 1], news[fi, 2])
            fi += 1
        cnt[3] = 0
        # The pose the controller gets, and the time it belongs to.
        if ekf:
            measured = fe.ekf_pose_at(e, t, pose)
            t_used, s_used = t, i0
        else:
            measured = have_newest
            pose[0], pose[1], pose[2] = newest_x, newest_y, newest_th
            t_used, s_used = newest_t, newest_step
        if measured:
            mx, my, mth = pose[0], pose[1], pose[2]
            has_wheels = False
            wr_o = wl_o = 0.0
            if math.isfinite(t_prev_used) and observer_wheels:
                has_wheels = fe.log_mean(lt, lwr, lwl, wc[0], wc[1], t_prev_used, t_used, mean)
                wr_o, wl_o = mean[0], mean[1]
            if not math.isfinite(t_first):
                t_first = t
            ramp = (t - t_first) / ramp_s if ramp_s > 0.0 else 1.0
            if ramp < 1.0 and not has_wheels:
                law_reset(law_kind, law_st)
            cmd_r, cmd_l = law_step(
                law_kind, law_p, law_st, status, t_used, mx, my, mth, t_used, ref[s_used], has_wheels, wr_o, wl_o
            )
            if ramp < 1.0:
                cmd_r, cmd_l = ramp * cmd_r, ramp * cmd_l
            t_prev_used = t_used
        else:
            t_used, s_used = 0.0, 0
            mx, my, mth = start_x, start_y, start_th
        if k % log_every == 0:
            # Ground truth at the true pose and time.
            row = rows[n_rows]
            rf = ref[i0]
            te1, te2, tw1, tw2 = tracking_error(state[0], state[1], state[2], rf[0], rf[1], rf[2], rf[3])
            w_r, w_l = state[3], state[4]
            gd_r = grid[0, i0] * r * w_r
            gd_l = grid[1, i0] * r * w_l
            eta_dot = grid[4, i0] + grid[8, i0] * r * (w_r + w_l) / 2.0
            yaw_s = (gd_r - gd_l) / (2.0 * b)
            d1, d2 = te2 * yaw_s - (gd_r + gd_l) / 2.0, -te1 * yaw_s - eta_dot
            speed = r * (w_r + w_l) / 2.0 + (gd_r + gd_l) / 2.0
            yaw = r * (w_r - w_l) / (2.0 * b) + (gd_r - gd_l) / (2.0 * b)
            ed1 = tw1 + yaw * te2 - speed
            ed2 = tw2 - yaw * te1 - eta_dot
            h11, h12, h21, h22 = h_matrix(te1, te2, r, b)
            dl1 = ed1 - tw1 - (h11 * cmd_r + h12 * cmd_l)
            dl2 = ed2 - tw2 - (h21 * cmd_r + h22 * cmd_l)
            sat = status[5] != 0.0 or abs(state[9]) >= umax or abs(state[10]) >= umax
            ru = ref[s_used]
            if not fe.log_mean(lt, lwr, lwl, wc[0], wc[1], t - 1.0 / control_hz, t, mean):
                mean[0], mean[1] = 0.0, 0.0
            if ekf:
                newest = e[6][fe.F_LAST_ACCEPT]
                hc = e[5]
                if hc[1] > hc[0]:
                    xl = e[3][hc[1] - 1]
                    sv, sw, sl = xl[3], xl[4], xl[5]
                else:
                    sv = sw = sl = 0.0
                rejected, reinits = float(e[7][fe.C_REJECTED]), float(e[7][fe.C_REINITS])
            else:
                newest = newest_t
                sv = sw = sl = 0.0
                rejected = reinits = 0.0
            row[0], row[1], row[2], row[3] = t_used, mx, my, mth
            row[4], row[5], row[6], row[7] = ru[0], ru[1], ru[2], ru[3]
            row[8], row[9], row[10] = status[0], status[1], status[2]
            row[11], row[12], row[13], row[14] = cmd_r, cmd_l, w_r, w_l
            row[15], row[16], row[17], row[18], row[19], row[20] = status[3], status[4], d1, d2, dl1, dl2
            row[21], row[22], row[23] = state[0], state[1], state[2]
            row[24], row[25], row[26], row[27] = math.hypot(te1, te2), state[9], state[10], 1.0 if sat else 0.0
            row[28] = load_kg + payload_of_step[k]
            row[29], row[30] = ru[4], ru[5]
            row[31] = t - (newest if math.isfinite(newest) else 0.0)
            row[32], row[33] = mean[0], mean[1]
            row[34], row[35], row[36] = sv, sw, sl
            row[37], row[38], row[39] = (gd_r + gd_l) / 2.0, (gd_r - gd_l) / (2.0 * b), eta_dot
            row[40], row[41] = rejected, reinits
            n_rows += 1
        cur = i0
        while True:
            s_cam = cam_step[cnt[0]] if cnt[0] < n_cam else 1 << 62
            s_fb = fb_step[cnt[1]] if cnt[1] < n_fb else 1 << 62
            s_ev = min(s_cam, s_fb)
            if s_ev >= i1:
                break
            if s_ev > cur:
                advance(state, cmd_r, cmd_l, s_ev - cur, c, grid, cur)
                cur = s_ev
            sense(s_cam <= s_fb, state, cnt, news, seen, pending, cam_lost, cam_noise, fb_step, dt, tick)
        if i1 > cur:
            advance(state, cmd_r, cmd_l, i1 - cur, c, grid, cur)
        if not (math.isfinite(state[0]) and math.isfinite(state[1]) and math.isfinite(state[3])):
            finite = False
            break
    return n_rows, finite
