# Xsens MTi-300 driver (bitnaza_drivers mti300_driver). Every key is declared by the node
# (a test loads this file into it). Override the port on the command line:
#   ros2 run bitnaza_drivers mti300_driver --ros-args \
#     --params-file config/mti300_driver.yaml -p port:=/dev/ttyUSB0
mti300_driver:
  ros__parameters:
    port: /dev/ttyUSB0                 # read-only; prefer /dev/serial/by-id/... on the robot
    baudrate: 115200                   # read-only; must match the device
    rate_hz: 20                        # a divisor of 400
    precision: float32                 # float32, fp1220, fp1632, float64
    frame_id: imu_link
    configure_device: true             # read-only
    use_sample_time_fine: true
    orientation_stddev_rad: 0.0035     # about 0.2 deg (MTi-300 roll/pitch)
    angular_velocity_stddev_rad_per_s: 0.002
    linear_acceleration_stddev_m_per_s2: 0.01
    read_timeout_s: 0.5
    configure_timeout_s: 2.0
    reconnect_backoff_min_s: 0.2
    reconnect_backoff_max_s: 5.0
    poll_period_s: 0.01                # read-only
    diagnostics_period_s: 1.0          # read-only
    plausibility:                      # read-only safety limits (docs/mti300_driver.md)
      spike_acceleration_m_per_s2: 15.0  # jump from the median of the last samples
      spike_rate_rad_per_s: 1.5
      spike_orientation_rad: 0.05        # plus 1.5 |w| dt
      quaternion_norm_tolerance: 0.01
      history: 3                         # samples in the median
