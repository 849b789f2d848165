"""Frames: snapshots of a run taken from the host between chunks.

``--frames K`` (``jaxdem deposit``) or ``[sweep] frames = K`` keeps ``K``
snapshots of every scene, evenly spaced in simulated time, each with its grains
(positions, angles, velocities, active mask, grain pressure) and its contacts
(the pair, the contact point and the normal force of every touching slot).

Schedule. Frames land on chunk boundaries: the runner never shortens a chunk
for a frame, because every chunk length is a program of its own (a shortened
chunk would compile anew). Scene ``b`` holds at most ``K`` frames: one at
every step that is a multiple of ``every_b``, and its final state, always the
last frame, with

    every_b = chunk_steps * ceil(H_b / (K * chunk_steps))

at the start, ``H_b`` the most steps the scene is expected to run: its feed at
the nominal rate, the last grain's fall and ``max_relax_time`` (:func:`horizon`),
or a step limit when the run has one. When ``K`` frames are held and another is
due, or the run ends off the schedule (it outlasts its horizon: insertions delayed for
want of room), every other frame is dropped and ``every_b`` doubles, so the
frames stay evenly spaced.
So a run that lasts ``K * every_b`` steps has ``K`` frames exactly evenly
spaced, ending on its final state; a longer one keeps at least about ``K / 2``
at the doubled spacing; one that relaxes sooner has fewer at the first
spacing. In every case the frames are evenly spaced in simulated time except
the last gap (to the final state), which is shorter than ``every_b``.
``K = 1`` keeps the final state only (with its contacts: what force-chain
figures need). The schedule depends on the step alone, so a resumed run takes
the frames an uninterrupted one takes.

Memory. A frame is computed on the device by one small jitted function of the
state (:func:`frame_fields`), copied to the host and kept there as numpy
arrays: device memory does not grow with ``K``. The frames are part of every
checkpoint (:func:`jaxdem.run.checkpoint.save`), cut at the checkpoint's step, so a
resumed run re-takes exactly the frames it had not saved and ends with the same
frames as an uninterrupted one.

Packed layout (checkpoints, sweep parts files and the result file's ``frames/``
group; ``B`` scenes, ``F`` = the largest frame count, ``N`` grain slots, ``C``
contacts of all frames; rows beyond a scene's ``count`` are padding):

================================  ==========  =========================================
name                              shape       meaning [unit]
================================  ==========  =========================================
``count``                         (B,)        frames of each scene
``every``                         (B,)        steps between scheduled frames
``dt``                            (B,)        time step [s]
``step``                          (B, F)      step of each frame (-1: padding)
``time``                          (B, F)      simulated time [s] (NaN: padding)
``position``                      (B, F, N, 2)  centres [w]
``angle``                         (B, F, N)   axis against the horizontal [rad]
``velocity``                      (B, F, N, 2)  [w/s]
``angular_velocity``              (B, F, N)   [rad/s]
``active``                        (B, F, N)   slot holds a grain (bool)
``pressure``                      (B, F, N)   grain pressure ``tr sigma_i`` [N/m]
``contact_start``                 (B, F)      first row of the frame's contacts
``contact_count``                 (B, F)      its number of contacts
``contact_pair``                  (C, 2)      ``(i, j)``, ``i < j`` grains; ``j = N + w``
                                              for wall ``w``; each grain pair once
``contact_point``                 (C, 2)      contact point [w]
``contact_force``                 (C,)        normal force, compression positive [N]
================================  ==========  =========================================

A contact is one touching slot (:mod:`jaxdem.engine.geometry`): a rod lying along
another touches it at two points and is listed twice, once per point.
"""

from __future__ import annotations

from typing import Optional

import numpy as np

GRAIN_FIELDS = ("position", "angle", "velocity", "angular_velocity", "active", "pressure")
CONTACT_FIELDS = ("contact_pair", "contact_point", "contact_force")
UNITS = {"step": "1", "time": "s", "position": "w", "angle": "rad", "velocity": "w/s",
         "angular_velocity": "rad/s", "active": "bool", "pressure": "N/m", "count": "1",
         "every": "1", "dt": "s", "contact_start": "1", "contact_count": "1", "contact_pair": "1",
         "contact_point": "w", "contact_force": "N"}
PARK = -10.0  # [w] position of padded slots (jaxdem.protocol.model.PARK)

_FIELDS: dict = {}


# ---- schedule ------------------------------------------------------------------------


