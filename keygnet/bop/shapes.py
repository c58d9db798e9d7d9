"""Procedural coloured objects in mm with their exact symmetries (BOP models_info conventions).

Each shape is built from closed parts (surfaces of revolution, grid boxes, extruded grids) without boolean
operations; every part is watertight once coincident vertices are merged (vertices are duplicated along sharp
edges so that vertex normals are right). Models are centred on their bounding-box centre, as BOP models are.

Colours carry information where the geometry allows it and respect the declared symmetries where it has them:
the symmetric shapes (can, cone: continuous about z; box: the three half-turns) are coloured so that each
symmetry maps the coloured surface onto itself, so symmetric poses are ambiguous in appearance too.

=========  =======  ==================================================================
name       obj id   symmetry
=========  =======  ==================================================================
can        101      continuous about z (lip on top: no flip)
box        102      discrete: half-turns about x, y and z (sides 120 x 80 x 50 mm)
mug        103      none (handle)
l_bracket  104      none (unequal arms)
duck       105      none
cone       106      continuous about z
=========  =======  ==================================================================
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np
import trimesh

from ..errors import ConfigError
from .models import ModelInfo, ObjectModel

SHAPE_IDS: dict[str, int] = {"can": 101, "box": 102, "mug": 103, "l_bracket": 104, "duck": 105, "cone": 106}
SHAPE_NAMES: tuple[str, ...] = tuple(SHAPE_IDS)

ColorFn = Callable[[np.ndarray], np.ndarray]  # points (N, 3) -> rgb (N, 3) in [0, 1]


@dataclass
class Part:
    """A piece of mesh: vertices (V, 3) mm, unit normals (V, 3), faces (F, 3), colours (V, 3) in [0, 1]."""

    vertices: np.ndarray
    normals: np.ndarray
    faces: np.ndarray
    colors: np.ndarray

    def transformed(self, A: np.ndarray, t: np.ndarray | None = None) -> Part:
        """x -> A x + t (normals by the inverse transpose, renormalised); mirror A flips the winding."""
        A = np.asarray(A, dtype=np.float64)
        v = self.vertices @ A.T + (np.zeros(3) if t is None else np.asarray(t, float))
        n = self.normals @ np.linalg.inv(A)
        n /= np.linalg.norm(n, axis=1, keepdims=True)
        f = self.faces if np.linalg.det(A) > 0 else self.faces[:, ::-1]
        return Part(v, n, f.copy(), self.colors.copy())

    def recolored(self, fn: ColorFn) -> Part:
        """The same part with colours fn(vertices)."""
        return Part(self.vertices, self.normals, self.faces, np.asarray(fn(self.vertices), dtype=np.float64))


def _const(rgb) -> ColorFn:
    c = np.asarray(rgb, dtype=np.float64)
    return lambda p: np.broadcast_to(c, (len(p), 3)).copy()


def merge_parts(parts: list[Part]) -> Part:
    """Concatenate parts into one (indices shifted)."""
    vs, ns, fs, cs, off = [], [], [], [], 0
    for p in parts:
        vs.append(p.vertices)
        ns.append(p.normals)
        fs.append(p.faces + off)
        cs.append(p.colors)
        off += len(p.vertices)
    return Part(np.concatenate(vs), np.concatenate(ns), np.concatenate(fs), np.concatenate(cs))


def orient_faces(part: Part) -> Part:
    """Flip the winding of faces whose geometric normal disagrees with their vertices' normals."""
    v, f = part.vertices, part.faces
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    vn = part.normals[f].sum(axis=1)
    flip = np.einsum("ij,ij->i", fn, vn) < 0
    faces = f.copy()
    faces[flip] = faces[flip][:, ::-1]
    return Part(part.vertices, part.normals, faces, part.colors)


# ------------------------------------------------------------------------------------- profile segments


@dataclass
class Segment:
    """A piece of a lathe profile: points (r, z) (P, 2) and their outward normals (nr, nz) (P, 2)."""

    points: np.ndarray
    normals: np.ndarray
    closed: bool = False


