"""Analytic primitives and exact ray intersection, vectorised over rays (numpy, float64).

Each primitive lives in its own local frame (axial shapes along local z) and
reports every *surface crossing* of a ray ``o + t d``: the ray parameter ``t``
of each point where the ray enters or leaves the solid, ``inf`` for none.  The
direction need not be unit length, so a ray mapped into the local frame by an
affine transform keeps its world parameter ``t``.  Semi-transparency needs all
crossings, not only the nearest; an opaque surface simply stops the ray.

Convex solids (sphere, box, rounded box, cylinder, capsule) have one interval
along a ray: [entry, exit].  A rounded box and a capsule are unions of convex
pieces (slabs, edge cylinders, corner spheres) whose union is convex, so their
interval is [min entry, max exit] over the pieces.  The torus is a quartic in
t, solved by bracketing: the quartic is monotone between the roots of its
derivative, the derivative between the roots of its second derivative (a
quadratic, closed form), and each monotone piece with a sign change holds
exactly one root, found by bisection and polished by Newton steps.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

INF = np.inf
EPS_T = 1e-9  # crossings at t <= EPS_T (behind or at the ray origin) are dropped
_TINY = 1e-200


def slab_interval(o: np.ndarray, d: np.ndarray, lo, hi) -> tuple[np.ndarray, np.ndarray]:
    """Ray vs axis-aligned box [lo, hi]: (t_near, t_far) [P] each; a miss has t_near > t_far.

    Per coordinate on 1-D columns: reductions over a length-3 last axis are slow in numpy.
    """
    t_near = np.full(len(o), -INF)
    t_far = np.full(len(o), INF)
    for k in range(3):
        dk = d[:, k]
        inv = 1.0 / np.where(np.abs(dk) < _TINY, _TINY, dk)
        a = (lo[k] - o[:, k]) * inv
        b = (hi[k] - o[:, k]) * inv
        np.maximum(t_near, np.minimum(a, b), out=t_near)
        np.minimum(t_far, np.maximum(a, b), out=t_far)
    return t_near, t_far


def _quadratic_interval(a, half_b, c) -> tuple[np.ndarray, np.ndarray]:
    """Roots of a t^2 + 2 half_b t + c = 0 as an interval (miss -> (inf, -inf)); a >= 0."""
    disc = half_b * half_b - a * c
    ok = (disc >= 0.0) & (a > 0.0)
    root = np.sqrt(np.where(ok, disc, 0.0))
    safe_a = np.where(ok, a, 1.0)
    return np.where(ok, (-half_b - root) / safe_a, INF), np.where(ok, (-half_b + root) / safe_a, -INF)


def _sphere_interval(o, d, centre, radius) -> tuple[np.ndarray, np.ndarray]:
    oc = o - centre
    return _quadratic_interval(np.einsum("pi,pi->p", d, d), np.einsum("pi,pi->p", oc, d),
                               np.einsum("pi,pi->p", oc, oc) - radius * radius)


def _cylinder_interval(o, d, centre, axis: int, radius: float, half_length: float):
    """Finite (capped) cylinder along a coordinate axis: infinite cylinder interval ∩ slab."""
    u, v = [i for i in range(3) if i != axis]
    oc = o - centre
    a = d[:, u] ** 2 + d[:, v] ** 2
    half_b = oc[:, u] * d[:, u] + oc[:, v] * d[:, v]
    c = oc[:, u] ** 2 + oc[:, v] ** 2 - radius * radius
    tn, tf = _quadratic_interval(a, half_b, c)
    parallel = a <= 1e-300  # a ray along the axis is inside the infinite cylinder or never
    tn = np.where(parallel, np.where(c <= 0.0, -INF, INF), tn)
    tf = np.where(parallel, np.where(c <= 0.0, INF, -INF), tf)
    dz = np.where(np.abs(d[:, axis]) < _TINY, _TINY, d[:, axis])
    s0 = (-half_length - oc[:, axis]) / dz
    s1 = (half_length - oc[:, axis]) / dz
    return np.maximum(tn, np.minimum(s0, s1)), np.minimum(tf, np.maximum(s0, s1))


def _union(intervals) -> tuple[np.ndarray, np.ndarray]:
    """Interval of a ray through a union of convex pieces whose union is convex."""
    entry = np.full(intervals[0][0].shape, INF)
    exit_ = np.full(intervals[0][0].shape, -INF)
    for tn, tf in intervals:
        hit = tn <= tf
        entry = np.where(hit, np.minimum(entry, tn), entry)
        exit_ = np.where(hit, np.maximum(exit_, tf), exit_)
    return entry, exit_


def _convex_crossings(tn, tf) -> np.ndarray:
    """(entry, exit) interval -> crossings [P, 2], keeping those in front of the origin."""
    hit = tn <= tf
    return np.stack([np.where(hit & (tn > EPS_T), tn, INF), np.where(hit & (tf > EPS_T), tf, INF)], axis=-1)


class Primitive:
    """A solid in its local frame."""

    max_crossings = 2

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Local axis-aligned bounds (lo, hi), [3] each."""
        raise NotImplementedError

    def crossings(self, o: np.ndarray, d: np.ndarray) -> np.ndarray:
        """o, d: [P, 3] local (d any length).  Returns t [P, max_crossings], ``inf`` for none."""
        raise NotImplementedError

    def normal(self, p: np.ndarray) -> np.ndarray:
        """Outward normal (any length) at surface points p [P, 3] (local)."""
        raise NotImplementedError


