import pytest

from ovla_data.capture.sim.rig import RigError, load_rig, shipped_objects


def test_preset_is_the_objectvla_rig():
    rig = load_rig()
    assert [c.name for c in rig.cameras] == ["left", "right", "wrist"]
    wrist = rig.camera("wrist")
    assert (wrist.width, wrist.height, wrist.hfov_deg) == (640, 480, 69.0)
    assert rig.episodes.annotated_camera == "right"
    assert [o.display_name for o in rig.objects] == ["bottle", "teapot", "can", "bracket"]
    assert all(o.mesh.is_file() for o in shipped_objects())


def test_intrinsics_rescale_with_the_image():
    camera = load_rig().camera("wrist")
    fx, fy, cx, cy, w, h = camera.intrinsics(320, 240)
    assert (w, h, cx, cy) == (320, 240, 160.0, 120.0)
    assert fx == pytest.approx(camera.intrinsics()[0] / 2)


def test_user_rig_overrides_preset_and_resolves_mesh_paths(tmp_path):
    (tmp_path / "meshes").mkdir()
    (tmp_path / "rig.toml").write_text(
        'name = "mine"\n'
        '[placement]\nmin_visibility = 0.8\n'
        '[[object]]\nmesh = "meshes/cup.obj"\nname = "red cup"\nsize_m = 0.1\n'
    )
    rig = load_rig(tmp_path / "rig.toml")
    assert rig.name == "mine" and rig.placement.min_visibility == 0.8
    assert rig.placement.max_attempts == 8  # not named: the model's default
    assert rig.objects[0].mesh == (tmp_path / "meshes" / "cup.obj").resolve()
    assert len(rig.cameras) == 3


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("[placement]\nmin_visibility = 2\n", "placement.min_visibility"),
        ("colour = 3\n", "colour"),
        ('image_cameras = ["top"]\n', "'top' is not one of"),
        ('[[camera]]\nname = "x"\nwidth = 64\nheight = 48\neye = [1, 0, 1]\n'
         'target = [0, 0, 0]\n', "needs hfov_deg"),
        ('[[camera]]\nname = "x"\nwidth = -4\nheight = 48\nhfov_deg = 60\neye = [1, 0, 1]\n'
         'target = [0, 0, 0]\n', "camera.0.width"),
        ("this is = not toml [", "not valid TOML"),
        ('preset = "nope"\n', "unknown rig preset 'nope'"),
    ],
)
def test_bad_rigs_are_one_line_errors(tmp_path, text, match):
    path = tmp_path / "rig.toml"
    path.write_text(text)
    with pytest.raises(RigError, match=match) as info:
        load_rig(path)
    assert "\n" not in str(info.value)


def test_missing_rig_file(tmp_path):
    with pytest.raises(RigError, match="rig file not found"):
        load_rig(tmp_path / "none.toml")