def line(p0, p1, step: float = 5.0) -> Segment:
    """Straight profile piece from p0 to p1 = (r, z) mm, subdivided every `step` mm; normal (dz, -dr)."""
    p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
    n = max(1, int(np.ceil(np.linalg.norm(p1 - p0) / step)))
    s = np.linspace(0.0, 1.0, n + 1)[:, None]
    pts = p0 + s * (p1 - p0)
    d = p1 - p0
    nrm = np.array([d[1], -d[0]]) / np.linalg.norm(d)
    return Segment(pts, np.broadcast_to(nrm, pts.shape).copy())


def half_ellipse(a: float, b: float, n: int = 32) -> Segment:
    """Profile of a spheroid (radius a, half-height b) from the south to the north pole."""
    t = np.linspace(-np.pi / 2, np.pi / 2, n + 1)
    pts = np.stack([a * np.cos(t), b * np.sin(t)], axis=1)
    pts[0, 0] = pts[-1, 0] = 0.0
    nrm = np.stack([np.cos(t) / a, np.sin(t) / b], axis=1)
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    return Segment(pts, nrm)


def circle(center_r: float, center_z: float, radius: float, n: int = 24) -> Segment:
    """Closed circular profile (a torus tube when revolved)."""
    t = np.linspace(0.0, 2 * np.pi, n, endpoint=False)
    nrm = np.stack([np.cos(t), np.sin(t)], axis=1)
    return Segment(np.array([center_r, center_z]) + radius * nrm, nrm, closed=True)


def lathe(segments: list[Segment], color: ColorFn, n_theta: int = 96,
          angle_range: tuple[float, float] | None = None) -> Part:
    """Surface of revolution about z of profile segments (r >= 0; r == 0 only at open ends: poles).

    Each segment gets its own rings (sharp edges between segments). A partial revolution (angle_range in
    radians) of a closed profile is capped with flat discs at both ends.
    """
    full = angle_range is None
    if full:
        theta = np.linspace(0.0, 2 * np.pi, n_theta, endpoint=False)
    else:
        theta = np.linspace(angle_range[0], angle_range[1], n_theta + 1)
    ct, st = np.cos(theta), np.sin(theta)
    nt = len(theta)
    verts, norms, faces = [], [], []
    count = 0

    def add(v, n):
        nonlocal count
        verts.append(np.atleast_2d(v))
        norms.append(np.atleast_2d(n))
        start = count
        count += len(verts[-1])
        return start

    cols = np.arange(nt)
    nxt = (cols + 1) % nt if full else cols[:-1] + 1
    cur = cols if full else cols[:-1]
    for seg in segments:
        ids: list[np.ndarray | int] = []
        for (r, z), (nr, nz) in zip(seg.points, seg.normals):
            if r <= 1e-12:
                if seg.closed:
                    raise ValueError("closed profiles cannot touch the axis")
                ids.append(add([0.0, 0.0, z], [0.0, 0.0, np.sign(nz) or 1.0]))
            else:
                v = np.stack([r * ct, r * st, np.full(nt, z)], axis=1)
                n = np.stack([nr * ct, nr * st, np.full(nt, nz)], axis=1)
                ids.append(add(v, n) + np.arange(nt))
        pairs = list(zip(ids[:-1], ids[1:]))
        if seg.closed:
            pairs.append((ids[-1], ids[0]))
        for a, b in pairs:
            if isinstance(a, int) and isinstance(b, int):
                continue
            if isinstance(a, int):
                faces.append(np.stack([np.full(len(cur), a), b[cur], b[nxt]], axis=1))
            elif isinstance(b, int):
                faces.append(np.stack([a[cur], a[nxt], np.full(len(cur), b)], axis=1))
            else:
                faces.append(np.stack([a[cur], b[cur], b[nxt]], axis=1))
                faces.append(np.stack([a[cur], b[nxt], a[nxt]], axis=1))
        if not full:
            if not seg.closed:
                raise ValueError("a partial revolution needs a closed profile")
            centre = seg.points.mean(axis=0)
            for col, sign in ((0, -1.0), (nt - 1, 1.0)):
                tangent = sign * np.array([-st[col], ct[col], 0.0])
                ring_v = np.stack([seg.points[:, 0] * ct[col], seg.points[:, 0] * st[col], seg.points[:, 1]], axis=1)
                c = add([centre[0] * ct[col], centre[0] * st[col], centre[1]], tangent)
                ring = add(ring_v, np.broadcast_to(tangent, ring_v.shape)) + np.arange(len(ring_v))
                faces.append(np.stack([np.full(len(ring), c), ring, np.roll(ring, -1)], axis=1))
    v = np.concatenate(verts)
    part = Part(v, np.concatenate(norms), np.concatenate(faces).astype(np.int64), np.asarray(color(v), float))
    return orient_faces(part)


