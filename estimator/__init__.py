"""The self-calibrating body model (McGrath & Stirling 2022) on GTSAM: factors, calibration, angles."""
