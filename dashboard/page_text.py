"""The page's HTML text: the status box, the Health tab and the Load test box.

Each is built from :class:`dashboard.state.DashboardState` alone (pure functions, no viser),
with ``data-*`` attributes that the browser tests read instead of the text.
"""

from __future__ import annotations

import html
import math
from typing import Any

from dashboard.state import SERVICES, DashboardState, LoadTest, RunInfo

STATE_COLOURS = {"running": "#2f9e44", "idle": "#868e96", "estop": "#e03131", "deadman": "#f08c00"}


def mm(v: float) -> str:
    """Metres as millimetres with one decimal ("–" if not a finite number)."""
    return f"{1000 * v:.1f}" if isinstance(v, (int, float)) and math.isfinite(v) else "–"


def num(v: float, fmt: str = ".3f") -> str:
    return format(v, fmt) if math.isfinite(v) else "nan"


def for_the_page(error: str) -> str:
    """A command's error as the operator reads it here: the page's buttons, not the query keys."""
    return error.replace("send controller/clear", "press Clear e-stop (controller/clear)")


def run_text(run: RunInfo | None) -> str:
    """Above the Run form: the run that goes, and that the form is a draft."""
    if run is None:
        return ('<div id="wmr-run" data-running="0" style="font-size:12px;color:#495057">'
                "No run: <b>Start</b> sends the form below.</div>")  # fmt: skip

    def words(params: dict[str, Any]) -> str:
        return ", ".join(f"{k} {v:g}" for k, v in params.items() if isinstance(v, (int, float)) and k != "name")

    traj = html.escape(f"{run.trajectory} ({words(run.params)})" if words(run.params) else run.trajectory)
    ctrl = html.escape(f"{run.controller} ({words(run.controller_params)})" if words(run.controller_params)
                       else run.controller)  # fmt: skip
    return (
        f'<div id="wmr-run" data-running="1" data-trajectory="{html.escape(run.trajectory)}" '
        f'data-controller="{html.escape(run.controller)}" style="font-size:12px;line-height:1.4">'
        f'<span style="background:#2f9e44;color:white;border-radius:4px;padding:0 4px">running</span> '
        f"{traj} with {ctrl}. The form shows it; what you change there is a draft until "
        "<b>Start</b> (a new run) or <b>Apply gains to the running law</b>.</div>"
    )


