# The hardware profile without the hardware: a recorded video as the camera and, as the wheel
# MCU, a pty on this host served by the stand-alone MCU emulator. To try the profile's
# containers, groups, flags and health checks before the robot and camera are there (and what
# `make compose-test` checks the profile with).
#
#   .venv/bin/python -m services.simulator.standalone_mcu --pty-link /tmp/wmr-mcu &  # prints /dev/pts/N
#   sudo chmod g+r /dev/pts/N          # a pty is root:tty 620; the bridge runs as an unprivileged user
#   cd docker
#   WMR_VIDEO_DIR=/path/to/run WMR_CAMERA_SOURCE=/video/run.avi WMR_CAMERA_CALIBRATION=/video/camera.yaml \
#   WMR_SERIAL_DEVICE=/dev/pts/N WMR_SERIAL_GROUP=5 \
#   docker compose -f compose.yaml -f compose.no-hardware.yaml --profile hardware up -d
#
# vision replays the video once at its own frame rate, then waits (alive, no poses): make it
# longer than the session. Everything else is compose.yaml's hardware profile.
services:
  vision-camera:
    devices: !reset []
    group_add: !reset []
    volumes:
      - ${WMR_VIDEO_DIR:?set WMR_VIDEO_DIR to the host folder with the video and its camera.yaml}:/video:ro

  motor-bridge-serial:
    devices: !reset []
    volumes:
      # A pty cannot come in as a device: the runtime makes a new device node for it, outside the
      # host's devpts, and the kernel opens a pty's slave only through its devpts (EIO). The host's
      # own node, bind-mounted, opens; pty slaves (major 136) are in the runtime's default device
      # rules. A USB serial port (/dev/ttyACM0) is an ordinary device: compose.yaml's `devices`.
      - ${WMR_SERIAL_DEVICE:?set WMR_SERIAL_DEVICE to the pty of the MCU emulator}:/dev/ttyACM0