def horizon(params, max_steps: Optional[int] = None) -> np.ndarray:
    """(B,) most steps each scene is expected to run: feeding at the nominal rate, the
    last grain's fall from where grains enter (from rest: the top band, or the drop
    height above the surface) and the relaxation allowance, capped by ``max_steps``.
    ``params`` is batched."""
    feed = np.asarray(params.n_target, np.int64) * np.asarray(params.feed_interval, np.int64)
    fall = np.sqrt(2.0 * np.asarray(params.insert_height, float)
                   / np.asarray(params.gravity, float)) / np.asarray(params.dt, float)
    h = feed + np.asarray(params.relax_steps, np.int64) + np.ceil(fall).astype(np.int64)
    if max_steps:
        h = np.minimum(h, int(max_steps))
    return np.maximum(h, 1).reshape(-1)


def spacing(horizon_steps, count: int, chunk_steps: int) -> np.ndarray:
    """(B,) steps between frames: the whole number of chunks that spreads ``count``
    frames over ``horizon_steps`` (:data:`every_b` of the module docstring)."""
    h = np.asarray(horizon_steps, np.int64).reshape(-1)
    chunks = np.ceil(h / (count * chunk_steps)).astype(np.int64)
    return chunk_steps * np.maximum(chunks, 1)


# ---- device side ---------------------------------------------------------------------


def frame_fields(model):
    """Jitted ``(params, state) -> dict`` of batched frame data (one device call).

    Keys: the grain fields of the packed layout (internal units: velocities
    [w/s], pressure [N/m]) and, per list entry and slot, ``pair_touching``,
    ``pair_force`` (normal force on the row's grain [kg w/s^2]), ``pair_x``,
    ``pair_y`` (contact point [w]) and ``neighbors`` (N, K); the same for the
    walls (``wall_*``, wall ``w`` at index ``w``).
    """
    if model not in _FIELDS:
        import jax
        import jax.numpy as jnp

        from ..analysis.stress import forces_now, grain_stress

        def one(params, state):
            g = state.grains
            pair, wall = forces_now(model, params, g, state.contacts)
            sigma = grain_stress(g, pair, wall)
            n, nw = model.n_slots, model.n_walls
            walls = jnp.broadcast_to(n + jnp.arange(nw, dtype=jnp.int32), (n, nw))
            out = dict(position=g.position, angle=g.angle, velocity=g.velocity,
                       angular_velocity=g.angular_velocity, active=g.active,
                       pressure=sigma[:, 0, 0] + sigma[:, 1, 1],
                       neighbors=state.contacts.neighbors)
            for name, c, other in (("pair", pair, state.contacts.neighbors), ("wall", wall, walls)):
                touching = c.touching & g.active[:, None, None]
                out[name + "_touching"] = touching
                out[name + "_force"] = jnp.where(
                    touching, _normal_force(model, params, g, other, c), 0.0)
                out[name + "_x"], out[name + "_y"] = c.px, c.py
            return out

        _FIELDS[model] = jax.jit(jax.vmap(one))
    return _FIELDS[model]


def _normal_force(model, params, grains, other, c):
    """``F . n`` of every slot, ``n`` the slot normal from the partner towards the row's
    grain (compression positive), shape of ``c.fx``."""
    import jax.numpy as jnp

    from ..engine.geometry import Body, slot_geometry
    from ..engine.neighbors import all_bodies

    n = model.n_slots
    bodies = all_bodies(grains, params)
    j = jnp.minimum(other, n + model.n_walls - 1)
    geo = slot_geometry(Body(*(f[:n, None] for f in bodies)), Body(*(f[j] for f in bodies)))
    return c.fx * geo.nx + c.fy * geo.ny


def _contacts(fields: dict, b: int, width: float):
    """(pairs (C, 2) int32, points (C, 2), forces (C,) [N]) of scene ``b``."""
    n = fields["position"].shape[1]
    i, k, s = np.nonzero(fields["pair_touching"][b])
    iw, w, sw = np.nonzero(fields["wall_touching"][b])
    pairs = np.concatenate([np.stack([i, fields["neighbors"][b][i, k]], -1),
                            np.stack([iw, n + w], -1)]).astype(np.int32)
    points = np.concatenate([
        np.stack([fields["pair_x"][b][i, k, s], fields["pair_y"][b][i, k, s]], -1),
        np.stack([fields["wall_x"][b][iw, w, sw], fields["wall_y"][b][iw, w, sw]], -1)])
    forces = np.concatenate([fields["pair_force"][b][i, k, s], fields["wall_force"][b][iw, w, sw]])
    return pairs, points.astype(np.float32), (forces * width).astype(np.float32)


# ---- host side -----------------------------------------------------------------------


