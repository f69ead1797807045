# Tests 7-9 of the paper: the slopes one behind the other, the 50 mm slope under the left
# legs (1, 5, 6) first, the 110 mm slope under the right legs (2, 3, 4) 2 m further, so
# that roll and pitch are both excited. Trapezoids: 0.3 m ramps, 0.5 m plateau.
course:
  name: separated
  description: 50 mm slope (left legs) at x = 1.5 m, 110 mm slope (right legs) at x = 3.5 m
  start_x_m: 0.0
  end_x_m: 6.5
  features:
    - {type: slope, height_m: 0.050, start_x_m: 1.5, ramp_length_m: 0.3,
       plateau_length_m: 0.5, y_min_m: 0.1, y_max_m: 1.5}
    - {type: slope, height_m: 0.110, start_x_m: 3.5, ramp_length_m: 0.3,
       plateau_length_m: 0.5, y_min_m: -1.5, y_max_m: -0.1}
  # The preset foot trajectory of the impedance baseline is planned on a terrain map (the
  # paper: from robot vision). The map here places the slopes 5 cm late and over-estimates
  # their height by 10 %, an error a stereo map at 1-2 m range easily makes; set
  # map_x_error_m: 0.0 and map_height_scale: 1.0 for a perfect map (see docs/experiments.md).
  foot_trajectory: {body_raise_m: 0.040, raise_start_x_m: 0.2, raise_length_m: 0.5,
                    map_x_error_m: 0.05, map_height_scale: 1.10}
