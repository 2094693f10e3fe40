# The wmr-dob stack, one container per process, all from the repository's Dockerfile.
#
#   cd docker
#   docker compose up -d --build          # simulated stack (profile "sim", the default in .env)
#   docker compose --profile hardware up -d   # real camera and wheel MCU (or COMPOSE_PROFILES=hardware in .env)
#   docker compose up -d recorder         # record every key to the "recordings" volume
#
# Every service joins the zenoh router by its service name (tcp/router:7447) and declares the
# liveliness token wmr/<robot>/alive/<service>; its health check is `wmr health` on that token.
# Published ports bind 127.0.0.1 unless a variable says otherwise (see .env and README.md).
# The services and their flags mirror `wmr up` (cli/up.py); tests/test_docker.py
# checks they agree. One difference: the simulator and the motor bridge live in different
# containers, so the emulated MCU's serial port is served on TCP (simulator --mcu-listen) and
# the bridge opens it as socket://simulator:5555 instead of a pty.
name: wmr-dob

x-service: &service
  image: ${WMR_IMAGE:-wmr-dob:latest}
  build:
    context: ..
    dockerfile: Dockerfile
  init: true
  restart: unless-stopped
  stop_grace_period: 10s
  cap_drop: [ALL]
  security_opt: ["no-new-privileges:true"]
  environment:
    WMR_ROBOT: ${WMR_ROBOT:-sim}
    WMR_CONNECT: tcp/router:7447
    WMR_LOG: ${WMR_LOG:-INFO}
    # every zenoh client in the container (services, health checks, `exec ... wmr status`)
    WMR_ZENOH_CONFIG: ${WMR_ZENOH_CONFIG:-/zenoh/client.json5}
  volumes:
    - ./config:/config:ro
    - ./zenoh:/zenoh:ro
  logging:
    driver: json-file
    options: {max-size: 10m, max-file: "3"}
  depends_on:
    router: {condition: service_healthy}

x-health: &health
  interval: 10s
  timeout: 5s
  retries: 3
  start_period: 30s

