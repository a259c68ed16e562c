"""Numerical core: pure numpy, never imports rclpy (docs/architecture.md)."""
