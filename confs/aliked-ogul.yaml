features: aliked-n16
matcher: ogul
objects: windownet-aliked
weights_dir: ../shared/weights
