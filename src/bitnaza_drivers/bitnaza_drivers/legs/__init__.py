"""Leg CAN driver (runs on the robot): CiA 402, force sensors, CAN master, safety, node."""
