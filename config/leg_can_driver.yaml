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
    force_min_n: -10000.0        # [N] the load cells' rated range (may only be narrowed)
    force_max_n: 10000.0
    force_stuck_noise_n: 0.005   # [N] a force that moves no more than this ...
    force_stuck_time_s: 0.5      # [s] ... for this long is a stuck sensor
    command_stamp_tolerance_s: 0.1   # [s] commands stamped further ahead or back are rejected
    heartbeat_timeout_s: 0.5
    master_heartbeat_period_s: 0.1   # [s] sent from the cycle itself (drift-free)
    master_node_id: 127
    heartbeat_consumer_time_s: 0.0   # 0 = 3 x master_heartbeat_period_s, written to 0x1016:1
    abort_connection_option: 3   # 0x6007: 3 quick stop (1 fault, 2 disable voltage)
    drive_heartbeat_period_s: 0.1    # 0x1017 of every drive
    # Vendor guards, written after the standard ones, read back and compared, e.g. an RPDO
    # timeout: drive_sdo_writes: ['0x2010,0,2,20']   ('index,subindex,size,value')
    sdo_timeout_s: 0.1
    sdo_retries: 3
    cycle_thread_priority: 0     # > 0: SCHED_FIFO priority of the cycle thread (robot: 80)
    enable_timeout_s: 2.0
    rated_torque_nm: 1.0
    diagnostics_period_s: 1.0
