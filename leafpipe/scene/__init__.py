"""Shot facts that the simulation, the render and the USD cache share: species and the leaf atlas,
the camera, the sun, the materials' constants, the set pieces and the tree assets.

Plain data and numpy: dataclasses, arrays and dicts, no scene objects. Files are read with the
libraries that read them (meshio for PLY/OBJ, pxr for USD assets, OpenEXR and Pillow for leaf
textures). The one use of Mitsuba is :mod:`.lighting`'s: the ``sunsky`` dict the render lights
with, and the USD light rig measured on that same emitter so that both agree. Imports only the base
modules.
"""
