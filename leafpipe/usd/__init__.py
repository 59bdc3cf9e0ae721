"""USD leaf caches for compositing: per-chunk value-clip layers, a stitched shot root, read-back
and validation.

Modules: :mod:`.cache` (a shot's cache folder: :func:`~leafpipe.usd.cache.cache_frames`, the
side-car, :func:`~leafpipe.usd.cache.stitch_cache`), :mod:`.clips` (the clip folder: layer names,
reading a layer, the newest complete layer of each frame, clean-up), :mod:`.layers` (the data handed over by the
simulation, chunk layers, shared authoring helpers), :mod:`.stitch` (finding and checking the chunks,
the root's value clips), :mod:`.root` (the rest of the root: prototypes, per-leaf constants, camera,
ground, set, lights) with :mod:`.looks` (its materials), :mod:`.read` (read-back in the simulation's
units), :mod:`.validate` (UsdValidation) and :mod:`.from_sim` (the bridge from the simulation).

Layout of one shot's cache (``out_dir``)::

    <shot>.usdc | <shot>.usda          root layer: stage metadata, prototypes, materials, camera,
                                       ground, set, sun, static per-leaf data, value-clip metadata
    clips/<shot>.leaves.####-####.usdc one layer per farm chunk (its first and last frame): time
                                       samples of /World/Leaves and /World/Camera
    clips/<shot>.manifest.usda         value-clip manifest (which attributes the clips animate)

Contracts (tested in ``tests/test_usdcache.py``):

* Units and axes: metres (``metersPerUnit = 1``), Y up, time codes are frame numbers,
  ``timeCodesPerSecond = framesPerSecond = float(fps)`` (24000/1001 -> 23.976...).
* Leaf local frame: the simulation's (:mod:`leafpipe.sim.quads`): the prototype is a unit quad in
  the XZ plane, x in [-0.5, 0.5] along the leaf's width, its length along -z (stem at z = +0.5,
  tip at z = -0.5), normal +Y; ``scales = (size_x, 1, size_y)``. An instance is the render's quad.
* Orientations: the simulation's quaternions are ``(x, y, z, w)``; ``GfQuath`` stores
  ``(i, j, k, real)`` in memory, i.e. the same order, so the array is handed to USD unchanged
  (as float16, ~5e-4 absolute error per component). ``Gf.Quath(real, i, j, k)`` is only the
  constructor's argument order.
* Angular velocities: radians/s in the simulation, degrees/s in USD (the schema's unit).
* Per-leaf tint: ``primvars:displayColor`` on the PointInstancer with interpolation ``vertex``,
  one value per instance (the PointInstancer's per-instance primvar convention).
* Time-sampled leaf data reaches the root through value clips authored with
  :class:`pxr.Usd.ClipsAPI` on ``/World/Leaves`` (identity time mapping, one clip per run of
  frames taken from one chunk layer, the newest complete one of each frame, an explicit
  manifest). USD brackets time samples across clip boundaries, so sub-frame values (motion-blur
  shutter times) interpolate between the last frame of one chunk and the first of the next: the
  composed stage equals a single-chunk cache at every time.
* The camera is small: its samples are copied from the chunks into the root layer, so it
  interpolates across chunk boundaries. ``camera_to_world`` is column-vector (``p_w = M p_c``);
  USD matrices are row-vector, so the authored ``xformOp:transform`` is ``M.T``. Focal length
  and apertures are in mm (the DCC convention; only their ratio sets the projection).
* ``sun_direction`` points from the scene towards the sun (as in Mitsuba's ``sunsky``); a
  DistantLight emits along its local -Z, so its local +Z is aimed at ``sun_direction``.
* Writes are atomic: every layer is written through :func:`leafpipe.atomic.atomic_output` to a
  temporary name beside the final path with the same suffix and moved into place; on any failure
  the temp file is removed and nothing appears at the final path.
"""
