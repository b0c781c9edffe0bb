import numpy as np
import pytest

from ovla_data.boxes import box_iou
from ovla_data.capture.sim.meshes import noise_texture
from ovla_data.detect import DetectionRequest, DetectorError, make_detector
from ovla_data.records import AnnotatedImage, Box, Image, make_sample_id
from ovla_data.shards import ShardWriter


def _poster(seed=0, size=(90, 120)):
    """A textured object: noise with shapes and text, rich in keypoints."""
    import cv2

    rng = np.random.default_rng(seed)
    h, w = size
    patch = noise_texture(rng, 128, (120, 80, 60), 80)[:h, :w].copy()
    for _ in range(12):
        centre = tuple(int(v) for v in rng.integers(5, min(h, w) - 5, 2))
        color = tuple(int(v) for v in rng.integers(0, 255, 3))
        cv2.circle(patch, centre, int(rng.integers(3, 12)), color, -1)
    cv2.putText(patch, "OVLA", (5, h // 2), cv2.FONT_HERSHEY_SIMPLEX, 0.9, (250, 250, 250), 2)
    return patch


def _photo(patch, x, y, scale, seed):
    import cv2

    rng = np.random.default_rng(100 + seed)
    canvas = np.full((240, 320, 3), 0, np.uint8)
    canvas[:] = rng.integers(90, 160, 3)
    canvas = np.clip(canvas.astype(int) + rng.integers(-8, 8, canvas.shape), 0, 255)
    canvas = canvas.astype(np.uint8)
    resized = cv2.resize(patch, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
    h, w = resized.shape[:2]
    canvas[y:y + h, x:x + w] = resized
    return canvas, np.array([x, y, x + w, y + h], dtype=float)


def _jpeg(rgb):
    import cv2

    return cv2.imencode(".jpg", rgb[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, 95])[1].tobytes()


@pytest.fixture
def reviewed(tmp_path):
    image, box = _photo(_poster(), 60, 50, 1.0, 0)
    data = _jpeg(image)
    row = AnnotatedImage(sample_id=make_sample_id("t", data), object="poster", source="phone",
                         image=Image(bytes=data), width=320, height=240,
                         box=Box.from_xyxy(box), status="accepted")
    plain = row.model_copy(update={"sample_id": "x", "object": "cup", "status": "auto"})
    with ShardWriter(tmp_path / "reviewed", AnnotatedImage) as writer:
        writer.write_many([row, plain])
    return tmp_path / "reviewed"


@pytest.mark.parametrize(("x", "y", "scale"), [(150, 90, 1.0), (20, 100, 0.8), (100, 20, 1.25)])
def test_finds_the_object_in_other_photos(reviewed, x, y, scale):
    detector = make_detector("exemplar", exemplars=str(reviewed))
    image, truth = _photo(_poster(), x, y, scale, seed=1)
    found = detector.detect([DetectionRequest(image, ("poster",))])[0]
    assert len(found) >= 1
    assert box_iou(found.xyxy[0], truth)[0, 0] > 0.8
    assert 0 < found.scores[0] < 1


def test_objects_without_exemplars_or_matches_are_flagged(reviewed):
    detector = make_detector("exemplar", exemplars=str(reviewed))
    image, _ = _photo(_poster(seed=7), 40, 40, 1.0, seed=2)
    other = detector.detect([DetectionRequest(image, ("cup",))])[0]
    assert len(other) == 0 and other.extra["flags"] == ["no_exemplar", "no_match"]
    plain = np.full((240, 320, 3), 128, np.uint8)
    none = detector.detect([DetectionRequest(plain, ("poster",))])[0]
    assert len(none) == 0 and none.extra["flags"] == ["no_match"]


def test_needs_accepted_boxes(tmp_path, shard_set_factory):
    with pytest.raises(DetectorError, match="needs a reviewed shard set"):
        make_detector("exemplar")
    annotated = shard_set_factory(2, kind="annotated")
    with pytest.raises(DetectorError, match="no accepted or corrected boxes"):
        make_detector("exemplar", exemplars=str(annotated))
