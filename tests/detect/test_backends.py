import json

import numpy as np
import pytest

from ovla_data.detect import DetectionRequest, Detections, DetectorError, make_detector
from ovla_data.detect.registry import list_detectors

IMAGE = np.zeros((48, 64, 3), np.uint8)
TRUTH = {"object": "apple", "modal": {"x1": 10.0, "y1": 5.0, "x2": 30.0, "y2": 25.0},
         "amodal": {"x1": 8.0, "y1": 5.0, "x2": 30.0, "y2": 40.0}}


def _request(**meta):
    return DetectionRequest(IMAGE, ("pear", "apple"), meta)


def test_registry_lists_and_refuses():
    assert {"border", "transformers", "dinox", "sim-gt", "fixed"} <= set(list_detectors())
    with pytest.raises(DetectorError, match="unknown detector 'yolo'"):
        make_detector("yolo")


@pytest.mark.parametrize(("which", "box"), [("modal", [10, 5, 30, 25]), ("amodal", [8, 5, 30, 40])])
def test_sim_gt_answers_the_truth(which, box):
    found = make_detector("sim-gt", which=which).detect([_request(truth=TRUTH)])[0]
    assert found.xyxy.tolist() == [box] and found.query_ids.tolist() == [1]
    assert found.scores.tolist() == [1.0]


def test_sim_gt_noise_and_misses_are_seeded():
    noisy = make_detector("sim-gt", noise_px=2.0, seed=3)
    a = noisy.detect([_request(truth=TRUTH, sample_id="s1")])[0]
    b = noisy.detect([_request(truth=TRUTH, sample_id="s1")])[0]
    assert np.array_equal(a.xyxy, b.xyxy) and not np.allclose(a.xyxy, [[10, 5, 30, 25]])
    missing = make_detector("sim-gt", miss_rate=1.0).detect([_request(truth=TRUTH)])[0]
    assert len(missing) == 0
    with pytest.raises(DetectorError, match="sim ground truth"):
        make_detector("sim-gt").detect([_request()])


def test_fixed_reads_boxes_by_sample(tmp_path):
    path = tmp_path / "boxes.json"
    path.write_text(json.dumps({"s1": [{"box": [1, 2, 90, 20], "score": 0.4, "query": "apple"},
                                       {"box": [5, 5, 9, 9], "score": 0.8, "query": "pear"}]}))
    found = make_detector("fixed", model=str(path)).detect([_request(sample_id="s1"),
                                                            _request(sample_id="s2")])
    assert found[0].scores.tolist() == [0.8, 0.4]
    assert found[0].xyxy[1].tolist() == [1, 2, 64, 20]  # clipped to the 64 px wide image
    assert len(found[1]) == 0


@pytest.mark.parametrize(("content", "match"), [(None, "not found"), ("{x", "not valid JSON"),
                                                ("[1]", "must map")])
def test_fixed_bad_files(tmp_path, content, match):
    path = tmp_path / "boxes.json"
    if content is not None:
        path.write_text(content)
    with pytest.raises(DetectorError, match=match):
        make_detector("fixed", model=str(path))


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"xyxy": [[0, 0, 1, 1]], "scores": [1.2], "query_ids": [0]}, "in \\[0, 1\\]"),
        ({"xyxy": [[0, 0, np.nan, 1]], "scores": [0.5], "query_ids": [0]}, "finite"),
        ({"xyxy": [[0, 0, 1, 1]], "scores": [0.5, 0.2], "query_ids": [0]}, "as many"),
        ({"xyxy": [[0, 0, 1, 1]], "scores": [0.5], "query_ids": [-1]}, ">= 0"),
    ],
)
def test_detections_are_validated(kwargs, match):
    with pytest.raises(DetectorError, match=match):
        Detections(**kwargs)


def test_requests_are_validated():
    with pytest.raises(DetectorError, match="uint8 RGB"):
        DetectionRequest(np.zeros((4, 4), np.uint8), ("a",))
    with pytest.raises(DetectorError, match="queries"):
        DetectionRequest(IMAGE, ("",))
