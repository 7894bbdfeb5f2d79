"""Multi-view geometry: two-view relative pose, epipolar primitives, rotation angles, GTSAM bundle adjustment."""
