# The mock robot (bitnaza_drivers mock_hardware; bringup's topic and wire faces both read it):
# `ros2 run bitnaza_drivers mock_hardware --ros-args --params-file <this file>`.
# Only what a run is expected to choose or differs from the defaults; every parameter, its
# default and range: docs/mock_robot.md (the table of mock_hardware_node.TABLE).
mock_hardware:
  ros__parameters:
    course: parallel            # flat, parallel, separated, rough, or a YAML path
    speed_m_per_s: 0.3          # the paper's crossing speed
    start_delay_s: 5.0          # stand still (controllers settle), then drive
    drive_after_enable: true    # wait for /legs/enable, then stand start_delay_s and drive
    seed: 0                     # sensor noise and rough ground: the same seed, the same run
    sim_time: false             # true: publish /clock, fixed step per tick (nodes: use_sim_time)
    auto_enable: false          # call /legs/enable (std_srvs/SetBool) to move
    # Injected faults, live: `ros2 param set /mock_hardware fault.force_silent_leg 3` (0 = none).
    fault:
      force_silent_leg: 0
      force_stuck_leg: 0
      imu_silent: false
      drive_fault_leg: 0
      heartbeat_lost_leg: 0
