"""MTi-300 IMU and leg CAN bus drivers, device emulators and the mock robot for BITNAZA."""
