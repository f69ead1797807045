# leg_can_driver on the robot: two SocketCAN channels, three legs each (see
# docs/leg_can_driver.md). `ros2 run bitnaza_drivers leg_can_driver --ros-args
# --params-file config/leg_can_driver.yaml`
leg_can_driver:
  ros__parameters:
    interface: socketcan
    channel: can0
    bitrate: 1000000
    buses:
      channels: ['can0', 'can1']
      legs: ['1,2,3', '4,5,6']
    dbc_file: ''                 # '' = share/bitnaza_drivers/config/legs.dbc
    cycle_rate_hz: 250.0
    counts_per_metre: 1000000.0
    mode: csv
    command_timeout_s: 0.1
    force_timeout_s: 0.05
    stroke_min_m: 0.002
    stroke_max_m: 0.158
    max_velocity_m_per_s: 0.3   # [m/s] the cylinders' speed; the funnel law commands up to kp*U/K = 0.28
    quick_stop_delay_s: 0.02
    heartbeat_timeout_s: 0.5
    master_heartbeat_period_s: 0.1
    master_node_id: 127
    enable_timeout_s: 2.0
    rated_torque_nm: 1.0
    diagnostics_period_s: 1.0
