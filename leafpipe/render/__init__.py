"""Rendering stage: simulated leaf states in, multi-layer EXR frames (and their previews) out.

Two rooms, and the loop on top:

* :mod:`.tracing`: everything that traces rays -- the shot's Mitsuba scene (assembled from a
  plain dict, updated per frame), the leaves' meshes, material and layout, the held leaves' second
  scene, leafpipe's integrator and the fixed-order per-pixel reduction of its samples. New
  sampling or geometry work (simplification, adaptive sampling, holdouts, a shadow layer) goes here.
* :mod:`.outputs`: what is made from a frame's pixels -- the EXR writer and reader, Cryptomatte,
  the denoiser, preview images and movies. Numpy and file libraries; nothing here builds or traces
  a scene, and nothing here imports :mod:`.tracing`.
* :mod:`.frame` (the frame loop: simulate, pose, trace, reduce, denoise, write) and
  :mod:`.flipbook` (a quick review movie) tie the two together.
"""
