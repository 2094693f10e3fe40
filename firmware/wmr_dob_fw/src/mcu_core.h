// The microcontroller's logic, free of hardware: protocol handling, the wheel PI at a fixed
// rate, the command watchdog and the e-stop. The sketch (wmr_dob_fw.ino) supplies a Hal with
// the board's serial port, encoders and H-bridges; the host unit tests supply a fake one.
// Mirror: services/motor_bridge/emulator.py (McuEmulator) behaves the same, frame for frame.
#pragma once
#include <stdint.h>

#include "wheel_pi.h"
#include "wmr_protocol.h"

namespace wmr {

class Hal {
 public:
  virtual ~Hal() {}
  virtual void write(const uint8_t* data, size_t n) = 0;     // bytes to the host
  virtual void set_volts(float right, float left) = 0;       // motor voltages (duty x supply)
  virtual void read_ticks(int32_t& right, int32_t& left) = 0;  // encoder counts
};

struct McuConfig {
  uint16_t pid_hz = 1000;
  uint16_t feedback_hz = 100;
  uint16_t watchdog_ms = 250;
  uint32_t ticks_per_rev = 76600;  // 500 CPR x 4 (quadrature) x 38.3 gear
  float kp = 0.8f;                  // V / (rad/s)
  float ki = 17.5f;                 // V / rad
  float u_max = 12.0f;              // output clamp, V
  float u_supply = 12.0f;           // the H-bridge supply, V: u_max cannot exceed it
  float speed_limit = 10.0f;        // rad/s
  uint8_t version = PROTOCOL_VERSION;
  char firmware[8] = {'w', 'm', 'r', '-', 'd', 'o', 'b', 0};
};

class McuCore {
 public:
  McuCore(Hal& hal, const McuConfig& cfg);
  // Bytes from the host, at MCU time now_us (frames are handled as soon as complete).
  void receive(const uint8_t* data, size_t n, uint32_t now_us);
  // One PID period at MCU time now_us: call at cfg.pid_hz. The wheel speeds are measured over
  // the time since the previous call, so a late or early period does not distort them.
  void control(uint32_t now_us);

  // state, for the tests and the sketch's diagnostics
  float setpoint_right() const { return sp_r_; }
  float setpoint_left() const { return sp_l_; }
  float volts_right() const { return u_r_; }
  float volts_left() const { return u_l_; }
  float speed_right() const { return w_r_; }  // measured, rad/s
  float speed_left() const { return w_l_; }
  bool watchdog_tripped() const { return wd_; }
  bool estopped() const { return estop_; }
  uint16_t watchdog_ms() const { return wd_ms_; }
  const Gains& gains() const { return gains_; }
  uint32_t rx_crc_errors() const { return reader_.bad_frames; }
  uint32_t rx_dropped() const { return rx_dropped_; }

 private:
  void handle(const RawFrame& f, uint32_t now_us);
  void send(uint8_t type, const uint8_t* payload, size_t n);
  void send_ack(const RawFrame& f, uint8_t status);
  void send_error(uint8_t code, uint8_t type, uint8_t seq, uint16_t detail);
  void send_feedback(uint32_t now_us);
  void zero_outputs();

  Hal& hal_;
  McuConfig cfg_;
  Gains gains_;
  FrameReader reader_;
  uint16_t wd_ms_;
  float sp_r_ = 0, sp_l_ = 0, u_r_ = 0, u_l_ = 0, i_r_ = 0, i_l_ = 0, w_r_ = 0, w_l_ = 0;
  int32_t ticks_r_ = 0, ticks_l_ = 0;
  bool have_ticks_ = false;
  uint32_t last_ctrl_us_ = 0;  // MCU time of the last control period
  bool wd_ = true;  // no command yet: motors at zero
  bool estop_ = false;
  uint32_t last_cmd_us_ = 0;
  uint8_t tx_seq_ = 0, ack_seq_ = 0, last_rx_seq_ = 0;
  bool have_rx_seq_ = false;
  uint32_t rx_dropped_ = 0;
  uint16_t fb_count_ = 0;
  uint32_t now_us_ = 0;
};

}  // namespace wmr
