"""Posture planner, per-leg funnel force controllers and impedance baseline for BITNAZA."""
