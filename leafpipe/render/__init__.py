"""Rendering stage: Mitsuba 3 scene assembly, leaf texture atlas, Cryptomatte and EXR output.

Modules here turn simulated leaf states into multi-layer EXR frames for compositing; the writers
(:mod:`.exr`, :mod:`.cryptomatte`) and the procedural atlas (:mod:`.atlas`) are pure numpy and do not
need a Mitsuba variant.
"""
