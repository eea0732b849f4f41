"""Tiny in-memory scenes for unit tests: ground truth rendered from an analytic field
through the package's own renderer, so no simulator or files are needed."""

from __future__ import annotations

import math

import torch

from moenerf.data.scene import Scene, Split
from moenerf.fields.base import Field
from moenerf.render import RenderSettings, render_image

AABB = [[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]]


class StripedBall(Field):
    """A ball of density 30 with colour stripes along x (some detail for a grid to learn)."""

    family = "test-striped-ball"

    def __init__(self):
        super().__init__(AABB)

    def density(self, x):
        return (x.norm(dim=-1) < 0.6).to(x.dtype) * 30.0

    def forward(self, x, d):
        stripes = 0.5 + 0.4 * torch.sin(6.0 * x[:, :1])
        rgb = torch.cat([stripes, 0.5 + 0.3 * x[:, 1:2], 1 - stripes], dim=-1).clamp(0, 1)
        return rgb, self.density(x)

    def resolution(self):
        return {"voxel_grid": [128, 128, 128]}


def look_at(eye: torch.Tensor) -> torch.Tensor:
    """OpenGL camera-to-world looking at the origin, world z up."""
    forward = -eye / eye.norm()
    up = torch.tensor([0.0, 0.0, 1.0])
    right = torch.linalg.cross(forward, up)
    right = right / right.norm()
    true_up = torch.linalg.cross(right, forward)
    c2w = torch.eye(4)
    c2w[:3, 0], c2w[:3, 1], c2w[:3, 2], c2w[:3, 3] = right, true_up, -forward, eye
    return c2w


def orbit(n: int, radius: float = 3.0, elevation_deg: float = 25.0, phase: float = 0.0) -> torch.Tensor:
    poses = []
    for i in range(n):
        az = 2 * math.pi * i / n + phase
        el = math.radians(elevation_deg + 15 * math.sin(3 * az))
        eye = radius * torch.tensor([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
        poses.append(look_at(eye))
    return torch.stack(poses)


def make_scene(n_train: int = 8, n_test: int = 2, size: int = 16, truth: Field | None = None) -> Scene:
    truth = truth or StripedBall()
    focal = 0.5 * size / math.tan(0.5 * 0.7)
    settings = RenderSettings(step_size=0.01, near=0.5, far=6.0, background=(1.0, 1.0, 1.0), skip_threshold=0.0)
    splits = {}
    for name, n, phase in (("train", n_train, 0.0), ("val", n_test, 0.37), ("test", n_test, 0.71)):
        c2w = orbit(n, phase=phase)
        split = Split(torch.zeros(n, size, size, 3), torch.ones(n, size, size), c2w, focal, [f"./{name}/r_{i}" for i in range(n)])
        o, d = split.rays()
        for i in range(n):
            out = render_image(truth, o[i], d[i], settings)
            split.images[i] = out["rgb"].reshape(size, size, 3)
            split.alphas[i] = out["opacity"].reshape(size, size)
        splits[name] = split
    return Scene("striped-ball", splits, torch.tensor(AABB), 0.5, 6.0, (1.0, 1.0, 1.0))
