"""The end-game finisher's physics twin: candidate pushes simulated on a perceived state.

:class:`Twin` holds one PyBullet scene of the twin's simulator config and simulates a batch of
candidate pushes from one perceived state (:meth:`Twin.run`: spawn the objects, settle, snapshot; then
for every candidate restore the snapshot, hold the objects it cannot reach static and push).
:class:`TwinPool` spreads the candidates over ``workers`` twins -- this process's and ``workers - 1``
spawned processes, each with its own scene -- in contiguous chunks, so that on two cores a single
episode's finisher takes about half the wall time (``plan.finish_workers``). A push's outcome depends
only on the perceived state and the push, not on the pushes simulated before it or on the twin that
ran it (:meth:`Twin.run`), so the pool gives the serial outcomes exactly (tests/test_finisher.py).

This module imports no torch: a worker process starts in about a quarter of a second.
"""

from __future__ import annotations

import os
from multiprocessing import get_context

import numpy as np

from workbench.data.parallel import ctrl_c_ignored, init_worker
from workbench.errors import PhysicsError


def reachable(pos: np.ndarray, u: np.ndarray, reach: float, pusher_length: float) -> np.ndarray:
    """(n,) bool: the objects a push ``u`` can reach -- within ``reach`` (m) of the rectangle the
    blade sweeps (from the put-down line to the end line, the blade's length wide)."""
    s, e = u[:2], u[2:]
    d = e - s
    length = float(np.linalg.norm(d))
    ax = d / length if length > 1e-9 else np.array([1.0, 0.0])
    rel = pos[:, :2] - s
    along, across = rel @ ax, rel @ np.array([-ax[1], ax[0]])
    return (along > -reach) & (along < length + reach) & (np.abs(across) < 0.5 * pusher_length + reach)


class Twin:
    """One PyBullet scene of the twin config ``sim`` (see module doc). ``reach``: objects farther
    than this from a push's swept rectangle are held static in its simulation (a third of the cost,
    the same outcome)."""

    def __init__(self, sim, cameras, reach: float):
        from workbench.sim.scene import Scene, particle_colors

        self.sim, self.reach = sim, reach
        self.scene = Scene(sim, cameras)
        self.colors = particle_colors(sim, np.random.default_rng(0))

    def run(self, pos: np.ndarray, quat: np.ndarray, cands: np.ndarray):
        """Simulate every push of ``cands`` (C, 4) from the objects at ``pos`` (n, 3), ``quat`` (n, 4)
        wxyz; returns (settled start (n, 3), end positions (C, n, 3), each push's physics issues).

        Every push starts from the snapshot with no contact cache: all objects are made static, then
        those it can reach dynamic again. A snapshot does not hold the contact caches, and a pair a
        previous push held static loses its own, so without this a push's outcome depended on the
        pushes simulated before it (up to 1 mm on a six-cube test scene) and a pool could not give
        the serial outcomes."""
        sc, cl = self.scene, self.scene.client
        sc.spawn_particles(pos, quat, self.colors[: len(pos)])
        sc.settle(max_seconds=0.5)
        start = sc.particle_states()[0]
        ends = np.zeros((len(cands), len(pos), 3))
        issues: list[list[str]] = []
        if len(cands) == 0:
            return start, ends, issues
        base = sc.save_state()
        try:
            for i, u in enumerate(cands):
                sc.restore_state(base)
                near = reachable(start, u, self.reach, self.sim.pusher_length)
                for b in sc.particles:
                    cl.changeDynamics(b, -1, mass=0.0)
                for b, moving in zip(sc.particles, near):
                    if moving:
                        cl.changeDynamics(b, -1, mass=self.sim.particle_mass)
                res = sc.push(u)
                ends[i] = sc.particle_states()[0]
                issues.append(list(res.issues))
        finally:
            sc.drop_state(base)
        return start, ends, issues

    def close(self) -> None:
        self.scene.close()


def _serve(conn, parent_pid: int, sim, cameras, reach: float) -> None:
    """A worker process: one :class:`Twin`, answering ``("run", pos, quat, cands)`` until ``("close",)``
    or a closed pipe. Ctrl-C is the parent's to handle (it closes the pool)."""
    init_worker(parent_pid)
    twin = Twin(sim, cameras, reach)
    try:
        while True:
            try:
                msg = conn.recv()
            except (EOFError, OSError):
                break
            if msg[0] != "run":
                break
            try:
                conn.send(("ok", twin.run(*msg[1:])))
            except Exception as e:  # noqa: BLE001 - reported to the parent as one line
                conn.send(("error", f"{type(e).__name__}: {e}"))
    finally:
        twin.close()
        conn.close()


class TwinPool:
    """``workers`` twins (this process's and ``workers - 1`` spawned processes); :meth:`run` as
    :meth:`Twin.run`, the candidates split in contiguous chunks. The twins are built on the first
    :meth:`run` (or :meth:`start`), so an episode whose finisher never engages pays for no second
    PyBullet scene and spawns no process. Call :meth:`close` (or use ``with``)."""

    def __init__(self, sim, cameras, reach: float, workers: int = 1):
        self._args = (sim, cameras, reach)
        self._workers = max(1, int(workers))
        self.local: Twin | None = None
        self._conns, self._procs = [], []

    @property
    def started(self) -> bool:
        """Whether the twins exist (after the first :meth:`run` or :meth:`start`, until :meth:`close`)."""
        return self.local is not None

    def start(self) -> "TwinPool":
        """Build this process's twin and spawn the workers' (a no-op when started)."""
        if self.local is not None:
            return self
        self.local = Twin(*self._args)
        ctx = get_context("spawn")
        try:
            for _ in range(self._workers - 1):
                parent, child = ctx.Pipe()
                p = ctx.Process(target=_serve, args=(child, os.getpid(), *self._args), daemon=True,
                                name="workbench-twin")
                with ctrl_c_ignored():
                    p.start()
                child.close()
                self._conns.append(parent)
                self._procs.append(p)
        except BaseException:
            self.close()
            raise
        return self

    @property
    def workers(self) -> int:
        """How many twins share a :meth:`run` (also before they are built)."""
        return self._workers

    def run(self, pos: np.ndarray, quat: np.ndarray, cands: np.ndarray):
        self.start()
        cands = np.asarray(cands, dtype=np.float64).reshape(-1, 4)
        chunks = np.array_split(np.arange(len(cands)), 1 + len(self._conns))
        for conn, idx in zip(self._conns, chunks[1:]):
            conn.send(("run", pos, quat, cands[idx]))
        start, ends, issues = self.local.run(pos, quat, cands[chunks[0]])
        parts, errors = [ends], []
        for conn in self._conns:
            try:
                kind, out = conn.recv()
            except (EOFError, OSError):
                kind, out = "error", "a twin worker process exited"
            if kind != "ok":
                errors.append(out)
                continue
            parts.append(out[1])
            issues.extend(out[2])
        if errors:
            raise PhysicsError(f"finisher twin: {errors[0]}")
        return start, np.concatenate(parts, axis=0), issues

    def close(self) -> None:
        for conn in self._conns:
            try:
                conn.send(("close",))
            except (OSError, EOFError, BrokenPipeError):
                pass
        for p in self._procs:
            p.join(timeout=2.0)
            if p.is_alive():
                p.terminate()
                p.join(timeout=1.0)
        for conn in self._conns:
            conn.close()
        self._conns, self._procs = [], []
        if self.local is not None:
            self.local.close()
            self.local = None

    def __enter__(self) -> "TwinPool":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
