"""``wmr.estimator.SlipEkf`` and ``WheelLog`` compiled with numba, for :mod:`wmr.fast_kernel`.

A transcription of the reference class, method for method in the same order of operations;
the filter's state lives in the arrays of one tuple ``e`` made by :func:`wmr.fast.ekf_arrays`
(see ``E_*`` for its layout). The history is a list kept in arrays from ``lo`` to ``n``:
dropping old entries moves ``lo``, re-filtering truncates and appends, a re-initialisation
starts again at 0. So ``n`` never exceeds the samples and poses of the run: the arrays are
sized for that and never move.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

WHEEL_LOG_KEEP = 4096  # wmr.estimator.WheelLog.KEEP
# Parameter vector (wmr.estimator.EstimatorParams, the gate as its chi-square quantile).
(P_SIG_M, P_SIG_RAD, P_WHEEL_SIG, P_V_WALK, P_W_WALK, P_LAT_WALK, P_POSE_WALK, P_GATE, P_HISTORY, P_LOST,
 P_REINIT, P_SMOOTH, P_R, P_B) = range(14)  # fmt: skip
# Scalars of the filter (ef) and its counters (ec).
(
    F_WHEEL_R,
    F_WHEEL_L,
    F_WHEEL_T,
    F_OFF_X,
    F_OFF_Y,
    F_OFF_TH,
    F_OFF_T,
    F_LAST_ACCEPT,
    F_FIRST_REJECT,
    F_LATENCY,
    F_NIS,
) = range(11)
C_ACCEPTED, C_REJECTED, C_TOO_OLD, C_REINITS = range(4)


# --- the wheel log ---------------------------------------------------------------------------


@njit(cache=True)
def log_add(lt, lr, ll, wc, t, w_r, w_l):  # type: ignore[no-untyped-def]
    """``WheelLog.add`` on the samples wc[0] .. wc[1]-1."""
    if not (math.isfinite(t) and math.isfinite(w_r) and math.isfinite(w_l)):
        return False
    lo, n = wc[0], wc[1]
    if n > lo and t <= lt[n - 1]:
        return False  # a repeat or out of order
    lt[n], lr[n], ll[n] = t, w_r, w_l
    n += 1
    if n - lo > WHEEL_LOG_KEEP:
        lo += WHEEL_LOG_KEEP // 2
    wc[0], wc[1] = lo, n
    return True


@njit(cache=True)
def log_trim(lt, wc, before):  # type: ignore[no-untyped-def]
    """``WheelLog.trim``."""
    lo, n = wc[0], wc[1]
    if n - lo > 64 and lt[lo] < before:
        j = lo + np.searchsorted(lt[lo:n], before, side="left")
        wc[0] = max(lo, j - 1)


@njit(cache=True)
def log_mean(lt, lr, ll, lo, n, t0, t1, out):  # type: ignore[no-untyped-def]
    """``WheelLog.mean`` into ``out``; False where it returns None (no sample)."""
    if n <= lo:
        return False
    if not t1 > t0:
        out[0], out[1] = lr[n - 1], ll[n - 1]
        return True
    acc_r = acc_l = total = 0.0
    i = n - 1
    while i >= lo + 1 and lt[i - 1] >= t1:
        i -= 1
    while i >= lo + 1:
        t_end, wr, wl = lt[i], lr[i], ll[i]
        a, b = max(lt[i - 1], t0), min(t_end, t1)
        if b > a:
            acc_r += wr * (b - a)
            acc_l += wl * (b - a)
            total += b - a
        if lt[i - 1] <= t0:
            break
        i -= 1
    last_end, wr, wl = lt[n - 1], lr[n - 1], ll[n - 1]
    if t1 > last_end:
        a = max(last_end, t0)
        acc_r += wr * (t1 - a)
        acc_l += wl * (t1 - a)
        total += t1 - a
    if total <= 0.0:
        out[0], out[1] = lr[n - 1], ll[n - 1]
        return True
    out[0], out[1] = acc_r / total, acc_l / total
    return True


# --- the filter's two steps ------------------------------------------------------------------


@njit(cache=True)
def wrap(a):  # type: ignore[no-untyped-def]
    return (a + math.pi) % (2.0 * math.pi) - math.pi


@njit(cache=True)
def predict(prm, x, p, dt, w_r, w_l, with_p):  # type: ignore[no-untyped-def]
    """``ekf_predict``; the covariance only if ``with_p`` (else ``p`` comes back as it went)."""
    if dt <= 0.0:
        return x.copy(), p.copy()
    r, b = prm[P_R], prm[P_B]
    th, bv, bw, eta = x[2], x[3], x[4], x[5]
    v = r * (w_r + w_l) / 2.0 + bv
    w = r * (w_r - w_l) / (2.0 * b) + bw
    thm = th + 0.5 * w * dt
    c, s = math.cos(thm), math.sin(thm)
    xn = np.empty(6)
    xn[0] = x[0] + (v * c - eta * s) * dt
    xn[1] = x[1] + (v * s + eta * c) * dt
    xn[2] = th + w * dt
    xn[3], xn[4], xn[5] = bv, bw, eta
    if not with_p:
        return xn, p
    dxdth = (-v * s - eta * c) * dt
    dydth = (v * c - eta * s) * dt
    f = np.eye(6)
    f[0, 2], f[1, 2] = dxdth, dydth
    f[0, 3], f[1, 3] = c * dt, s * dt
    f[0, 4], f[1, 4], f[2, 4] = 0.5 * dt * dxdth, 0.5 * dt * dydth, dt
    f[0, 5], f[1, 5] = -s * dt, c * dt
    var_v = 0.5 * (r * prm[P_WHEEL_SIG]) ** 2
    var_w = var_v / (b * b)
    g_v = np.array([c * dt, s * dt, 0.0])
    g_w = np.array([0.5 * dt * dxdth, 0.5 * dt * dydth, dt])
    q = np.zeros((6, 6))
    q[:3, :3] = var_v * np.outer(g_v, g_v) + var_w * np.outer(g_w, g_w)
    q[0, 0] += prm[P_POSE_WALK] ** 2 * dt
    q[1, 1] += prm[P_POSE_WALK] ** 2 * dt
    q[3, 3] = prm[P_V_WALK] ** 2 * dt
    q[4, 4] = prm[P_W_WALK] ** 2 * dt
    q[5, 5] = prm[P_LAT_WALK] ** 2 * dt
    # numpy's products and inverse go to BLAS and LAPACK; so do numba's, and the same calls give
    # the same bits. Plain loops round differently, and a closed loop can grow 1e-16 into 1e-3.
    return xn, (f @ p) @ np.ascontiguousarray(f.T) + q


@njit(cache=True)
def update(x, p, z, rm):  # type: ignore[no-untyped-def]
    """``ekf_update``: (x, p, nis)."""
    nu = z - x[:3]
    nu[2] = wrap(nu[2])
    s = p[:3, :3] + rm
    s_inv = np.linalg.solve(s, np.eye(3))  # numpy's inv is this solve (LAPACK gesv)
    nis = (nu @ s_inv) @ nu
    k = np.ascontiguousarray(p[:, :3]) @ s_inv
    xn = x + k @ nu
    ikh = np.eye(6)
    ikh[:, :3] -= k
    pn = (ikh @ p) @ np.ascontiguousarray(ikh.T) + (k @ rm) @ np.ascontiguousarray(k.T)
    return xn, pn, nis


# --- SlipEkf ---------------------------------------------------------------------------------


@njit(cache=True)
def _append(e, t, kind, d0, d1, d2, x, p):  # type: ignore[no-untyped-def]
    ht, hk, hd, hx, hp, hc = e[0], e[1], e[2], e[3], e[4], e[5]
    n = hc[1]
    ht[n], hk[n] = t, kind
    hd[n, 0], hd[n, 1], hd[n, 2] = d0, d1, d2
    hx[n] = x
    hp[n] = p
    hc[1] = n + 1


@njit(cache=True)
def _offset_at(e, t, out):  # type: ignore[no-untyped-def]
    prm, ef = e[8], e[6]
    if prm[P_SMOOTH] <= 0.0 or not math.isfinite(ef[F_OFF_T]):
        out[:] = 0.0
        return
    k = math.exp(-max(0.0, t - ef[F_OFF_T]) / prm[P_SMOOTH])
    out[0], out[1], out[2] = ef[F_OFF_X] * k, ef[F_OFF_Y] * k, ef[F_OFF_TH] * k


@njit(cache=True)
def _shift_output(e, b0, b1, b2, after, t):  # type: ignore[no-untyped-def]
    prm, ef = e[8], e[6]
    if prm[P_SMOOTH] <= 0.0:
        return
    j0, j1, j2 = b0 - after[0], b1 - after[1], wrap(b2 - after[2])
    off = np.empty(3)
    _offset_at(e, t, off)
    ef[F_OFF_X], ef[F_OFF_Y], ef[F_OFF_TH] = off[0] + j0, off[1] + j1, off[2] + j2
    ef[F_OFF_T] = t


@njit(cache=True)
def _initialise(e, t, z0, z1, z2):  # type: ignore[no-untyped-def]
    ht, hx, hp, hc, ef, ec, prm = e[0], e[3], e[4], e[5], e[6], e[7], e[8]
    lt, lr, ll, wc = e[10], e[11], e[12], e[13]
    x = np.zeros(6)
    if hc[1] > hc[0]:
        old = hx[hc[1] - 1]
        x[3], x[4], x[5] = old[3], old[4], old[5]
    x[0], x[1], x[2] = z0, z1, z2
    cov = np.zeros((6, 6))
    cov[0, 0] = prm[P_SIG_M] ** 2
    cov[1, 1] = prm[P_SIG_M] ** 2
    cov[2, 2] = prm[P_SIG_RAD] ** 2
    cov[3, 3], cov[4, 4], cov[5, 5] = 0.02**2, 0.1**2, 0.02**2
    hc[0] = hc[1] = 0
    _append(e, t, 1, z0, z1, z2, x, cov)
    for j in range(wc[0], wc[1]):
        if lt[j] > t:
            n = hc[1] - 1
            xn, pn = predict(prm, hx[n], hp[n], lt[j] - ht[n], lr[j], ll[j], True)
            _append(e, lt[j], 0, lr[j], ll[j], 0.0, xn, pn)
    ef[F_OFF_X] = ef[F_OFF_Y] = ef[F_OFF_TH] = 0.0
    ef[F_OFF_T] = math.nan
    ef[F_LAST_ACCEPT] = t
    ef[F_FIRST_REJECT] = math.nan
    ec[C_REINITS] += 1


@njit(cache=True)
def _replay(e, m):  # type: ignore[no-untyped-def]
    """Filter the m entries of the tail buffer again on top of the history's last entry."""
    ht, hx, hp, hc, ef, prm, rm = e[0], e[3], e[4], e[5], e[6], e[8], e[9]
    tt, tk, td = e[14], e[15], e[16]
    for q in range(m):
        n = hc[1] - 1
        if tk[q] == 0:
            x, p = predict(prm, hx[n], hp[n], tt[q] - ht[n], td[q, 0], td[q, 1], True)
        else:
            x, p = hx[n].copy(), hp[n].copy()
            if tt[q] > ht[n]:
                # _wheels_after_time(tail, t): the first wheel sample at or after t, else the newest
                wr, wl = ef[F_WHEEL_R], ef[F_WHEEL_L]
                for u in range(m):
                    if tk[u] == 0 and tt[u] >= tt[q]:
                        wr, wl = td[u, 0], td[u, 1]
                        break
                x, p = predict(prm, x, p, tt[q] - ht[n], wr, wl, True)
            x, p, _ = update(x, p, td[q].copy(), rm)
        _append(e, tt[q], tk[q], td[q, 0], td[q, 1], td[q, 2], x, p)


