"""fitting: estimation on top of diffcam's models (calibration, depth curves, IK, hand-eye)."""
