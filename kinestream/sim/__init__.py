"""Simulator: synthetic subjects, motions and IMU streams with ground truth."""