@njit(cache=True)
def _trim(e, now):  # type: ignore[no-untyped-def]
    ht, hc, prm = e[0], e[5], e[8]
    cut = now - prm[P_HISTORY]
    lo, n = hc[0], hc[1]
    if n - lo > 2 and ht[lo + 1] < cut:
        i = lo + np.searchsorted(ht[lo:n], cut, side="left")
        hc[0] = max(lo, i - 1)
    log_trim(e[10], e[13], cut - 1.0)


@njit(cache=True)
def ekf_wheels(e, t, w_r, w_l):  # type: ignore[no-untyped-def]
    """``SlipEkf.wheels``."""
    ht, hk, hd, hc, ef = e[0], e[1], e[2], e[5], e[6]
    tt, tk, td = e[14], e[15], e[16]
    if not log_add(e[10], e[11], e[12], e[13], t, w_r, w_l):
        return
    ef[F_WHEEL_R], ef[F_WHEEL_L], ef[F_WHEEL_T] = w_r, w_l, t
    lo, n = hc[0], hc[1]
    if n == lo:
        return
    i0 = n
    while i0 > lo + 1 and hk[i0 - 1] == 1:
        i0 -= 1
    if i0 == n:
        x, p = predict(e[8], e[3][n - 1], e[4][n - 1], t - ht[n - 1], w_r, w_l, True)
        _append(e, t, 0, w_r, w_l, 0.0, x, p)
    else:
        # the tail, re-ordered: the poses up to t, this sample, the poses after t
        m = 0
        for j in range(i0, n):
            if ht[j] <= t:
                tt[m], tk[m], td[m] = ht[j], hk[j], hd[j]
                m += 1
        tt[m], tk[m] = t, 0
        td[m, 0], td[m, 1], td[m, 2] = w_r, w_l, 0.0
        m += 1
        for j in range(i0, n):
            if ht[j] > t:
                tt[m], tk[m], td[m] = ht[j], hk[j], hd[j]
                m += 1
        old_t, old_x = ht[n - 1], e[3][n - 1].copy()
        hc[1] = i0
        _replay(e, m)
        last = hc[1] - 1
        before = old_x
        if ht[last] > old_t:
            before = predict(e[8], old_x, e[4][last], ht[last] - old_t, w_r, w_l, False)[0]
        _shift_output(e, before[0], before[1], before[2], e[3][last], ht[last])
    _trim(e, t)


