"""Multi-view geometry: two-view relative pose, absolute pose (PnP), GTSAM bundle adjustment."""
