"""The in-memory scene every other part of the package consumes."""

from __future__ import annotations

from dataclasses import dataclass, field

from torch import Tensor

from moenerf.cameras import ndc_rays, rays_from_poses


@dataclass
class Split:
    """One split (train / val / test) of a scene.

    images:  [N, H, W, 3] float32 in [0, 1], already composited onto the scene background
    alphas:  [N, H, W]    float32 coverage from the RGBA source (1 where there was no alpha)
    c2w:     [N, 4, 4]    camera-to-world, OpenGL axes (x right, y up, looking down -z)
    focal:   pixels; the principal point is the image centre
    names:   the frames' ``file_path`` entries, for error messages and render file names
    principal: (cx, cy) in pixels; None is the image centre
    ndc_near:  None: rays in world space; a number: rays in NDC space with that near plane
               (forward-facing LLFF scenes; the scene's box is then the NDC box)
    """

    images: Tensor
    alphas: Tensor
    c2w: Tensor
    focal: float
    names: list[str]
    principal: tuple[float, float] | None = None
    ndc_near: float | None = None

    @property
    def num_images(self) -> int:
        return int(self.images.shape[0])

    @property
    def height(self) -> int:
        return int(self.images.shape[1])

    @property
    def width(self) -> int:
        return int(self.images.shape[2])

    def rays(self) -> tuple[Tensor, Tensor]:
        """All rays of the split: origins and unit directions, [N, H*W, 3] each."""
        origins, dirs = rays_from_poses(self.c2w, self.height, self.width, self.focal, self.principal)
        if self.ndc_near is not None:
            origins, dirs = ndc_rays(origins, dirs, self.height, self.width, self.focal, self.ndc_near)
        return origins, dirs


@dataclass
class Scene:
    """A scene ready for training and evaluation.

    aabb:        [2, 3] scene bounding box (min corner, max corner)
    near, far:   ray-depth bounds used together with the box clip
    background:  RGB the images were composited onto (white [1,1,1] or black [0,0,0])
    """

    name: str
    splits: dict[str, Split]
    aabb: Tensor
    near: float
    far: float
    background: tuple[float, float, float]
    meta: dict = field(default_factory=dict)

    def split(self, name: str) -> Split:
        if name not in self.splits:
            raise KeyError(f"scene {self.name!r} has no split {name!r} (has: {sorted(self.splits)})")
        return self.splits[name]
