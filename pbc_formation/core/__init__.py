"""Numerical core: pure numpy, never imports rclpy (see ../shared/STYLE.md)."""
