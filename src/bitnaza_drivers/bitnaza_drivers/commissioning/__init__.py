"""Commissioning tools: the first day with the robot (hardware check)."""
