"""Obstacles: the shapes a scenario keeps out of, and the operations every consumer needs.

Two convex shapes, frozen keyword-only dataclasses loaded from `[[scenario.obstacles]]`:
`Sphere` (the thesis's) and `Cylinder`, a vertical pillar capped at z_min and z_max (either
bound may be left out: None, unbounded that way). The paper scenario flies the plane z = 0,
where a pillar through it is a disc, as a sphere is.

Each shape gives, in one array namespace `xp` (numpy on the host, jax.numpy in traced code):
the signed distance of points (m, negative inside), the outward unit normal (the gradient of
the signed distance; a fixed `tie_break` direction where it is undefined), and the SCP's
keep-out half-space a . p >= b about a reference point, tangent to the obstacle (scaled by
1 / radius); on the host, the support function and the funnel's clearance of an ellipsoid.
Obstacles grown by a margin (`inflated`) keep their shape: a cylinder grows in radius and at
both caps by the margin, a superset of every point within the margin of it. `seen_from_slab`
leaves out a cap that points within a band of heights cannot reach (the planner's state box).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from types import ModuleType
from typing import Any, Literal

import numpy as np

Vec2 = tuple[float, float]
Vec3 = tuple[float, float, float]

DEGENERATE = 1e-9  # relative to the radius: a point this near a centre (axis) has no normal


def _config_error(message: str) -> Exception:
    from jaxscp.config import ConfigError  # config imports this module

    return ConfigError(message)


@dataclass(frozen=True, kw_only=True)
class Sphere:
    """A spherical obstacle."""

    center: Vec3  # m
    radius: float  # m

    def __post_init__(self) -> None:
        if not self.radius > 0:
            raise _config_error(f"radius: must be > 0, got {self.radius}")

    def inflated(self, margin: float) -> Sphere:
        """The sphere with its radius grown by `margin` (m)."""
        return dataclasses.replace(self, radius=self.radius + margin)

    def seen_from_slab(self, z_lo: float, z_hi: float) -> Sphere:
        """The sphere (its part within z_lo <= z <= z_hi is the sphere's own)."""
        return self

    def signed_distance(self, p: Any, xp: ModuleType = np) -> Any:
        """Signed distance (m) of points p (..., 3) to the surface, (...)."""
        return xp.linalg.norm(p - xp.asarray(self.center), axis=-1) - self.radius

    def no_normal(self, p: Any, xp: ModuleType = np) -> Any:
        """Whether points p (..., 3) sit on the centre, where the normal is the tie-break's."""
        return xp.linalg.norm(p - xp.asarray(self.center), axis=-1) < DEGENERATE * self.radius

    def normal(self, p: Any, tie_break: Any = (0.0, 1.0, 0.0), xp: ModuleType = np) -> Any:
        """Outward unit normal (..., 3) at points p (..., 3): from the centre to p; the unit
        vector `tie_break` (3,) at the centre."""
        diff = p - xp.asarray(self.center)
        dist = xp.linalg.norm(diff, axis=-1)
        degenerate = self.no_normal(p, xp)
        return xp.where(
            degenerate[..., None],
            xp.asarray(tie_break, dtype=diff.dtype),
            diff / xp.where(degenerate, 1.0, dist)[..., None],
        )

    def halfspace(
        self, p_ref: Any, tie_break: Any = (0.0, 1.0, 0.0), xp: ModuleType = np
    ) -> tuple[Any, Any]:
        """The keep-out half-space a . p >= b (a (..., 3), b (...)) linearised about p_ref
        (..., 3): the tangent plane at the surface point along the normal, scaled by 1 / R."""
        normal = self.normal(p_ref, tie_break, xp)
        center = xp.asarray(self.center)
        return normal / self.radius, 1.0 + normal @ center / self.radius

    def support(self, n: np.ndarray) -> float:
        """max over the sphere of n . q (m for a unit n)."""
        n = np.asarray(n, dtype=float)
        return float(n @ np.asarray(self.center) + self.radius * np.linalg.norm(n))

    def plane_gap(self, a: np.ndarray, p: np.ndarray) -> float:
        """How far (m) p lies beyond the sphere's supporting plane with unit normal a."""
        return float(np.asarray(a) @ (np.asarray(p) - np.asarray(self.center))) - self.radius

    def gap(self, p: np.ndarray) -> tuple[np.ndarray, float]:
        """(outward unit normal (3,), signed distance) at a point p (3,) off the centre."""
        diff = np.asarray(p, dtype=float) - np.asarray(self.center)
        dist = float(np.linalg.norm(diff))
        return diff / max(dist, 1e-12), dist - self.radius

    def ellipsoid_clearance(
        self, p: np.ndarray, M: np.ndarray, W: np.ndarray | None = None, rho: float = 0.0
    ) -> float:
        """A lower bound (m) on the distance to the set p + {x : x' M^-1 x <= 1} + rho W B
        (B the unit ball), by the support function (`support_clearance`)."""
        return support_clearance(self, p, M, W, rho)


@dataclass(frozen=True, kw_only=True)
class Cylinder:
    """A vertical pillar: the disc of `radius` about `center` (x, y), from z_min up to z_max;
    a bound left out (None) is unbounded that way."""

    center: Vec2  # m, (x, y) of the axis
    radius: float  # m
    z_min: float | None = None  # m, bottom cap; left out (None): unbounded below
    z_max: float | None = None  # m, top cap; left out (None): unbounded above
    shape: Literal["cylinder"] = dataclasses.field(default="cylinder", init=False)

    def __post_init__(self) -> None:
        if not self.radius > 0:
            raise _config_error(f"radius: must be > 0, got {self.radius}")
        for name in ("z_min", "z_max"):
            z = getattr(self, name)
            if z is not None and not math.isfinite(z):
                raise _config_error(f"{name}: must be finite (leave it out if unbounded)")
        if self.z_min is not None and self.z_max is not None and not self.z_min < self.z_max:
            raise _config_error(f"z_min: must be below z_max, got {self.z_min} >= {self.z_max}")

    @property
    def z_range(self) -> tuple[float, float]:
        """(bottom, top) in m, +-inf where unbounded."""
        lo = -math.inf if self.z_min is None else float(self.z_min)
        hi = math.inf if self.z_max is None else float(self.z_max)
        return lo, hi

    def inflated(self, margin: float) -> Cylinder:
        """The pillar grown by `margin` (m) in radius and at both caps."""
        grow = {k: None if z is None else z + s * margin for k, z, s in self._caps()}
        return dataclasses.replace(self, radius=self.radius + margin, **grow)

    def seen_from_slab(self, z_lo: float, z_hi: float) -> Cylinder:
        """The pillar as points with z_lo <= z <= z_hi (m) meet it: a cap beyond that range
        left out (the part within the slab is the same), so that the linearisation never
        pushes such points towards a cap they cannot reach (a planar flight inside a pillar
        leaves it sideways)."""
        drop = {}
        if self.z_max is not None and z_hi < self.z_max:
            drop["z_max"] = None
        if self.z_min is not None and z_lo > self.z_min:
            drop["z_min"] = None
        return dataclasses.replace(self, **drop) if drop else self

    def _caps(self):
        return (("z_min", self.z_min, -1.0), ("z_max", self.z_max, 1.0))

    def _parts(self, p: Any, xp: ModuleType):
        """Horizontal offset (dx, dy), its length, the side and cap distances (dr, dz) and
        whether the top cap is the nearer one."""
        lo, hi = self.z_range
        dx, dy = p[..., 0] - self.center[0], p[..., 1] - self.center[1]
        rho = xp.sqrt(dx * dx + dy * dy)
        above, below = p[..., 2] - hi, lo - p[..., 2]
        up = above >= below
        return dx, dy, rho, rho - self.radius, xp.where(up, above, below), up

    def signed_distance(self, p: Any, xp: ModuleType = np) -> Any:
        """Signed distance (m) of points p (..., 3) to the surface, (...): exact, the rim
        included."""
        _, _, _, dr, dz, _ = self._parts(p, xp)
        n2 = xp.maximum(dr, 0.0) ** 2 + xp.maximum(dz, 0.0) ** 2
        positive = n2 > 0  # the square root kept off 0, where its derivative is not finite
        outside = xp.where(positive, xp.sqrt(xp.where(positive, n2, 1.0)), 0.0)
        return xp.minimum(xp.maximum(dr, dz), 0.0) + outside

    def no_normal(self, p: Any, xp: ModuleType = np) -> Any:
        """Whether points p (..., 3) sit on the axis, where the radial direction is the
        tie-break's."""
        return self._parts(p, xp)[2] < DEGENERATE * self.radius

    def normal(self, p: Any, tie_break: Any = (0.0, 1.0, 0.0), xp: ModuleType = np) -> Any:
        """Outward unit normal (..., 3) at points p (..., 3), the gradient of the signed
        distance: radial beside the side, vertical over a cap, between the two beyond the rim;
        inside, that of the nearer face. On the axis the horizontal part of `tie_break`
        (3,) stands in for the radial direction (+x if it has none)."""
        dx, dy, rho, dr, dz, up = self._parts(p, xp)
        t = xp.asarray(tie_break, dtype=float)[:2]
        tn = xp.linalg.norm(t)
        t = xp.where(tn > 0, t / xp.where(tn > 0, tn, 1.0), xp.asarray([1.0, 0.0]))
        degenerate = self.no_normal(p, xp)
        safe = xp.where(degenerate, 1.0, rho)
        ex = xp.where(degenerate, t[0], dx / safe)
        ey = xp.where(degenerate, t[1], dy / safe)
        ez = xp.where(up, 1.0, -1.0)
        wr, wz = xp.maximum(dr, 0.0), xp.maximum(dz, 0.0)
        norm = xp.sqrt(wr * wr + wz * wz)
        outside = norm > 0
        side = dr >= dz  # inside (or on the surface): the nearer face
        wr = xp.where(outside, wr / xp.where(outside, norm, 1.0), xp.where(side, 1.0, 0.0))
        wz = xp.where(outside, wz / xp.where(outside, norm, 1.0), xp.where(side, 0.0, 1.0))
        return xp.stack([wr * ex, wr * ey, wz * ez], axis=-1)

    def halfspace(
        self, p_ref: Any, tie_break: Any = (0.0, 1.0, 0.0), xp: ModuleType = np
    ) -> tuple[Any, Any]:
        """The keep-out half-space a . p >= b (a (..., 3), b (...)) linearised about p_ref
        (..., 3): sd(p_ref) + n . (p - p_ref) >= 0, the plane tangent to the pillar at its point
        nearest p_ref (the nearest face's plane from inside), scaled by 1 / R."""
        normal = self.normal(p_ref, tie_break, xp)
        offset = xp.sum(normal * p_ref, axis=-1) - self.signed_distance(p_ref, xp)
        return normal / self.radius, offset / self.radius

    def support(self, n: np.ndarray) -> float:
        """max over the pillar of n . q (m for a unit n; inf along an unbounded axis)."""
        n = np.asarray(n, dtype=float)
        lo, hi = self.z_range
        cap = 0.0 if n[2] == 0 else max(n[2] * lo, n[2] * hi)
        return float(n[:2] @ np.asarray(self.center) + self.radius * np.linalg.norm(n[:2]) + cap)

    def plane_gap(self, a: np.ndarray, p: np.ndarray) -> float:
        """How far (m) p lies beyond the pillar's supporting plane with unit normal a."""
        return float(np.asarray(a) @ np.asarray(p)) - self.support(a)

    def gap(self, p: np.ndarray) -> tuple[np.ndarray, float]:
        """(outward unit normal (3,), signed distance) at a point p (3,)."""
        p = np.asarray(p, dtype=float)
        return self.normal(p), float(self.signed_distance(p))

    def ellipsoid_clearance(
        self, p: np.ndarray, M: np.ndarray, W: np.ndarray | None = None, rho: float = 0.0
    ) -> float:
        """A lower bound (m) on the distance to the set p + {x : x' M^-1 x <= 1} + rho W B
        (B the unit ball), by the support function (`support_clearance`)."""
        return support_clearance(self, p, M, W, rho)


Obstacle = Sphere | Cylinder
SHAPES: dict[str, type] = {"sphere": Sphere, "cylinder": Cylinder}  # `shape` key -> class


def tie_break_normal(direction: Any, tangent: Any, xp: ModuleType = np) -> Any:
    """Unit push-out direction (3,) used where a reference point sits exactly on a sphere's
    centre: `direction` (3,) with its component along the path `tangent` (3,) removed (a unit
    vector orthogonal to the tangent if nothing is left)."""
    d, t = xp.asarray(direction, dtype=float), xp.asarray(tangent, dtype=float)
    tn = xp.linalg.norm(t)
    t = t / xp.where(tn > 0, tn, 1.0)
    d = xp.where(tn > 0, d - (d @ t) * t, d)
    alt = xp.where(
        xp.abs(t[2]) < 0.9, xp.cross(t, xp.asarray([0.0, 0.0, 1.0])), xp.cross(t, xp.eye(3)[0])
    )
    d = xp.where(xp.linalg.norm(d) < 1e-12, alt, d)
    return d / xp.linalg.norm(d)


def horizontal_tie_break(direction: Any, tangent: Any, xp: ModuleType = np) -> Any:
    """Unit horizontal push-out direction used where a reference point sits on a cylinder's
    axis: `tie_break_normal` of the horizontal parts of `direction` and the path tangent (+x if
    both vanish)."""
    d = xp.asarray([direction[0], direction[1], 0.0], dtype=float)
    t = xp.asarray(tangent, dtype=float) * xp.asarray([1.0, 1.0, 0.0])
    none = (xp.linalg.norm(d) == 0) & (xp.linalg.norm(t) == 0)
    safe = xp.where(none, xp.asarray([1.0, 0.0, 0.0]), d)  # keeps the unused branch finite
    return xp.where(none, xp.asarray([1.0, 0.0, 0.0]), tie_break_normal(safe, t, xp))


def separation(
    obstacle: Obstacle, p: np.ndarray, M: np.ndarray, W: np.ndarray | None, rho: float, n
) -> float:
    """The separation (m) along the direction n (3,) of the set p + {x' M^-1 x <= 1} + rho W B
    from the obstacle: min over the set of n . x less max over the obstacle, over |n|; a lower
    bound on their distance for every n != 0 (<= 0 where they may touch)."""
    n = np.asarray(n, dtype=float)
    size = float(np.linalg.norm(n))
    if not size > 0:
        return -math.inf
    n = n / size
    reach = math.sqrt(max(float(n @ M @ n), 0.0))
    if W is not None and rho > 0:
        reach += rho * float(np.linalg.norm(np.asarray(W).T @ n))
    return float(n @ np.asarray(p, dtype=float)) - reach - obstacle.support(n)


def support_clearance(
    obstacle: Obstacle, p: np.ndarray, M: np.ndarray, W: np.ndarray | None = None, rho: float = 0.0
) -> float:
    """A lower bound (m) on the distance from the set p + {x : x' M^-1 x <= 1} + rho W B to the
    obstacle: the best `separation` over directions, searched from the obstacle's normal at p
    (the distance itself, for disjoint convex sets, is the maximum over directions)."""
    import scipy.optimize

    n0, _ = obstacle.gap(p)
    start = separation(obstacle, p, M, W, rho, n0)
    res = scipy.optimize.minimize(
        lambda n: -separation(obstacle, p, M, W, rho, n),
        n0,
        method="Nelder-Mead",
        options=dict(xatol=1e-10, fatol=1e-12, maxiter=400),
    )
    best = -float(res.fun) if np.isfinite(res.fun) else -math.inf
    return max(start, best)


def obstacle_from_mapping(data: Any, path: str) -> Obstacle:
    """An obstacle from a `[[scenario.obstacles]]` table: `shape` ('sphere', the default, or
    'cylinder') picks the class; ConfigError naming the field otherwise."""
    from collections.abc import Mapping

    from jaxscp.config import ConfigError, from_mapping

    if not isinstance(data, Mapping):
        raise ConfigError(f"{path}: expected a table, got {type(data).__name__}")
    data = dict(data)
    shape = data.pop("shape", "sphere")
    if shape not in SHAPES:
        known = ", ".join(map(repr, SHAPES))
        raise ConfigError(f"{path}.shape: must be one of {known}, got {shape!r}")
    return from_mapping(SHAPES[shape], data, path)


__all__ = [
    "Cylinder",
    "Obstacle",
    "SHAPES",
    "Sphere",
    "obstacle_from_mapping",
    "separation",
    "support_clearance",
    "tie_break_normal",
    "horizontal_tie_break",
]