def status_text(s: DashboardState, now: float, frame: int) -> str:
    """The status box: the controller's state, the pose, the wheel commands, the sensing and
    the last command's reply; its ``data-*`` attributes are what the browser tests read."""
    st = s.latest_status
    if st is None:
        state = "no controller"
    elif now - st.stamp < 2.0:
        state = s.controller_state(now) or st.state
    else:
        state = "silent"
    colour = STATE_COLOURS.get(state, "#495057")
    reason = html.escape(st.reason) if st is not None else "no status heard"
    p = s.latest_pose
    x, y, th = (p.x, p.y, p.theta) if p is not None else (math.nan, math.nan, math.nan)
    c = s.latest_cmd
    cr, cl, creason = (c.right, c.left, c.reason) if c is not None else (0.0, 0.0, "")
    e = math.hypot(st.e1, st.e2) if st is not None else math.nan
    t_run = st.t_run if st is not None else 0.0
    run = s.run
    what = f"{html.escape(st.controller or '-')} on {html.escape(st.trajectory or '-')}" if st is not None else "-"
    r = s.last_reply
    if r is None:
        reply_html, rok, rcmd, rerr = "", "", "", ""
    else:
        rok, rcmd, rerr = ("1" if r.ok else "0"), r.command, r.error
        ago = max(now - r.at, 0.0)
        if r.ok:
            reply_html = (
                f'<div style="color:#2f9e44;font-size:12px">✓ {html.escape(r.command)} ok ({ago:.0f} s ago)</div>'
            )
        else:
            reply_html = (
                '<div id="wmr-error" style="color:#fff;background:#e03131;padding:6px 8px;border-radius:4px;'
                f'margin-top:4px;font-size:13px"><b>{html.escape(r.command)} refused</b>: '
                f"{html.escape(for_the_page(r.error))}</div>"
            )
    pose_rate = s.current_pose_rate(now)
    est = st.estimator if st is not None else ""
    lat_ms = 1000.0 * st.pose_latency if st is not None else 0.0
    refused = st.poses_rejected if st is not None else 0
    reinits = st.estimator_reinits if st is not None else 0
    sensing = (
        f"camera latency {lat_ms:.0f} ms, estimator {html.escape(est)}: {refused} pose(s) refused by its gate, "
        f"{reinits} re-init(s), slip {st.slip_v * 1000:+.1f} mm/s, {st.slip_w:+.3f} rad/s"
        if st is not None and est == "ekf"
        else f"camera latency {lat_ms:.0f} ms, no estimator"
    )
    untrusted = st.poses_refused if st is not None else 0
    if untrusted and st is not None:
        sensing += (
            f'<br><span id="wmr-refused" style="color:#e8590c">{untrusted} pose(s) refused before the '
            f"estimator (newest: {html.escape(st.pose_refusal)})</span>"
        )
    if st is not None and st.run_id:
        sensing += f"<br>run {html.escape(st.run_id)} started by {html.escape(st.origin or 'an unnamed client')}"
    return (
        f'<div id="wmr-status" data-state="{html.escape(state)}" data-x="{num(x, ".4f")}" '
        f'data-y="{num(y, ".4f")}" data-theta="{num(th, ".4f")}" data-t-run="{t_run:.2f}" '
        f'data-cmd-right="{cr:.4f}" data-cmd-left="{cl:.4f}" data-cmd-reason="{html.escape(creason)}" '
        f'data-e-mm="{mm(e)}" data-reply-ok="{rok}" data-reply-cmd="{html.escape(rcmd)}" '
        f'data-reply-error="{html.escape(rerr)}" data-run-t0="{run.t0 if run else 0:.3f}" '
        f'data-latency-ms="{lat_ms:.1f}" data-estimator="{html.escape(est)}" data-rejected="{refused}" '
        f'data-refused="{untrusted}" data-run-id="{html.escape(st.run_id if st else "")}" '
        f'data-frame="{frame}" style="font-size:13px;line-height:1.45">'
        f'<span style="background:{colour};color:#fff;padding:2px 8px;border-radius:10px;font-weight:600">'
        f'{html.escape(state.upper())}</span> <span style="color:#495057">{reason}</span><br>'
        f"{what}, t<sub>run</sub> {t_run:.1f} s, |e| {mm(e)} mm<br>"
        f"pose x {num(x)} y {num(y)} m, θ {num(th, '.2f')} rad, {pose_rate:.0f} Hz<br>"
        f"wheels cmd R {cr:+.2f} L {cl:+.2f} rad/s ({html.escape(creason)})<br>"
        f'<span style="color:#495057;font-size:12px">{sensing}</span>'
        f"{reply_html}</div>"
    )


def link_text(s: DashboardState, now: float) -> str:
    """The serial link as the motor bridge reports it, in words ("n/a" without a bridge)."""
    h = s.bridge
    if h is None:
        return "n/a (no bridge/health heard)"
    if now - s.bridge_arrival > 2.0:
        return f"stale: last report {now - s.bridge_arrival:.0f} s ago ({h.state})"
    text = f"{h.state}" + (f" ({h.error})" if h.error else "")
    text += (
        f", {h.frames_rx} frames in, {h.frames_tx} out, rtt {h.rtt_ms:.1f} ms (max {h.rtt_max_ms:.1f}), "
        f"{h.reconnects} reconnect(s), "
        f"{h.crc_errors} CRC error(s), {h.watchdog_trips} watchdog trip(s), "
        f"{h.feedback_rejected} feedback frame(s) rejected, {h.commands_coalesced} set-point(s) coalesced"
    )
    return text


def camera_text(s: DashboardState, now: float) -> str:
    """The camera as vision measures it, in words ("n/a" without vision/stats)."""
    c = s.camera
    if c is None:
        return "n/a (no vision/stats heard: poses from the simulator, or no vision service)"
    words = f"{c.rate_hz:.1f} poses/s, latency {1000 * c.latency:.0f} ms (p95 {1000 * c.latency_p95:.0f} ms)"
    if s.camera_noise is not None:
        words += f", noise {1000 * s.camera_noise[0]:.2f} mm / {s.camera_noise[1]:.4f} rad"
    else:
        words += ", noise: measured once the marker stands still"
    if now - s.camera_arrival > 5.0:
        words = f"stale: last report {now - s.camera_arrival:.0f} s ago ({words})"
    return words


