"""leafpipe: falling-leaf simulation (Li et al. 2015) on Dr.Jit, path traced with Mitsuba 3.

The package is a pipeline of small stages with plain data between them:

config -> dataset -> features -> sim -> render / usdcache -> farm

No backend, variant or RNG is initialised at import time; the entry point chooses one
(:func:`leafpipe.backend.init_backend`).
"""

__version__ = "0.1.0"
