"""Image captures and scripted episodes of the rig, on the shared test meshes, at small sizes."""

import io

import numpy as np
import pytest

from ovla_data.capture.sim.episodes import capture_sim_episodes
from ovla_data.capture.sim.images import capture_sim_images
from ovla_data.capture.sim.rig import ObjectSpec, RigError, load_rig
from ovla_data.records import AnnotatedRobotStep, CapturedImage, RobotStep
from ovla_data.shards import ShardReader
from ovla_data.templates import parse_instruction
from ovla_data.validate import validate_shard_set

from factories import SHARED_MESHES as MESHES

SIZE = (160, 120)


def _rig(**placement):
    rig = load_rig()
    objects = [
        ObjectSpec(mesh=MESHES / "fuze.obj", name="fuze bottle", size_m=0.2),
        ObjectSpec(mesh=MESHES / "Duck.glb", name="rubber duck", size_m=0.12),
        ObjectSpec(mesh=MESHES / "featuretype.STL", name="machined part", size_m=0.12,
                   color=(40, 160, 60)),
    ]
    rig = rig.model_copy(update={"objects": objects})
    if placement:
        rig = rig.model_copy(update={"placement": rig.placement.model_copy(update=placement)})
    return rig


def _decode(data: bytes) -> np.ndarray:
    import cv2

    return cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)


def _mask(png: bytes) -> np.ndarray:
    import cv2

    return cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_GRAYSCALE) > 0


@pytest.fixture(scope="module")
def captures(tmp_path_factory):
    out = tmp_path_factory.mktemp("sim") / "images"
    capture_sim_images(out, _rig(), images_per_object=6, seed=1, size=SIZE, workers=2,
                       command="test")
    return out


def test_captures_are_valid_rows_with_exact_truth(captures):
    report = validate_shard_set(captures)
    assert report.ok, report.problems
    rows = list(ShardReader(captures).iter_records())
    assert len(rows) == 18
    assert {r.object for r in rows} == {"fuze bottle", "rubber duck", "machined part"}
    assert {r.camera for r in rows} == {"left", "right", "wrist"}
    for row in rows:
        assert isinstance(row, CapturedImage) and row.source == "sim"
        assert (row.width, row.height) == SIZE
        assert _decode(row.image.bytes).shape == (SIZE[1], SIZE[0], 3)
        truth = row.truth
        assert truth.object == row.object and len(truth.world_from_camera) == 16
        if truth.modal is None:
            assert "not_visible" in row.quality_flags
            continue
        mask = _mask(truth.mask_png)
        ys, xs = np.nonzero(mask)
        assert truth.modal.xyxy() == (xs.min(), ys.min(), xs.max() + 1, ys.max() + 1)
        a, m = truth.amodal, truth.modal
        assert a.x1 <= m.x1 + 1 and a.y1 <= m.y1 + 1 and a.x2 >= m.x2 - 1 and a.y2 >= m.y2 - 1
        low = truth.visibility < 0.5
        assert low == ("low_visibility" in row.quality_flags)


def test_unoccluded_modal_and_amodal_agree(captures):
    checked = 0
    for row in ShardReader(captures).iter_records():
        truth = row.truth
        if truth.visibility == 1.0 and truth.modal is not None:
            assert np.allclose(truth.modal.xyxy(), truth.amodal.xyxy(), atol=1.0)
            checked += 1
    assert checked >= 5


def test_same_seed_gives_byte_identical_shards(captures, tmp_path):
    again = tmp_path / "again"
    capture_sim_images(again, _rig(), images_per_object=6, seed=1, size=SIZE, workers=1,
                       command="test")
    first = {p.name: p.read_bytes() for p in captures.glob("*.parquet")}
    assert first == {p.name: p.read_bytes() for p in again.glob("*.parquet")}


def test_another_seed_gives_other_images(captures, tmp_path):
    other = tmp_path / "other"
    capture_sim_images(other, _rig(), images_per_object=1, seed=2, size=SIZE, workers=1)
    first = ShardReader(captures)[0]["image"]["bytes"]
    assert ShardReader(other)[0]["image"]["bytes"] != first


def test_demanding_visibility_redraws_then_flags(tmp_path):
    out = tmp_path / "strict"
    capture_sim_images(out, _rig(min_visibility=1.0, max_attempts=1, distractors=(2, 2)),
                       images_per_object=4, seed=5, size=SIZE, workers=1)
    for row in ShardReader(out).iter_records():
        assert (row.truth.visibility < 1.0) == bool(row.quality_flags)


