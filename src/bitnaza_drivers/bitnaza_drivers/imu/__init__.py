"""MTi-300 IMU driver (runs on the robot): the Xbus protocol, plausibility checks and the node."""
