"""Tests of the sim renderer: cameras, mesh loading, rendering and ground-truth boxes.

Real meshes come from the project's shared test-mesh folder (``../shared/data/meshes`` beside
the checkout, or ``OVLA_TEST_MESHES``). Renders are 320×240 so that the whole file runs in
seconds.
"""

from __future__ import annotations

import os
import sys
from contextlib import ExitStack as DoesNotRaise
from pathlib import Path

import numpy as np
import pytest

from ovla_data.capture.sim import (
    BACKGROUND_ID,
    TABLE_ID,
    CameraError,
    Light,
    MeshAsset,
    MeshLoadError,
    MeshPart,
    PinholeCamera,
    RenderScene,
    SceneError,
    SceneInstance,
    checker_texture,
    load_mesh,
    look_at,
    make_table_part,
    noise_texture,
    wood_texture,
)
from ovla_data.errors import MissingDependencyError, OvlaError

from factories import SHARED_MESHES

MESHES = Path(os.environ.get("OVLA_TEST_MESHES", SHARED_MESHES))
W, H = 320, 240


def pose(x=0.0, y=0.0, z=0.0, yaw_deg=0.0) -> np.ndarray:
    yaw = np.radians(yaw_deg)
    matrix = np.eye(4)
    matrix[:2, :2] = [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]
    matrix[:3, 3] = (x, y, z)
    return matrix


def camera_at(eye, target=(0.0, 0.0, 0.08), hfov=50.0, width=W, height=H) -> PinholeCamera:
    return PinholeCamera.from_fov(width, height, hfov, look_at(eye, target))


@pytest.fixture(scope="module")
def meshes():
    assert (MESHES / "fuze.obj").is_file(), f"test meshes not found in {MESHES}"
    cache = {}

    def get(name, size=0.15, **kwargs):
        key = (name, size, tuple(sorted(kwargs.items())))
        if key not in cache:
            cache[key] = load_mesh(MESHES / name, target_size_m=size, **kwargs)
        return cache[key]

    return get


@pytest.fixture(scope="module")
def table():
    return make_table_part((1.0, 0.8), rng=np.random.default_rng(0))


@pytest.fixture(scope="module")
def fuze_scene(meshes, table):
    scene = RenderScene([SceneInstance(meshes("fuze.obj", 0.2), pose(), 0)], table)
    return scene, camera_at((0.35, -0.3, 0.25))


@pytest.fixture(scope="module")
def occlusion_scene(meshes, table):
    """A cylinder (id 1) standing between the camera and a box (id 0), both on the table."""
    instances = [
        SceneInstance(meshes("BoxTextured.glb", 0.12), pose(0.0, 0.0), 0),
        SceneInstance(meshes("cylinder.stl", 0.14), pose(-0.15, 0.0), 1),
    ]
    return RenderScene(instances, table), camera_at((-0.45, 0.0, 0.1), (0.0, 0.0, 0.06))


# --- camera ---------------------------------------------------------------------------------


def test_look_at_uses_opencv_axes():
    matrix = look_at((1.0, 0.0, 0.0), (0.0, 0.0, 0.0))
    np.testing.assert_allclose(matrix[:3, 2], [-1, 0, 0], atol=1e-12)  # forward
    np.testing.assert_allclose(matrix[:3, 1], [0, 0, -1], atol=1e-12)  # image down = world down
    np.testing.assert_allclose(matrix[:3, 0], [0, 1, 0], atol=1e-12)  # image right
    np.testing.assert_allclose(matrix[:3, 3], [1, 0, 0])


def test_rays_pass_through_pixel_centres_and_t_is_depth():
    camera = camera_at((0.3, -0.2, 0.4), width=8, height=6)
    origins, directions = camera.ray_directions()
    assert origins.shape == directions.shape == (48, 3)
    assert directions.dtype == np.float32 and not directions.flags.writeable
    points = origins + 0.7 * directions
    uv, z = camera.project(points)
    cols, rows = np.meshgrid(np.arange(8) + 0.5, np.arange(6) + 0.5)
    np.testing.assert_allclose(uv, np.column_stack([cols.ravel(), rows.ravel()]), atol=1e-4)
    np.testing.assert_allclose(z, 0.7, rtol=1e-5)
    assert camera.ray_directions() is camera.ray_directions()