def test_loads_in_hf_datasets(captures):
    datasets = pytest.importorskip("datasets", reason="the dev extra installs datasets")
    ds = datasets.load_dataset("parquet", data_files=str(captures / "*.parquet"), split="train")
    assert ds[0]["image"].size == SIZE


@pytest.mark.parametrize(
    ("objects", "match"),
    [
        ([ObjectSpec(mesh=MESHES / "fuze.obj", name="a<|box_end|>b")], "<|box_end|>"),
        ([ObjectSpec(mesh=MESHES / "nothing.obj")], "mesh file not found"),
        ([ObjectSpec(mesh=MESHES / "fuze.obj", name="x"),
          ObjectSpec(mesh=MESHES / "teapot.stl", name="x")], "unique"),
    ],
)
def test_bad_objects_fail_before_any_work(tmp_path, objects, match):
    rig = load_rig().model_copy(update={"objects": objects})
    with pytest.raises(Exception, match=match):
        capture_sim_images(tmp_path / "out", rig, images_per_object=1, size=SIZE)
    assert not (tmp_path / "out").exists()


def test_images_per_object_must_be_positive(tmp_path):
    with pytest.raises(RigError, match="at least 1"):
        capture_sim_images(tmp_path / "out", load_rig(), images_per_object=0)


@pytest.fixture(scope="module")
def episodes(tmp_path_factory):
    out = tmp_path_factory.mktemp("sim") / "episodes"
    capture_sim_episodes(out, _rig(), episodes=2, steps=5, seed=3, size=SIZE, workers=2,
                         command="test")
    return out


def test_episodes_are_robot_steps_with_truth_in_every_camera(episodes):
    assert validate_shard_set(episodes).ok
    reader = ShardReader(episodes)
    assert reader.manifest.info["annotated_camera"] == "right"
    rows = list(reader.iter_records())
    assert len(rows) == 10
    for episode in ("episode_000000", "episode_000001"):
        steps = [r for r in rows if r.episode_id == episode]
        assert [s.frame_index for s in steps] == list(range(5))
        assert len({s.instruction for s in steps}) == 1
        match = parse_instruction(steps[0].instruction)
        assert match.task == "move-to" and match.object == steps[0].object
        states = np.array([s.state for s in steps])
        actions = np.array([s.action for s in steps])
        assert np.allclose(actions[:-1], np.diff(states, axis=0))
        assert np.allclose(actions[-1], 0)
        assert states[0, 2] > states[-1, 2]  # the gripper comes down towards the target
        for step in steps:
            assert isinstance(step, RobotStep)
            assert step.cameras == ["left", "right", "wrist"]
            assert step.annotated_camera == "right"
            assert all(t.object == step.object for t in step.truth)
            assert all(_decode(im.bytes).shape == (SIZE[1], SIZE[0], 3) for im in step.images)


def test_wrist_camera_moves_and_sees_the_gripper(episodes):
    rows = [r for r in ShardReader(episodes).iter_records() if r.episode_id == "episode_000000"]
    wrist = rows[0].cameras.index("wrist")
    poses = [tuple(r.truth[wrist].world_from_camera) for r in rows]
    assert len(set(poses)) == len(rows)
    left = rows[0].cameras.index("left")
    assert len({tuple(r.truth[left].world_from_camera) for r in rows}) == 1
    bottom = _decode(rows[0].images[wrist].bytes)[-SIZE[1] // 8:]
    assert (bottom.max(axis=2) < 90).mean() > 0.02  # the dark fingertips at the image bottom


def test_robot_steps_load_in_hf_datasets(episodes):
    datasets = pytest.importorskip("datasets", reason="the dev extra installs datasets")
    ds = datasets.load_dataset("parquet", data_files=str(episodes / "*.parquet"), split="train")
    assert len(ds[0]["images"]) == 3 and ds[0]["images"][0].size == SIZE


def test_annotated_model_reads_robot_rows(episodes):
    row = ShardReader(episodes)[0]
    assert AnnotatedRobotStep.model_validate(row).status == "captured"


def test_episode_masks_are_pngs_of_the_image_size(episodes):
    from PIL import Image

    masks = [t.mask_png for r in ShardReader(episodes).iter_records() for t in r.truth]
    assert sum(m is not None for m in masks) >= len(masks) // 2
    for png in filter(None, masks):
        assert Image.open(io.BytesIO(png)).size == SIZE