class Sphere(Primitive):
    def __init__(self, radius: float):
        self.radius = float(radius)

    def bounds(self):
        r = self.radius
        return np.full(3, -r), np.full(3, r)

    def crossings(self, o, d):
        return _convex_crossings(*_sphere_interval(o, d, np.zeros(3), self.radius))

    def normal(self, p):
        return p


class Box(Primitive):
    """An axis-aligned box of full extents ``size``, its edges optionally rounded with radius ``rounding``."""

    def __init__(self, size, rounding: float = 0.0):
        self.half = 0.5 * np.asarray(size, dtype=np.float64)
        self.rounding = float(rounding)
        self.inner = self.half - self.rounding  # the rounded box is {p : dist(p, inner box) <= rounding}

    def bounds(self):
        return -self.half, self.half.copy()

    def crossings(self, o, d):
        r, b = self.rounding, self.inner
        if r <= 0.0:
            return _convex_crossings(*slab_interval(o, d, -self.half, self.half))
        pieces = []
        for axis in range(3):  # the faces: the inner box grown by r along one axis
            grown = b.copy()
            grown[axis] += r
            pieces.append(slab_interval(o, d, -grown, grown))
        for axis in range(3):  # the 12 edges
            u, v = [i for i in range(3) if i != axis]
            for su in (-1.0, 1.0):
                for sv in (-1.0, 1.0):
                    centre = np.zeros(3)
                    centre[u], centre[v] = su * b[u], sv * b[v]
                    pieces.append(_cylinder_interval(o, d, centre, axis, r, b[axis]))
        for sx in (-1.0, 1.0):  # the 8 corners
            for sy in (-1.0, 1.0):
                for sz in (-1.0, 1.0):
                    pieces.append(_sphere_interval(o, d, np.array([sx, sy, sz]) * b, r))
        return _convex_crossings(*_union(pieces))

    def normal(self, p):
        if self.rounding > 0.0:
            return p - np.clip(p, -self.inner, self.inner)
        ratio = np.abs(p) / self.half
        axis = ratio.argmax(axis=-1)
        n = np.zeros_like(p)
        rows = np.arange(len(p))
        n[rows, axis] = np.sign(p[rows, axis])
        return n


class Cylinder(Primitive):
    """A capped cylinder along local z."""

    def __init__(self, radius: float, height: float):
        self.radius, self.half_height = float(radius), 0.5 * float(height)

    def bounds(self):
        r, h = self.radius, self.half_height
        return np.array([-r, -r, -h]), np.array([r, r, h])

    def crossings(self, o, d):
        return _convex_crossings(*_cylinder_interval(o, d, np.zeros(3), 2, self.radius, self.half_height))

    def normal(self, p):
        radial = np.hypot(p[:, 0], p[:, 1]) / self.radius
        cap = np.abs(p[:, 2]) / self.half_height >= radial
        n = np.stack([p[:, 0], p[:, 1], np.zeros(len(p))], axis=-1)
        n_cap = np.stack([np.zeros(len(p)), np.zeros(len(p)), np.sign(p[:, 2])], axis=-1)
        return np.where(cap[:, None], n_cap, n)


class Capsule(Primitive):
    """A segment along local z of length ``height``, swept by a sphere of ``radius``."""

    def __init__(self, radius: float, height: float):
        self.radius, self.half_height = float(radius), 0.5 * float(height)

    def bounds(self):
        r, h = self.radius, self.half_height
        return np.array([-r, -r, -h - r]), np.array([r, r, h + r])

    def crossings(self, o, d):
        r, h = self.radius, self.half_height
        pieces = [
            _cylinder_interval(o, d, np.zeros(3), 2, r, h),
            _sphere_interval(o, d, np.array([0.0, 0.0, -h]), r),
            _sphere_interval(o, d, np.array([0.0, 0.0, h]), r),
        ]
        return _convex_crossings(*_union(pieces))

    def normal(self, p):
        axis_point = np.zeros_like(p)
        axis_point[:, 2] = np.clip(p[:, 2], -self.half_height, self.half_height)
        return p - axis_point


