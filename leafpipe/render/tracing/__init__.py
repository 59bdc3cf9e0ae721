"""Ray tracing with Mitsuba 3: the scene, the leaves in it, the integrator and its samples.

* :mod:`.mitsuba_scene`: the shot's Mitsuba scene (camera, lights, ground, trunks, set pieces,
  the leaf mesh), built once and posed per (sub-)frame.
* :mod:`.leaves`: the leaves' material (``mask(principledthin)`` over the atlas) and quad meshes;
  :mod:`.leafmesh`: their layout in the flat vertex buffer and its rigid motion.
* :mod:`.held`: the leaves that stand still all shot, in a second scene built once;
  :mod:`.bvh_costs`: where that, and instancing the moving leaves, pays.
* :mod:`.integrator`: leafpipe's path tracer (beauty and every AOV from the same rays);
  :mod:`.accumulate`: the per-pixel reduction of its samples in a fixed order;
  :mod:`.aovs`: the frame's AOV records and the leaves' Cryptomatte names.

What belongs here: anything that needs a Mitsuba variant to build, pose or trace a scene. What
does not: writing files (:mod:`leafpipe.render.outputs`), and shot facts that the USD cache shares
(:mod:`leafpipe.scene`).
"""
