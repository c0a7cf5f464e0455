"""The procedural phantom: closed meshes, anatomy nested and separated as the issue asks,
and the committed STL files equal what the generator produces."""

from __future__ import annotations

import numpy as np
import pytest

from twin import meshtools
from twin.assets_build import outputs, phantom
from twin.scene import load_port_in_phantom_frame

NOGO = ("renal_artery", "renal_vein", "colon", "pleura")
STONES = ("stone_upper", "stone_middle", "stone_lower")
MAX_FACES = 6000  # the gate runs python-fcl on these at 1 kHz


@pytest.fixture(scope="module")
def meshes():
    return phantom.build_phantom()


def test_every_mesh_is_watertight_with_outward_normals_and_modest_size(meshes):
    for name, m in meshes.items():
        assert m.is_watertight and m.is_winding_consistent, name
        assert m.volume > 0.0, name
        assert len(m.faces) <= MAX_FACES, (name, len(m.faces))


def test_kidney_is_a_bean_about_110_by_55_by_40_mm(meshes):
    k = meshes["kidney"]
    ext = k.extents  # x width, y length, z thickness
    assert ext[1] == pytest.approx(0.110, rel=0.1)
    assert ext[0] == pytest.approx(0.055, rel=0.1)
    assert ext[2] == pytest.approx(0.040, rel=0.1)
    assert 80e-6 < k.volume < 160e-6  # 80..160 cm^3
    # bean: the hilum indentation makes it clearly non-convex
    assert k.volume < 0.975 * k.convex_hull.volume


def test_kidney_lies_inside_the_tissue_block_below_the_skin(meshes):
    assert meshtools.inside(meshes["tissue"], meshes["kidney"].vertices).all()
    assert meshes["kidney"].bounds[1, 2] < meshes["tissue"].bounds[1, 2] - 0.02


def test_collecting_system_lies_inside_the_kidney(meshes):
    cs = meshes["collecting_system"]
    assert meshtools.inside(meshes["kidney"], cs.vertices).all()
    assert meshtools.mesh_distance(meshes["kidney"], cs) > 0.001
    assert 0.02 < cs.volume / meshes["kidney"].volume < 0.3


def test_collecting_system_has_a_pelvis_and_at_least_three_calyces(meshes):
    cs = meshes["collecting_system"]
    assert len(phantom.CALYCES) >= 3
    centers = [phantom.KIDNEY_CENTER + np.array(c.center) for c in phantom.CALYCES]
    pelvis = phantom.KIDNEY_CENTER + phantom.PELVIS_CENTER
    assert meshtools.inside(cs, centers + [pelvis]).all()
    # branched, not a blob: the cavity fills well under its convex hull
    assert cs.volume < 0.6 * cs.convex_hull.volume
    # the calyces are separate cups: the straight line between two calyx centres leaves the cavity
    for a, b in [(0, 1), (1, 3), (0, 3)]:
        line = np.linspace(centers[a], centers[b], 50)
        assert not meshtools.inside(cs, line).all(), (a, b)


def test_each_stone_lies_inside_its_own_calyx(meshes):
    cs = meshes["collecting_system"]
    seen = set()
    for name in STONES:
        stone = meshes[name]
        assert meshtools.inside(cs, stone.vertices).all(), name
        c = stone.center_mass
        cal = min(phantom.CALYCES, key=lambda k: np.linalg.norm(phantom.KIDNEY_CENTER + k.center - c))
        assert np.linalg.norm(phantom.KIDNEY_CENTER + cal.center - c) < cal.radius_m, name
        seen.add(cal.name)
    assert len(seen) == len(STONES)


def test_no_go_structures_are_disjoint_from_the_kidney_and_inside_the_flank(meshes):
    k = meshes["kidney"]
    for name in NOGO:
        m = meshes[name]
        assert meshtools.mesh_distance(k, m) > 0.002, name
        assert not meshtools.inside(k, m.vertices).any(), name
        assert not meshtools.inside(m, k.vertices).any(), name
        assert meshtools.inside(meshes["tissue"], m.vertices).all(), name


def test_no_go_structures_sit_where_the_anatomy_puts_them(meshes):
    kc = meshes["kidney"].centroid
    for vessel in ("renal_artery", "renal_vein"):
        assert meshes[vessel].centroid[0] < kc[0]  # medial, at the hilum
    assert meshes["colon"].centroid[0] > kc[0]  # lateral
    assert meshes["pleura"].centroid[1] > meshes["kidney"].bounds[1, 1]  # cranial to the upper pole


def test_port_sheath_sits_on_the_skin(meshes):
    port = meshes["port"]
    assert port.bounds[0, 2] == pytest.approx(meshes["tissue"].bounds[1, 2])
    np.testing.assert_allclose(port.bounds.mean(axis=0)[:2], load_port_in_phantom_frame().center_m[:2], atol=1e-9)


def test_the_committed_collar_is_the_scenes_port_centre_axis_bore_and_height(default_scene):
    """The scene's ``[port]`` is the one source of the port: the collar mesh the scene loads
    is centred on its axis at its entry point, with its bore radius, standing its length out."""
    port, collar = default_scene.port, default_scene.port_mesh.mesh
    rel = np.asarray(collar.vertices) - port.center_m
    along = rel @ port.axis  # > 0 into the body
    radial = np.linalg.norm(rel - np.outer(along, port.axis), axis=1)
    assert radial.min() == pytest.approx(port.radius_m, abs=1e-6)  # the bore
    assert along.max() == pytest.approx(0.0, abs=1e-6)  # on the skin ...
    assert along.min() == pytest.approx(-port.length_m, abs=1e-6)  # ... standing length_m out of it
    np.testing.assert_allclose(rel.mean(axis=0) - along.mean() * port.axis, 0.0, atol=1e-6)  # centred on the axis
    cos = np.abs(collar.face_normals @ port.axis)
    assert np.all((cos < 1e-5) | (cos > 1.0 - 1e-5))  # caps across the axis, walls along it


def test_generator_is_deterministic(meshes):
    again = phantom.build_phantom()
    for name, m in meshes.items():
        np.testing.assert_array_equal(m.vertices, again[name].vertices)
        np.testing.assert_array_equal(m.faces, again[name].faces)


def test_committed_phantom_files_equal_the_generator_output():
    for path, data in outputs.phantom_files().items():
        assert path.is_file(), f"{path.name} is not committed; run python -m twin.assets_build"
        assert outputs.same_content(path, data), f"{path.name} is stale; run python -m twin.assets_build"


def test_stale_detection_catches_a_moved_vertex(tmp_path):
    path, data = next(iter(outputs.phantom_files().items()))
    tri = outputs.stl_triangles(data).copy()
    tri[0, 3] += 1e-4
    moved = bytearray(data)
    rec = np.dtype([("v", "<f4", (12,)), ("attr", "<u2")])
    arr = np.frombuffer(moved, dtype=rec, count=len(tri), offset=84)
    arr["v"][0] = tri[0]
    f = tmp_path / path.name
    f.write_bytes(bytes(moved))
    assert not outputs.same_content(f, data)
