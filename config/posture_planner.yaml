# posture_planner: body dynamics -> six desired leg forces (docs/posture_planner.md).
# Every parameter, its default (from PlannerConfig and ImuCheckConfig), range and unit is in
# the table of docs/posture_planner.md; set here only what differs or what you choose.
posture_planner:
  ros__parameters:
    # virtual_model (erratum 10, the default) | paper (eq. (6): no position term, drifts)
    law: virtual_model
    # The body mass sets the static share m*g/6 and the box inertia: change it with the load.
    mass_kg: 436.0
    # IMU lost (stale) or implausible: hold_static (static share m*g/6 with an ERROR) or
    # stop_legs (no /legs/force_desired: every controller holds zero velocity). A choice
    # for the operator: which is safer depends on the ground.
    imu_fault_policy: hold_static