def health_text(s: DashboardState, now: float, rejected: int) -> str:
    """The Health tab: each service alive or absent (and since when), the link, the message counts."""
    rows = []
    for name in sorted(set(SERVICES) | set(s.services)):
        if name == "dashboard":
            continue
        alive = s.services.get(name, False)
        since = s.service_since.get(name)
        when = f"{now - since:.0f} s" if since is not None else ""
        mark = '<span style="color:#2f9e44">● alive</span>' if alive else '<span style="color:#e03131">○ absent</span>'
        rows.append(
            f'<tr data-service="{html.escape(name)}" data-alive="{int(alive)}"><td>{html.escape(name)}</td>'
            f"<td>{mark}</td><td style='color:#868e96'>{when}</td></tr>"
        )
    link_state = html.escape(s.bridge.state if s.bridge else "")
    st = s.latest_status
    if st is not None and st.estimator == "ekf":
        est = (f"ekf: {st.poses_rejected} pose(s) refused by its gate, {st.estimator_reinits} re-init(s), "
               f"{st.poses_refused} untrusted pose(s) refused")  # fmt: skip
    else:
        est = "none (the law steps on each pose)" if st is not None else "n/a (no controller status)"
    return (
        '<div id="wmr-health" style="font-size:13px"><table style="width:100%">'
        + "".join(rows)
        + f'<tr id="wmr-link" data-state="{link_state}"><td>link (motor bridge)</td>'
        f"<td colspan=2>{html.escape(link_text(s, now))}</td></tr>"
        f'<tr id="wmr-camera"><td>camera (vision)</td><td colspan=2>{html.escape(camera_text(s, now))}</td></tr>'
        f'<tr id="wmr-estimator"><td>estimator</td><td colspan=2>{html.escape(est)}</td></tr></table>'
        f"<div style='color:#868e96;font-size:12px;margin-top:6px'>{s.messages} messages in, "
        f"{rejected} rejected as invalid</div></div>"
    )


def load_text(load: LoadTest | None) -> str:
    """The Load test tab's box: the phase, the loop going, and the per-loop table."""
    if load is None:
        return '<div id="wmr-load" data-phase="none" style="font-size:13px;color:#868e96">no load test yet</div>'
    stats = load.stats
    head = (
        f"<b>{html.escape(load.phase)}</b>: {html.escape(load.trajectory)} / {html.escape(load.controller)}, "
        f"{load.payload_kg:g} kg, {html.escape(load.disturbance)}, "
    )
    if stats is not None and load.phase in ("running", "finishing"):
        head += f"loop {stats.current_loop} of {load.loops}"
    else:
        head += html.escape(load.loops_text())
    rows = []
    if load.metrics is not None:
        source = "true |e|, per loop"
        for item in load.metrics.get("per_loop", []):
            rows.append((item["loop"], item["rms_error_m"], item["max_error_m"]))
        if not rows:
            rows.append(("all", load.metrics.get("rms_error_m", math.nan), load.metrics.get("max_error_m", math.nan)))
    else:
        source = "measured |e|, live"
        rows = [(r["loop"], r["rms_error_m"], r["max_error_m"]) for r in (stats.summary() if stats else [])]
    table = "".join(
        f'<tr class="loop-row" data-loop="{k}" data-rms-mm="{mm(rms)}" data-max-mm="{mm(mx)}">'
        f"<td>{k}</td><td>{mm(rms)}</td><td>{mm(mx)}</td></tr>"
        for k, rms, mx in rows
    )
    msg = f"<div style='color:#868e96;font-size:12px'>{html.escape(load.message)}</div>" if load.message else ""
    return (
        f'<div id="wmr-load" data-phase="{html.escape(load.phase)}" style="font-size:13px">{head}'
        f'<table style="width:100%;margin-top:4px"><tr><th>loop</th><th>RMS |e| mm</th><th>max |e| mm</th></tr>'
        f"{table}</table><div style='color:#868e96;font-size:11px'>{source}</div>{msg}</div>"
    )


__all__ = ["STATE_COLOURS", "for_the_page", "health_text", "load_text", "mm", "num", "status_text"]
