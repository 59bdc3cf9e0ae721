"""The materials' constants that the render and the USD cache share, one home for each.

The render's leaf is ``mask(principledthin)`` (:mod:`leafpipe.render.tracing.leaves`); the USD
cache's is a ``UsdPreviewSurface`` with the same roughness (UsdPreviewSurface has no diffuse
transmission). Trunks and the from_mesh assets' bark are diffuse in both.
"""

#: principledthin roughness of the leaves (the USD looks' ``roughness`` too).
LEAF_ROUGHNESS = 0.6
#: principledthin diffuse transmission of the leaves (backlit leaves glow); a species'
#: translucency texture replaces it in its atlas column.
LEAF_DIFF_TRANS = 0.45
#: Albedo of the procedural trunks and the default of the assets' bark (sRGB), in the render and
#: the USD cache.
BARK_SRGB = "#4a3b2e"
