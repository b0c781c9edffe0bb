import numpy as np
import pytest

from ovla_data.boxes import box_iou
from ovla_data.capture.sim.meshes import wood_texture
from ovla_data.detect.base import DetectionRequest, DetectorError
from ovla_data.detect.border import BorderDetector


def _scene(background, box, color=(200, 30, 30), ellipse=True):
    import cv2

    image = np.ascontiguousarray(background.copy())
    x1, y1, x2, y2 = box
    if ellipse:
        cv2.ellipse(image, ((x1 + x2) // 2, (y1 + y2) // 2), ((x2 - x1) // 2, (y2 - y1) // 2),
                    0, 0, 360, color, -1)
    else:
        image[y1:y2, x1:x2] = color
    return image


def _detect(image, **options):
    return BorderDetector(**options).detect([DetectionRequest(image, ("red cup",))])[0]


@pytest.mark.parametrize(
    "background",
    [
        np.full((240, 320, 3), 120, np.uint8),
        np.ascontiguousarray(wood_texture(np.random.default_rng(0), 320)[:240]),
    ],
    ids=["plain", "wood"],
)
def test_finds_one_object_on_a_table(background):
    truth = (100, 60, 220, 180)
    found = _detect(_scene(background, truth))
    assert len(found) >= 1
    assert box_iou(found.xyxy[0], truth)[0, 0] > 0.85
    assert found.extra["flags"] == []
    assert (found.query_ids == 0).all()


def test_works_at_full_resolution_units():
    background = np.full((960, 1280, 3), 90, np.uint8)
    truth = (400, 300, 800, 700)
    found = _detect(_scene(background, truth, ellipse=False))
    assert box_iou(found.xyxy[0], truth)[0, 0] > 0.95


@pytest.mark.parametrize(
    ("box", "flag"),
    [
        ((0, 100, 150, 150), "touches_border"),
        ((150, 110, 162, 120), "foreground_under_1pct"),
        ((20, 20, 300, 225), "foreground_over_60pct"),
    ],
)
def test_flags_its_own_failures(box, flag):
    background = np.full((240, 320, 3), 120, np.uint8)
    background[:3] = background[-3:] = 110
    found = _detect(_scene(background, box, ellipse=False), min_component=0.0005)
    assert flag in found.extra["flags"]


def test_plain_image_has_no_detection():
    found = _detect(np.full((120, 160, 3), 77, np.uint8))
    assert len(found) == 0
    assert found.extra["flags"] == ["no_foreground"]


def test_two_objects_give_each_and_their_union():
    background = np.full((240, 320, 3), 120, np.uint8)
    image = _scene(_scene(background, (40, 80, 100, 160)), (200, 80, 280, 160), (30, 30, 200))
    found = _detect(image)
    assert len(found) == 3
    union = np.array([40, 80, 280, 160])
    assert any(box_iou(b, union)[0, 0] > 0.9 for b in found.xyxy)


def test_every_query_gets_the_candidates():
    image = _scene(np.full((120, 160, 3), 120, np.uint8), (50, 30, 110, 90))
    found = BorderDetector().detect([DetectionRequest(image, ("a", "b"))])[0]
    assert sorted(set(found.query_ids.tolist())) == [0, 1]


@pytest.mark.parametrize("options", [{"border_frac": 0.7}, {"clusters": 0}, {"work_side": 8}])
def test_bad_options(options):
    with pytest.raises(DetectorError):
        BorderDetector(**options)