services:
  router:
    <<: *service
    command: [wmr, router, --config, "${WMR_ROUTER_CONFIG:-/zenoh/router.json5}"]
    depends_on: {}
    ports:
      - "${WMR_ZENOH_BIND:-127.0.0.1}:${WMR_ZENOH_PORT:-7447}:7447"
      - "${WMR_ZENOH_TLS_BIND:-127.0.0.1}:${WMR_ZENOH_TLS_PORT:-7448}:7448"
    healthcheck:
      <<: *health
      interval: 5s
      test: [CMD, wmr, health, --router, --connect, tcp/127.0.0.1:7447]

  # --- the simulated robot (profile sim) --------------------------------------------------

  simulator:
    <<: *service
    profiles: [sim]
    command: [wmr, simulator, --robot, "${WMR_ROBOT:-sim}", --connect, tcp/router:7447,
              --serial, --mcu-listen, "0.0.0.0:5555", --pose-hz, "0", --config, /config/simulator.toml]
    expose: ["5555"]  # the emulated MCU's serial port, for motor-bridge only: never publish it
    healthcheck:
      <<: *health
      test: [CMD, wmr, health, --connect, tcp/router:7447, --robot, "${WMR_ROBOT:-sim}", simulator]

  camera-sim:
    <<: *service
    profiles: [sim]
    command: [wmr, camera-sim, --robot, "${WMR_ROBOT:-sim}", --connect, tcp/router:7447]
    healthcheck:
      <<: *health
      test: [CMD, wmr, health, --connect, tcp/router:7447, --robot, "${WMR_ROBOT:-sim}", camera-sim]

  vision:
    <<: *service
    profiles: [sim]
    command: [wmr, vision, --robot, "${WMR_ROBOT:-sim}", --connect, tcp/router:7447,
              --source, "zenoh:wmr/${WMR_ROBOT:-sim}/camera/frame"]
    healthcheck:
      <<: *health
      test: [CMD, wmr, health, --connect, tcp/router:7447, --robot, "${WMR_ROBOT:-sim}", vision]

  motor-bridge:
    <<: *service
    profiles: [sim]
    command: [wmr, motor-bridge, --robot, "${WMR_ROBOT:-sim}", --connect, tcp/router:7447,
              --port, "socket://simulator:5555", --config, /config/motor-bridge.toml]
    depends_on:
      router: {condition: service_healthy}
      simulator: {condition: service_healthy}
    healthcheck:
      <<: *health
      test: [CMD, wmr, health, --connect, tcp/router:7447, --robot, "${WMR_ROBOT:-sim}", motor-bridge]

  # --- the real robot (profile hardware): camera and wheel MCU instead of the simulator --

  vision-camera:
    <<: *service
    profiles: [hardware]
    command: [wmr, vision, --robot, "${WMR_ROBOT:-sim}", --connect, tcp/router:7447,
              --source, "${WMR_CAMERA_SOURCE:-/dev/video0}", --calibration, "${WMR_CAMERA_CALIBRATION:-/config/camera.yaml}",
              --marker-id, "${WMR_MARKER_ID:-0}", --marker-size, "${WMR_MARKER_SIZE:-0.1}",
              --marker-height, "${WMR_MARKER_HEIGHT:-0.12}"]
    devices: ["${WMR_CAMERA_DEVICE:-/dev/video0}:/dev/video0"]
    group_add: ["${WMR_VIDEO_GROUP:-video}"]
    healthcheck:
      <<: *health
      test: [CMD, wmr, health, --connect, tcp/router:7447, --robot, "${WMR_ROBOT:-sim}", vision]

  motor-bridge-serial:
    <<: *service
    profiles: [hardware]
    command: [wmr, motor-bridge, --robot, "${WMR_ROBOT:-sim}", --connect, tcp/router:7447,
              --port, /dev/ttyACM0, --baud, "${WMR_SERIAL_BAUD:-115200}", --config, /config/motor-bridge.toml]
    devices: ["${WMR_SERIAL_DEVICE:-/dev/ttyACM0}:/dev/ttyACM0"]
    group_add: ["${WMR_SERIAL_GROUP:-dialout}"]
    healthcheck:
      <<: *health
      test: [CMD, wmr, health, --connect, tcp/router:7447, --robot, "${WMR_ROBOT:-sim}", motor-bridge]

  # --- both stacks --------------------------------------------------------------------------

  controller:
    <<: *service
    command: [wmr, controller, --robot, "${WMR_ROBOT:-sim}", --connect, tcp/router:7447,
              --config, /config/controller.toml, --state-file, /state/controller.json,
              --pose-source, vision]
    volumes:
      - ./config:/config:ro
      - ./zenoh:/zenoh:ro
      - state:/state
    healthcheck:
      <<: *health
      test: [CMD, wmr, health, --connect, tcp/router:7447, --robot, "${WMR_ROBOT:-sim}", controller]

  dashboard:
    <<: *service
    command: [wmr, dashboard, --robot, "${WMR_ROBOT:-sim}", --connect, tcp/router:7447,
              --host, 0.0.0.0, --port, "8080", --runs-dir, /recordings/dashboard]
    ports:
      - "${WMR_DASHBOARD_BIND:-127.0.0.1}:${WMR_DASHBOARD_PORT:-8080}:8080"
    volumes:
      - ./config:/config:ro
      - ./zenoh:/zenoh:ro
      - recordings:/recordings
    healthcheck:
      <<: *health
      test: [CMD, wmr, health, --connect, tcp/router:7447, --robot, "${WMR_ROBOT:-sim}", dashboard]

  # `docker compose up -d recorder`: every key of the robot (camera frames left out) to
  # /recordings/<prefix>-<UTC time>.mcap; `docker compose stop recorder` finishes the file.
  # A restart after a failure starts a new file, it never overwrites one.
  recorder:
    <<: *service
    profiles: [record]
    restart: on-failure
    command: [sh, -c, 'exec wmr record --robot "${WMR_ROBOT:-sim}" --connect tcp/router:7447
              --out "/recordings/${WMR_RECORDING_PREFIX:-run}-$$(date -u +%Y%m%dT%H%M%SZ).mcap"']
    volumes:
      - ./config:/config:ro
      - ./zenoh:/zenoh:ro
      - recordings:/recordings
    healthcheck:
      <<: *health
      test: [CMD, wmr, health, --connect, tcp/router:7447, --robot, "${WMR_ROBOT:-sim}", recorder]

volumes:
  recordings:  # MCAP recordings, live experiments and the dashboard's load tests
  state:       # the controller's persisted run (a recreated container resumes it)
