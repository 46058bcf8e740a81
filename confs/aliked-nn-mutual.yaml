features: aliked-n16
matcher: NN-mutual
weights_dir: ../shared/weights
