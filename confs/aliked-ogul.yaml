features: aliked-n16
matcher: ogul-aliked
objects: windownet-aliked
