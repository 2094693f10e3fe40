#include "wheel_pi.h"

namespace wmr {

PiOut pi_update(float err, float integ, float kp, float ki, float umax, float dt) {
  float new_integ = integ + ki * err * dt;
  if (new_integ > umax) new_integ = umax;
  else if (new_integ < -umax) new_integ = -umax;
  float u = kp * err + new_integ;
  if (u > umax) {
    u = umax;
    if (err > 0.0f) new_integ = integ;  // the integrator may only move back out of saturation
  } else if (u < -umax) {
    u = -umax;
    if (err < 0.0f) new_integ = integ;
  }
  return PiOut{u, new_integ};
}

}  // namespace wmr
