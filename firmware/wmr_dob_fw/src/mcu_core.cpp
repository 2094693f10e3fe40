#include "mcu_core.h"

#include <math.h>
#include <string.h>

namespace wmr {

namespace {
const float TWO_PI_F = 6.28318530717958647692f;
inline bool finite(float x) { return !isnan(x) && !isinf(x); }
inline float clamp(float x, float lim) { return x > lim ? lim : (x < -lim ? -lim : x); }
}  // namespace

McuCore::McuCore(Hal& hal, const McuConfig& cfg) : hal_(hal), cfg_(cfg), wd_ms_(cfg.watchdog_ms) {
  gains_.kp = cfg.kp;
  gains_.ki = cfg.ki;
  gains_.kd = 0.0f;
  gains_.u_max = cfg.u_max;
  gains_.speed_limit = cfg.speed_limit;
}

void McuCore::send(uint8_t type, const uint8_t* payload, size_t n) {
  uint8_t wire[MAX_WIRE];
  size_t len = encode_frame(type, tx_seq_++, payload, n, wire);
  hal_.write(wire, len);
}

void McuCore::send_ack(const RawFrame& f, uint8_t status) {
  Ack a{f.type, f.seq, status};
  uint8_t p[LEN_ACK];
  send(T_ACK, p, pack(a, p));
}

void McuCore::send_error(uint8_t code, uint8_t type, uint8_t seq, uint16_t detail) {
  Error e{code, type, seq, detail};
  uint8_t p[LEN_ERROR];
  send(T_ERROR, p, pack(e, p));
}

void McuCore::send_feedback(uint32_t now_us) {
  Feedback fb;
  fb.t_us = now_us;
  fb.ack_seq = ack_seq_;
  fb.flags = static_cast<uint8_t>((wd_ ? F_WATCHDOG : 0) | (estop_ ? F_ESTOP : 0) |
                                  (fabsf(u_r_) >= gains_.u_max ? F_SAT_R : 0) |
                                  (fabsf(u_l_) >= gains_.u_max ? F_SAT_L : 0));
  fb.speed_right = w_r_;
  fb.speed_left = w_l_;
  fb.ticks_right = ticks_r_;
  fb.ticks_left = ticks_l_;
  fb.setpoint_right = sp_r_;
  fb.setpoint_left = sp_l_;
  fb.volts_right = u_r_;
  fb.volts_left = u_l_;
  fb.rx_crc_errors = static_cast<uint16_t>(reader_.bad_frames);
  fb.rx_dropped = static_cast<uint16_t>(rx_dropped_);
  uint8_t p[LEN_FEEDBACK];
  send(T_FEEDBACK, p, pack(fb, p));
}

void McuCore::zero_outputs() {
  sp_r_ = sp_l_ = 0.0f;
  i_r_ = i_l_ = 0.0f;
  u_r_ = u_l_ = 0.0f;
  hal_.set_volts(0.0f, 0.0f);
}

void McuCore::receive(const uint8_t* data, size_t n, uint32_t now_us) {
  now_us_ = now_us;
  RawFrame f;
  for (size_t i = 0; i < n; ++i) {
    if (reader_.push(data[i], f) == 1) handle(f, now_us);
  }
}

void McuCore::handle(const RawFrame& f, uint32_t now_us) {
  // A HELLO starts a new host session whose sequence numbers start afresh: no gap before it.
  if (have_rx_seq_ && f.type != T_HELLO) rx_dropped_ += static_cast<uint8_t>(f.seq - last_rx_seq_ - 1);
  last_rx_seq_ = f.seq;
  have_rx_seq_ = true;
  int want;
  switch (f.type) {
    case T_HELLO: case T_SET_SPEED: case T_SET_GAINS: case T_GET_GAINS: case T_SET_WATCHDOG:
    case T_ESTOP: case T_CLEAR: case T_PING:
      want = payload_length(f.type);
      break;
    default:
      send_error(E_UNKNOWN_TYPE, f.type, f.seq, 0);
      return;
  }
  if (f.len != want) {
    send_error(E_LENGTH, f.type, f.seq, f.len);
    return;
  }
  switch (f.type) {
    case T_HELLO: {
      Hello h;
      unpack(f.payload, h);
      HelloReply r;
      r.version = cfg_.version;
      r.accepted = h.version == cfg_.version ? 1 : 0;
      r.pid_hz = cfg_.pid_hz;
      r.feedback_hz = cfg_.feedback_hz;
      r.watchdog_ms = wd_ms_;
      r.ticks_per_rev = cfg_.ticks_per_rev;
      memcpy(r.firmware, cfg_.firmware, 8);
      uint8_t p[LEN_HELLO_REPLY];
      send(T_HELLO_REPLY, p, pack(r, p));
      if (!r.accepted) send_error(E_VERSION, f.type, f.seq, h.version);
      break;
    }
    case T_SET_SPEED: {
      SetSpeed s;
      unpack(f.payload, s);
      if (!finite(s.right) || !finite(s.left)) {
        send_error(E_BAD_VALUE, f.type, f.seq, 0);
        break;
      }
      last_cmd_us_ = now_us;
      wd_ = false;
      ack_seq_ = f.seq;
      if (!estop_) {
        sp_r_ = clamp(s.right, gains_.speed_limit);
        sp_l_ = clamp(s.left, gains_.speed_limit);
      }
      break;
    }
    case T_SET_GAINS: {
      Gains g;
      unpack(f.payload, g);
      bool ok = finite(g.kp) && finite(g.ki) && finite(g.kd) && finite(g.u_max) && finite(g.speed_limit) &&
                g.kp >= 0.0f && g.ki >= 0.0f && g.kd == 0.0f && g.u_max > 0.0f && g.u_max <= cfg_.u_supply &&
                g.speed_limit > 0.0f;
      if (ok) {
        gains_ = g;
        i_r_ = clamp(i_r_, g.u_max);
        i_l_ = clamp(i_l_, g.u_max);
        sp_r_ = clamp(sp_r_, g.speed_limit);
        sp_l_ = clamp(sp_l_, g.speed_limit);
      }
      send_ack(f, ok ? OK : E_BAD_VALUE);
      break;
    }
    case T_GET_GAINS: {
      uint8_t p[LEN_GAINS];
      send(T_GAINS, p, pack(gains_, p));
      break;
    }
    case T_SET_WATCHDOG: {
      SetWatchdog w;
      unpack(f.payload, w);
      bool ok = w.timeout_ms >= 10 && w.timeout_ms <= 10000;
      if (ok) wd_ms_ = w.timeout_ms;
      send_ack(f, ok ? OK : E_BAD_VALUE);
      break;
    }
    case T_ESTOP:
      estop_ = true;
      zero_outputs();
      send_ack(f, OK);
      send_feedback(now_us);
      break;
    case T_CLEAR:
      estop_ = false;
      sp_r_ = sp_l_ = 0.0f;
      send_ack(f, OK);
      send_feedback(now_us);
      break;
    case T_PING: {
      Ping q;
      unpack(f.payload, q);
      Pong r{q.token, now_us};
      uint8_t p[LEN_PONG];
      send(T_PONG, p, pack(r, p));
      break;
    }
  }
}

void McuCore::control(uint32_t now_us) {
  now_us_ = now_us;
  int32_t tr, tl;
  hal_.read_ticks(tr, tl);
  // Speed over the time that really passed since the last period: a late period (a busy loop)
  // followed by one that catches up would otherwise read as a speed spike and a dip.
  uint32_t nominal_us = 1000000u / cfg_.pid_hz;
  uint32_t span_us = have_ticks_ ? now_us - last_ctrl_us_ : nominal_us;
  if (span_us == 0) span_us = nominal_us;
  last_ctrl_us_ = now_us;
  float per_tick = TWO_PI_F / static_cast<float>(cfg_.ticks_per_rev) * (1.0e6f / static_cast<float>(span_us));
  if (have_ticks_) {
    w_r_ = static_cast<float>(static_cast<int32_t>(static_cast<uint32_t>(tr) - static_cast<uint32_t>(ticks_r_))) * per_tick;
    w_l_ = static_cast<float>(static_cast<int32_t>(static_cast<uint32_t>(tl) - static_cast<uint32_t>(ticks_l_))) * per_tick;
  }
  ticks_r_ = tr;
  ticks_l_ = tl;
  have_ticks_ = true;
  if (!wd_ && static_cast<uint32_t>(now_us - last_cmd_us_) >= static_cast<uint32_t>(wd_ms_) * 1000u) {
    wd_ = true;
    zero_outputs();
    send_error(E_WATCHDOG, 0, 0, wd_ms_);
  }
  if (wd_ || estop_) {
    zero_outputs();
  } else {
    float dt = 1.0f / static_cast<float>(cfg_.pid_hz);
    PiOut r = pi_update(sp_r_ - w_r_, i_r_, gains_.kp, gains_.ki, gains_.u_max, dt);
    PiOut l = pi_update(sp_l_ - w_l_, i_l_, gains_.kp, gains_.ki, gains_.u_max, dt);
    u_r_ = r.u;
    i_r_ = r.integ;
    u_l_ = l.u;
    i_l_ = l.integ;
    hal_.set_volts(u_r_, u_l_);
  }
  if (++fb_count_ >= cfg_.pid_hz / cfg_.feedback_hz) {
    fb_count_ = 0;
    send_feedback(now_us);
  }
}

}  // namespace wmr
