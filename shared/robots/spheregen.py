"""Collision spheres fitted to a URDF's collision geometry, not placed by hand.

The rule :func:`fit_spheres` follows for every link with collision geometry, and
:func:`measure` checks on any set of spheres:

- **inside**: every sphere lies inside one piece of the link's geometry (its radius is its
  centre's exact distance to that piece's surface: analytic for primitives, coal's for meshes);
- **covered**: every surface sample of the link lies within ``margin_m`` of some sphere
  (``|p - c| - r <= margin_m``), so every surface point lies within ``margin_m`` plus the
  samples' spacing (``LinkFit.spacing_m``); surfaces inside another piece of the link do not count;
- **bounded**: at most ``max_per_link`` spheres per link. A link the bound cannot cover at the
  margin is reported with its worst gap, never hidden (``LinkFit.covered``).

How: surface points are sampled by area over every piece (box, sphere, cylinder, capsule,
triangle mesh) in the link's frame; candidate centres are those points moved inward along their
normals by a range of depths and kept where they are inside (exact tests for primitives, the
winding number for meshes); each candidate is as large as fits; a greedy set cover picks the
candidate that covers the most uncovered points until all are covered or the bound is reached.
Sampling is seeded, so a URDF always gives the same spheres. :func:`fit_urdf_cached` keeps the
result under the content hash of the URDF, its meshes and the settings.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from bunny.errors import BunnyError, InternalError

from .robotfile import Part, Robot
from .spheres import Sphere

#: Bumped when the algorithm changes what it outputs (part of the cache key).
GENERATOR_VERSION = 1


class SphereFitError(BunnyError, ValueError):
    """A URDF whose collision geometry cannot be fitted; the message names the file and link."""


@dataclass(frozen=True)
class FitSettings:
    #: Inside-spheres leave sharp edges uncovered: a box corner is within ``margin_m`` of a
    #: sphere in the corner only if that sphere's radius is at most 1.37 ``margin_m``.
    margin_m: float = 0.02
    max_per_link: int = 16
    #: Surface samples per square metre (capped per link by ``max_samples``).
    samples_per_m2: float = 250_000.0
    min_samples: int = 400
    max_samples: int = 4000
    seed: int = 0


@dataclass(frozen=True)
class LinkFit:
    """What the fit achieved on one link (lengths in metres)."""

    link: str
    spheres: int
    #: The largest ``|p - c| - r`` over the link's surface samples: <= margin when covered.
    worst_gap_m: float
    covered: bool
    #: The surface sampling's resolution (the coverage is measured at the samples).
    spacing_m: float
    samples: int


@dataclass(frozen=True)
class _Piece:
    kind: str  # box | sphere | cylinder | capsule | mesh
    T_link_piece: np.ndarray  # (4, 4)
    params: tuple[float, ...]
    vertices: np.ndarray | None = None  # mesh: (V, 3) in the piece frame
    triangles: np.ndarray | None = None  # mesh: (F, 3)
    geometry: Any = None  # mesh: its coal BVH (exact distances)

    def mesh(self) -> tuple[np.ndarray, np.ndarray]:
        if self.vertices is None or self.triangles is None:
            raise InternalError(f"a {self.kind} piece has no triangles")
        return self.vertices, self.triangles

    def area(self) -> float:
        if self.kind == "box":
            a, b, c = (2 * x for x in self.params)
            return 2 * (a * b + b * c + a * c)
        if self.kind == "sphere":
            return 4 * np.pi * self.params[0] ** 2
        if self.kind in ("cylinder", "capsule"):
            r, hl = self.params
            ends = 2 * np.pi * r * r if self.kind == "cylinder" else 4 * np.pi * r * r
            return 2 * np.pi * r * 2 * hl + ends
        return float(_triangle_areas(*self.mesh()).sum())

    # -- sampling (points and outward normals, in the piece frame)
    def sample(self, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        if self.kind == "box":
            h = np.asarray(self.params)
            areas = np.array([h[1] * h[2], h[1] * h[2], h[0] * h[2], h[0] * h[2], h[0] * h[1], h[0] * h[1]])
            face = rng.choice(6, size=n, p=areas / areas.sum())
            axis, sign = face // 2, np.where(face % 2 == 0, 1.0, -1.0)
            p = rng.uniform(-1, 1, size=(n, 3)) * h
            p[np.arange(n), axis] = sign * h[axis]
            normals = np.zeros((n, 3))
            normals[np.arange(n), axis] = sign
            return p, normals
        if self.kind == "sphere":
            d = _unit(rng.normal(size=(n, 3)))
            return d * self.params[0], d
        if self.kind in ("cylinder", "capsule"):
            r, hl = self.params
            side = 2 * np.pi * r * 2 * hl
            ends = 2 * np.pi * r * r if self.kind == "cylinder" else 4 * np.pi * r * r
            on_side = rng.uniform(size=n) < side / (side + ends)
            theta = rng.uniform(0, 2 * np.pi, size=n)
            p = np.column_stack([r * np.cos(theta), r * np.sin(theta), rng.uniform(-hl, hl, size=n)])
            normals = np.column_stack([np.cos(theta), np.sin(theta), np.zeros(n)])
            ends_idx = np.flatnonzero(~on_side)
            top = np.where(rng.uniform(size=len(ends_idx)) < 0.5, 1.0, -1.0)
            if self.kind == "cylinder":
                rho = r * np.sqrt(rng.uniform(size=len(ends_idx)))
                p[ends_idx, 0] *= rho / r
                p[ends_idx, 1] *= rho / r
                p[ends_idx, 2] = top * hl
                normals[ends_idx] = np.column_stack([np.zeros_like(top), np.zeros_like(top), top])
            else:
                d = _unit(rng.normal(size=(len(ends_idx), 3)))
                d[:, 2] = np.abs(d[:, 2]) * top
                p[ends_idx] = d * r + np.column_stack([np.zeros_like(top), np.zeros_like(top), top * hl])
                normals[ends_idx] = d
            return p, normals
        V, F = self.mesh()
        areas = _triangle_areas(V, F)
        tri = rng.choice(len(F), size=n, p=areas / areas.sum())
        u, v = rng.uniform(size=n), rng.uniform(size=n)
        flip = u + v > 1
        u[flip], v[flip] = 1 - u[flip], 1 - v[flip]
        a, b, c = V[F[tri, 0]], V[F[tri, 1]], V[F[tri, 2]]
        p = a + u[:, None] * (b - a) + v[:, None] * (c - a)
        return p, _unit(np.cross(b - a, c - a))

    # -- depth inside (points in the piece frame): the distance to the surface, <= 0 outside
    def depth(self, x: np.ndarray) -> np.ndarray:
        if self.kind == "box":
            return (np.asarray(self.params) - np.abs(x)).min(axis=1)
        if self.kind == "sphere":
            return self.params[0] - np.linalg.norm(x, axis=1)
        if self.kind == "cylinder":
            r, hl = self.params
            return np.minimum(r - np.hypot(x[:, 0], x[:, 1]), hl - np.abs(x[:, 2]))
        if self.kind == "capsule":
            r, hl = self.params
            z = np.clip(x[:, 2], -hl, hl)
            return r - np.linalg.norm(x - np.column_stack([np.zeros_like(z), np.zeros_like(z), z]), axis=1)
        out = np.zeros(len(x))
        inside = np.flatnonzero(_winding_number(*self.mesh(), x) > 0.5)
        if len(inside):
            import coal

            point, request, result, identity = coal.Sphere(1e-9), coal.DistanceRequest(), coal.DistanceResult(), \
                coal.Transform3s()
            for i in inside:  # a point inside a closed mesh: its distance to the nearest triangle
                result.clear()
                out[i] = coal.distance(point, coal.Transform3s(np.eye(3), x[i]), self.geometry, identity,
                                       request, result)
        return out

    def inside(self, x: np.ndarray) -> np.ndarray:
        if self.kind == "mesh":
            return _winding_number(*self.mesh(), x) > 0.5
        return self.depth(x) >= 0


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.maximum(np.linalg.norm(v, axis=1, keepdims=True), 1e-18)


def _triangle_areas(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    return 0.5 * np.linalg.norm(np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]]), axis=1)


def _winding_number(V: np.ndarray, F: np.ndarray, x: np.ndarray, chunk: int = 64) -> np.ndarray:
    """Generalised winding number of a triangle mesh at points ``x`` (about 1 inside, 0 outside;
    robust to small holes and to either orientation of the whole mesh)."""
    out = np.zeros(len(x))
    # Outside the mesh's bounding box the winding number of a closed mesh is 0: only the points
    # within it are summed over the triangles (the fit's candidates mostly are not).
    near = np.flatnonzero(np.all((x >= V.min(axis=0)) & (x <= V.max(axis=0)), axis=1))
    A, B, C = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    for i in range(0, len(near), chunk):
        xi = x[near[i:i + chunk], None]
        a, b, c = A[None] - xi, B[None] - xi, C[None] - xi
        la, lb, lc = (np.sqrt(np.einsum("ijk,ijk->ij", v, v)) for v in (a, b, c))
        det = np.einsum("ijk,ijk->ij", a, np.cross(b, c))
        den = la * lb * lc + np.einsum("ijk,ijk->ij", a, b) * lc + np.einsum("ijk,ijk->ij", b, c) * la \
            + np.einsum("ijk,ijk->ij", c, a) * lb
        out[near[i:i + chunk]] = np.arctan2(det, den).sum(axis=1) / (2 * np.pi)
    return np.abs(out)


# --------------------------------------------------------------------------- the URDF's geometry
def collision_pieces(urdf: Path) -> dict[str, list[_Piece]]:
    """Every link's collision pieces, in the link's frame (Pinocchio's URDF and mesh loaders;
    relative mesh paths resolve against the URDF's folder)."""
    return _pieces(Path(urdf), *_load(Path(urdf)))


def _load(urdf: Path) -> tuple[Any, Any]:
    """(Pinocchio model, collision GeometryModel) of ``urdf``."""
    import pinocchio as pin

    try:
        model = pin.buildModelFromUrdf(str(urdf))
        geoms = pin.buildGeomFromUrdf(model, str(urdf), pin.GeometryType.COLLISION, package_dirs=[str(urdf.parent)])
    except (ValueError, RuntimeError) as exc:
        raise SphereFitError(f"{urdf}: cannot load the URDF or its collision meshes: {exc}") from exc
    return model, geoms


def _pieces(urdf: Path, model: Any, geoms: Any) -> dict[str, list[_Piece]]:
    out: dict[str, list[_Piece]] = {}
    for g in geoms.geometryObjects:
        frame = model.frames[g.parentFrame]
        T = (frame.placement.inverse() * g.placement).homogeneous
        out.setdefault(frame.name, []).append(_piece(g.geometry, T, f"{urdf}: link {frame.name}"))
    return out


def _piece(geo: Any, T: np.ndarray, where: str) -> _Piece:
    kind = type(geo).__name__
    if kind == "Box":
        return _Piece("box", T, tuple(float(h) for h in geo.halfSide))
    if kind == "Sphere":
        return _Piece("sphere", T, (float(geo.radius),))
    if kind == "Cylinder":
        return _Piece("cylinder", T, (float(geo.radius), float(geo.halfLength)))
    if kind == "Capsule":
        return _Piece("capsule", T, (float(geo.radius), float(geo.halfLength)))
    if kind.startswith("BVHModel"):
        V = np.asarray(geo.vertices(), dtype=float)
        F = np.array([[t[0], t[1], t[2]] for t in map(geo.tri_indices, range(geo.num_tris))], dtype=np.int64)
        if len(F) == 0:
            raise SphereFitError(f"{where}: an empty collision mesh")
        return _Piece("mesh", T, (), V, F, geo)
    raise SphereFitError(f"{where}: unsupported collision geometry {kind} (box, sphere, cylinder, capsule, mesh)")


# --------------------------------------------------------------------------- the fit
def _link_surface(pieces: list[_Piece], s: FitSettings,
                  rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, float]:
    """Surface samples (points, outward normals) of a link in its frame, without the surfaces
    that lie inside another of its pieces; and the sampling's resolution."""
    area = sum(p.area() for p in pieces)
    n_total = min(max(int(area * s.samples_per_m2), s.min_samples), s.max_samples)
    pts, nrm = [], []
    for i, piece in enumerate(pieces):
        n = max(8, round(n_total * piece.area() / area))
        p, normals = piece.sample(n, rng)
        R, t = piece.T_link_piece[:3, :3], piece.T_link_piece[:3, 3]
        p_link, n_link = p @ R.T + t, normals @ R.T
        probe = p_link + 1e-3 * n_link  # just outside this piece: inside another one means internal
        internal = np.zeros(len(p_link), dtype=bool)
        for j, other in enumerate(pieces):
            if j != i:
                internal |= other.inside(_to_piece(other, probe))
        pts.append(p_link[~internal])
        nrm.append(n_link[~internal])
    points = np.concatenate(pts)
    return points, np.concatenate(nrm), float(np.sqrt(area / max(n_total, 1)))


def _to_piece(piece: _Piece, x_link: np.ndarray) -> np.ndarray:
    R, t = piece.T_link_piece[:3, :3], piece.T_link_piece[:3, 3]
    return (x_link - t) @ R


def fit_link(link: str, pieces: list[_Piece], settings: FitSettings = FitSettings()) -> tuple[list[Sphere], LinkFit]:
    """Spheres for one link by the module's rule, and what they achieve."""
    rng = np.random.default_rng(settings.seed)
    points, normals, spacing = _link_surface(pieces, settings, rng)
    extent = float(np.ptp(points, axis=0).max())
    depths = np.geomspace(1e-3, max(extent / 2, 2e-3), 10)
    seeds = rng.choice(len(points), size=min(len(points), 240), replace=False)
    inward = (points[seeds, None, :] - normals[seeds, None, :] * depths[None, :, None]).reshape(-1, 3)
    # and a grid through the volume: the centres near edges and corners that inward steps miss
    lo, hi = points.min(axis=0), points.max(axis=0)
    step = max(settings.margin_m, extent / 30)
    axes = [np.arange(a + step / 2, b, step) if b - a > step else np.array([(a + b) / 2])
            for a, b in zip(lo, hi, strict=True)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    centres = np.concatenate([inward, grid])
    # a sphere inside one of the link's pieces, as large as that piece allows (exact depths)
    radii = np.max([piece.depth(_to_piece(piece, centres)) for piece in pieces], axis=0)
    keep = radii > 1e-3
    centres, radii = centres[keep], radii[keep]
    if len(centres) == 0:
        raise SphereFitError(f"link {link}: no sphere of 1 mm or more fits inside its collision geometry")
    gap = np.sqrt(((points[None] - centres[:, None]) ** 2).sum(axis=2)) - radii[:, None]  # (K, N)
    covers = gap <= settings.margin_m
    uncovered = np.ones(len(points), dtype=bool)
    chosen: list[int] = []
    best_gap = np.full(len(points), np.inf)
    # Each step serves the surface point farthest from the spheres so far (corners and edges
    # first, the way a k-centre cover does): of the candidates that cover it, the one that covers
    # the most points still uncovered. Plain most-points-first leaves the corners to the end.
    while uncovered.any() and len(chosen) < settings.max_per_link:
        farthest = int(np.argmax(np.where(uncovered, best_gap, -np.inf)))
        able = np.flatnonzero(covers[:, farthest])
        if len(able) == 0:  # no candidate reaches it: the gap is reported
            uncovered[farthest] = False
            continue
        gain = (covers[able] & uncovered).sum(axis=1)
        pick = int(able[np.argmax(gain + 1e-6 * radii[able])])  # ties: the larger sphere
        chosen.append(pick)
        uncovered &= ~covers[pick]
        best_gap = np.minimum(best_gap, gap[pick])
    worst = float(gap[chosen].min(axis=0).max()) if chosen else float("inf")
    spheres = [Sphere(link, (float(c[0]), float(c[1]), float(c[2])), float(r))
               for c, r in zip(centres[chosen], radii[chosen], strict=True)]
    return spheres, LinkFit(link, len(spheres), worst, worst <= settings.margin_m, spacing, len(points))


def measure(spheres: list[Sphere], pieces: dict[str, list[_Piece]],
            settings: FitSettings = FitSettings()) -> dict[str, LinkFit]:
    """The rule's numbers for any spheres (hand-placed ones too) on the same geometry."""
    rng = np.random.default_rng(settings.seed)
    out = {}
    for link, link_pieces in pieces.items():
        points, _, spacing = _link_surface(link_pieces, settings, rng)
        own = [s for s in spheres if s.link == link]
        if own:
            c = np.array([s.center_m for s in own])
            r = np.array([s.radius_m for s in own])
            worst = float((np.sqrt(((points[None] - c[:, None]) ** 2).sum(axis=2)) - r[:, None]).min(axis=0).max())
        else:
            worst = float("inf")
        out[link] = LinkFit(link, len(own), worst, worst <= settings.margin_m, spacing, len(points))
    return out


def fit_urdf(urdf: Path, settings: FitSettings = FitSettings()) -> tuple[list[Sphere], list[LinkFit]]:
    return _fit(collision_pieces(urdf), settings)


def _fit(pieces: dict[str, list[_Piece]], settings: FitSettings) -> tuple[list[Sphere], list[LinkFit]]:
    spheres: list[Sphere] = []
    fits = []
    for link, link_pieces in pieces.items():
        s, fit = fit_link(link, link_pieces, settings)
        spheres += s
        fits.append(fit)
    return spheres, fits


# --------------------------------------------------------------------------- the cache
def content_key(urdf: Path, settings: FitSettings) -> str:
    """Hash of the URDF, every mesh its collision geometry loads, the settings and the version."""
    return _key(Path(urdf), _load(Path(urdf))[1], settings)


def _key(urdf: Path, geoms: Any, settings: FitSettings) -> str:
    h = hashlib.sha256()
    h.update(urdf.read_bytes())
    for path in sorted({g.meshPath for g in geoms.geometryObjects if g.meshPath and os.path.isfile(g.meshPath)}):
        h.update(Path(path).read_bytes())
    h.update(json.dumps([GENERATOR_VERSION, asdict(settings)], sort_keys=True).encode())
    return h.hexdigest()[:24]


def fit_urdf_cached(urdf: Path, settings: FitSettings = FitSettings(),
                    cache_dir: Path | None = None) -> tuple[list[Sphere], list[LinkFit], bool]:
    """:func:`fit_urdf`, kept under the content hash; the last value says whether it was cached.
    The URDF and its meshes are loaded once, for the key and (on a miss) the fit."""
    from bunny.compiled import default_cache_dir

    urdf = Path(urdf)
    model, geoms = _load(urdf)
    folder = Path(cache_dir) if cache_dir is not None else default_cache_dir("spheres")
    path = folder / f"{_key(urdf, geoms, settings)}.yaml"
    if path.is_file():
        data = yaml.safe_load(path.read_text())
        return ([Sphere(s["link"], (s["center_m"][0], s["center_m"][1], s["center_m"][2]), s["radius_m"])
                 for s in data["spheres"]], [LinkFit(**f) for f in data["links"]], True)
    spheres, fits = _fit(_pieces(urdf, model, geoms), settings)
    folder.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(f".tmp{os.getpid()}")
    tmp.write_text(yaml.safe_dump({"spheres": [{"link": s.link, "center_m": list(s.center_m), "radius_m": s.radius_m}
                                               for s in spheres], "links": [asdict(f) for f in fits]}))
    tmp.replace(path)  # atomic: a reader never sees half a file
    return spheres, fits, False


def fit_settings(robot: Robot) -> FitSettings:
    """The fit a robot file asks for (its ``spheres`` section)."""
    return FitSettings(margin_m=robot.spec.spheres.margin_m, max_per_link=robot.spec.spheres.max_per_link)


def fit_part_cached(part: Part, settings: FitSettings = FitSettings(),
                    cache_dir: Path | None = None) -> tuple[list[Sphere], list[LinkFit], bool]:
    """:func:`fit_urdf_cached` of a robot file's arm or hand; a builtin model's generated URDF is
    written to the cache folder first (named by its content), so the fitter reads a file."""
    from bunny.compiled import default_cache_dir

    urdf = part.urdf_path
    if urdf is None:
        folder = Path(cache_dir) if cache_dir is not None else default_cache_dir("spheres")
        urdf = folder / f"builtin-{hashlib.sha256(part.urdf.text.encode()).hexdigest()[:16]}.urdf"
        if not urdf.is_file():
            folder.mkdir(parents=True, exist_ok=True)
            tmp = urdf.with_suffix(f".tmp{os.getpid()}")
            tmp.write_text(part.urdf.text)
            tmp.replace(urdf)
    return fit_urdf_cached(urdf, settings, cache_dir)


def spheres_yaml(spheres: list[Sphere], decimals: int = 4) -> dict[str, list[dict[str, Any]]]:
    """``{link: [{center_m, radius_m}]}``, the layout of ``spheres.yaml``'s sections."""
    out: dict[str, list[dict[str, Any]]] = {}
    for s in spheres:
        out.setdefault(s.link, []).append({"center_m": [round(x, decimals) for x in s.center_m],
                                           "radius_m": round(s.radius_m, decimals)})
    return out


__all__ = ["FitSettings", "LinkFit", "SphereFitError", "collision_pieces", "content_key", "fit_link",
           "fit_part_cached", "fit_settings", "fit_urdf", "fit_urdf_cached", "measure", "spheres_yaml"]
