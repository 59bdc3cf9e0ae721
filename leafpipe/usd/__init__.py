"""USD caches for compositing: clip layers, stitching, reading back and validation (:mod:`.layers`),
and the bridge from the simulation (:mod:`.from_sim`)."""
