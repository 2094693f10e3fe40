// Wheel-speed PI with conditional-integration anti-windup, clamped to +-umax: the same law as
// wmr.model.pi_update (the simulator's inner loop). Pure C++.
#pragma once

namespace wmr {

struct PiOut {
  float u;      // voltage, V
  float integ;  // new integrator state, V
};

// One update: err = set-point - measured (rad/s), integ = integrator (V), dt = period (s).
PiOut pi_update(float err, float integ, float kp, float ki, float umax, float dt);

}  // namespace wmr
