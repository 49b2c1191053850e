"""tagloc: offline Monte Carlo Localization with AprilTag fusion for recorded ROS logs."""

__version__ = "0.1.0"
