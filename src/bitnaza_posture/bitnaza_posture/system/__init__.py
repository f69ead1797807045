"""Whole-system runs: bringup, the closed loop, the experiments and the single-leg run."""
