#include "wmr_protocol.h"

#include <string.h>

namespace wmr {

uint16_t crc16(const uint8_t* data, size_t n, uint16_t crc) {
  for (size_t i = 0; i < n; ++i) {
    crc ^= static_cast<uint16_t>(data[i]) << 8;
    for (int k = 0; k < 8; ++k) crc = (crc & 0x8000) ? static_cast<uint16_t>((crc << 1) ^ 0x1021) : static_cast<uint16_t>(crc << 1);
  }
  return crc;
}

size_t cobs_encode(const uint8_t* in, size_t n, uint8_t* out) {
  size_t code_at = 0, o = 1;
  uint8_t code = 1;
  for (size_t i = 0; i < n; ++i) {
    if (in[i] == 0) {
      out[code_at] = code;
      code_at = o++;
      code = 1;
    } else {
      out[o++] = in[i];
      if (++code == 0xFF) {
        out[code_at] = code;
        code_at = o++;
        code = 1;
      }
    }
  }
  out[code_at] = code;
  return o;
}

int cobs_decode(const uint8_t* in, size_t n, uint8_t* out, size_t out_cap) {
  size_t i = 0, o = 0;
  while (i < n) {
    uint8_t code = in[i];
    if (code == 0) return -1;
    size_t end = i + code;
    if (end > n) return -1;
    for (size_t k = i + 1; k < end; ++k) {
      if (o >= out_cap) return -1;
      out[o++] = in[k];
    }
    i = end;
    if (code != 0xFF && i < n) {
      if (o >= out_cap) return -1;
      out[o++] = 0;
    }
  }
  return static_cast<int>(o);
}

int payload_length(uint8_t type) {
  switch (type) {
    case T_HELLO: return LEN_HELLO;
    case T_SET_SPEED: return LEN_SET_SPEED;
    case T_SET_GAINS: case T_GAINS: return LEN_GAINS;
    case T_GET_GAINS: case T_ESTOP: case T_CLEAR: return 0;
    case T_SET_WATCHDOG: return LEN_SET_WATCHDOG;
    case T_PING: return LEN_PING;
    case T_HELLO_REPLY: return LEN_HELLO_REPLY;
    case T_FEEDBACK: return LEN_FEEDBACK;
    case T_ACK: return LEN_ACK;
    case T_PONG: return LEN_PONG;
    case T_ERROR: return LEN_ERROR;
    default: return -1;
  }
}

namespace {
inline void put_u8(uint8_t*& p, uint8_t v) { *p++ = v; }
inline void put_u16(uint8_t*& p, uint16_t v) { *p++ = v & 0xFF; *p++ = v >> 8; }
inline void put_u32(uint8_t*& p, uint32_t v) { for (int k = 0; k < 4; ++k) *p++ = (v >> (8 * k)) & 0xFF; }
inline void put_f32(uint8_t*& p, float v) { uint32_t u; memcpy(&u, &v, 4); put_u32(p, u); }
inline uint8_t get_u8(const uint8_t*& p) { return *p++; }
inline uint16_t get_u16(const uint8_t*& p) { uint16_t v = p[0] | (static_cast<uint16_t>(p[1]) << 8); p += 2; return v; }
inline uint32_t get_u32(const uint8_t*& p) {
  uint32_t v = 0;
  for (int k = 0; k < 4; ++k) v |= static_cast<uint32_t>(p[k]) << (8 * k);
  p += 4;
  return v;
}
inline float get_f32(const uint8_t*& p) { uint32_t u = get_u32(p); float v; memcpy(&v, &u, 4); return v; }
inline int32_t get_i32(const uint8_t*& p) { return static_cast<int32_t>(get_u32(p)); }
}  // namespace

#define PACK_BEGIN uint8_t* q = p
#define PACK_END return static_cast<size_t>(q - p)
size_t pack(const Hello& m, uint8_t* p) { PACK_BEGIN; put_u8(q, m.version); PACK_END; }
size_t pack(const SetSpeed& m, uint8_t* p) { PACK_BEGIN; put_f32(q, m.right); put_f32(q, m.left); PACK_END; }
size_t pack(const Gains& m, uint8_t* p) {
  PACK_BEGIN; put_f32(q, m.kp); put_f32(q, m.ki); put_f32(q, m.kd); put_f32(q, m.u_max); put_f32(q, m.speed_limit); PACK_END;
}
size_t pack(const SetWatchdog& m, uint8_t* p) { PACK_BEGIN; put_u16(q, m.timeout_ms); PACK_END; }
size_t pack(const Ping& m, uint8_t* p) { PACK_BEGIN; put_u32(q, m.token); PACK_END; }
size_t pack(const HelloReply& m, uint8_t* p) {
  PACK_BEGIN;
  put_u8(q, m.version); put_u8(q, m.accepted); put_u16(q, m.pid_hz); put_u16(q, m.feedback_hz);
  put_u16(q, m.watchdog_ms); put_u32(q, m.ticks_per_rev);
  for (int k = 0; k < 8; ++k) put_u8(q, m.firmware[k]);
  PACK_END;
}
size_t pack(const Feedback& m, uint8_t* p) {
  PACK_BEGIN;
  put_u32(q, m.t_us); put_u8(q, m.ack_seq); put_u8(q, m.flags);
  put_f32(q, m.speed_right); put_f32(q, m.speed_left);
  put_u32(q, static_cast<uint32_t>(m.ticks_right)); put_u32(q, static_cast<uint32_t>(m.ticks_left));
  put_f32(q, m.setpoint_right); put_f32(q, m.setpoint_left); put_f32(q, m.volts_right); put_f32(q, m.volts_left);
  put_u16(q, m.rx_crc_errors); put_u16(q, m.rx_dropped);
  PACK_END;
}
size_t pack(const Ack& m, uint8_t* p) { PACK_BEGIN; put_u8(q, m.acked_type); put_u8(q, m.acked_seq); put_u8(q, m.status); PACK_END; }
size_t pack(const Pong& m, uint8_t* p) { PACK_BEGIN; put_u32(q, m.token); put_u32(q, m.t_us); PACK_END; }
size_t pack(const Error& m, uint8_t* p) {
  PACK_BEGIN; put_u8(q, m.code); put_u8(q, m.about_type); put_u8(q, m.about_seq); put_u16(q, m.detail); PACK_END;
}

void unpack(const uint8_t* p, Hello& m) { m.version = get_u8(p); }
void unpack(const uint8_t* p, SetSpeed& m) { m.right = get_f32(p); m.left = get_f32(p); }
void unpack(const uint8_t* p, Gains& m) {
  m.kp = get_f32(p); m.ki = get_f32(p); m.kd = get_f32(p); m.u_max = get_f32(p); m.speed_limit = get_f32(p);
}
void unpack(const uint8_t* p, SetWatchdog& m) { m.timeout_ms = get_u16(p); }
void unpack(const uint8_t* p, Ping& m) { m.token = get_u32(p); }
void unpack(const uint8_t* p, HelloReply& m) {
  m.version = get_u8(p); m.accepted = get_u8(p); m.pid_hz = get_u16(p); m.feedback_hz = get_u16(p);
  m.watchdog_ms = get_u16(p); m.ticks_per_rev = get_u32(p);
  for (int k = 0; k < 8; ++k) m.firmware[k] = get_u8(p);
}
void unpack(const uint8_t* p, Feedback& m) {
  m.t_us = get_u32(p); m.ack_seq = get_u8(p); m.flags = get_u8(p);
  m.speed_right = get_f32(p); m.speed_left = get_f32(p); m.ticks_right = get_i32(p); m.ticks_left = get_i32(p);
  m.setpoint_right = get_f32(p); m.setpoint_left = get_f32(p); m.volts_right = get_f32(p); m.volts_left = get_f32(p);
  m.rx_crc_errors = get_u16(p); m.rx_dropped = get_u16(p);
}
void unpack(const uint8_t* p, Ack& m) { m.acked_type = get_u8(p); m.acked_seq = get_u8(p); m.status = get_u8(p); }
void unpack(const uint8_t* p, Pong& m) { m.token = get_u32(p); m.t_us = get_u32(p); }
void unpack(const uint8_t* p, Error& m) {
  m.code = get_u8(p); m.about_type = get_u8(p); m.about_seq = get_u8(p); m.detail = get_u16(p);
}

size_t encode_frame(uint8_t type, uint8_t seq, const uint8_t* payload, size_t n, uint8_t* out) {
  uint8_t body[MAX_DECODED];
  if (n + 4 > MAX_DECODED) return 0;
  body[0] = type;
  body[1] = seq;
  if (n) memcpy(body + 2, payload, n);  // payload may be null when n == 0
  uint16_t crc = crc16(body, n + 2);
  body[n + 2] = crc & 0xFF;
  body[n + 3] = crc >> 8;
  size_t len = cobs_encode(body, n + 4, out);
  out[len++] = 0;
  return len;
}

int FrameReader::push(uint8_t b, RawFrame& out) {
  if (b != 0) {
    if (discarding_) return 0;
    if (len_ >= MAX_ENCODED) {  // too long for any frame: drop it, wait for the next delimiter
      len_ = 0;
      discarding_ = true;
      ++bad_frames;
      return -1;
    }
    buf_[len_++] = b;
    return 0;
  }
  if (discarding_) {
    discarding_ = false;
    return 0;
  }
  if (len_ == 0) return 0;  // empty chunk (back-to-back delimiters)
  uint8_t raw[MAX_DECODED];
  int n = cobs_decode(buf_, len_, raw, sizeof raw);
  len_ = 0;
  if (n < 4 || crc16(raw, n - 2) != (raw[n - 2] | (static_cast<uint16_t>(raw[n - 1]) << 8))) {
    ++bad_frames;
    return -1;
  }
  out.type = raw[0];
  out.seq = raw[1];
  out.len = static_cast<uint8_t>(n - 4);
  memcpy(out.payload, raw + 2, n - 4);
  ++frames;
  return 1;
}

}  // namespace wmr
