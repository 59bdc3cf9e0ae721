"""Leaf simulation on Dr.Jit (Li et al. 2015, Sec. 5): the shot's falling leaves, frame by frame.

The pipeline of the room, lowest first: :mod:`.inputs` (the shot's parts each stage reads) and
:mod:`.params` (the kernels' shot-wide constants); :mod:`.streams` (per-leaf random streams: the
trajectory of each leaf through the motion dataset); the kernels -- :mod:`.layout` and
:mod:`.packing` (the packed per-leaf streams), :mod:`.pose` (primitive motion), :mod:`.wind`
(Eqs. (6)-(7), the only stepped term), :mod:`.contact` (ground and settling) and :mod:`.kernels`
(the compiled frame steps); :mod:`.quads` (leaf quads for the render and the cache); and
:mod:`.leafsim`, :class:`LeafSim`, the one object per shot that owns them. :mod:`.reference` is
the kernels' plain numpy twin, for the tests and the benchmark.

:mod:`.collide` (collisions with the set: a contact state stepped with the drift, rays through a
collider-only Mitsuba scene) sits beside :mod:`.contact`, reading its constants from
:class:`SimParams`.
"""

from leafpipe.sim.inputs import SimInputs
from leafpipe.sim.leafsim import LeafSim, grid_index
from leafpipe.sim.params import SimParams
from leafpipe.sim.quads import QuadBuffers
from leafpipe.sim.streams import GeometricStreams, LeafState, MotionConstants, TrajectoryStreams

__all__ = ["LeafSim", "LeafState", "QuadBuffers", "SimInputs", "SimParams", "GeometricStreams", "MotionConstants",
           "TrajectoryStreams", "grid_index"]
