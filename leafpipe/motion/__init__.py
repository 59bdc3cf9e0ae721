"""The motion model's data: the primitive-motion dataset (:mod:`.dataset`, Eqs. 1-3) and the per-leaf
trajectory features (:mod:`.features`, Table 1, Eq. 4)."""
