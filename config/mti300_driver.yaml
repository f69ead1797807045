# Xsens MTi-300 driver (bitnaza_drivers mti300_driver). Only what a user is expected to edit
# for a given robot or adapter is here; every other parameter keeps its default (the table
# in docs/mti300_driver.md). A test loads this file into the node and fails on an
# undeclared key. Override the port on the command line:
#   ros2 run bitnaza_drivers mti300_driver --ros-args \
#     --params-file config/mti300_driver.yaml -p port:=/dev/serial/by-id/...
# The driver is a lifecycle node that configures and activates itself (autostart: true);
# under an orchestrator add -p autostart:=false and drive it with
#   ros2 lifecycle set /mti300_driver configure   (then activate, deactivate, cleanup).
mti300_driver:
  ros__parameters:
    # Which adapter: prefer /dev/serial/by-id/... on the robot (survives re-enumeration).
    port: /dev/ttyUSB0
    # Must match the baud rate stored in the device (set with MT Manager); read-only.
    baudrate: 115200
    # Output rate, a divisor of 400 Hz; 115200 baud carries up to 100 Hz.
    rate_hz: 20
    # The frame of imu/data and imu/rpy (the robot's URDF link of the sensor).
    frame_id: imu_link
