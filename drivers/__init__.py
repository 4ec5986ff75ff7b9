"""Serial IMU drivers: bytes -> timestamped samples (Xbus, khub), live ports, time alignment, importers."""
