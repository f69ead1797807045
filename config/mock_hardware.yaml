# The mock robot (bitnaza_drivers mock_hardware): simulated BITNAZA behind the drivers'
# topics. `ros2 run bitnaza_drivers mock_hardware --ros-args --params-file <this file>`.
mock_hardware:
  ros__parameters:
    course: parallel            # flat, parallel, separated, rough, or a YAML path
    speed_m_per_s: 0.3
    start_delay_s: 5.0          # stand still (controllers settle), then drive
    drive_after_enable: true    # wait for /legs/enable, then stand start_delay_s and drive
    seed: 0
    force_rate_hz: 250.0
    imu_rate_hz: 20.0           # MTi-300 in the paper's tests
    foot_trajectory_rate_hz: 50.0
    real_time_factor: 1.0
    sim_time: false             # true: publish /clock, fixed step per tick (nodes: use_sim_time)
    auto_enable: false          # call /legs/enable (std_srvs/SetBool) to move
    force_noise_stddev_n: 5.0
    force_bias_stddev_n: 0.0
    cylinder_time_constant_s: 0.02
    max_substep_s: 0.004
    imu:
      angle_white_stddev_rad: 0.000349      # 0.02 deg
      angle_bias_stddev_rad: 0.001745       # 0.1 deg
      angle_markov_stddev_rad: 0.001745     # 0.1 deg
      angle_markov_time_constant_s: 5.0
      yaw_bias_stddev_rad: 0.008727         # 0.5 deg
      gyro_noise_density_rad_per_s_sqrt_hz: 0.0001745   # 0.01 deg/s/sqrt(Hz)
      gyro_bias_stddev_rad_per_s: 0.000349  # 0.02 deg/s
      accel_noise_density_m_per_s2_sqrt_hz: 0.000589    # 60 ug/sqrt(Hz)
      accel_bias_stddev_m_per_s2: 0.005
    # The CAN driver's stop rules (same names and defaults as leg_can_driver.yaml).
    command_timeout_s: 0.1
    force_timeout_s: 0.05
    stroke_min_m: 0.002
    stroke_max_m: 0.158
    max_velocity_m_per_s: 0.3   # [m/s] the cylinders' speed; the funnel law commands up to kp*U/K = 0.28
    quick_stop_delay_s: 0.02
    diagnostics_period_s: 1.0
    fault:
      force_silent_leg: 0
      force_stuck_leg: 0
      imu_silent: false
      drive_fault_leg: 0
      heartbeat_lost_leg: 0