def test_supersampled_rays_are_sub_pixel_centres():
    camera = camera_at((0.3, -0.2, 0.4), width=4, height=3)
    origins, directions = camera.ray_directions(supersample=2)
    uv, _ = camera.project(origins + directions)
    np.testing.assert_allclose(uv[:3, 0], [0.25, 0.75, 1.25], atol=1e-4)
    np.testing.assert_allclose(uv[0, 1], 0.25, atol=1e-4)
    assert len(directions) == 4 * 3 * 4


def test_points_behind_the_camera_project_to_nan():
    camera = camera_at((1.0, 0.0, 0.0), (0.0, 0.0, 0.0))
    uv, z = camera.project([[2.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
    assert z[0] < 0 < z[1]
    assert np.isnan(uv[0]).all() and np.isfinite(uv[1]).all()


@pytest.mark.parametrize(
    ("kwargs", "expectation"),
    [
        ({}, DoesNotRaise()),
        ({"fx": 0.0}, pytest.raises(CameraError, match="focal")),
        ({"width": 0}, pytest.raises(CameraError, match="width")),
        ({"height": 2.5}, pytest.raises(CameraError, match="height")),
        ({"world_from_camera": np.diag([2.0, 1, 1, 1])}, pytest.raises(CameraError, match="rigid")),
        ({"world_from_camera": np.eye(3)}, pytest.raises(CameraError, match="4x4")),
    ],
)
def test_camera_validation(kwargs, expectation):
    values = dict(fx=100.0, fy=100.0, cx=16.0, cy=12.0, width=32, height=24)
    values["world_from_camera"] = np.eye(4)
    values.update(kwargs)
    with expectation:
        PinholeCamera(**values)


def test_look_at_rejects_degenerate_views():
    with pytest.raises(CameraError, match="parallel"):
        look_at((0, 0, 1), (0, 0, 0))
    with pytest.raises(CameraError, match="same point"):
        look_at((0, 0, 1), (0, 0, 1))


# --- meshes ---------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "name",
    ["fuze.obj", "capsule.obj", "Duck.glb", "BoxTextured.glb", "featuretype.STL", "teapot.stl"],
)
def test_load_mesh_rescales_centres_and_rests_on_the_table(meshes, name):
    asset = meshes(name, 0.12)
    low, high = asset.bounds
    assert asset.name == Path(name).stem
    assert asset.extent.max() == pytest.approx(0.12)
    assert low[2] == pytest.approx(0.0, abs=1e-12)
    assert (low[:2] + high[:2]) == pytest.approx([0.0, 0.0], abs=1e-12)
    for part in asset.parts:
        np.testing.assert_allclose(np.linalg.norm(part.vertex_normals, axis=1), 1.0, atol=1e-6)


def test_textured_files_bring_uv_and_rgb_textures(meshes):
    for name in ("fuze.obj", "Duck.glb", "BoxTextured.glb"):
        part = meshes(name).parts[0]
        assert part.texture is not None and part.texture.dtype == np.uint8
        assert part.texture.shape[2] == 3  # palette PNG and RGBA converted to RGB
        assert part.uv.shape == (len(part.vertices), 2)
    assert meshes("teapot.stl").parts[0].texture is None


def test_y_up_glb_rests_upright(meshes):
    duck = meshes("Duck.glb", 0.15)
    sideways = meshes("Duck.glb", 0.15, up_axis="z")
    # The duck is 165 x 154 x 115 units with y up: its height (154) must end up along z.
    assert duck.extent[2] == pytest.approx(0.15 * 154.0 / 165.5, rel=0.01)
    assert sideways.extent[2] == pytest.approx(0.15 * 115.3 / 165.5, rel=0.01)
    top = duck.parts[0].vertices[:, 2] > 0.8 * duck.extent[2]
    assert top.any()  # the head is on top, above a flat bottom at z = 0


@pytest.mark.parametrize(
    ("filename", "content", "message"),
    [
        ("missing.obj", None, "not found"),
        ("notes.txt", b"hello", "unsupported mesh file"),
        ("garbage.stl", b"\x00\x01garbage" * 3, "garbage.stl"),
        ("empty.obj", b"# no faces\nv 0 0 0\n", "empty.obj"),
    ],
)
def test_bad_mesh_paths_give_one_line_errors(tmp_path, filename, content, message):
    path = tmp_path / filename
    if content is not None:
        path.write_bytes(content)
    with pytest.raises(MeshLoadError, match=message) as caught:
        load_mesh(path, target_size_m=0.1)
    assert "\n" not in str(caught.value)
    assert isinstance(caught.value, OvlaError)


@pytest.mark.parametrize("size", [0.0, -1.0, float("nan")])
def test_target_size_must_be_positive(tmp_path, size):
    with pytest.raises(MeshLoadError, match="target_size_m"):
        load_mesh(tmp_path / "x.obj", target_size_m=size)


def test_auto_shading_keeps_cad_edges_sharp_and_curves_smooth(meshes):
    crease = meshes("cylinder.stl").parts[0]
    averaged = meshes("cylinder.stl", flat_shading=False).parts[0]
    # Crease normals are either the cap normal (±z) or radial; plain averaging bends the rim.
    z = np.abs(crease.vertex_normals[:, 2])
    assert np.all((z > 0.999) | (z < 0.001))
    bent = np.abs(averaged.vertex_normals[:, 2])
    assert np.any((bent > 0.1) & (bent < 0.9))
    assert not meshes("featuretype.STL", flat_shading=False).parts[0].flat
    assert meshes("featuretype.STL", flat_shading=True).parts[0].flat


def test_multi_part_glb_loads_part_by_part_with_own_textures(tmp_path):
    import trimesh
    from PIL import Image

    scene = trimesh.Scene()
    for index, color in enumerate([(230, 30, 30), (30, 30, 230)]):
        box = trimesh.creation.box((1.0, 1.0, 1.0))
        image = Image.fromarray(np.full((8, 8, 3), color, dtype=np.uint8))
        uv = np.column_stack([box.vertices[:, 0] + 0.5, box.vertices[:, 1] + 0.5])
        box.visual = trimesh.visual.TextureVisuals(
            uv=uv, material=trimesh.visual.material.PBRMaterial(baseColorTexture=image)
        )
        transform = np.eye(4)
        transform[0, 3] = 2.0 * index
        scene.add_geometry(box, geom_name=f"box{index}", transform=transform)
    path = tmp_path / "two_boxes.glb"
    path.write_bytes(scene.export(file_type="glb"))

    asset = load_mesh(path, target_size_m=0.3)
    assert len(asset.parts) == 2
    assert asset.extent[0] == pytest.approx(0.3)
    colors = sorted(tuple(part.texture[0, 0]) for part in asset.parts)
    assert colors == [(30, 30, 230), (230, 30, 30)]
    centres = sorted(part.vertices[:, 0].mean() for part in asset.parts)
    assert centres[1] - centres[0] == pytest.approx(0.2)  # node transforms applied, then scaled

    render_scene = RenderScene([SceneInstance(asset, pose(), 3)], None)
    camera = camera_at((0.0, -0.6, 0.3), (0.0, 0.0, 0.05))
    result = render_scene.render(camera, Light((0.0, -1.0, 1.0), ambient=0.5))
    pixels = result.rgb[result.instance_ids == 3].astype(int)
    assert np.sum(pixels[:, 0] > pixels[:, 2] + 50) > 50  # red part
    assert np.sum(pixels[:, 2] > pixels[:, 0] + 50) > 50  # blue part


def test_vertex_coloured_ply_renders_its_colours(tmp_path):
    import trimesh
    mesh = trimesh.creation.icosphere(subdivisions=2)
    mesh.visual.vertex_colors = np.tile([20, 200, 40, 255], (len(mesh.vertices), 1))
    path = tmp_path / "green.ply"
    mesh.export(path)
    asset = load_mesh(path, target_size_m=0.1)
    assert asset.parts[0].vertex_colors is not None
    scene = RenderScene([SceneInstance(asset, pose(), 0)], None)
    result = scene.render(camera_at((0.3, 0.0, 0.2), (0, 0, 0.05)), Light(ambient=1.0, intensity=0))
    pixels = result.rgb[result.instance_ids == 0]
    np.testing.assert_allclose(pixels.mean(axis=0), [20, 200, 40], atol=1.0)


def test_procedural_textures_and_table_are_seeded():
    first = wood_texture(np.random.default_rng(5), size_px=64)
    assert np.array_equal(first, wood_texture(np.random.default_rng(5), size_px=64))
    assert not np.array_equal(first, wood_texture(np.random.default_rng(6), size_px=64))
    assert first.shape == (64, 64, 3) and first.dtype == np.uint8 and first.std() > 2
    assert noise_texture(np.random.default_rng(0), size_px=32).shape == (32, 32, 3)
    checker = checker_texture(size_px=16, squares=2)
    assert checker[0, 0].tolist() != checker[0, 8].tolist()
    table = make_table_part((0.6, 0.4), texture=checker, tile_m=0.2)
    assert len(table.faces) == 2 and np.ptp(table.vertices[:, 2]) == 0
    assert table.vertices[:, 0].max() == pytest.approx(0.3)
    assert table.uv[:, 0].max() == pytest.approx(3.0)  # 0.6 m at one tile per 0.2 m


# --- rendering ------------------------------------------------------------------------------


def test_missing_embreex_gives_the_install_command(monkeypatch):
    monkeypatch.setitem(sys.modules, "embreex", None)
    with pytest.raises(MissingDependencyError, match="pip install embreex") as caught:
        RenderScene([], None)
    assert "half an hour" in str(caught.value)


def test_outputs_have_the_documented_types_and_ids(fuze_scene):
    scene, camera = fuze_scene
    result = scene.render(camera, Light())
    assert result.rgb.shape == (H, W, 3) and result.rgb.dtype == np.uint8
    assert result.instance_ids.shape == (H, W) and result.instance_ids.dtype == np.int32
    assert result.depth.shape == (H, W) and result.depth.dtype == np.float32
    assert set(np.unique(result.instance_ids)) == {BACKGROUND_ID, TABLE_ID, 0}
    assert np.all(result.depth[result.instance_ids == BACKGROUND_ID] == 0)
    assert np.all(result.depth[result.instance_ids != BACKGROUND_ID] > 0)
    assert np.array_equal(scene.render_ids(camera), result.instance_ids)


def test_table_depth_is_the_camera_z_of_the_plane(fuze_scene):
    scene, camera = fuze_scene
    result = scene.render(camera)
    rows, cols = np.nonzero(result.instance_ids == TABLE_ID)
    origins, directions = camera.ray_directions()
    flat = rows * W + cols
    t = -origins[flat, 2] / directions[flat, 2]  # ray parameter to the plane z = 0
    points = origins[flat] + directions[flat] * t[:, None]
    _, z = camera.project(points)
    np.testing.assert_allclose(result.depth[rows, cols], z, rtol=1e-4)


def test_embree_and_closed_form_table_agree(fuze_scene, meshes, table):
    scene, camera = fuze_scene
    fast = scene.render(camera, Light(), shadows=True)
    scene._planar_table, saved = None, scene._planar_table
    try:
        slow = scene.render(camera, Light(), shadows=True)
    finally:
        scene._planar_table = saved
    assert np.mean(fast.instance_ids != slow.instance_ids) < 1e-3
    assert np.mean(np.abs(fast.rgb.astype(int) - slow.rgb.astype(int)) > 2) < 2e-3
    np.testing.assert_allclose(fast.depth, slow.depth, rtol=1e-4, atol=1e-6)


def test_modal_box_is_the_pixel_edge_extent_of_the_mask():
    ids = np.full((10, 12), BACKGROUND_ID, dtype=np.int32)
    ids[3, 4] = 7
    assert RenderScene.modal_box(ids, 7).tolist() == [4.0, 3.0, 5.0, 4.0]
    ids[6:9, 2:5] = 7
    assert RenderScene.modal_box(ids, 7).tolist() == [2.0, 3.0, 5.0, 9.0]
    assert RenderScene.modal_box(ids, 8) is None


def test_unoccluded_object_modal_and_amodal_boxes_agree(fuze_scene):
    scene, camera = fuze_scene
    ids = scene.render(camera).instance_ids
    modal = scene.modal_box(ids, 0)
    amodal = scene.amodal_box(camera, 0)
    rows, cols = np.nonzero(ids == 0)
    assert modal.tolist() == [cols.min(), rows.min(), cols.max() + 1, rows.max() + 1]
    np.testing.assert_allclose(modal, amodal, atol=1.0)
    assert scene.visibility(camera, ids, 0) == 1.0
    assert np.array_equal(scene.render_ids(camera, only_instance=0) == 0, ids == 0)


def test_occluded_object_has_partial_visibility_and_modal_inside_amodal(occlusion_scene):
    scene, camera = occlusion_scene
    ids = scene.render(camera).instance_ids
    visibility = scene.visibility(camera, ids, 0)
    assert 0.05 < visibility < 0.95
    assert scene.visibility(camera, ids, 1) == 1.0
    modal, amodal = scene.modal_box(ids, 0), scene.amodal_box(camera, 0)
    assert modal[0] >= amodal[0] - 0.5 and modal[1] >= amodal[1] - 0.5
    assert modal[2] <= amodal[2] + 0.5 and modal[3] <= amodal[3] + 0.5
    alone = scene.render_ids(camera, only_instance=0)
    assert set(np.unique(alone)) == {BACKGROUND_ID, 0}
    assert np.all(alone[ids == 0] == 0)  # visible pixels are a subset of the unoccluded ones
    np.testing.assert_allclose(scene.modal_box(alone, 0), amodal, atol=1.0)


def test_amodal_box_clips_and_handles_objects_behind_the_camera(meshes):
    scene = RenderScene([SceneInstance(meshes("teapot.stl", 0.2), pose(), 0)], None)
    behind = camera_at((0.5, 0.0, 0.05), (1.5, 0.0, 0.05))
    assert scene.amodal_box(behind, 0) is None
    assert scene.visibility(behind, scene.render_ids(behind), 0) == 0.0
    outside = camera_at((0.5, 0.0, 0.05), (0.5, 1.0, 0.05))
    assert scene.amodal_box(outside, 0) is None
    straddling = camera_at((0.0, 0.0, 0.05), (1.0, 0.0, 0.05))  # eye inside the teapot
    box = scene.amodal_box(straddling, 0)
    assert box is not None and box[0] == 0 and box[2] == W
    with pytest.raises(SceneError, match="no instance 5"):
        scene.amodal_box(behind, 5)


def test_textures_appear_and_differ_from_the_untextured_mesh(meshes, table):
    camera = camera_at((0.3, -0.25, 0.2), (0.0, 0.0, 0.09))
    textured_asset = meshes("fuze.obj", 0.2)
    plain_asset = textured_asset.without_textures(color=(200, 200, 200))
    unshaded = Light(ambient=1.0, intensity=0.0)  # albedo only: shading cannot add variation
    results = [
        RenderScene([SceneInstance(asset, pose(), 0)], table).render(camera, unshaded)
        for asset in (textured_asset, plain_asset)
    ]
    mask = (results[0].instance_ids == 0) & (results[1].instance_ids == 0)
    textured, plain = (r.rgb[mask].astype(float) for r in results)
    assert mask.sum() > 1000
    assert textured.std(axis=0).mean() > 25  # a printed label, not a flat colour
    assert plain.std(axis=0).max() < 1.0
    assert np.abs(textured - plain).mean() > 30
    shaded = RenderScene([SceneInstance(textured_asset, pose(), 0)], table).render(camera)
    assert shaded.rgb[mask].astype(float).std(axis=0).mean() > 25


def test_two_renders_are_byte_identical(meshes, table):
    instances = [
        SceneInstance(meshes("Duck.glb", 0.12), pose(0.05, 0.05, yaw_deg=30), 0),
        SceneInstance(meshes("featuretype.STL", 0.12), pose(-0.1, -0.05), 1),
    ]
    camera = camera_at((0.35, -0.3, 0.3))
    light = Light.from_angles(200.0, 40.0)
    first = RenderScene(instances, table).render(camera, light, shadows=True, supersample=2)
    again = RenderScene(instances, table)
    for _ in range(2):
        second = again.render(camera, light, shadows=True, supersample=2)
        assert first.rgb.tobytes() == second.rgb.tobytes()
        assert first.instance_ids.tobytes() == second.instance_ids.tobytes()
        assert first.depth.tobytes() == second.depth.tobytes()


def test_flat_and_smooth_shading_differ(meshes):
    camera = camera_at((0.2, -0.2, 0.18), (0.0, 0.0, 0.02))
    renders = {}
    for flat in (True, False):
        asset = meshes("featuretype.STL", 0.15, flat_shading=flat)
        scene = RenderScene([SceneInstance(asset, pose(), 0)], None)
        renders[flat] = scene.render(camera, Light.from_angles(120.0, 35.0))
    assert np.array_equal(renders[True].instance_ids, renders[False].instance_ids)
    mask = renders[True].instance_ids == 0
    difference = np.abs(renders[True].rgb.astype(int) - renders[False].rgb.astype(int))[mask]
    assert np.mean(difference.max(axis=1) > 10) > 0.05


def test_shadows_only_remove_light_and_fall_on_the_table(occlusion_scene):
    scene, _ = occlusion_scene
    camera = camera_at((0.1, -0.5, 0.4), (0.0, 0.0, 0.0))
    light = Light.from_angles(180.0, 30.0)
    lit = scene.render(camera, light).rgb.astype(int)
    shaded = scene.render(camera, light, shadows=True)
    darker = shaded.rgb.astype(int) - lit
    assert np.all(darker <= 0)
    on_table = (shaded.instance_ids == TABLE_ID) & (darker.sum(axis=2) < -30)
    assert on_table.sum() > 200


def test_supersampling_keeps_centre_ids_and_smooths_edges(fuze_scene):
    scene, camera = fuze_scene
    base = scene.render(camera)
    for k in (2, 3):
        smooth = scene.render(camera, supersample=k)
        assert np.array_equal(smooth.instance_ids, base.instance_ids)
        # Table pixels on the border of the objects' window may flip between Embree and the
        # closed-form plane: the same depth within float32 rounding.
        np.testing.assert_allclose(smooth.depth, base.depth, rtol=1e-6)
        assert not np.array_equal(smooth.rgb, base.rgb)


def test_minified_textures_are_mip_filtered_not_aliased():
    checker = checker_texture(size_px=512, squares=128, colors=((255, 255, 255), (0, 0, 0)))
    table = make_table_part(2.0, checker, tile_m=0.25)  # 2 mm squares, far smaller than a pixel
    scene = RenderScene([], table)
    camera = camera_at((0.0, -1.2, 0.8), (0.0, 0.0, 0.0), width=160, height=120)
    result = scene.render(camera, Light(ambient=1.0, intensity=0.0))
    pixels = result.rgb[result.instance_ids == TABLE_ID].astype(float)
    assert abs(pixels.mean() - 127.5) < 15
    assert pixels.std() < 40  # point sampling would give a std near 127


def test_light_validation_and_angles():
    light = Light.from_angles(90.0, 30.0)
    np.testing.assert_allclose(light.direction, [0.0, np.cos(np.pi / 6), 0.5], atol=1e-12)
    assert np.linalg.norm(Light((0, 0, 5)).direction) == pytest.approx(1.0)
    with pytest.raises(SceneError, match="direction"):
        Light((0, 0, 0))
    with pytest.raises(SceneError, match="ambient"):
        Light(ambient=-0.1)


def test_scene_validation():
    part = make_table_part(0.1)
    asset = MeshAsset("tile", (part,))
    with pytest.raises(SceneError, match="unique"):
        RenderScene([SceneInstance(asset, pose(), 1), SceneInstance(asset, pose(), 1)])
    with pytest.raises(SceneError, match=">= 0"):
        SceneInstance(asset, pose(), -3)
    with pytest.raises(SceneError, match="4x4"):
        SceneInstance(asset, np.eye(3), 0)
    with pytest.raises(MeshLoadError, match="uv and texture"):
        MeshPart(part.vertices, part.faces, part.vertex_normals, uv=part.uv)


def test_empty_scene_renders_background():
    scene = RenderScene([], None)
    result = scene.render(camera_at((1, 0, 1)), background=(10, 20, 30))
    assert np.all(result.rgb == [10, 20, 30])
    assert np.all(result.instance_ids == BACKGROUND_ID) and np.all(result.depth == 0)
