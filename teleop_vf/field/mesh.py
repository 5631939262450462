"""Triangle meshes: face and vertex normals, and the outward normal near a point.

The station knows its object as a mesh (the bunny's collision and visual geometry); the fields
never need one. Winding is counter-clockwise seen from outside, so normals point outward.
"""

import numpy as np
from scipy.spatial import cKDTree

__all__ = ["SurfaceNormalLookup", "face_area_normals", "smoothed_vertex_normals", "vertex_normals"]


def face_area_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """The normal of each triangle, twice its area long: (b − a) × (c − a)."""
    a, b, c = (vertices[faces[:, i]] for i in range(3))
    return np.cross(b - a, c - a)


def _unit_rows(v: np.ndarray) -> np.ndarray:
    """Rows of v normalised; zero rows become +z."""
    length = np.linalg.norm(v, axis=1, keepdims=True)
    return np.divide(v, length, out=np.tile([0.0, 0.0, 1.0], (len(v), 1)), where=length > 0)


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Unit vertex normals, the area-weighted mean of the normals of each vertex's triangles."""
    area_normal = face_area_normals(np.asarray(vertices, float), np.asarray(faces))
    sums = np.zeros((len(vertices), 3))
    for i in range(3):
        np.add.at(sums, faces[:, i], area_normal)
    return _unit_rows(sums)


def smoothed_vertex_normals(vertices: np.ndarray, faces: np.ndarray, radius: float) -> np.ndarray:
    """Outward unit normals at the vertices of a mesh (counter-clockwise seen from outside),
    the area-weighted mean of the face normals whose centroid lies within ``radius``."""
    vertices = np.asarray(vertices, float)
    faces = np.asarray(faces)
    area_normal = face_area_normals(vertices, faces)
    a, b, c = (vertices[faces[:, i]] for i in range(3))
    centroids = (a + b + c) / 3.0
    pairs = cKDTree(vertices).query_ball_tree(cKDTree(centroids), radius)
    counts = np.fromiter((len(p) for p in pairs), dtype=np.int64, count=len(pairs))
    if counts.sum() == 0:
        raise ValueError("no face lies within the smoothing radius of any vertex")
    rows = np.repeat(np.arange(len(vertices)), counts)
    cols = np.fromiter((j for p in pairs for j in p), dtype=np.int64, count=int(counts.sum()))
    normals = np.zeros_like(vertices)
    for axis in range(3):
        normals[:, axis] = np.bincount(
            rows, weights=area_normal[cols, axis], minlength=len(vertices)
        )
    # Vertices with no face centroid within the radius take their own faces' normals.
    lonely = counts == 0
    if lonely.any():
        normals[lonely] = vertex_normals(vertices, faces)[lonely]
    return _unit_rows(normals)


class SurfaceNormalLookup:
    """The outward surface normal near a query point, blended from the mesh's vertex normals.

    The ``neighbors`` nearest vertices are weighted by (1 − d/r)², r the distance of the next
    nearest, so the result changes continuously as the query moves (a plain nearest-vertex
    normal jumps from vertex to vertex, and every jump jolts the tool). The kd-tree is built once.
    """

    def __init__(self, vertices: np.ndarray, normals: np.ndarray, neighbors: int = 8) -> None:
        vertices = np.asarray(vertices, float)
        normals = np.asarray(normals, float)
        if vertices.ndim != 2 or vertices.shape[1] != 3 or normals.shape != vertices.shape:
            raise ValueError("vertices and normals must both be (V, 3)")
        if len(vertices) <= neighbors or neighbors < 1:
            raise ValueError(f"need more than neighbors = {neighbors} vertices")
        self.vertices = vertices
        self.normals = normals
        self._k = int(neighbors)
        self._tree = cKDTree(vertices)

    def __call__(self, point: np.ndarray) -> np.ndarray:
        k = self._k
        distance, index = self._tree.query(point, k + 1)
        radius = distance[k]
        if not radius > 0:
            return self.normals[index[0]]
        w = 1.0 - distance[:k] / radius
        w *= w
        n = w @ self.normals[index[:k]]
        length = (n[0] * n[0] + n[1] * n[1] + n[2] * n[2]) ** 0.5
        return n / length if length > 0 else self.normals[index[0]]
