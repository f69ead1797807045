# Funnel force controller of every leg (/leg_1/funnel_controller .. /leg_6/funnel_controller).
# The leg number comes from the command line: -r __ns:=/leg_3 -p leg:=3.
# Every parameter, its default (from FunnelParameters and leg_inputs.InputLimits), range and
# unit is in the table of docs/funnel_controller.md; set here only what differs or what you
# choose. Bringup overrides the funnel set with its own funnel.a/b/xi.
/**:
  ros__parameters:
    # The funnel set [a, b, xi]: the paper's best (Test 1), psi(0) = a + xi = 1000 N.
    funnel.a: 750.0                        # [N]
    funnel.b: 7.20                         # [1/s]
    funnel.xi: 250.0                       # [N]
    # Stale force or desired force -> zero command after this long (hard maximum 0.5 s).
    watchdog_timeout_s: 0.1                # [s]
