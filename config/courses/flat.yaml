# Flat ground: the static-equilibrium and drive-off course.
course:
  name: flat
  description: flat ground, 6 m
  start_x_m: 0.0
  end_x_m: 6.0
  features: []
