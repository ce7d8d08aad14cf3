"""An analytic push model over Gaussians: what a blade does to free, frictionless points.

:class:`SweepDynamics` is f(Z, u) with no learning: every Gaussian whose centre lies in the
rectangle the blade's front face sweeps (``width`` across, from ``front`` behind the push start to
``front`` beyond the push end, where ``front`` is half the blade's thickness) is carried to the
blade's final front face; everything else stays. Membership is a product of sigmoids of softness
``tau`` (m), so the result is smooth in u and the gradient MPC can optimise through it. Heights,
rotations, shapes, colours and opacities are unchanged.

What it leaves out, and the learned model has to learn: material piles up in front of the blade
(here it collapses onto one line), slides off its ends, tumbles, pushes its neighbours, and a
blade put down on a cube pins it. It is

* the ``sweep`` episode policy: the gradient MPC with this model instead of the GNN, the baseline
  that says what the learned dynamics adds (``workbench eval --policy sweep``);
* the stand-in model of the planner's unit tests (``front = 0``, i.e. carried to the end line).
"""

from __future__ import annotations

import torch

from workbench.perception.gaussians import Gaussians


class SweepDynamics:
    """f(Z, u): Gaussians swept by a ``width`` blade moving from (x0, y0) to (x1, y1) end on its
    front face, ``front`` beyond the push end. Batched: ``u`` is (num_scenes, 4) for a batched Z."""

    def __init__(self, width: float = 0.10, front: float = 0.0, tau: float = 0.002):
        if width <= 0 or front < 0 or tau <= 0:
            raise ValueError(f"SweepDynamics needs width > 0, front >= 0, tau > 0 (got {width}, {front}, {tau})")
        self.width = float(width)
        self.front = float(front)
        self.tau = float(tau)

    @classmethod
    def for_sim(cls, sim, tau: float = 0.002) -> "SweepDynamics":
        """The simulator's blade: ``pusher_length`` across, its front face half of ``pusher_thickness``
        ahead of the pushed line."""
        return cls(width=sim.pusher_length, front=0.5 * sim.pusher_thickness, tau=tau)

    def describe(self) -> str:
        return f"analytic-w{self.width * 1000:g}mm-f{self.front * 1000:g}mm-tau{self.tau * 1000:g}mm"

    def eval(self) -> "SweepDynamics":  # the planner's interface of a torch module; nothing to switch
        return self

    def __call__(self, z: Gaussians, u: torch.Tensor) -> Gaussians:
        u = u.reshape(-1, 4).to(z.dtype)
        b = z.batch_vector()
        if u.shape[0] != (z.num_scenes if z.batch is not None else 1):
            raise ValueError(f"{u.shape[0]} pushes for {z.num_scenes} scenes")
        s, e = u[b, :2], u[b, 2:]
        d = e - s
        length = d.norm(dim=1, keepdim=True).clamp_min(1e-6)
        t = d / length
        n = torch.stack([-t[:, 1], t[:, 0]], 1)
        rel = z.means[:, :2] - s
        a = (rel * t).sum(1, keepdim=True)  # along the push, from its start
        c = (rel * n).sum(1, keepdim=True)  # across it
        h, tau, f = self.width / 2, self.tau, self.front
        end = length + f  # the front face at the end of the push
        w = (torch.sigmoid((a + f) / tau) * torch.sigmoid((end - a) / tau)
             * torch.sigmoid((h - c) / tau) * torch.sigmoid((h + c) / tau))
        xy = z.means[:, :2] + w * (end - a) * t
        return z.replace(means=torch.cat([xy, z.means[:, 2:]], 1))
