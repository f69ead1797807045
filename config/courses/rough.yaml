# Seeded random rough ground: Gaussian-filtered noise, 15 mm rms, 0.25 m correlation
# length, faded in over 0.5 m from x = 1 m so that the robot starts on flat ground.
# The mock_hardware `seed` parameter (or load_course(seed=...)) overrides this seed.
course:
  name: rough
  description: random rough ground, 15 mm rms, 0.25 m correlation length
  start_x_m: 0.0
  end_x_m: 9.0
  features:
    - {type: rough, seed: 1, rms_height_m: 0.015, correlation_length_m: 0.25,
       x_min_m: 1.0, x_max_m: 10.0, y_min_m: -1.5, y_max_m: 1.5, resolution_m: 0.05,
       fade_length_m: 0.5}
  foot_trajectory: {body_raise_m: 0.030, raise_start_x_m: 0.2, raise_length_m: 0.5}
