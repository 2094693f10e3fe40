# The simulated stack with the real firmware: the simulator runs the Uno build of
# firmware/wmr_dob_fw in simavr (the image's simavr variant, Dockerfile target "simavr") instead
# of the Python emulator, and serves its UART on TCP for the motor-bridge container.
#
#   cd docker
#   docker compose -f compose.yaml -f compose.simavr.yaml up -d --build
#   (or COMPOSE_FILE=compose.yaml:compose.simavr.yaml in .env)
#
# Everything else is compose.yaml's sim profile. The simulated MCU takes about a fifth of a core
# at real time (firmware/README.md); on a starved machine its UART falls behind real time.
services:
  simulator:
    image: ${WMR_SIMAVR_IMAGE:-wmr-dob:simavr}
    build:
      context: ..
      dockerfile: Dockerfile
      target: simavr
    command: [wmr, simulator, --robot, "${WMR_ROBOT:-sim}", --connect, tcp/router:7447,
              --serial, --mcu, simavr, --mcu-listen, "0.0.0.0:5555", --pose-hz, "0",
              --config, /config/simulator.toml]
    # Two busy processes in one container (the simulator and the simavr harness, about 0.3 and
    # 0.4 of a core at real time) where every other container holds one: a CPU weight of one
    # container starved the harness on a busy 2-core machine (it ran at 0.4x real time and the
    # firmware read the encoders wrong: -29 rad/s). Three shares put it level with the processes
    # it holds.
    cpu_shares: 3072

  motor-bridge:
    environment:
      # The firmware boots with its own PI gains, made for the real motors: the bridge sends the
      # simulated motors' design after each connect (services.common.stack.SIM_GAINS, as
      # `wmr up --mcu simavr` does; the Python emulator starts with them already).
      WMR_BRIDGE_KP: "0.7780466275123253"
      WMR_BRIDGE_KI: "44.045"
