"""The falling leaves of one shot: :class:`LeafSim`, the object that owns the simulation.

:class:`LeafSim` owns the packed per-leaf constants of one shot and the last on-grid drift state.
Its ``state_at(frame, offset)`` is a pure function of (shot, time): the primitive motion, ground
contact and settling are closed forms of the time (:mod:`.kernels`); only the wind drift is
integrated, on the absolute grid ``t_k = k wind_dt_s`` from the simulation start (the shot's first
frame less ``simulation.preroll_s``), by the same compiled
step for every k, so a frame computed alone, after the previous frame, or inside any chunk is
bit-identical. Requests later than the cached grid point integrate forward from it; earlier ones
restart from the simulation start. Times between grid points take one partial step from the grid point
below without touching the cache. Nothing is kept per frame.
"""

from __future__ import annotations

import dataclasses
import math
from fractions import Fraction

import numpy as np

from leafpipe import backend, progress, rng
from leafpipe.motion.dataset import load_shot_dataset
from leafpipe.frames import frame_time
from leafpipe.sim import collide, kernels, quads
from leafpipe.sim.inputs import sim_inputs
from leafpipe.sim.params import SimParams
from leafpipe.sim.quads import QuadBuffers
from leafpipe.sim.streams import LeafState, TrajectoryStreams, build_streams, motion_table, release_times

GRID_EPS = 1e-6   # a time within this many steps of a grid point is that grid point
SEEK_S = 2.0      # an advance over this many seconds of simulation or more is reported as a stage (a seek)


def _assets_text(shot, dataset: bool) -> str:
    """What :class:`LeafSim` loads, for its stage message."""
    meshes = sum(1 for e in shot.emitters if getattr(e, "from_mesh", None) is not None)
    parts = ([f"{meshes} tree mesh{'es' if meshes > 1 else ''}"] if meshes else []) + (["the motion dataset"] if dataset else [])
    return ", ".join(parts)


def grid_index(t: float, dt: float) -> tuple[int, float]:
    """(k, h): the grid point k = floor(t/dt) at or below t, and the remainder h = t - k dt (0 on grid)."""
    k = math.floor(t / dt + GRID_EPS)
    h = t - k * dt
    if h < GRID_EPS * dt:
        h = 0.0
    return max(k, 0), h


