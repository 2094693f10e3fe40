// wmr serial protocol v1: COBS framing, CRC-16/CCITT-FALSE, message layouts.
// Specification: docs/serial-protocol.md. Pure C++ (no heap, no Arduino headers), so it
// compiles for the board and for the host unit tests alike. Mirror: wmr/protocol.py.
#pragma once
#include <stddef.h>
#include <stdint.h>

namespace wmr {

const uint8_t PROTOCOL_VERSION = 1;
const size_t MAX_DECODED = 64;               // type + seq + payload + crc
const size_t MAX_ENCODED = MAX_DECODED + 2;  // COBS-encoded, without the delimiter
const size_t MAX_WIRE = MAX_ENCODED + 1;     // with the delimiter

// message types: host -> MCU
const uint8_t T_HELLO = 0x01, T_SET_SPEED = 0x02, T_SET_GAINS = 0x03, T_GET_GAINS = 0x04,
              T_SET_WATCHDOG = 0x05, T_ESTOP = 0x06, T_CLEAR = 0x07, T_PING = 0x08;
// MCU -> host
const uint8_t T_HELLO_REPLY = 0x81, T_FEEDBACK = 0x82, T_ACK = 0x83, T_GAINS = 0x84, T_PONG = 0x88,
              T_ERROR = 0x8F;

// feedback flags
const uint8_t F_WATCHDOG = 0x01, F_ESTOP = 0x02, F_SAT_R = 0x04, F_SAT_L = 0x08;

// ACK status / ERROR codes
const uint8_t OK = 0, E_CRC = 1, E_LENGTH = 2, E_UNKNOWN_TYPE = 3, E_BAD_VALUE = 4, E_VERSION = 5,
              E_WATCHDOG = 6, E_OVERFLOW = 7;

uint16_t crc16(const uint8_t* data, size_t n, uint16_t crc = 0xFFFF);
// COBS; cobs_encode writes at most n + n / 254 + 1 bytes. cobs_decode returns the decoded
// length, or -1 for input no encoder produces.
size_t cobs_encode(const uint8_t* in, size_t n, uint8_t* out);
int cobs_decode(const uint8_t* in, size_t n, uint8_t* out, size_t out_cap);

// payload layouts (little-endian, floats binary32)
struct Hello { uint8_t version; };
struct SetSpeed { float right, left; };
struct Gains { float kp, ki, kd, u_max, speed_limit; };  // SET_GAINS and GAINS
struct SetWatchdog { uint16_t timeout_ms; };
struct Ping { uint32_t token; };
struct HelloReply {
  uint8_t version, accepted;
  uint16_t pid_hz, feedback_hz, watchdog_ms;
  uint32_t ticks_per_rev;
  uint8_t firmware[8];
};
struct Feedback {
  uint32_t t_us;
  uint8_t ack_seq, flags;
  float speed_right, speed_left;
  int32_t ticks_right, ticks_left;
  float setpoint_right, setpoint_left, volts_right, volts_left;
  uint16_t rx_crc_errors, rx_dropped;
};
struct Ack { uint8_t acked_type, acked_seq, status; };
struct Pong { uint32_t token, t_us; };
struct Error { uint8_t code, about_type, about_seq; uint16_t detail; };

const size_t LEN_HELLO = 1, LEN_SET_SPEED = 8, LEN_GAINS = 20, LEN_SET_WATCHDOG = 2, LEN_PING = 4,
             LEN_HELLO_REPLY = 20, LEN_FEEDBACK = 42, LEN_ACK = 3, LEN_PONG = 8, LEN_ERROR = 5;

// Payload length of a type, or -1 if the type is unknown.
int payload_length(uint8_t type);

// pack: payload bytes into p (returns the length); unpack: from p (length already checked)
size_t pack(const Hello& m, uint8_t* p);
size_t pack(const SetSpeed& m, uint8_t* p);
size_t pack(const Gains& m, uint8_t* p);
size_t pack(const SetWatchdog& m, uint8_t* p);
size_t pack(const Ping& m, uint8_t* p);
size_t pack(const HelloReply& m, uint8_t* p);
size_t pack(const Feedback& m, uint8_t* p);
size_t pack(const Ack& m, uint8_t* p);
size_t pack(const Pong& m, uint8_t* p);
size_t pack(const Error& m, uint8_t* p);
void unpack(const uint8_t* p, Hello& m);
void unpack(const uint8_t* p, SetSpeed& m);
void unpack(const uint8_t* p, Gains& m);
void unpack(const uint8_t* p, SetWatchdog& m);
void unpack(const uint8_t* p, Ping& m);
void unpack(const uint8_t* p, HelloReply& m);
void unpack(const uint8_t* p, Feedback& m);
void unpack(const uint8_t* p, Ack& m);
void unpack(const uint8_t* p, Pong& m);
void unpack(const uint8_t* p, Error& m);

// A whole frame: COBS(type, seq, payload, crc16 LE) + 0x00 into out (>= MAX_WIRE bytes).
size_t encode_frame(uint8_t type, uint8_t seq, const uint8_t* payload, size_t n, uint8_t* out);

// A frame that passed COBS and CRC.
struct RawFrame {
  uint8_t type, seq;
  uint8_t len;
  uint8_t payload[MAX_DECODED];
};

// Streaming receiver: push bytes; returns 1 when `out` holds a CRC-valid frame, -1 when a
// chunk was rejected (counted in bad_frames), 0 otherwise. Resynchronises at every 0x00.
class FrameReader {
 public:
  int push(uint8_t b, RawFrame& out);
  uint32_t bad_frames = 0;  // COBS, CRC, too short, overflow
  uint32_t frames = 0;

 private:
  uint8_t buf_[MAX_ENCODED];
  size_t len_ = 0;
  bool discarding_ = false;
};

}  // namespace wmr
