"""The leaf species leafpipe knows: one list for the config's choices, the atlas columns, the
simulation's species index and the USD prototypes."""

SPECIES = ("maple", "oak", "birch")
