"""AprilTag detection, pose from corners with covariance, and tag survey."""
