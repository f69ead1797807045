# Bringup: the whole graph in one process (a launch-free stand-in for a launch file).
# `ros2 run bitnaza_posture bringup --ros-args --params-file config/bringup.yaml`
# Each started node reads its own file from share/<pkg>/config; this file picks the graph.
bringup:
  ros__parameters:
    hardware: mock              # mock | mock_wire | robot
    controller: funnel          # funnel | impedance
    course: parallel            # mock courses: flat, parallel, separated, rough
    funnel.a: 750.0             # the paper's best funnel set [750, 7.20, 250]
    funnel.b: 7.20
    funnel.xi: 250.0
    duration_s: 0.0             # 0: course duration (mock) or until Ctrl-C (robot)
    start_delay_s: 3.0
    speed_m_per_s: 0.3
    seed: 1
    enable_legs: true           # mock: bringup enables the legs once every sensor reports
    # hardware robot: the legs move only after an operator calls /legs/enable; set this to
    # true only on purpose to let enable_legs enable the real legs (once per start).
    auto_enable_on_robot: false
    sim_time: false             # mock only: the mock publishes /clock, nodes use_sim_time
    progress_period_s: 1.0
    executor: auto              # auto = events (EventsExecutor, spun with spin_once) | single
    report_json: ''