def grid_solid(occupancy: np.ndarray, spacing: tuple[float, float, float], color: ColorFn,
               origin: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> Part:
    """Closed surface of a union of grid cells (occupancy (nx, ny, nz) bool), quads split in two triangles.

    Vertices lie on a lattice and are shared within each face orientation, so the part is watertight once
    coincident vertices of different orientations are merged.
    """
    occ = np.pad(np.asarray(occupancy, dtype=bool), 1)
    sp = np.asarray(spacing, dtype=np.float64)
    org = np.asarray(origin, dtype=np.float64)
    verts, norms, faces = [], [], []
    count = 0
    for axis in range(3):
        for sign in (-1, 1):
            shifted = np.roll(occ, -sign, axis=axis)
            boundary = occ & ~shifted  # cell occupied, neighbour in direction sign*axis empty
            cells = np.argwhere(boundary) - 1
            if len(cells) == 0:
                continue
            u_ax, v_ax = [a for a in range(3) if a != axis]
            # lattice corners of each face: the face lies at cell[axis] + (sign > 0)
            base = cells.copy()
            base[:, axis] += 1 if sign > 0 else 0
            corners = []
            for du, dv in ((0, 0), (1, 0), (1, 1), (0, 1)):
                c = base.copy()
                c[:, u_ax] += du
                c[:, v_ax] += dv
                corners.append(c)
            allc = np.concatenate(corners)
            uniq, inv = np.unique(allc, axis=0, return_inverse=True)
            inv = inv.reshape(4, -1).T + count
            n = np.zeros(3)
            n[axis] = sign
            # each quad gets a centre vertex (4 triangles), so the triangulation has the quad's symmetries
            centres = org + (np.mean(corners, axis=0)) * sp
            verts.append(np.concatenate([org + uniq * sp, centres]))
            norms.append(np.broadcast_to(n, (len(uniq) + len(centres), 3)).astype(np.float64))
            mid = count + len(uniq) + np.arange(len(centres))
            count += len(uniq) + len(centres)
            for i in range(4):
                faces.append(np.stack([inv[:, i], inv[:, (i + 1) % 4], mid], axis=1))
    v = np.concatenate(verts)
    part = Part(v, np.concatenate(norms), np.concatenate(faces).astype(np.int64), np.asarray(color(v), float))
    return orient_faces(part)


# ------------------------------------------------------------------------------------------------ shapes


@dataclass(frozen=True)
class Shape:
    """A procedural object: its model (mm, bbox-centred) and symmetries in the BOP models_info format."""

    name: str
    model: ObjectModel
    symmetries_discrete: np.ndarray = field(default_factory=lambda: np.zeros((0, 4, 4)))
    symmetries_continuous: tuple[dict, ...] = ()

    @property
    def obj_id(self) -> int:
        """Object id."""
        return self.model.obj_id

    def info(self) -> ModelInfo:
        """The models_info.json entry: exact diameter (over the convex hull), extents and the symmetries."""
        v = self.model.vertices
        hull = trimesh.convex.convex_hull(v).vertices
        d = max(float(np.sqrt(((hull[i:i + 512, None, :] - hull[None, :, :]) ** 2).sum(-1)).max())
                for i in range(0, len(hull), 512))
        return ModelInfo(self.obj_id, d, v.min(axis=0), v.max(axis=0) - v.min(axis=0),
                         np.asarray(self.symmetries_discrete, dtype=np.float64).reshape(-1, 4, 4),
                         tuple(self.symmetries_continuous))


def _finish(name: str, obj_id: int, parts: list[Part], disc=None, cont=()) -> Shape:
    p = merge_parts(parts)
    centre = 0.5 * (p.vertices.min(axis=0) + p.vertices.max(axis=0))
    # symmetric shapes are built centred on their symmetry elements; keep them exactly there
    if disc is not None or cont:
        centre = np.where(np.abs(centre) < 1e-9, 0.0, centre)
    v = p.vertices - centre
    model = ObjectModel(obj_id, v, p.faces, np.clip(p.colors, 0, 1).astype(np.float32), p.normals)
    disc_arr = np.zeros((0, 4, 4)) if disc is None else np.asarray(disc, dtype=np.float64).reshape(-1, 4, 4)
    cont_t = tuple({"axis": np.asarray(c["axis"], float), "offset": np.asarray(c["offset"], float)} for c in cont)
    return Shape(name, model, disc_arr, cont_t)


def _bands(z_edges: list[float], colors: list) -> ColorFn:
    """Colour by height: colors[i] between z_edges[i-1] and z_edges[i] (len(colors) = len(z_edges) + 1)."""
    cols = np.asarray(colors, dtype=np.float64)
    edges = np.asarray(z_edges, dtype=np.float64)
    return lambda p: cols[np.searchsorted(edges, p[:, 2])]


def make_can(obj_id: int = SHAPE_IDS["can"]) -> Shape:
    """A can (r 35, h 100 mm) with a raised lid rim on top; coloured bands; continuous symmetry about z only."""
    R, H, step = 35.0, 100.0, 4.0
    z0 = -H / 2
    L = 10.0  # lid: a raised rim 10 mm high, 6 mm in from the side, recessed 3 mm at its centre
    body = [line((0, z0), (R, z0), step), line((R, z0), (R, z0 + H), step), line((R, z0 + H), (R - 6, z0 + H), step),
            line((R - 6, z0 + H), (R - 6, z0 + H + L), step), line((R - 6, z0 + H + L), (R - 9, z0 + H + L), step),
            line((R - 9, z0 + H + L), (R - 9, z0 + H + L - 3), step),
            line((R - 9, z0 + H + L - 3), (0, z0 + H + L - 3), step)]
    red, white, blue, dark, metal = (0.8, 0.1, 0.1), (0.95, 0.93, 0.88), (0.1, 0.25, 0.75), (0.15, 0.12, 0.1), (0.7, 0.7, 0.72)
    color = _bands([z0 + 0.5, z0 + 14, z0 + 40, z0 + 62, z0 + 80, z0 + H - 0.5],
                   [metal, dark, red, white, red, blue, metal])
    part = lathe(body, color, n_theta=96)
    part = part.transformed(np.eye(3), [0.0, 0.0, -(z0 + (H + L) / 2)])  # centre the bbox; the axis stays z
    return _finish("can", obj_id, [part], cont=[{"axis": [0, 0, 1], "offset": [0, 0, 0]}])


def make_cone(obj_id: int = SHAPE_IDS["cone"]) -> Shape:
    """A traffic-cone-like cone (base r 45, h 110 mm) with white rings; continuous symmetry about z."""
    R, H = 45.0, 110.0
    part = lathe([line((0, -H / 2), (R, -H / 2), 4.0), line((R, -H / 2), (0, H / 2), 4.0)],
                 _bands([-H / 2 + 0.5, -15, 5, 20, 35], [(0.3, 0.3, 0.3), (0.95, 0.45, 0.05), (0.97, 0.97, 0.97),
                                                        (0.95, 0.45, 0.05), (0.97, 0.97, 0.97), (0.95, 0.45, 0.05)]),
                 n_theta=96)
    return _finish("cone", obj_id, [part], cont=[{"axis": [0, 0, 1], "offset": [0, 0, 0]}])


def _half_turn(axis: int) -> np.ndarray:
    T = np.eye(4)
    for a in range(3):
        if a != axis:
            T[a, a] = -1.0
    return T


def make_box(obj_id: int = SHAPE_IDS["box"]) -> Shape:
    """A 120 x 80 x 50 mm box, face pairs coloured alike with a centred cross: symmetric under the half-turns."""
    size = np.array([120.0, 80.0, 50.0])
    cell = np.array([5.0, 5.0, 5.0])
    n = (size / cell).astype(int)
    base = np.array([(0.85, 0.2, 0.15), (0.15, 0.55, 0.2), (0.2, 0.3, 0.8)])
    stripe = np.array([12.0, 10.0, 8.0])

    def color(p):
        a = np.abs(p)
        axis = np.argmax(a / (size / 2), axis=1)  # which face pair the point is on
        out = base[axis].copy()
        others = np.ones(len(p), dtype=bool)
        for k in range(3):
            band = (a[:, k] < stripe[k]) & (axis != k)
            others &= ~band
        cross = ~others
        out[cross] = 0.5 * out[cross] + 0.5  # lighter cross through the face centre
        corner = np.all(a > size / 2 - 10.5, axis=1)
        out[corner] = 0.1  # dark corners
        return out

    part = grid_solid(np.ones(n, dtype=bool), tuple(cell), color, origin=tuple(-size / 2))
    disc = [_half_turn(k) for k in range(3)]
    return _finish("box", obj_id, [part], disc=disc)


def make_mug(obj_id: int = SHAPE_IDS["mug"]) -> Shape:
    """A hollow mug (r 42, h 95 mm, wall 7 mm) with a handle and an off-centre logo: no symmetry."""
    R, H, w, b = 42.0, 95.0, 7.0, 8.0
    prof = [line((0, 0), (R, 0), 4.0), line((R, 0), (R, H), 4.0), line((R, H), (R - w, H), 4.0),
            line((R - w, H), (R - w, b), 4.0), line((R - w, b), (0, b), 4.0)]
    cream, blue, red, grey = (0.93, 0.9, 0.8), (0.12, 0.2, 0.55), (0.8, 0.15, 0.1), (0.6, 0.6, 0.62)

    def body_color(p):
        out = np.broadcast_to(np.asarray(cream), (len(p), 3)).copy()
        r = np.hypot(p[:, 0], p[:, 1])
        ang = np.arctan2(p[:, 1], p[:, 0])
        outer = r > R - 0.5
        out[r < R - w + 0.5] = grey  # inside
        band = outer & (np.abs(p[:, 2] - 80.0) < 5) & (ang > -np.pi / 2) & (ang < np.pi)  # stripe over 3/4 turn
        out[band] = blue
        logo = outer & (np.abs(ang - 2.3) < 0.45) & (np.abs(p[:, 2] - 45.0) < 16)  # patch off the handle's side
        out[logo] = red
        return out

    body = lathe(prof, body_color, n_theta=96)
    Rh, a = 28.0, 6.0
    handle = lathe([circle(Rh, 0.0, a, 20)], _const(blue), n_theta=40,
                   angle_range=(np.radians(-100), np.radians(100)))
    # ring in the xy plane -> the xz plane (x-z vertical half-ring bulging to +x), ends sunk into the wall
    Rx = np.array([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]])
    x_c = R - 3.0 - Rh * np.cos(np.radians(100))
    handle = handle.transformed(Rx, [x_c, 0.0, H / 2 + 2.0])
    return _finish("mug", obj_id, [body, handle])


