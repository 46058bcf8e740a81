features: sift
matcher: adalam
