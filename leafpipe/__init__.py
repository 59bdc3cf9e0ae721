"""leafpipe: falling-leaf simulation (Li et al. 2015) on Dr.Jit, path traced with Mitsuba 3.

The package is a pipeline of small stages with plain data between them, one folder a stage,
imports only downwards (``tests/test_layout.py`` checks it)::

    scene (shot facts: species, atlas, camera, sun, set pieces)
      < config (schema, loader) < motion (dataset, features) < sim (LeafSim)
      < render (tracing, outputs) and usd (the cache), which never import each other
      < farm < bench < cli

with the base modules (errors, frames, atomic, backend, rng, colour) below them all.

No backend, variant or RNG is initialised at import time; the entry point chooses one
(:func:`leafpipe.backend.init_backend`).
"""

__version__ = "0.1.0"
