"""What the simulated stack is made of: the services ``wmr up`` starts, in start order.

``wmr up`` (cli/up.py) starts them and ``wmr status`` expects them; docker/compose.yaml mirrors
them (tests/test_docker.py keeps the two in step).
"""

from __future__ import annotations

from wmr.params import InnerLoopParams, MotorParams, RobotParams, design_inner_loop

#: The simulated stack, in start order. Poses take the camera path: the simulator publishes no
#: poses of its own, camera-sim renders frames from sim/truth and vision tracks them. With both the
#: simulator and motor-bridge in it, wheel commands take the hardware path: controller ->
#: motor-bridge -> serial (a pty) -> the simulator's emulated microcontroller -> motors. Without
#: motor-bridge (``--services simulator,controller``) the simulator takes wheels/cmd directly.
SIM_STACK: tuple[str, ...] = ("simulator", "camera-sim", "vision", "motor-bridge", "controller")
#: What `wmr up` starts by default: the stack and the web dashboard.
DEFAULT_SERVICES: tuple[str, ...] = (*SIM_STACK, "dashboard")
#: The inner-loop gains of the simulator's emulated MCU (wmr.params' design for the default robot),
#: which the bridge sends to the real firmware with ``--mcu simavr``.
SIM_GAINS: tuple[float, float] = design_inner_loop(RobotParams(), MotorParams(), InnerLoopParams())