class Disc(Primitive):
    """A zero-thickness disc in the local xy plane (normal +z); one crossing."""

    max_crossings = 1

    def __init__(self, radius: float):
        self.radius = float(radius)

    def bounds(self):
        r = self.radius
        return np.array([-r, -r, -1e-6]), np.array([r, r, 1e-6])

    def crossings(self, o, d):
        dz = d[:, 2]
        ok = np.abs(dz) > 1e-300
        t = np.where(ok, -o[:, 2] / np.where(ok, dz, 1.0), 0.0)
        x = o[:, 0] + t * d[:, 0]
        y = o[:, 1] + t * d[:, 1]
        hit = ok & (t > EPS_T) & (x * x + y * y <= self.radius**2)
        return np.where(hit, t, INF)[:, None]

    def normal(self, p):
        n = np.zeros_like(p)
        n[:, 2] = 1.0
        return n


class Torus(Primitive):
    """A ring torus around local z: centre-line radius ``major``, tube radius ``minor``."""

    max_crossings = 4
    bisection_steps = 26
    newton_steps = 3

    def __init__(self, major: float, minor: float):
        self.major, self.minor = float(major), float(minor)

    def bounds(self):
        e, r = self.major + self.minor, self.minor
        return np.array([-e, -e, -r]), np.array([e, e, r])

    def _coefficients(self, p0, u):
        """Quartic in x (distance along unit u from p0): x^4 + c3 x^3 + c2 x^2 + c1 x + c0."""
        big, small = self.major**2, self.minor**2
        k = np.einsum("pi,pi->p", p0, u)
        alpha = np.einsum("pi,pi->p", p0, p0) + big - small
        c3 = 4.0 * k
        c2 = 4.0 * k * k + 2.0 * alpha - 4.0 * big * (u[:, 0] ** 2 + u[:, 1] ** 2)
        c1 = 4.0 * k * alpha - 8.0 * big * (p0[:, 0] * u[:, 0] + p0[:, 1] * u[:, 1])
        c0 = alpha * alpha - 4.0 * big * (p0[:, 0] ** 2 + p0[:, 1] ** 2)
        return c3, c2, c1, c0

    @staticmethod
    def _bisect(fn, lo, hi, steps):
        """Root of fn in each [lo, hi] column where fn changes sign ([P, m]); others -> nan."""
        f_lo, f_hi = fn(lo), fn(hi)
        has = (f_lo * f_hi <= 0.0) & (hi > lo)
        negative_lo = f_lo < 0.0
        for _ in range(steps):
            mid = 0.5 * (lo + hi)
            go_right = (fn(mid) < 0.0) == negative_lo
            lo = np.where(go_right, mid, lo)
            hi = np.where(go_right, hi, mid)
        return np.where(has, 0.5 * (lo + hi), np.nan), lo, hi

    def crossings(self, o, d):
        out = np.full((len(o), 4), INF)
        lo_box, hi_box = self.bounds()
        # Padded so that the search interval starts and ends strictly outside the
        # torus: the tight box touches it, and a root on the interval's end is lost.
        pad = 1e-3 * (self.major + self.minor)
        tn, tf = slab_interval(o, d, lo_box - pad, hi_box + pad)
        tn = np.maximum(tn, 0.0)
        rows = np.nonzero(tn < tf)[0]
        if rows.size == 0:
            return out
        scale = np.linalg.norm(d[rows], axis=-1)
        u = d[rows] / scale[:, None]
        p0 = o[rows] + tn[rows, None] * d[rows]
        length = (tf[rows] - tn[rows]) * scale
        c3, c2, c1, c0 = (c[:, None] for c in self._coefficients(p0, u))

        def f(x):
            return (((x + c3) * x + c2) * x + c1) * x + c0

        def df(x):
            return ((4.0 * x + 3.0 * c3) * x + 2.0 * c2) * x + c1

        def ddf(x):
            return (12.0 * x + 6.0 * c3) * x + 2.0 * c2

        # Roots of f'' (closed form), then f' (bisection on monotone pieces), then f.
        L = length[:, None]
        disc = 36.0 * c3 * c3 - 96.0 * c2
        root = np.sqrt(np.maximum(disc, 0.0))
        r2 = np.where(disc > 0.0, np.concatenate([(-6.0 * c3 - root) / 24.0, (-6.0 * c3 + root) / 24.0], 1), L)
        r2 = np.sort(np.clip(r2, 0.0, L), axis=1)
        edges = np.concatenate([np.zeros_like(L), r2, L], axis=1)
        crit, _, _ = self._bisect(df, edges[:, :-1].copy(), edges[:, 1:].copy(), self.bisection_steps + 2)
        crit = np.sort(np.where(np.isnan(crit), L, crit), axis=1)
        edges = np.concatenate([np.zeros_like(L), crit, L], axis=1)
        lo, hi = edges[:, :-1].copy(), edges[:, 1:].copy()
        x, lo, hi = self._bisect(f, lo, hi, self.bisection_steps)
        found = ~np.isnan(x)
        x = np.where(found, x, 0.0)
        for _ in range(self.newton_steps):  # safeguarded: a step leaving the bracket is refused
            slope = df(x)
            step = np.where(np.abs(slope) > 1e-300, f(x) / np.where(slope == 0.0, 1.0, slope), 0.0)
            candidate = x - step
            x = np.where((candidate >= lo) & (candidate <= hi), candidate, x)
        t = tn[rows, None] + x / scale[:, None]
        out[rows] = np.where(found & (t > EPS_T), t, INF)
        return np.sort(out, axis=1)

    def normal(self, p):
        rho = np.maximum(np.hypot(p[:, 0], p[:, 1]), 1e-300)
        centre = np.stack([p[:, 0] / rho, p[:, 1] / rho, np.zeros(len(p))], axis=-1) * self.major
        return p - centre


