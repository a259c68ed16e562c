"""Bags (MCAP / rosbag2), their analysis and the thesis-style plots."""
