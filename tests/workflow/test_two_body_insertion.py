"""The later of two bodies slides past the seated first one without touching it, checked on the
written meshes with exact Booleans (manifold3d).

The recipe (the phantom at 0.385 mm, the two approaches 20° apart, each body with a flange
along the same line) came from the random-recipe sweep: there the first body ended exactly on
the later one's surface, which is parallel to the later approach, and the later mesh, sliding
along it, overlapped the first by up to 0.9 mm³."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from bonescaffold.workflow.recipe import load_recipe
from bonescaffold.workflow.run import Workflow

RECIPE = Path(__file__).parent / "recipes" / "two_bodies_side_by_side.toml"
#: exact overlap allowed anywhere along the way in (mm³): a few cubic voxels' hundredths
MAX_OVERLAP_MM3 = 0.05


def _manifold(mesh):
    m3d = pytest.importorskip("manifold3d")
    m = m3d.Manifold(
        m3d.Mesh(
            vert_properties=np.asarray(mesh.vertices, np.float32),
            tri_verts=np.asarray(mesh.faces, np.uint32),
        )
    )
    assert m.status() == m3d.Error.NoError
    return m


def test_the_later_body_clears_the_seated_first_one_all_the_way_in():
    wf = Workflow(load_recipe(RECIPE))
    bodies = wf.get("bodies")
    first, later = bodies.order
    seated = _manifold(wf.get(f"solid_mesh_{first}"))
    moving = _manifold(wf.get(f"solid_mesh_{later}"))
    d = np.asarray(bodies.directions[later], float)
    d /= np.linalg.norm(d)
    worst = 0.0
    for s in np.linspace(0.0, 20.0, 81):  # mm of travel left: the overlap was at 0.5-15.5
        worst = max(worst, (moving.translate(tuple(-s * d)) ^ seated).volume())
    assert worst <= MAX_OVERLAP_MM3
    # and the engine's own measure agrees that nothing collides
    ins = wf.get("insertion")
    assert ins[later].max_overlap_mm3 <= MAX_OVERLAP_MM3
