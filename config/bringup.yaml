# Bringup: the whole graph in one process (a launch-free stand-in for a launch file).
# `ros2 run bitnaza_posture bringup --ros-args --params-file config/bringup.yaml`
# Each started node reads its own file from share/<pkg>/config; this file picks the graph.
# Every parameter with its default is in docs/bringup.md (and `bringup --help`).
bringup:
  ros__parameters:
    hardware: mock              # mock | mock_wire | robot
    controller: funnel          # funnel | impedance
    course: parallel            # mock courses: flat, parallel, separated, rough
    funnel.a: 750.0             # the paper's best funnel set [750, 7.20, 250]
    funnel.b: 7.20
    funnel.xi: 250.0
    # hardware robot: the legs move only after an operator calls /legs/enable; set this to
    # true only on purpose to let enable_legs enable the real legs (once per start).
    auto_enable_on_robot: false
