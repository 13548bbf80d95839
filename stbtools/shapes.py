"""Collision shapes of meshes (coal, the plan extra), shared by the scene sampler, which spaces
berries by their exact mesh distance, and the planner's world."""

from __future__ import annotations

import numpy as np

from stbtools.optional import require
from stbtools.types import Mesh


def mesh_shape(mesh: Mesh):
    """A coal BVH (OBBRSS) of a triangle mesh, exact to its triangles, in the mesh's own frame."""
    coal = require("coal", "plan")
    model = coal.BVHModelOBBRSS()
    model.beginModel(len(mesh.faces), len(mesh.vertices))
    model.addVertices(np.ascontiguousarray(mesh.vertices, np.float64))
    model.addTriangles(np.ascontiguousarray(mesh.faces, np.int64))
    model.endModel()
    return model