class Recorder:
    """Frames of a batch of ``B`` scenes, kept on the host.

    Args:
        count: ``K`` frames per scene (>= 1).
        every: (B,) steps between scheduled frames (:func:`spacing`).
        dt: (B,) time step [s]; width: (B,) grain width ``w`` [m] (forces in N).
    """

    def __init__(self, count: int, every, dt, width):
        if int(count) < 1:
            raise ValueError(f"frames: must be >= 1, got {count}")
        self.count = int(count)
        self.every = np.asarray(every, np.int64).reshape(-1)
        b = self.every.shape[0]
        self.dt = np.broadcast_to(np.asarray(dt, float).reshape(-1), (b,)).copy()
        self.width = np.broadcast_to(np.asarray(width, float).reshape(-1), (b,)).copy()
        self.frames = [[] for _ in range(b)]  # per scene: list of dicts

    @classmethod
    def for_run(cls, runner, count: int, width, max_steps: Optional[int] = None) -> "Recorder":
        """A recorder for ``runner``'s deposition (horizon from its params)."""
        every = spacing(horizon(runner.params, max_steps), count, runner.chunk_steps)
        return cls(count, every, np.asarray(runner.params.dt, float), width)

    @property
    def n_scenes(self) -> int:
        return self.every.shape[0]

    def meta(self) -> dict:
        """What a checkpoint stores to check a resumed run asks for the same frames."""
        return {"count": self.count, "every": self.every.tolist()}

    # ---- taking frames ---------------------------------------------------------------

    def after_chunk(self, runner):
        """Take the frames due at this chunk boundary (called by the runner)."""
        from ..run.sharding import to_host

        steps = np.asarray(to_host(runner.state.step)).reshape(-1)
        done = np.asarray(to_host(runner.state.feed.done)).reshape(-1)
        due = []
        for b in range(self.n_scenes):
            if done[b] or steps[b] <= 0 or self._last_step(b) >= steps[b] \
                    or steps[b] % self.every[b]:
                continue
            while len(self.frames[b]) >= self.count:
                self._thin(b)  # the run outlasts its horizon: halve the frame rate
            if steps[b] % self.every[b] == 0:
                due.append(b)
        if due:
            self._take(runner, due)

    def _thin(self, b: int):
        """Keep the frames at multiples of twice the spacing, and double it."""
        self.every[b] *= 2
        self.frames[b] = [f for f in self.frames[b] if f["step"] % self.every[b] == 0]

    def finish(self, runner):
        """Append every scene's final state as its last frame (unless it is one)."""
        from ..run.sharding import to_host

        steps = np.asarray(to_host(runner.state.step)).reshape(-1)
        todo = [b for b in range(self.n_scenes) if self._last_step(b) != steps[b]]
        for b in todo:
            while len(self.frames[b]) >= self.count:
                self._thin(b)
        if todo:
            self._take(runner, todo)

    def _last_step(self, b: int) -> int:
        return int(self.frames[b][-1]["step"]) if self.frames[b] else -1

    def _take(self, runner, scenes):
        from ..run import sharding

        fields = frame_fields(runner.model)(runner.params, runner.state)
        fields = sharding.to_host(fields)
        steps = np.asarray(sharding.to_host(runner.state.step)).reshape(-1)
        for b in scenes:
            frame = {k: fields[k][b] for k in GRAIN_FIELDS}
            frame["step"] = int(steps[b])
            frame["contact_pair"], frame["contact_point"], frame["contact_force"] = _contacts(
                fields, b, self.width[b])
            self.frames[b].append(frame)

    # ---- packed arrays ---------------------------------------------------------------

    def packed(self, upto=None, rows=None) -> dict:
        """The packed layout; ``upto`` (B,): keep frames at steps <= it (a checkpoint's
        state); ``rows``: keep only these scenes (a batch's real points)."""
        keep = range(self.n_scenes) if rows is None else list(rows)
        upto = None if upto is None else np.asarray(upto).reshape(-1)
        lists = [[f for f in self.frames[b] if upto is None or f["step"] <= upto[b]]
                 for b in keep]
        return pack(lists, [self.dt[b] for b in keep], [self.every[b] for b in keep])

    @classmethod
    def from_packed(cls, count: int, arrays: dict, dt, width) -> "Recorder":
        """A recorder continuing from packed frames (a checkpoint's)."""
        rec = cls(count, arrays["every"], dt, width)
        rec.frames = unpack(arrays)
        return rec


