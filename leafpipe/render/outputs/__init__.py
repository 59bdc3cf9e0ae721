"""What is made from a frame's pixels: files and pictures.

* :mod:`.exr`: the multi-layer EXR writer (atomic, half/float channels, header) and reader.
* :mod:`.cryptomatte`: Cryptomatte ID hashing, ranked layers, manifests and their metadata.
* :mod:`.denoise`: the denoised beauty (Intel Open Image Denoise, guided by albedo and normal).
* :mod:`.preview`: display-referred previews (PNG, contact sheets) of the EXRs.
* :mod:`.movie`: H.264 movies of preview frames, with burnt-in frame numbers.

What belongs here: anything that turns arrays of pixels into files or pictures, or reads them
back. Numpy and file libraries (OpenEXR, OIDN, OCIO, PyAV, Pillow, Mitsuba's ``Bitmap`` for PNG);
nothing here builds or traces a scene, and nothing imports :mod:`leafpipe.render.tracing` or the
frame loop (``tests/test_layout.py`` checks it).
"""
