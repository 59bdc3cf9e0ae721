"""Where the leaves' BVH layouts pay: instancing the moving leaves, holding the still ones.

Mitsuba 3.9.1 rebuilds the whole BVH whenever a shape changes (:mod:`.mitsuba_scene`). Two
layouts trade rebuild time for tracing time: the moving leaves in a shape group with one
instance (a faster rebuild, a slower trace) and the leaves that stand still in a second scene
(:mod:`.held`: fewer leaves rebuilt, a second scene traced). The choice depends only on the
shot's settings, so every chunk of a job makes the same one (frames stay bit-identical across
chunkings). The constants were measured (``benchmarks/README.md``).
"""

from __future__ import annotations


# Measured at 1M leaves, 480x270, 16 spp (benchmarks/README.md): one rebuild saves ~1.37 s per 1M
# leaves, tracing the instanced leaves costs ~0.13 us more per camera sample.
INSTANCE_BREAK_EVEN_SAMPLES_PER_LEAF_UPDATE = 10.5


def leaf_instance_pays(n_leaves: int, updates_per_frame: int, samples_per_frame: int) -> bool:
    """Whether a frame is faster with the leaves instanced (:func:`build_scene`'s ``leaf_instance``):
    the BVH rebuilds it saves (``n_leaves`` x ``updates_per_frame``) outweigh its slower tracing of
    ``samples_per_frame`` camera samples. Depends only on the shot's settings, so every chunk of a
    job makes the same choice (frames stay bit-identical across chunkings)."""
    return n_leaves * updates_per_frame * INSTANCE_BREAK_EVEN_SAMPLES_PER_LEAF_UPDATE > samples_per_frame


# The leaves' share of a frame, per leaf rebuilt and per camera sample (1M leaves, 2 cores,
# benchmarks/README.md): a plain mesh's rebuild, what instancing saves of it and costs in tracing,
# and what tracing the held leaves' second scene costs.
REBUILD_US_PER_LEAF = 2.5
INSTANCE_SAVES_US_PER_LEAF = 1.37
INSTANCE_TRACE_US_PER_SAMPLE = 0.13
HELD_TRACE_US_PER_SAMPLE = 0.15
HELD_MARGIN = 0.9                    # split only for a clear gain (the constants are rough)


def _leaf_bvh_us(n: int, updates: int, samples: int) -> float:
    """Microseconds a frame spends on the BVH of ``n`` moving leaves: rebuilt ``updates`` times as
    a plain mesh, or instanced (a faster rebuild, a slower trace), whichever is less."""
    plain = n * updates * REBUILD_US_PER_LEAF
    return min(plain, plain - n * updates * INSTANCE_SAVES_US_PER_LEAF + samples * INSTANCE_TRACE_US_PER_SAMPLE)


def held_pays(n_leaves: int, n_held: int, updates_per_frame: int, samples_per_frame: int) -> bool:
    """Whether a frame is faster with the ``n_held`` leaves that stand still in a scene of their own
    (:class:`HeldLeaves`): the rebuilds of the others only, plus a second scene traced by every
    camera sample, against the rebuilds of all, by :data:`HELD_MARGIN` at least. Depends only on
    the shot, so every chunk of a job makes the same choice (frames stay bit-identical across
    chunkings)."""
    split = _leaf_bvh_us(n_leaves - n_held, updates_per_frame, samples_per_frame) \
        + samples_per_frame * HELD_TRACE_US_PER_SAMPLE
    return n_held > 0 and split < HELD_MARGIN * _leaf_bvh_us(n_leaves, updates_per_frame, samples_per_frame)