def make_l_bracket(obj_id: int = SHAPE_IDS["l_bracket"]) -> Shape:
    """An L-bracket with unequal arms (90 and 60 mm, 15 mm thick, 40 mm wide), two-coloured: no symmetry."""
    cell = 5.0
    nx, ny, nz = 18, 8, 12
    occ = np.zeros((nx, ny, nz), dtype=bool)
    occ[:, :, :3] = True  # base arm: 90 x 40 x 15
    occ[:3, :, :] = True  # upright arm: 15 x 40 x 60

    def color(p):
        out = np.broadcast_to(np.asarray((0.35, 0.4, 0.5)), (len(p), 3)).copy()
        out[p[:, 0] < 15.0 + 1e-6] = (0.9, 0.5, 0.1)  # upright orange
        out[p[:, 2] > 50.0] = (0.95, 0.85, 0.1)  # yellow tip on the upright
        out[(p[:, 0] > 75.0) & (p[:, 2] <= 15.0 + 1e-6)] = (0.1, 0.6, 0.6)  # teal end of the base
        return out

    part = grid_solid(occ, (cell, cell, cell), color)
    return _finish("l_bracket", obj_id, [part])


def make_duck(obj_id: int = SHAPE_IDS["duck"]) -> Shape:
    """A duck-like composite: spheroid body, head, flattened beak, eyes, tail (yellow, orange, black)."""
    yellow, orange, black, wing = (0.95, 0.8, 0.1), (0.95, 0.45, 0.05), (0.05, 0.05, 0.05), (0.85, 0.65, 0.1)

    def body_color(p):
        out = np.broadcast_to(np.asarray(yellow), (len(p), 3)).copy()
        out[(np.abs(p[:, 1]) > 24) & (p[:, 2] > -5) & (p[:, 0] < 20)] = wing  # wings on the sides, towards the back
        out[p[:, 2] < -25] = (0.9, 0.9, 0.85)  # pale belly
        return out

    to_x = np.array([[0, 0, 1.0], [0, 1.0, 0], [-1.0, 0, 0]])  # lathe z axis -> x axis
    body = lathe([half_ellipse(36.0, 60.0, 40)], lambda p: np.zeros((len(p), 3)), n_theta=64)
    body = body.transformed(to_x @ np.diag([1.0, 1.0, 1.0]))
    body = body.transformed(np.diag([1.0, 0.9, 0.85])).recolored(body_color)
    head = lathe([half_ellipse(26.0, 26.0, 24)], _const(yellow), n_theta=48).transformed(np.eye(3), [42.0, 0.0, 42.0])
    beak = lathe([line((0, 0), (9.0, 0), 3.0), line((9.0, 0), (0, 22.0), 3.0)], _const(orange), n_theta=32)
    beak = beak.transformed(to_x @ np.diag([1.0, 1.0, 1.0])).transformed(np.diag([1.0, 1.0, 0.55]), [62.0, 0.0, 38.0])
    eyes = [lathe([half_ellipse(4.0, 4.0, 8)], _const(black), n_theta=16).transformed(np.eye(3), [58.0, s * 14.0, 52.0])
            for s in (-1.0, 1.0)]
    tail_dir = np.array([-0.8, 0.0, 0.6]) / np.linalg.norm([-0.8, 0.0, 0.6])
    z = tail_dir
    x = np.cross([0.0, 1.0, 0.0], z)
    x /= np.linalg.norm(x)
    Rt = np.stack([x, np.cross(z, x), z], axis=1)
    tail = lathe([line((0, 0), (14.0, 0), 3.0), line((14.0, 0), (0, 26.0), 3.0)], _const(orange), n_theta=32)
    tail = tail.transformed(Rt @ np.diag([1.0, 0.5, 1.0]), [-50.0, 0.0, 12.0])
    return _finish("duck", obj_id, [body, head, beak, *eyes, tail])


_BUILDERS: dict[str, Callable[[int], Shape]] = {
    "can": make_can, "box": make_box, "mug": make_mug, "l_bracket": make_l_bracket, "duck": make_duck,
    "cone": make_cone,
}


def make_shape(name: str, obj_id: int | None = None) -> Shape:
    """Build a procedural shape by name (see SHAPE_NAMES); obj_id defaults to SHAPE_IDS[name]."""
    if name not in _BUILDERS:
        raise ConfigError(f"unknown shape {name!r}; choose from {', '.join(SHAPE_NAMES)}")
    return _BUILDERS[name](SHAPE_IDS[name] if obj_id is None else int(obj_id))


def all_shapes() -> list[Shape]:
    """Every procedural shape with its default id, in SHAPE_NAMES order."""
    return [make_shape(n) for n in SHAPE_NAMES]
