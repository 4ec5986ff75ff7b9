"""Per-IMU orientation front end: a filterpy error-state EKF (attitude + gyro bias), no magnetometer."""