def pack(lists, dt, every) -> dict:
    """Per-scene lists of frame dicts as the packed layout (module docstring)."""
    b = len(lists)
    f = max([len(x) for x in lists] + [0])
    sample = next((x[0] for x in lists if x), None)
    n = sample["angle"].shape[0] if sample is not None else 0
    dtype = sample["position"].dtype if sample is not None else np.float32
    out = {"count": np.array([len(x) for x in lists], np.int64),
           "every": np.asarray(every, np.int64).reshape(b), "dt": np.asarray(dt, float).reshape(b),
           "step": np.full((b, f), -1, np.int64), "time": np.full((b, f), np.nan),
           "position": np.full((b, f, n, 2), PARK, dtype), "angle": np.zeros((b, f, n), dtype),
           "velocity": np.zeros((b, f, n, 2), dtype),
           "angular_velocity": np.zeros((b, f, n), dtype),
           "active": np.zeros((b, f, n), bool), "pressure": np.zeros((b, f, n), dtype),
           "contact_start": np.zeros((b, f), np.int64),
           "contact_count": np.zeros((b, f), np.int64)}
    pairs, points, forces, start = [], [], [], 0
    for i, frames in enumerate(lists):
        for j, frame in enumerate(frames):
            out["step"][i, j] = frame["step"]
            out["time"][i, j] = frame["step"] * float(dt[i])
            for key in GRAIN_FIELDS:
                out[key][i, j] = frame[key]
            c = frame["contact_force"].shape[0]
            out["contact_start"][i, j], out["contact_count"][i, j] = start, c
            start += c
            pairs.append(frame["contact_pair"])
            points.append(frame["contact_point"])
            forces.append(frame["contact_force"])
    out["contact_pair"] = np.concatenate(pairs) if pairs else np.zeros((0, 2), np.int32)
    out["contact_point"] = np.concatenate(points) if points else np.zeros((0, 2), np.float32)
    out["contact_force"] = np.concatenate(forces) if forces else np.zeros((0,), np.float32)
    return out


def unpack(arrays: dict) -> list:
    """Per-scene lists of frame dicts from the packed layout."""
    return [scene_list(arrays, b) for b in range(np.asarray(arrays["count"]).shape[0])]


def scene_list(arrays: dict, b: int) -> list:
    """Scene ``b``'s frames from the packed layout, as dicts (``time`` [s] included)."""
    frames = []
    for j in range(int(np.asarray(arrays["count"])[b])):
        s, c = int(arrays["contact_start"][b, j]), int(arrays["contact_count"][b, j])
        frame = {k: np.asarray(arrays[k][b, j]) for k in GRAIN_FIELDS}
        frame["step"], frame["time"] = int(arrays["step"][b, j]), float(arrays["time"][b, j])
        for k in CONTACT_FIELDS:
            frame[k] = np.asarray(arrays[k][s:s + c])
        frames.append(frame)
    return frames


def concatenate(parts: list, order=None) -> dict:
    """Packed frames of several batches as one (rows in ``order`` when given):
    frame and slot axes padded to the largest, contact rows re-based."""
    lists, dt, every = [], [], []
    for part in parts:
        lists.extend(unpack(part))
        dt.extend(np.asarray(part["dt"]).tolist())
        every.extend(np.asarray(part["every"]).tolist())
    if order is not None:
        lists = [lists[i] for i in order]
        dt = [dt[i] for i in order]
        every = [every[i] for i in order]
    n = max([f["angle"].shape[0] for x in lists for f in x] + [0])
    for frames in lists:  # pad the slots of smaller ("shape") batches: parked, inactive
        for frame in frames:
            extra = n - frame["angle"].shape[0]
            if extra:
                for key in GRAIN_FIELDS:
                    pad = [(0, extra)] + [(0, 0)] * (frame[key].ndim - 1)
                    frame[key] = np.pad(frame[key], pad, constant_values=PARK if key ==
                                        "position" else 0)
                wall = frame["contact_pair"][:, 1] >= n - extra
                frame["contact_pair"] = frame["contact_pair"].copy()
                frame["contact_pair"][wall, 1] += extra
    return pack(lists, dt, every)


def scene_frames(data: dict, b: int) -> list:
    """Frames of scene ``b`` of a result read by :func:`jaxdem.io.results.open_result`, as a list
    of dicts (``time`` [s], ``step``, grain fields, ``contact_*``); a result without
    frames gives its final state as the one frame (no velocities nor contacts)."""
    if "frames/count" in data:
        return scene_list({k[len("frames/"):]: v for k, v in data.items()
                           if k.startswith("frames/")}, b)
    n = data["state/angle"].shape[1]
    steps = np.asarray(data["steps"]).reshape(-1)
    dt = np.broadcast_to(np.asarray(data["attrs"].get("dt", np.nan), float).reshape(-1),
                         steps.shape)
    return [{"step": int(steps[b]), "time": float(steps[b] * dt[b]),
             "position": data["state/position"][b], "angle": data["state/angle"][b],
             "active": np.asarray(data["state/active"][b], bool),
             "velocity": np.zeros((n, 2)), "angular_velocity": np.zeros(n),
             "pressure": np.full(n, np.nan), "contact_pair": np.zeros((0, 2), np.int32),
             "contact_point": np.zeros((0, 2)), "contact_force": np.zeros(0)}]
