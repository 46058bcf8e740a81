# Upright RootSIFT + OGuL: objects (windows) guide the matching; drop-in for NN.
features: sift
matcher: ogul
objects: windownet-aliked   # detect_objects preset (learned windows, ALIKED GeM box descriptors)
