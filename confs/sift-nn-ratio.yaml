# Upright RootSIFT + mutual NN with Lowe's ratio test (0.8).
features: sift
matcher: NN-ratio
