features: aliked-n16
matcher: NN-mutual
