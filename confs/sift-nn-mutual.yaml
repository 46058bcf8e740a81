# Upright RootSIFT + mutual nearest neighbour (the paper's baseline).
features: sift
matcher: NN-mutual
