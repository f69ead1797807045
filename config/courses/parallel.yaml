# Tests 4-6 of the paper: the 50 mm slope under the left legs (1, 5, 6) and the 110 mm slope
# under the right legs (2, 3, 4), side by side at the same x. Trapezoids: 0.3 m ramps,
# 0.5 m plateau. The COG starts at x = 0; the front legs (x = +0.69 m) reach the slopes
# after (1.5 - 0.69) / 0.3 = 2.7 s at 0.3 m/s.
course:
  name: parallel
  description: 50 mm slope (left legs) beside 110 mm slope (right legs), same x
  start_x_m: 0.0
  end_x_m: 4.5
  features:
    - {type: slope, height_m: 0.050, start_x_m: 1.5, ramp_length_m: 0.3,
       plateau_length_m: 0.5, y_min_m: 0.1, y_max_m: 1.5}
    - {type: slope, height_m: 0.110, start_x_m: 1.5, ramp_length_m: 0.3,
       plateau_length_m: 0.5, y_min_m: -1.5, y_max_m: -0.1}
  # The rods work at 80 mm: the preset trajectory raises the body by 40 mm first so that
  # the right rods can retract 110 mm (e = 0.080 + 0.040 - 0.110 = 0.010 m on the plateau).
  # The preset foot trajectory of the impedance baseline is planned on a terrain map (the
  # paper: from robot vision). The map here places the slopes 5 cm late and over-estimates
  # their height by 10 %, an error a stereo map at 1-2 m range easily makes; set
  # map_x_error_m: 0.0 and map_height_scale: 1.0 for a perfect map (see docs/experiments.md).
  foot_trajectory: {body_raise_m: 0.040, raise_start_x_m: 0.2, raise_length_m: 0.5,
                    map_x_error_m: 0.05, map_height_scale: 1.10}