@njit(cache=True)
def ekf_pose_at(e, t, out):  # type: ignore[no-untyped-def]
    """``SlipEkf.pose_at`` into ``out``; False before the first pose."""
    ht, hx, hp, hc, ef = e[0], e[3], e[4], e[5], e[6]
    lo, n = hc[0], hc[1]
    if n == lo:
        return False
    x = hx[n - 1]
    if t > ht[n - 1]:
        x = predict(e[8], x, hp[n - 1], t - ht[n - 1], ef[F_WHEEL_R], ef[F_WHEEL_L], False)[0]
    off = np.empty(3)
    _offset_at(e, t, off)
    out[0], out[1], out[2] = x[0] + off[0], x[1] + off[1], x[2] + off[2]
    return True


@njit(cache=True)
def ekf_camera(e, t_cap, z0, z1, z2, t_arr):  # type: ignore[no-untyped-def]
    """``SlipEkf.camera`` (what became of the pose is not needed here)."""
    ht, hk, hd, hx, hp, hc, ef, ec, prm, rm = e[0], e[1], e[2], e[3], e[4], e[5], e[6], e[7], e[8], e[9]
    tt, tk, td = e[14], e[15], e[16]
    if not (
        math.isfinite(t_cap) and math.isfinite(t_arr) and math.isfinite(z0) and math.isfinite(z1) and math.isfinite(z2)
    ):
        return
    ef[F_LATENCY] = t_arr - t_cap
    z = np.array([z0, z1, z2])
    la = ef[F_LAST_ACCEPT]
    lost = not math.isfinite(la) or t_cap - la > prm[P_LOST]
    lo, n = hc[0], hc[1]
    if n == lo or (lost and t_cap >= la):
        _initialise(e, t_cap, z0, z1, z2)
        return
    if t_cap < ht[lo]:
        ec[C_TOO_OLD] += 1
        return
    i = lo + np.searchsorted(ht[lo:n], t_cap, side="right")
    x, p = hx[i - 1].copy(), hp[i - 1].copy()
    if t_cap > ht[i - 1]:
        wr, wl = ef[F_WHEEL_R], ef[F_WHEEL_L]  # _wheels_after(i)
        for j in range(i, n):
            if hk[j] == 0:
                wr, wl = hd[j, 0], hd[j, 1]
                break
        x, p = predict(prm, x, p, t_cap - ht[i - 1], wr, wl, True)
    x_new, p_new, nis = update(x, p, z, rm)
    ef[F_NIS] = nis
    if nis > prm[P_GATE]:
        ec[C_REJECTED] += 1
        if not math.isfinite(ef[F_FIRST_REJECT]):
            ef[F_FIRST_REJECT] = t_cap
        elif t_cap - ef[F_FIRST_REJECT] >= prm[P_REINIT] and prm[P_REINIT] > 0:
            now = ht[n - 1]
            shown = np.empty(3)
            ekf_pose_at(e, now, shown)
            _initialise(e, t_cap, z0, z1, z2)
            last = hc[1] - 1
            _shift_output(e, shown[0], shown[1], shown[2], hx[last], ht[last])
        return
    ef[F_FIRST_REJECT] = math.nan
    ec[C_ACCEPTED] += 1
    if t_cap > la:  # max(last_accept, t_cap)
        ef[F_LAST_ACCEPT] = t_cap
    old_t, old_x, old_p = ht[n - 1], hx[n - 1].copy(), hp[n - 1].copy()
    m = 0
    for j in range(i, n):
        tt[m], tk[m], td[m] = ht[j], hk[j], hd[j]
        m += 1
    hc[1] = i
    _append(e, t_cap, 1, z0, z1, z2, x_new, p_new)
    _replay(e, m)
    last = hc[1] - 1
    before = old_x
    if ht[last] > old_t:
        before = predict(prm, old_x, old_p, ht[last] - old_t, ef[F_WHEEL_R], ef[F_WHEEL_L], False)[0]
    _shift_output(e, before[0], before[1], before[2], hx[last], ht[last])