def make_primitive(shape: str, params: dict) -> Primitive:
    if shape == "sphere":
        return Sphere(params["radius"])
    if shape == "box":
        return Box(params["size"], params.get("rounding", 0.0))
    if shape == "torus":
        return Torus(params["major_radius"], params["minor_radius"])
    if shape == "cylinder":
        return Cylinder(params["radius"], params["height"])
    if shape == "capsule":
        return Capsule(params["radius"], params["height"])
    if shape == "disc":
        return Disc(params["radius"])
    raise ValueError(f"unknown shape {shape!r}")


def rotation_matrix(degrees) -> np.ndarray:
    """Rotation about x, then y, then z (extrinsic), angles in degrees: [3, 3]."""
    ax, ay, az = (math.radians(a) for a in degrees)
    cx, sx, cy, sy, cz, sz = math.cos(ax), math.sin(ax), math.cos(ay), math.sin(ay), math.cos(az), math.sin(az)
    rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return rz @ ry @ rx


@dataclass
class Body:
    """A primitive placed in the world: x_world = R (S x_local) + position."""

    name: str
    primitive: Primitive
    material: str
    rotation: np.ndarray  # [3, 3]
    scale: np.ndarray  # [3]
    position: np.ndarray  # [3]

    def __post_init__(self):
        self.world_to_local = (self.rotation / self.scale[None, :]).T  # S^-1 R^T
        lo, hi = self.primitive.bounds()
        corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
        world = (corners * self.scale) @ self.rotation.T + self.position
        self.world_bounds = (world.min(axis=0), world.max(axis=0))

    def to_local(self, x: np.ndarray) -> np.ndarray:
        return (x - self.position) @ self.world_to_local.T

    def crossings(self, o: np.ndarray, d: np.ndarray) -> np.ndarray:
        """World rays [P, 3] -> world t of each crossing [P, k]."""
        return self.primitive.crossings(self.to_local(o), d @ self.world_to_local.T)

    def normal(self, x: np.ndarray) -> np.ndarray:
        """Unit outward world normals at world surface points [P, 3] (inverse-transpose rule)."""
        n = self.primitive.normal(self.to_local(x)) @ self.world_to_local
        return n / np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-300)

    def frame_coordinates(self, x: np.ndarray) -> np.ndarray:
        """World points in the object's rotated, translated but unscaled frame (for textures)."""
        return (x - self.position) @ self.rotation


def make_body(obj) -> Body:
    """An ``ObjectSpec`` -> a placed ``Body``."""
    return Body(
        name=obj.name,
        primitive=make_primitive(obj.shape, obj.params),
        material=obj.material,
        rotation=rotation_matrix(obj.rotation),
        scale=np.asarray(obj.scale, dtype=np.float64),
        position=np.asarray(obj.position, dtype=np.float64),
    )