class LeafSim:
    """The falling leaves of one shot.

    Args:
        shot: a validated :class:`leafpipe.config.Shot`.
        dataset: the :class:`leafpipe.dataset.MotionDataset` (``samples`` (6, V, S, 4), ``rate_hz``).
        base_dir: directory relative dataset paths (unless ``dataset`` is given) and
            ``emitters[].from_mesh`` files are resolved against (default: the current directory).
        leaf_ids: optional subset of leaf ids (default ``0..leaves.count-1``); a leaf's motion
            does not depend on which other leaves are simulated.
        order: ``"release"`` (default) keeps the leaves sorted by release time internally (faster on
            CPU: coherent SIMD packets), ``"id"`` in the order of ``leaf_ids``. Dr.Jit arrays
            (states, quads, :attr:`static`) are in this simulation order; :meth:`to_numpy`
            returns leaf-id order by default. Every leaf's values are bit-identical either way.
    """

    def __init__(self, shot, dataset=None, base_dir=None, leaf_ids=None, order: str = "release"):
        self.shot = shot
        with progress.stage("loading assets", _assets_text(shot, dataset is None)):
            self.inputs = inp = sim_inputs(shot, base_dir)
            self.dataset = dataset if dataset is not None else load_shot_dataset(shot.simulation.dataset, base_dir)
        n = inp.population.count if leaf_ids is None else len(leaf_ids)
        with progress.stage("leaf streams", f"{n} leaves (trajectories, kernel streams"
                                            + (", colliders)" if inp.collision else ")")):
            self._build(leaf_ids, order)

    def _build(self, leaf_ids, order: str) -> None:
        """The per-leaf streams, packed for the kernels, the colliders and the state at t = 0."""
        import drjit as dr

        inp = self.inputs
        m = backend.current().module
        self._m = m
        pop = inp.population
        n = pop.count
        ids = np.arange(n, dtype=np.uint32) if leaf_ids is None else np.asarray(leaf_ids, dtype=np.uint32)
        if order == "release":
            # Simulation order: by release time, so SIMD packets hold leaves in the same regime
            # (on the tree / in the air / at rest) and skip the branches they do not need.
            rel = np.asarray(release_times(pop.seed, inp.emitters, m.UInt32(ids)))
            ids = ids[np.argsort(rel, kind="stable")]
        elif order != "id":
            raise ValueError(f"LeafSim: order must be 'release' or 'id' (got {order!r})")
        self.order = order
        self._ids_np = ids
        self._id_order = None
        ids = m.UInt32(ids)
        self.n = dr.width(ids)
        samples = np.ascontiguousarray(self.dataset.samples, dtype=np.float32)
        if samples.ndim != 4 or samples.shape[0] != 6 or samples.shape[3] != 4:
            from leafpipe.errors import DatasetError

            raise DatasetError(f"motion dataset: samples must have shape (6, V, S, 4) (got {samples.shape})")
        self.geo, traj, self.cons, q0 = self._streams(ids)
        gust = rng.leaf_uniforms(pop.seed, m.UInt32(0), "sim.gust.phase", 3)
        phases = tuple(2.0 * math.pi * float(g[0]) for g in gust)
        self.params = SimParams.build(inp.wind, inp.clock, inp.ground, self.dataset, phases,
                                      release_turn=inp.emitters.cards is not None)
        self.table = motion_table(samples, self.params.rate_hz)
        self.packed = kernels.build_packed(self.cons, traj, self.geo, q0, self.table, self.params, self.n)
        self.colliders = None                   # :class:`.collide.ColliderData` (None: no colliders)
        if inp.collision is not None:
            self._build_colliders(inp.collision, samples)
        # The frame kernels read only the packed streams: the 35 trajectory arrays (140 MB at 1M
        # leaves) are dropped and rebuilt, bit for bit, if a test or the benchmark asks (traj).
        del traj
        self._traj = None
        self._q0 = q0
        self._initial = kernels.initial(self.packed, self.params, self.n, self.colliders)[0]   # drift state at t = 0
        self._cache_k, self._cache = 0, (self._initial, None)
        self._quad_static = None
        self.fps: Fraction = self.shot.frames.rate

    def _build_colliders(self, c, samples):
        """The collider scene and occupancy grid (:mod:`.collide`); the grid's cells reach a leaf's
        half diagonal, one step's travel (:func:`.collide.speed_bound`) and the clearance further."""
        import drjit as dr

        size = self.geo.size
        radius = 0.5 * float(dr.max(dr.sqrt(size[0] * size[0] + size[1] * size[1]))[0]) if self.n else 0.0
        v_rec = float(np.linalg.norm(samples[..., :3], axis=-1).max())
        fs = float(dr.max(self.cons.fall_scale)[0]) if self.n else 1.0
        wi = float(dr.max(self.cons.wind_i)[0]) if self.n else 1.0
        travel = collide.speed_bound(self.packed, self.params, fs, wi, v_rec, self.n) * self.params.wind_dt
        margin = radius + travel * collide.reach_steps(self.params.wind_dt) + collide.CLEAR_M + collide.SLACK_M
        cp, self.colliders = collide.build(c.colliders, c.rest_slope_deg, c.friction, margin)
        self.params = dataclasses.replace(self.params, collide=cp)

    def _streams(self, ids):
        """:func:`.streams.build_streams` of the leaves ``ids`` (UInt32) of this shot."""
        inp = self.inputs
        g = inp.ground
        if g.terrain is not None and getattr(self, "_ground_at", None) is None:
            self._ground_at = collide.heights_below(g.terrain, g.height)      # one scene per simulation
        ground = g.height if g.terrain is None else self._ground_at
        return build_streams(inp.population, inp.emitters, ground, self.dataset, ids)

    @property
    def traj(self) -> TrajectoryStreams:
        """The leaves' trajectory streams (features D and what the kernels derive from them),
        rebuilt on first use: they are a pure function of (shot seed, leaf id)."""
        if self._traj is None:
            self._traj = self._streams(self._m.UInt32(self._ids_np))[1]
        return self._traj

    # ------------------------------------------------------------------ time
    def time_of(self, frame: int, offset: float = 0.0) -> float:
        """Simulation time of ``frame`` + sub-frame ``offset``: seconds since the simulation start,
        ``simulation.preroll_s`` before the shot's first frame (summed exactly: a shot with preroll P
        and one without whose frames start P earlier give the same time to the same frame)."""
        return frame_time(frame, self.shot.frames.start, self.fps, offset, self.inputs.clock.preroll)

    def state_at_time(self, t: float) -> LeafState:
        """State at ``t`` seconds after the simulation start (t >= 0; the shot's first frame is at
        ``simulation.preroll_s``)."""
        if t < 0:
            from leafpipe.errors import InputError

            raise InputError(f"simulation: time {t} s is before the simulation start")
        k, h = grid_index(t, self.params.wind_dt)
        base_k, base = (self._cache_k, self._cache) if k >= self._cache_k else (0, (self._initial, None))
        if (k - base_k) * self.params.wind_dt >= SEEK_S:
            import drjit as dr

            with progress.stage("pre-roll seek" if base_k == 0 else "seek", f"{k - base_k} wind steps "
                                f"({(k - base_k) * self.params.wind_dt:.1f} s of simulation)"):
                base = kernels.advance(base[0], self.packed, self.params, self.n, base_k, k, self.colliders)
                dr.sync_thread()                    # the kernel's time is the stage's (LLVM runs asynchronously)
        elif k > base_k:
            base = kernels.advance(base[0], self.packed, self.params, self.n, base_k, k, self.colliders)
        elif base[1] is None and h == 0.0:          # grid point 0: the output built with the initial state
            base = kernels.initial(self.packed, self.params, self.n, self.colliders)
        self._cache_k, self._cache = k, base
        if h == 0.0:
            return base[1]
        return kernels.partial_step(base[0], self.packed, self.params, self.n, k, t, self.colliders)

    def state_at(self, frame: int, offset: float = 0.0) -> LeafState:
        """State at ``frame`` (+ ``offset`` in frames, motion blur: [-0.5, 0.5])."""
        return self.state_at_time(self.time_of(frame, offset))

    # ------------------------------------------------------------------ outputs
    @property
    def static(self) -> dict:
        """Per-leaf constants as Dr.Jit arrays: leaf_id, species, size, tint, wind_i."""
        return {"leaf_id": self.cons.leaf_id, "species": self.geo.species, "size": self.geo.size,
                "tint": self.geo.tint, "wind_i": self.cons.wind_i}

    def static_numpy(self, order: str = "sim") -> dict:
        """Host copies of :attr:`static`, each broadcast to N rows (Dr.Jit keeps a constant, e.g.
        one species for all leaves, as a width-1 literal): leaf_id (N,), species (N,), size (N, 2),
        tint (N, 3) linear Rec.709, wind_i (N,); rows in simulation order or, ``order="id"``, by leaf id.
        """
        n = self.n

        def host(v, k=None):
            if k is None:
                return np.broadcast_to(np.asarray(v), (n,)).copy()
            return np.stack([np.broadcast_to(np.asarray(v[i]), (n,)) for i in range(k)], axis=1)

        st = self.static
        out = {"leaf_id": host(st["leaf_id"]).astype(np.uint32), "species": host(st["species"]).astype(np.int32),
               "size": host(st["size"], 2).astype(np.float32), "tint": host(st["tint"], 3).astype(np.float32),
               "wind_i": host(st["wind_i"]).astype(np.float32)}
        if order == "id":
            if self._id_order is None:
                self._id_order = np.argsort(self._ids_np, kind="stable")
            out = {k: v[self._id_order] for k, v in out.items()}
        elif order != "sim":
            raise ValueError(f"static_numpy: order must be 'id' or 'sim' (got {order!r})")
        return out

    def quads(self, state: LeafState, normals: bool = True) -> QuadBuffers:
        """Quad mesh buffers of ``state`` (faces and texcoords are built once and reused)."""
        if self._quad_static is None:
            self._quad_static = quads.static_buffers(self.geo.species, self.n)
        return quads.build_quads(state, self.geo.size, self.geo.species, self._quad_static, normals)

    @property
    def leaf_ids(self) -> np.ndarray:
        """Leaf ids in simulation order (host copy)."""
        return self._ids_np

    def to_numpy(self, state: LeafState, order: str = "id") -> dict:
        """Host copies: leaf_id (N,), positions (N,3), orientations (N,4 xyzw), velocities,
        angular_velocities (N,3), landed (N,) bool, landing_time (N,) (inf while in the air).

        ``order="id"``: rows sorted by leaf id; ``"sim"``: simulation order.
        """
        def a(v, k):
            if self.n == 0:
                return np.zeros((0, k), np.float32)
            return np.stack([np.asarray(v[i]) for i in range(k)], axis=1)

        out = {"leaf_id": self._ids_np.copy(),
               "positions": a(state.position, 3), "orientations": a(state.orientation, 4),
               "velocities": a(state.velocity, 3), "angular_velocities": a(state.angular_velocity, 3),
               "landed": np.asarray(state.landed, dtype=bool).reshape(self.n),
               "landing_time": np.asarray(state.landing_time, dtype=np.float32).reshape(self.n)}
        if order == "id":
            if self._id_order is None:              # constant over the shot: sort once
                self._id_order = np.argsort(self._ids_np, kind="stable")
            out = {k: v[self._id_order] for k, v in out.items()}
        elif order != "sim":
            raise ValueError(f"to_numpy: order must be 'id' or 'sim' (got {order!r})")
        return out

    def contact_numpy(self, order: str = "id") -> dict | None:
        """The contact state (:mod:`.collide`) at the last grid point computed (the frame asked for
        last, or the grid point below a sub-frame): ``push`` (N, 3) m, its rate ``push_rate`` (N, 3)
        m/s, ``t_rest`` (N,) (+inf while not resting), ``rest_point`` (N, 3), ``rest_normal`` (N, 3);
        None without colliders."""
        cs = self._cache[0].contact
        if cs is None:
            return None
        n = self.n

        def col(*xs):
            return np.stack([np.broadcast_to(np.asarray(x, dtype=np.float32), (n,)) for x in xs], axis=1)

        nx, nz = np.asarray(cs.rest_nx, np.float32), np.asarray(cs.rest_nz, np.float32)
        out = {"push": col(cs.push_x, cs.push_y, cs.push_z), "push_rate": col(cs.vel_x, cs.vel_y, cs.vel_z),
               "t_rest": col(cs.t_rest)[:, 0],
               "rest_point": col(cs.rest_x, cs.rest_y, cs.rest_z),
               "rest_normal": col(nx, np.sqrt(np.maximum(1 - nx * nx - nz * nz, 0)), nz)}
        if order == "id":
            if self._id_order is None:
                self._id_order = np.argsort(self._ids_np, kind="stable")
            out = {k: v[self._id_order] for k, v in out.items()}
        elif order != "sim":
            raise ValueError(f"contact_numpy: order must be 'id' or 'sim' (got {order!r})")
        return out

    def schedule(self) -> dict:
        """Each leaf's release and stages, by leaf id (host copies): ``release_time`` (N,) simulation
        time (:meth:`time_of`; +inf for a leaf that stays on the tree), ``stage_start`` (N, 5)
        simulation time at which each stage begins, ``labels`` (N, 5) primitive of each stage
        (0..5, SD..PS)."""
        t = self.traj
        rel = np.asarray(self.cons.release_time, dtype=np.float64).reshape(self.n)
        ends = [np.broadcast_to(np.asarray(e, dtype=np.float64), (self.n,)) for e in t.stage_end]
        start = np.stack([rel] + [rel + e for e in ends], axis=1)
        labels = np.stack([np.broadcast_to(np.asarray(x), (self.n,)) for x in t.labels], axis=1).astype(np.int64)
        if self._id_order is None:
            self._id_order = np.argsort(self._ids_np, kind="stable")
        o = self._id_order
        return {"release_time": rel[o], "stage_start": start[o], "labels": labels[o]}

    def reference_inputs(self) -> dict:
        """Numpy copies of the streams the numpy reference (:mod:`.reference`) needs."""
        def n(x):
            return np.asarray(x)

        c, t, g = self.cons, self.traj, self.geo
        return {
            "anchor": np.stack([n(c.anchor[i]) for i in range(3)], 1).astype(np.float64),
            "release_time": n(c.release_time).astype(np.float64),
            "heading": np.stack([n(c.heading[0]), n(c.heading[1])], 1).astype(np.float64),
            "wind_i": n(c.wind_i).astype(np.float64), "fall_scale": n(c.fall_scale).astype(np.float64),
            "sway_phase": n(c.sway_phase).astype(np.float64), "sway_amp": n(c.sway_amp).astype(np.float64),
            "lift": n(c.lift).astype(np.float64),
            "size": np.stack([n(g.size[0]), n(g.size[1])], 1).astype(np.float64),
            "labels": np.stack([n(x) for x in t.labels], 1).astype(np.int64),
            "variants": np.stack([n(x) for x in t.variants], 1).astype(np.int64),
            "durations": np.stack([n(x) for x in t.durations], 1).astype(np.float64),
            "phases": np.stack([n(x) for x in t.phases], 1).astype(np.float64),
            "q0": np.stack([n(self._q0[i]) for i in range(4)], 1).astype(np.float64),
            **({} if c.flight_q is None else
               {"flight_q": np.stack([n(c.flight_q[i]) for i in range(4)], 1).astype(np.float64)}),
        }
