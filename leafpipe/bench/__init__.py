"""Benchmarks (never part of the tests): the simulation (:mod:`.sim`) and one frame (:mod:`.frame`)."""
