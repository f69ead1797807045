# Funnel force controller of every leg (/leg_1/funnel_controller .. /leg_6/funnel_controller).
# The leg number comes from the command line: -r __ns:=/leg_3 -p leg:=3.
# Defaults: the paper's best funnel (Test 1) and the errata's consistent set; see
# docs/funnel_controller.md. Every key here is declared by the node (a test checks it).
/**:
  ros__parameters:
    funnel.a: 750.0                        # [N]  psi(0) = a + xi = 1000 N as in the paper
    funnel.b: 7.20                         # [1/s]
    funnel.xi: 250.0                       # [N]
    event.rho5: 0.2                        # trigger ratio, < 1 - Omega/(kp*u_max) = 0.26
    event.varrho: 0.4                      # varrho*u_max = 0.8 < 1
    u_max: 2.0                             # U-hat; kp*u_max = 10 kN/s
    plant.kp: 5000.0                       # [N/s per unit u]
    plant.stiffness: 36000.0               # [N/m]; v = kp*u/K, at most 0.278 m/s
    force_rate_bound_n_per_s: 2000.0       # sup|dF*/dt| the planner guarantees
    disturbance_rate_bound_n_per_s: 0.0    # sup|force-rate disturbance| in the Omega bound
    require_feasible: true                 # reject sets failing the corrected Theorem 1
    watchdog_timeout_s: 0.1                # [s] stale force / desired force -> zero command
                                           #     (hard maximum 0.5 s)
    stamp_tolerance_s: 0.05                # [s] largest stamp lead over the node clock
    desired_stamp_max_age_s: 0.25          # [s] largest age of an F* stamp (hard max 0.5 s)
    max_velocity_m_per_s: 0.3              # [m/s] command clamp, at most the cylinders' top
                                           #     speed 0.3 m/s (kp*u_max/K = 0.278 m/s)
    force_desired_min_n: 100.0             # [N] accepted F* range: the planner's
    force_desired_max_n: 3000.0            #     force_min_n / force_max_n
