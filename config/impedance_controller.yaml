# impedance_controller: the paper's impedance baseline, one node per leg
# (ros2 run bitnaza_posture impedance_controller --ros-args -r __ns:=/leg_3 -p leg:=3
#  --params-file config/impedance_controller.yaml); docs/impedance_controller.md.
/**:
  ros__parameters:
    impedance.m: 114.0            # [N s^2/mm]: the filter maps N to the output unit
    impedance.c: 62.5             # [N s/mm]
    impedance.k: 109.0            # [N/mm]
    output_unit_m: 0.001          # filter output in millimetres
    position_gain_per_s: 10.0
    max_velocity_m_per_s: 0.28    # k_p * U_hat / K of the funnel set (at most 0.3 m/s)
    watchdog_timeout_s: 0.1       # [s] hard maximum 0.5 s
    stamp_tolerance_s: 0.05       # [s] largest stamp lead over the node clock
    desired_stamp_max_age_s: 0.25 # [s] largest age of an F* stamp (hard max 0.5 s)
    force_desired_min_n: 100.0    # [N] accepted F* range: the planner's
    force_desired_max_n: 3000.0   #     force_min_n / force_max_n
    force_reference: static       # the paper's baseline (m*g/6, no posture feedback), as on the
                                  # fast path; planner (/legs/force_desired) is a named variant
