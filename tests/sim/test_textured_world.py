"""Texture coordinates on object visual shapes (``World(textured=True)``), for training renders."""

import cv2
import numpy as np
import pybullet
import pytest
import trimesh

from unveiler.sim.household import household_model
from unveiler.sim.objects import library_model
from unveiler.sim.world import TEXTURE_TILE, World, box_mapped_mesh


def test_box_mapping_gives_every_face_its_own_vertices_and_an_undistorted_projection():
    cube = trimesh.creation.box(extents=(0.1, 0.1, 0.1))
    vertices, indices, uvs, normals = box_mapped_mesh(cube.vertices, cube.faces)
    faces = len(cube.faces)
    assert vertices.shape == (3 * faces, 3) and indices.shape == (3 * faces,) and uvs.shape == (3 * faces, 2) and normals.shape == (3 * faces, 3)
    assert np.array_equal(indices, np.arange(3 * faces))
    assert np.allclose(np.linalg.norm(normals, axis=1), 1.0)
    # Each triangle of a cube lies in one axis plane: its texture span is the side over the tile, no face collapses.
    spans = np.ptp(uvs.reshape(faces, 3, 2), axis=1)
    assert np.allclose(spans.max(axis=1), 0.1 / TEXTURE_TILE)
    assert np.all(spans.min(axis=1) > 0)
    assert np.allclose(np.cross(vertices[1::3] - vertices[0::3], vertices[2::3] - vertices[0::3])[:, None, :] @ normals[0::3, :, None] > 0, True)


def _object_pixels(world: World, body: int, texture_file: str) -> np.ndarray:
    texture = world.client.loadTexture(texture_file)
    world.client.changeVisualShape(body, -1, textureUniqueId=texture, rgbaColor=[1, 1, 1, 1])
    view = pybullet.computeViewMatrix([0.15, 0.15, 0.35], [0, 0, 0.05], [0, 0, 1])
    projection = pybullet.computeProjectionMatrixFOV(50, 1, 0.01, 2)
    _, _, rgb, _, seg = world.client.getCameraImage(96, 96, view, projection, renderer=pybullet.ER_TINY_RENDERER)
    rgb, seg = np.asarray(rgb).reshape(96, 96, 4)[..., :3], np.asarray(seg).reshape(96, 96)
    return rgb[seg == body].astype(np.float64)


@pytest.mark.sim
@pytest.mark.parametrize("model", [library_model("box/3"), household_model("mug", 2)], ids=["convex", "compound"])
def test_a_texture_renders_as_a_pattern_only_in_a_textured_world(tmp_path, model):
    yy, xx = np.mgrid[0:64, 0:64]
    checkers = np.where((((xx // 8) + (yy // 8)) % 2 == 0)[..., None], 255, 0).astype(np.uint8).repeat(3, axis=2)
    path = str(tmp_path / "checkers.png")
    cv2.imwrite(path, checkers)
    spread = {}
    for textured in (False, True):
        world = World(textured=textured)
        try:
            body = world.add_object(model, (0.0, 0.0, 0.08))
            pixels = _object_pixels(world, body, path)
        finally:
            world.close()
        assert len(pixels) > 200
        spread[textured] = float(pixels.std(axis=0).max())
    assert spread[True] > 40.0, "black and white checkers show on the object"
    assert spread[False] < 1.0, "without texture coordinates a texture is one colour (the simulator's own shapes are unchanged)"
