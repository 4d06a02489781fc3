"""Registrations become pose factors, fused with odometry in a GTSAM factor graph."""
