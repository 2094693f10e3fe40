// Host unit tests of the firmware's protocol, PI and MCU logic (`make -C firmware test`).
// Checks the shared vectors written by the Python codec (test/vectors.csv) byte for byte.
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include <fstream>
#include <random>
#include <sstream>
#include <string>
#include <vector>

#include "../wmr_dob_fw/src/mcu_core.h"

using namespace wmr;

static int g_failed = 0, g_checks = 0;
#define CHECK(cond)                                                        \
  do {                                                                     \
    ++g_checks;                                                            \
    if (!(cond)) {                                                         \
      ++g_failed;                                                          \
      fprintf(stderr, "%s:%d: CHECK failed: %s\n", __FILE__, __LINE__, #cond); \
    }                                                                      \
  } while (0)
#define CHECK_MSG(cond, msg)                                                               \
  do {                                                                                     \
    ++g_checks;                                                                            \
    if (!(cond)) {                                                                         \
      ++g_failed;                                                                          \
      fprintf(stderr, "%s:%d: CHECK failed: %s (%s)\n", __FILE__, __LINE__, #cond, (msg).c_str()); \
    }                                                                                      \
  } while (0)

static std::vector<std::string> split(const std::string& s, char sep) {
  std::vector<std::string> out;
  std::string cur;
  std::istringstream in(s);
  while (std::getline(in, cur, sep)) out.push_back(cur);
  if (!s.empty() && s.back() == sep) out.push_back("");
  return out;
}

static std::vector<uint8_t> unhex(const std::string& h) {
  std::vector<uint8_t> out;
  for (size_t i = 0; i + 1 < h.size(); i += 2) out.push_back(static_cast<uint8_t>(strtoul(h.substr(i, 2).c_str(), nullptr, 16)));
  return out;
}

static std::string hex(const uint8_t* p, size_t n) {
  std::string s;
  char b[3];
  for (size_t i = 0; i < n; ++i) {
    snprintf(b, sizeof b, "%02x", p[i]);
    s += b;
  }
  return s;
}

struct Fields {
  std::vector<std::string> v;
  size_t i = 0;
  float f() { return static_cast<float>(strtod(v.at(i++).c_str(), nullptr)); }
  uint32_t u() { return static_cast<uint32_t>(strtoul(v.at(i++).c_str(), nullptr, 10)); }
  int32_t s() { return static_cast<int32_t>(strtol(v.at(i++).c_str(), nullptr, 10)); }
};

// The frame of message `name` built from its fields with the firmware's own pack().
static bool build(const std::string& name, Fields& fl, uint8_t& type, uint8_t* payload, size_t& n) {
  if (name == "Hello") { Hello m{static_cast<uint8_t>(fl.u())}; type = T_HELLO; n = pack(m, payload); }
  else if (name == "SetSpeed") { SetSpeed m; m.right = fl.f(); m.left = fl.f(); type = T_SET_SPEED; n = pack(m, payload); }
  else if (name == "SetGains" || name == "Gains") {
    Gains m; m.kp = fl.f(); m.ki = fl.f(); m.kd = fl.f(); m.u_max = fl.f(); m.speed_limit = fl.f();
    type = name == "Gains" ? T_GAINS : T_SET_GAINS; n = pack(m, payload);
  }
  else if (name == "GetGains") { type = T_GET_GAINS; n = 0; }
  else if (name == "SetWatchdog") { SetWatchdog m{static_cast<uint16_t>(fl.u())}; type = T_SET_WATCHDOG; n = pack(m, payload); }
  else if (name == "Estop") { type = T_ESTOP; n = 0; }
  else if (name == "Clear") { type = T_CLEAR; n = 0; }
  else if (name == "Ping") { Ping m{fl.u()}; type = T_PING; n = pack(m, payload); }
  else if (name == "HelloReply") {
    HelloReply m;
    m.version = static_cast<uint8_t>(fl.u()); m.accepted = static_cast<uint8_t>(fl.u());
    m.pid_hz = static_cast<uint16_t>(fl.u()); m.feedback_hz = static_cast<uint16_t>(fl.u());
    m.watchdog_ms = static_cast<uint16_t>(fl.u()); m.ticks_per_rev = fl.u();
    std::vector<uint8_t> fw = unhex(fl.v.at(fl.i++));
    memcpy(m.firmware, fw.data(), 8);
    type = T_HELLO_REPLY; n = pack(m, payload);
  }
  else if (name == "Feedback") {
    Feedback m;
    m.t_us = fl.u(); m.ack_seq = static_cast<uint8_t>(fl.u()); m.flags = static_cast<uint8_t>(fl.u());
    m.speed_right = fl.f(); m.speed_left = fl.f(); m.ticks_right = fl.s(); m.ticks_left = fl.s();
    m.setpoint_right = fl.f(); m.setpoint_left = fl.f(); m.volts_right = fl.f(); m.volts_left = fl.f();
    m.rx_crc_errors = static_cast<uint16_t>(fl.u()); m.rx_dropped = static_cast<uint16_t>(fl.u());
    type = T_FEEDBACK; n = pack(m, payload);
  }
  else if (name == "Ack") {
    Ack m{static_cast<uint8_t>(fl.u()), static_cast<uint8_t>(fl.u()), static_cast<uint8_t>(fl.u())};
    type = T_ACK; n = pack(m, payload);
  }
  else if (name == "Pong") { Pong m; m.token = fl.u(); m.t_us = fl.u(); type = T_PONG; n = pack(m, payload); }
  else if (name == "Error") {
    Error m;
    m.code = static_cast<uint8_t>(fl.u()); m.about_type = static_cast<uint8_t>(fl.u());
    m.about_seq = static_cast<uint8_t>(fl.u()); m.detail = static_cast<uint16_t>(fl.u());
    type = T_ERROR; n = pack(m, payload);
  }
  else return false;
  return true;
}

// Decode a payload into its struct and pack it again: must give the same bytes.
static bool repack(uint8_t type, const uint8_t* p, size_t n, uint8_t* out, size_t& m) {
  switch (type) {
    case T_HELLO: { Hello x; unpack(p, x); m = pack(x, out); break; }
    case T_SET_SPEED: { SetSpeed x; unpack(p, x); m = pack(x, out); break; }
    case T_SET_GAINS: case T_GAINS: { Gains x; unpack(p, x); m = pack(x, out); break; }
    case T_SET_WATCHDOG: { SetWatchdog x; unpack(p, x); m = pack(x, out); break; }
    case T_PING: { Ping x; unpack(p, x); m = pack(x, out); break; }
    case T_HELLO_REPLY: { HelloReply x; unpack(p, x); m = pack(x, out); break; }
    case T_FEEDBACK: { Feedback x; unpack(p, x); m = pack(x, out); break; }
    case T_ACK: { Ack x; unpack(p, x); m = pack(x, out); break; }
    case T_PONG: { Pong x; unpack(p, x); m = pack(x, out); break; }
    case T_ERROR: { Error x; unpack(p, x); m = pack(x, out); break; }
    default: m = 0;
  }
  return m == n;
}

static void test_vectors(const char* path) {
  std::ifstream in(path);
  CHECK_MSG(in.good(), std::string("cannot open ") + path);
  std::string line;
  int n_msg = 0, n_cobs = 0, n_crc = 0, n_pi = 0;
  while (std::getline(in, line)) {
    if (line.empty() || line[0] == '#') continue;
    std::vector<std::string> c = split(line, ',');
    if (c[0] == "crc") {
      std::vector<uint8_t> d = unhex(c[1]);
      CHECK_MSG(crc16(d.data(), d.size()) == strtoul(c[2].c_str(), nullptr, 10), line);
      ++n_crc;
    } else if (c[0] == "cobs") {
      std::vector<uint8_t> d = unhex(c[1]), want = unhex(c[2]);
      std::vector<uint8_t> enc(d.size() + d.size() / 254 + 2);
      size_t len = cobs_encode(d.data(), d.size(), enc.data());
      CHECK_MSG(hex(enc.data(), len) == c[2], line);
      std::vector<uint8_t> dec(d.size() + 8);
      int m = cobs_decode(want.data(), want.size(), dec.data(), dec.size());
      CHECK_MSG(m == static_cast<int>(d.size()) && memcmp(dec.data(), d.data(), d.size()) == 0, line);
      ++n_cobs;
    } else if (c[0] == "msg") {
      Fields fl;
      fl.v = split(c[3], ' ');
      uint8_t type = 0, payload[MAX_DECODED], wire[MAX_WIRE];
      size_t n = 0;
      CHECK_MSG(build(c[1], fl, type, payload, n), c[1]);
      size_t len = encode_frame(type, static_cast<uint8_t>(strtoul(c[2].c_str(), nullptr, 10)), payload, n, wire);
      CHECK_MSG(hex(wire, len) == c[4], line + " -> " + hex(wire, len));
      // and decoding the Python frame gives the same message back
      std::vector<uint8_t> bytes = unhex(c[4]);
      FrameReader r;
      RawFrame f;
      int got = 0;
      for (uint8_t b : bytes) got += r.push(b, f) == 1;
      CHECK_MSG(got == 1 && f.type == type && f.len == n && memcmp(f.payload, payload, n) == 0, line);
      uint8_t again[MAX_DECODED];
      size_t m = 0;
      CHECK_MSG(n == 0 || (repack(f.type, f.payload, f.len, again, m) && memcmp(again, payload, n) == 0), line);
      CHECK(payload_length(type) == static_cast<int>(n));
      ++n_msg;
    } else if (c[0] == "pi") {
      std::vector<std::string> a = split(c[1], ' '), b = split(c[2], ' ');
      float x[6];
      for (int k = 0; k < 6; ++k) x[k] = static_cast<float>(strtod(a[k].c_str(), nullptr));
      PiOut o = pi_update(x[0], x[1], x[2], x[3], x[4], x[5]);
      double u = strtod(b[0].c_str(), nullptr), integ = strtod(b[1].c_str(), nullptr);
      CHECK_MSG(fabs(o.u - u) <= 1e-5 * (1.0 + fabs(u)) && fabs(o.integ - integ) <= 1e-5 * (1.0 + fabs(integ)), line);
      ++n_pi;
    }
  }
  CHECK(n_msg >= 14 && n_cobs >= 5 && n_crc >= 1 && n_pi >= 10);
  printf("vectors: %d messages, %d cobs, %d crc, %d pi cases checked\n", n_msg, n_cobs, n_crc, n_pi);
}

// --- the MCU core against a fake board --------------------------------------------------

struct FakeHal : Hal {
  std::vector<uint8_t> out;
  float vr = 99, vl = 99;
  int32_t tr = 0, tl = 0;
  void write(const uint8_t* d, size_t n) override { out.insert(out.end(), d, d + n); }
  void set_volts(float r, float l) override { vr = r; vl = l; }
  void read_ticks(int32_t& r, int32_t& l) override { r = tr; l = tl; }
  std::vector<RawFrame> frames() {  // everything sent since the last call
    std::vector<RawFrame> fs;
    FrameReader rd;
    RawFrame f;
    for (uint8_t b : out)
      if (rd.push(b, f) == 1) fs.push_back(f);
    out.clear();
    return fs;
  }
};

template <class T>
static std::vector<uint8_t> frame(uint8_t type, const T& m, uint8_t seq) {
  uint8_t p[MAX_DECODED], w[MAX_WIRE];
  size_t n = pack(m, p);
  size_t len = encode_frame(type, seq, p, n, w);
  return std::vector<uint8_t>(w, w + len);
}
static std::vector<uint8_t> empty_frame(uint8_t type, uint8_t seq) {
  uint8_t w[MAX_WIRE];
  size_t len = encode_frame(type, seq, nullptr, 0, w);
  return std::vector<uint8_t>(w, w + len);
}
static void feed(McuCore& c, const std::vector<uint8_t>& b, uint32_t t) { c.receive(b.data(), b.size(), t); }
static int count(const std::vector<RawFrame>& fs, uint8_t type) {
  int n = 0;
  for (auto& f : fs) n += f.type == type;
  return n;
}
static const RawFrame* find(const std::vector<RawFrame>& fs, uint8_t type) {
  for (auto& f : fs)
    if (f.type == type) return &f;
  return nullptr;
}

static void test_handshake_and_ping() {
  FakeHal hal;
  McuCore c(hal, McuConfig());
  feed(c, frame(T_HELLO, Hello{1}, 0), 0);
  auto fs = hal.frames();
  const RawFrame* r = find(fs, T_HELLO_REPLY);
  CHECK(r != nullptr && r->len == LEN_HELLO_REPLY);
  HelloReply h;
  unpack(r->payload, h);
  CHECK(h.version == 1 && h.accepted == 1 && h.pid_hz == 1000 && h.watchdog_ms == 250);
  feed(c, frame(T_HELLO, Hello{2}, 1), 0);
  fs = hal.frames();
  unpack(find(fs, T_HELLO_REPLY)->payload, h);
  CHECK(h.accepted == 0 && count(fs, T_ERROR) == 1);
  feed(c, frame(T_PING, Ping{0xCAFE}, 2), 1234);
  fs = hal.frames();
  Pong p;
  unpack(find(fs, T_PONG)->payload, p);
  CHECK(p.token == 0xCAFE && p.t_us == 1234);
  // unknown type and wrong length are reported, not acted on
  feed(c, empty_frame(0x42, 3), 0);
  feed(c, empty_frame(T_SET_SPEED, 4), 0);
  fs = hal.frames();
  CHECK(fs.size() == 2);
  Error e;
  unpack(fs[0].payload, e);
  CHECK(e.code == E_UNKNOWN_TYPE && e.about_type == 0x42 && e.about_seq == 3);
  unpack(fs[1].payload, e);
  CHECK(e.code == E_LENGTH && e.about_type == T_SET_SPEED && e.detail == 0);
  CHECK(c.rx_dropped() == 0);
  feed(c, frame(T_PING, Ping{1}, 9), 0);  // 5..8 never arrived
  CHECK(c.rx_dropped() == 4);
}

static void test_pid_watchdog_estop() {
  FakeHal hal;
  McuConfig cfg;
  McuCore c(hal, cfg);
  uint32_t t = 0;
  c.control(t);
  CHECK(c.watchdog_tripped() && hal.vr == 0.0f);  // no command yet: motors at zero
  feed(c, frame(T_SET_SPEED, SetSpeed{5.0f, 50.0f}, 0), t);
  CHECK(!c.watchdog_tripped() && c.setpoint_right() == 5.0f && c.setpoint_left() == 10.0f);  // clamped
  t += 1000;
  c.control(t);
  CHECK(hal.vr > 0.0f && hal.vl > 0.0f);
  // the watchdog: still running 1 ms before the timeout, zero at it
  for (int k = 2; k < 250; ++k) { t += 1000; c.control(t); }
  CHECK(!c.watchdog_tripped() && hal.vr != 0.0f);
  hal.frames();
  t += 1000;
  c.control(t);  // t = 250 ms after the command
  CHECK(c.watchdog_tripped() && hal.vr == 0.0f && hal.vl == 0.0f && c.setpoint_right() == 0.0f);
  auto fs = hal.frames();
  Error e;
  CHECK(find(fs, T_ERROR) != nullptr);
  unpack(find(fs, T_ERROR)->payload, e);
  CHECK(e.code == E_WATCHDOG && e.detail == 250);
  // a new command resumes
  feed(c, frame(T_SET_SPEED, SetSpeed{2.0f, 2.0f}, 1), t);
  t += 1000;
  c.control(t);
  CHECK(!c.watchdog_tripped() && hal.vr > 0.0f);
  // e-stop: zero at once (not at the next tick), ACK + FEEDBACK; commands ignored until CLEAR
  feed(c, empty_frame(T_ESTOP, 2), t);
  CHECK(c.estopped() && hal.vr == 0.0f && hal.vl == 0.0f);
  fs = hal.frames();
  CHECK(count(fs, T_ACK) == 1 && count(fs, T_FEEDBACK) == 1);
  Feedback fb;
  unpack(find(fs, T_FEEDBACK)->payload, fb);
  CHECK((fb.flags & F_ESTOP) && fb.volts_right == 0.0f);
  feed(c, frame(T_SET_SPEED, SetSpeed{3.0f, 3.0f}, 3), t);
  t += 1000;
  c.control(t);
  CHECK(hal.vr == 0.0f && c.setpoint_right() == 0.0f);
  feed(c, empty_frame(T_CLEAR, 4), t);
  CHECK(!c.estopped() && c.setpoint_right() == 0.0f);
  feed(c, frame(T_SET_SPEED, SetSpeed{3.0f, 3.0f}, 5), t);
  t += 1000;
  c.control(t);
  CHECK(hal.vr > 0.0f);
  // feedback at 100 Hz
  hal.frames();
  for (int k = 0; k < 100; ++k) {
    t += 1000;
    c.control(t);
    if (k % 20 == 0) feed(c, frame(T_SET_SPEED, SetSpeed{3.0f, 3.0f}, static_cast<uint8_t>(6 + k)), t);
  }
  CHECK(count(hal.frames(), T_FEEDBACK) == 10);
  // non-finite set-points are refused
  feed(c, frame(T_SET_SPEED, SetSpeed{NAN, 1.0f}, 200), t);
  fs = hal.frames();
  unpack(find(fs, T_ERROR)->payload, e);
  CHECK(e.code == E_BAD_VALUE && c.setpoint_right() == 3.0f);
}

static void test_hello_restarts_sequence_tracking() {
  // A host that reconnects starts its sequence numbers at 0 again: that is not a loss.
  FakeHal hal;
  McuCore c(hal, McuConfig());
  for (uint8_t s = 0; s < 40; ++s) feed(c, frame(T_PING, Ping{s}, s), 0);
  CHECK(c.rx_dropped() == 0);
  feed(c, frame(T_HELLO, Hello{1}, 0), 0);
  feed(c, frame(T_PING, Ping{1}, 1), 0);
  CHECK(c.rx_dropped() == 0);
  feed(c, frame(T_PING, Ping{3}, 3), 0);  // but a gap inside a session still counts
  CHECK(c.rx_dropped() == 1);
}

static void test_speed_over_the_time_that_passed() {
  // 5 rad/s on both wheels; periods late, early and on time all read 5 rad/s.
  FakeHal hal;
  McuConfig cfg;
  McuCore c(hal, cfg);
  const double ticks_per_us = cfg.ticks_per_rev / 6.283185307179586 * 5.0 * 1e-6;
  const uint32_t times[] = {0, 1000, 2000, 3900, 4000, 5000, 7500, 7600, 9000, 10000};
  for (size_t k = 0; k < sizeof times / sizeof times[0]; ++k) {
    hal.tr = static_cast<int32_t>(ticks_per_us * times[k] + 0.5);
    hal.tl = -hal.tr;
    c.control(times[k]);
    if (k == 0) continue;
    // rounding the tick counts costs at most one tick over the period's span
    float one_tick = static_cast<float>(6.283185307179586 / cfg.ticks_per_rev / ((times[k] - times[k - 1]) * 1e-6));
    CHECK(fabsf(c.speed_right() - 5.0f) <= one_tick);
    CHECK(fabsf(c.speed_left() + 5.0f) <= one_tick);
  }
}

static void test_gains_and_watchdog_config() {
  FakeHal hal;
  McuCore c(hal, McuConfig());
  Gains g{1.0f, 20.0f, 0.0f, 10.0f, 8.0f};
  feed(c, frame(T_SET_GAINS, g, 0), 0);
  auto fs = hal.frames();
  Ack a;
  unpack(find(fs, T_ACK)->payload, a);
  CHECK(a.acked_type == T_SET_GAINS && a.acked_seq == 0 && a.status == OK);
  feed(c, empty_frame(T_GET_GAINS, 1), 0);
  fs = hal.frames();
  Gains back;
  unpack(find(fs, T_GAINS)->payload, back);
  CHECK(back.kp == 1.0f && back.ki == 20.0f && back.u_max == 10.0f && back.speed_limit == 8.0f);
  Gains bad[] = {{1, 20, 0.5f, 10, 8}, {-1, 20, 0, 10, 8}, {1, 20, 0, 13, 8}, {1, 20, 0, 10, 0}, {NAN, 20, 0, 10, 8}};
  for (auto& b : bad) {
    feed(c, frame(T_SET_GAINS, b, 2), 0);
    fs = hal.frames();
    unpack(find(fs, T_ACK)->payload, a);
    CHECK(a.status == E_BAD_VALUE);
  }
  CHECK(c.gains().kp == 1.0f);
  feed(c, frame(T_SET_WATCHDOG, SetWatchdog{100}, 3), 0);
  feed(c, frame(T_SET_WATCHDOG, SetWatchdog{5}, 4), 0);
  fs = hal.frames();
  CHECK(fs.size() == 2);
  unpack(fs[0].payload, a);
  CHECK(a.status == OK);
  unpack(fs[1].payload, a);
  CHECK(a.status == E_BAD_VALUE && c.watchdog_ms() == 100);
  feed(c, frame(T_SET_SPEED, SetSpeed{1, 1}, 5), 0);
  uint32_t t = 0;
  for (int k = 0; k < 99; ++k) c.control(t += 1000);
  CHECK(!c.watchdog_tripped());
  c.control(t += 1000);
  CHECK(c.watchdog_tripped());
}

// >= 10^6 random and corrupted bytes into the MCU: no crash, only sent set-points applied,
// and after any garbage the first whole frame after a delimiter is accepted.
static void test_fuzz() {
  FakeHal hal;
  McuConfig cfg;
  cfg.speed_limit = 1000.0f;
  McuCore c(hal, cfg);
  std::mt19937 rng(12345);
  std::vector<float> sent;  // every set-point value ever sent intact
  size_t bytes = 0;
  int resync_checks = 0, accepted = 0;
  uint8_t seq = 0;
  while (bytes < 1200000) {
    // garbage: random bytes, or a valid frame with corruption (flip, insert, delete, truncate)
    int kind = rng() % 4;
    std::vector<uint8_t> junk;
    if (kind == 0) {
      size_t n = rng() % 200;
      for (size_t i = 0; i < n; ++i) junk.push_back(static_cast<uint8_t>(rng()));
    } else {
      float v = static_cast<float>(rng() % 100000) / 7.0f + 2000.0f;  // outside what valid frames send
      junk = frame(T_SET_SPEED, SetSpeed{v, v}, seq++);
      junk.pop_back();  // without its delimiter: garbage merges with the next frame
      size_t at = rng() % junk.size();
      if (kind == 1) junk[at] ^= static_cast<uint8_t>(1 + rng() % 255);
      else if (kind == 2) junk.insert(junk.begin() + at, static_cast<uint8_t>(rng()));
      else junk.erase(junk.begin() + at);
    }
    feed(c, junk, 0);
    bytes += junk.size();
    // the garbage may end anywhere; one delimiter then a valid frame must get through
    float good = static_cast<float>(rng() % 1000) / 4.0f;
    sent.push_back(good);
    std::vector<uint8_t> f = frame(T_SET_SPEED, SetSpeed{good, -good}, seq++);
    f.insert(f.begin(), 0);
    feed(c, f, 0);
    bytes += f.size();
    ++resync_checks;
    if (c.setpoint_right() == good && c.setpoint_left() == -good) ++accepted;
    CHECK(c.setpoint_right() < 1000.0f);  // never a corrupted value
  }
  hal.frames();
  CHECK(accepted == resync_checks);
  printf("fuzz: %zu bytes, %d valid frames after garbage all accepted, %u chunks rejected\n", bytes, accepted,
         static_cast<unsigned>(c.rx_crc_errors()));
  // pure random stream (no valid frames): nothing applied
  FakeHal h2;
  McuCore c2(h2, cfg);
  std::vector<uint8_t> r(1000000);
  for (auto& b : r) b = static_cast<uint8_t>(rng());
  feed(c2, r, 0);
  CHECK(c2.setpoint_right() == 0.0f && c2.watchdog_tripped());
}

int main(int argc, char** argv) {
  const char* vectors = argc > 1 ? argv[1] : "test/vectors.csv";
  uint8_t check[] = {'1', '2', '3', '4', '5', '6', '7', '8', '9'};
  CHECK(crc16(check, 9) == 0x29B1);
  test_vectors(vectors);
  test_handshake_and_ping();
  test_pid_watchdog_estop();
  test_gains_and_watchdog_config();
  test_hello_restarts_sequence_tracking();
  test_speed_over_the_time_that_passed();
  test_fuzz();
  printf("%d checks, %d failed\n", g_checks, g_failed);
  return g_failed ? 1 : 0;
}
