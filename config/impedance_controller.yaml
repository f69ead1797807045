# impedance_controller: the paper's impedance baseline, one node per leg
# (ros2 run bitnaza_posture impedance_controller --ros-args -r __ns:=/leg_3 -p leg:=3
#  --params-file config/impedance_controller.yaml); docs/impedance_controller.md has every
# parameter with its default (from ImpedanceConfig and leg_inputs.InputLimits).
/**:
  ros__parameters:
    # The paper's impedance [m, c, k] (the filter maps N to millimetres).
    impedance.m: 114.0            # [N s^2/mm]
    impedance.c: 62.5             # [N s/mm]
    impedance.k: 109.0            # [N/mm]
    # static (m*g/6): the paper's baseline, no posture feedback, the same as the fast path;
    # planner (/legs/force_desired, the node's default) is a named variant.
    force_reference: static
