# posture_planner: body dynamics -> six desired leg forces (docs/posture_planner.md).
posture_planner:
  ros__parameters:
    law: virtual_model            # virtual_model (erratum 10) | paper (eq. (6), drifts)
    # omega_n = 20 rad/s, zeta = 0.8: K_P = omega_n^2 [1/s^2], K_D = 2 zeta omega_n [1/s]
    gains.kp_roll: 400.0
    gains.kd_roll: 32.0
    gains.kp_pitch: 400.0
    gains.kd_pitch: 32.0
    gains.kd_heave: 2.0           # [1/s] on the leaky-integrated vertical velocity
    heave.leak_time_s: 1.0
    reference.roll_rad: 0.0
    reference.pitch_rad: 0.0
    mass_kg: 436.0
    force_min_n: 100.0            # > 0: a wheel cannot pull
    force_max_n: 3000.0
    force_rate_limit_n_per_s: 2000.0   # the funnel controllers' sup|dF*/dt|
    filter_time_constant_s: 0.0
    imu_timeout_s: 0.25           # 5 IMU periods at 20 Hz (hard maximum 0.5 s)
    # IMU lost (stale) or implausible: hold_static (static share m*g/6 with an ERROR) or
    # stop_legs (no /legs/force_desired: every controller holds zero velocity).
    imu_fault_policy: hold_static
    # IMU plausibility (bitnaza_posture/imu_check.py); the MTi-300 ranges are hard limits.
    imu_check.spike_acceleration_m_per_s2: 30.0   # jump between two samples = spike
    imu_check.spike_rate_rad_per_s: 3.0
    imu_check.spike_angle_rad: 0.15
    imu_check.quasi_static_accel_m_per_s2: 0.5    # quasi-static: ||a| - g| below this
    imu_check.quasi_static_rate_rad_per_s: 0.1    # ... and every |rate| below this
    imu_check.gravity_angle_max_rad: 0.0873       # 5 deg orientation vs accelerometer
    imu_check.gravity_samples: 10                 # consecutive samples to set / clear
    rate_hz: 100.0                # fallback rate without a /legs/force stream
    force_stream_timeout_s: 0.1
    diagnostics_period_s: 1.0
    # Rod centring (not in the paper): the heave row steers the mean rod extension back to
    # the working extension at omega_c = 2 rad/s, zeta = 0.7, using /legs/cylinder_state.
    rod_centering.gain_per_s2: 4.0
    rod_centering.damping_per_s: 2.8
    rod_centering.working_extension_m: 0.080
    rod_centering.timeout_s: 0.25
