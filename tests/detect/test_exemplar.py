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


# -- non-maximum suppression ----------------------------------------------------------------


@pytest.mark.parametrize(
    ("boxes", "scores", "iou", "kept"),
    [
        ([], [], 0.3, []),
        ([[0, 0, 10, 10]], [0.2], 0.3, [0]),
        ([[0, 0, 10, 10], [1, 0, 11, 10], [20, 0, 30, 10]], [0.5, 0.9, 0.4], 0.3, [1, 2]),
        ([[0, 0, 10, 10], [1, 0, 11, 10], [20, 0, 30, 10]], [0.5, 0.9, 0.4], 0.9, [1, 0, 2]),
        ([[0, 0, 10, 10], [0, 0, 10, 10]], [0.5, 0.9], 1.0, [1, 0]),
        # a dropped box suppresses nothing: 2 overlaps 1 (dropped by 0) but not 0
        ([[0, 0, 10, 10], [5, 0, 15, 10], [10, 0, 20, 10]], [0.9, 0.8, 0.7], 0.3, [0, 2]),
    ],
)
def test_nms_keep(boxes, scores, iou, kept):
    from ovla_data.detect.exemplar import nms_keep

    got = nms_keep(np.asarray(boxes, dtype=float).reshape(-1, 4), np.asarray(scores), iou)
    assert got.tolist() == kept


# -- OWL image-guided mode (tiny random OWLv2 / OWL-ViT) ----------------------------------
#
# The weights are random, so these check bookkeeping, not box quality: the same logits and boxes
# as transformers' image_guided_detection, pixels on the real (non-square) image, query names,
# thresholds, batching, cache identity and errors.

OWL_SIZE = (240, 320)  # height, width: not square, so OWLv2's square padding matters


@pytest.fixture(scope="module")
def owl_models(tmp_path_factory):
    pytest.importorskip("transformers", reason="the OWL mode needs the 'hf' extra")
    import tiny_models

    root = tmp_path_factory.mktemp("tiny-owl")
    return {
        "owlv2": tiny_models.build_tiny_owlv2(root / "owlv2"),
        "owlvit": tiny_models.build_tiny_owlvit(root / "owlvit"),
        "grounding-dino": tiny_models.build_tiny_grounding_dino(root / "gdino"),
        "bert": tiny_models.build_tiny_bert(root / "bert"),
    }


@pytest.fixture
def offline(monkeypatch, owl_models):
    """Hub offline, and any network connection refused."""
    import socket

    import huggingface_hub.constants

    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    monkeypatch.setattr(huggingface_hub.constants, "HF_HUB_OFFLINE", True)

    def refuse(sock, address, *args):
        raise OSError(f"test refused a network connection to {address}")

    monkeypatch.setattr(socket.socket, "connect", refuse)
    return owl_models


def _accepted(obj, image, box):
    data = _jpeg(image)
    return AnnotatedImage(sample_id=make_sample_id("t", obj, data), object=obj, source="phone",
                          image=Image(bytes=data), width=image.shape[1], height=image.shape[0],
                          box=Box.from_xyxy(box), status="accepted")


@pytest.fixture(scope="module")
def owl_reviewed(tmp_path_factory):
    """Two accepted poster photos and one accepted plain can (no texture for SIFT)."""
    first, box1 = _photo(_poster(), 60, 50, 1.0, 0)
    second, box2 = _photo(_poster(), 150, 90, 0.8, 3)
    can = np.full((240, 320, 3), (40, 90, 200), np.uint8)
    rows = [_accepted("poster", first, box1), _accepted("poster", second, box2),
            _accepted("can", can, [100.0, 60.0, 160.0, 180.0])]
    out = tmp_path_factory.mktemp("owl-reviewed") / "reviewed"
    with ShardWriter(out, AnnotatedImage) as writer:
        writer.write_many(rows)
    return out


def _owl(models, reviewed, arch="owlv2", **options):
    from ovla_data.detect.exemplar import ExemplarDetector

    options.setdefault("device", "cpu")
    return ExemplarDetector(exemplars=str(reviewed), model=str(models[arch]), **options)


def _crops(reviewed, obj):
    import cv2

    from ovla_data.shards import ShardReader

    out = []
    for row in ShardReader(reviewed).iter_rows(columns=["object", "image", "box"]):
        if row["object"] == obj:
            rgb = cv2.imdecode(np.frombuffer(row["image"]["bytes"], np.uint8),
                               cv2.IMREAD_COLOR)[:, :, ::-1]
            b = row["box"]
            out.append(np.ascontiguousarray(rgb[int(b["y1"]):int(np.ceil(b["y2"])),
                                                int(b["x1"]):int(np.ceil(b["x2"]))]))
    return out


def _expected(detector, image, crops, arch, threshold):
    """What transformers' image_guided_detection says, one call per exemplar, in pixels."""
    import torch
    from PIL import Image as PILImage

    processor, model = detector._owl._processor.image_processor, detector._owl._model
    pixels = processor([PILImage.fromarray(image)], return_tensors="pt")["pixel_values"]
    logits = []
    with torch.inference_mode():
        for crop in crops:
            query = processor([PILImage.fromarray(crop)], return_tensors="pt")["pixel_values"]
            out = model.image_guided_detection(pixel_values=pixels, query_pixel_values=query)
            logits.append(out.logits[0, :, 0].double().numpy())
            cx, cy, w, h = out.target_pred_boxes[0].double().numpy().T
    scores = 1 / (1 + np.exp(-np.max(logits, axis=0)))
    height, width = image.shape[:2]
    sx, sy = (max(height, width),) * 2 if arch == "owlv2" else (width, height)
    xyxy = np.stack([(cx - w / 2) * sx, (cy - h / 2) * sy, (cx + w / 2) * sx,
                     (cy + h / 2) * sy], axis=1)
    xyxy = np.clip(xyxy, 0, [width, height, width, height])
    keep = (scores > threshold) & (xyxy[:, 2] > xyxy[:, 0]) & (xyxy[:, 3] > xyxy[:, 1])
    return xyxy[keep], scores[keep]


def _rows(xyxy, scores):
    """Boxes and scores as rows sorted lexicographically (order-free comparison)."""
    table = np.column_stack([xyxy, scores])
    return table[np.lexsort(table.T[::-1])]


@pytest.mark.parametrize("arch", ["owlv2", "owlvit"])
def test_owl_mode_gives_image_guided_detection_in_image_pixels(offline, owl_reviewed, arch):
    detector = _owl(offline, owl_reviewed, arch, threshold=0.0, nms_threshold=1.0)
    image, _ = _photo(_poster(), 120, 40, 1.1, seed=5)
    request = DetectionRequest(image, ("poster",))
    found = detector.detect([request])[0]

    xyxy, scores = _expected(detector, image, _crops(owl_reviewed, "poster"), arch, 0.0)
    assert len(found) == len(scores) > 0
    np.testing.assert_allclose(_rows(found.xyxy, found.scores), _rows(xyxy, scores),
                               atol=1e-3, rtol=1e-5)
    h, w = OWL_SIZE
    assert (found.xyxy[:, :2] >= 0).all() and (found.xyxy[:, 2] <= w).all()
    assert (found.xyxy[:, 3] <= h).all()
    assert (found.xyxy[:, 2:] > found.xyxy[:, :2]).all()
    assert (np.diff(found.scores) <= 0).all()
    assert found.query_ids.tolist() == [0] * len(found)
    if arch == "owlv2":
        # the 4 x 4 tiny grid over the 320 px padded square: its bottom row starts at y = 280,
        # below the 240 px image, so those 4 boxes are gone and the row above is clipped at 240
        assert len(found) == 12 and found.xyxy[:, 3].max() == 240
    else:
        assert len(found) == 16  # OWL-ViT stretches: the grid covers the image, clipped at edges


def test_owl_several_exemplars_score_each_box_by_the_best_one(offline, owl_reviewed):
    detector = _owl(offline, owl_reviewed, threshold=0.0, nms_threshold=1.0)
    image, _ = _photo(_poster(), 120, 40, 1.1, seed=5)
    found = detector.detect([DetectionRequest(image, ("poster",))])[0]
    one = _owl(offline, owl_reviewed, threshold=0.0, nms_threshold=1.0, per_object=1)
    first = one.detect([DetectionRequest(image, ("poster",))])[0]
    # two exemplars score each box by the better one, never below what the first alone gives
    best = {tuple(b): s for b, s in zip(found.xyxy.round(3).tolist(), found.scores, strict=True)}
    for box, score in zip(first.xyxy.round(3).tolist(), first.scores, strict=True):
        assert best[tuple(box)] >= score - 1e-9
    assert any(best[tuple(b)] > s + 1e-6 for b, s in
               zip(first.xyxy.round(3).tolist(), first.scores, strict=True))


def test_owl_boxes_answer_the_requested_object_names(offline, owl_reviewed):
    detector = _owl(offline, owl_reviewed, threshold=0.0)
    image, _ = _photo(_poster(), 30, 100, 0.9, seed=6)
    request = DetectionRequest(image, ("mug", "poster", "can"))
    found = detector.detect([request])[0]
    assert len(found) > 0
    names = {request.queries[i] for i in found.query_ids}
    assert names <= {"poster", "can"} and "mug" not in names
    assert found.extra["flags"] == ["no_exemplar"]
    for q in (1, 2):  # per-query NMS: a query's kept boxes overlap at most nms_threshold
        mine = found.xyxy[found.query_ids == q]
        iou = box_iou(mine, mine) - np.eye(len(mine))
        assert (iou <= detector.nms_threshold).all()

    nothing = detector.detect([DetectionRequest(image, ("mug",))])[0]
    assert len(nothing) == 0 and nothing.extra["flags"] == ["no_exemplar", "no_match"]


def test_owl_threshold_keeps_only_higher_scores(offline, owl_reviewed):
    image, _ = _photo(_poster(), 120, 40, 1.1, seed=5)
    request = DetectionRequest(image, ("poster",))
    every = _owl(offline, owl_reviewed, threshold=0.0).detect([request])[0]
    cut = float(np.median(every.scores))
    some = _owl(offline, owl_reviewed, threshold=cut).detect([request])[0]
    assert 0 < len(some) < len(every)
    assert len(some) == int((every.scores > cut).sum())
    assert (some.scores > cut).all()
    none = _owl(offline, owl_reviewed, threshold=1.0).detect([request])[0]
    assert len(none) == 0 and none.extra["flags"] == ["no_match"]


def test_owl_batches_give_the_same_answers(offline, owl_reviewed):
    requests = [DetectionRequest(_photo(_poster(), 20 + 40 * i, 30, 1.0, seed=i)[0], queries)
                for i, queries in enumerate([("poster",), ("can",), ("mug",),
                                             ("can", "poster")])]
    batched = _owl(offline, owl_reviewed, threshold=0.0, batch_size=3).detect(requests)
    single = _owl(offline, owl_reviewed, threshold=0.0, batch_size=1)
    one_by_one = [single.detect([r])[0] for r in requests]
    assert [len(d) for d in batched] == [len(d) for d in one_by_one]
    assert len(batched[2]) == 0 and all(len(d) for i, d in enumerate(batched) if i != 2)
    for a, b in zip(batched, one_by_one, strict=True):
        np.testing.assert_allclose(a.xyxy, b.xyxy, atol=1e-3)
        np.testing.assert_allclose(a.scores, b.scores, atol=1e-4)
        np.testing.assert_array_equal(a.query_ids, b.query_ids)
        assert a.extra["flags"] == b.extra["flags"]


def test_owl_settings_and_revision_key_the_cache(offline, owl_reviewed):
    from ovla_data.annotate import DetectionCache

    sift = make_detector("exemplar", exemplars=str(owl_reviewed))
    owl = _owl(offline, owl_reviewed)
    assert sift.exemplars["can"] == [] and len(sift.exemplars["poster"]) == 2  # plain: no
    assert owl.settings()["objects"] == ["can", "poster"]                      # keypoints
    can = DetectionRequest(np.full((240, 320, 3), (40, 90, 200), np.uint8), ("can",))
    assert sift.detect([can])[0].extra["flags"] == ["no_exemplar", "no_match"]
    assert owl.detect([can])[0].extra["flags"] == []
    assert owl.settings()["mode"] == "owl" and owl.settings()["model_type"] == "owlv2"
    assert owl.model_id == str(offline["owlv2"]) and sift.model_id == str(owl_reviewed)
    assert owl.revision.startswith("sha256:") and owl.revision != sift.revision
    keys = {DetectionCache("/c", d).key(b"image", ["poster"]) for d in
            (sift, owl, _owl(offline, owl_reviewed, "owlvit"),
             _owl(offline, owl_reviewed, threshold=0.3), _owl(offline, owl_reviewed, per_object=1))}
    assert len(keys) == 5
    assert owl.settings()["exemplars"] != _owl(offline, owl_reviewed,
                                               per_object=1).settings()["exemplars"]


def test_owl_mode_through_the_registry_and_close(offline, owl_reviewed):
    detector = make_detector("exemplar", exemplars=str(owl_reviewed),
                             model=str(offline["owlvit"]), device="cpu")
    assert detector.mode == "owl" and detector.model_type == "owlvit"
    settings = detector.settings()
    detector.close()
    detector.close()  # idempotent
    assert detector.settings() == settings  # the cache identity outlives the model
    with pytest.raises(DetectorError, match="closed"):
        detector.detect([DetectionRequest(np.zeros((8, 8, 3), np.uint8), ("can",))])


@pytest.mark.parametrize(
    ("model", "match"),
    [
        ("{tmp}/nowhere", "does not exist"),
        ("{grounding-dino}", "is a 'grounding-dino' model; the exemplar detector's image-guided "
                             "mode needs an OWLv2 or OWL-ViT checkpoint"),
        ("{bert}", "is a 'bert' model; the exemplar detector's image-guided mode"),
        ("ovla-data-tests/not-cached", "neither a local directory nor in the Hugging Face cache"),
    ],
)
def test_owl_bad_models_are_one_line_errors(offline, owl_reviewed, tmp_path, monkeypatch,
                                            model, match):
    from ovla_data.detect import hf

    model = model.format(tmp=tmp_path, **{k: str(v) for k, v in offline.items()})
    if not model.startswith("ovla-data-tests"):
        # local checkpoints of the wrong kind are refused before any weights load
        monkeypatch.setattr(hf.TransformersDetector, "__init__",
                            lambda *a, **k: pytest.fail("loaded a model it should refuse"))
    with pytest.raises(DetectorError, match=match) as info:
        make_detector("exemplar", exemplars=str(owl_reviewed), model=model, device="cpu")
    assert "\n" not in str(info.value)


def test_owl_options_are_checked(offline, owl_reviewed):
    for options, match in [({"threshold": 2}, "threshold must be"),
                           ({"nms_threshold": -1}, "nms_threshold must be"),
                           ({"batch_size": 0}, "batch_size must be"),
                           ({"per_object": 0}, "per_object must be")]:
        with pytest.raises(DetectorError, match=match):
            _owl(offline, owl_reviewed, **options)


def test_owl_mode_without_transformers_names_the_extra(offline, owl_reviewed, monkeypatch):
    import sys

    from ovla_data.errors import MissingDependencyError

    monkeypatch.setitem(sys.modules, "transformers", None)
    with pytest.raises(MissingDependencyError, match=r"pip install 'ovla-data\[hf\]'"):
        _owl(offline, owl_reviewed)


def test_cli_annotates_with_owl_exemplars(offline, owl_reviewed, tmp_path):
    from typer.testing import CliRunner

    from ovla_data.cli.app import app
    from ovla_data.records import CapturedImage
    from ovla_data.shards import ShardReader

    captures = tmp_path / "captures"
    rows = []
    for i in range(3):
        image, _ = _photo(_poster(), 30 + 50 * i, 40, 0.9, seed=10 + i)
        data = _jpeg(image)
        rows.append(CapturedImage(sample_id=make_sample_id("c", str(i), data), object="poster",
                                  source="phone", image=Image(bytes=data), width=320,
                                  height=240))
    with ShardWriter(captures, CapturedImage) as writer:
        writer.write_many(rows)
    out = tmp_path / "annotated"
    result = CliRunner().invoke(app, [
        "annotate", str(captures), "--out", str(out), "--detector", "exemplar",
        "--exemplars", str(owl_reviewed), "--model", str(offline["owlv2"]),
        "--options", '{"device": "cpu", "threshold": 0.0}', "--threshold", "0.0",
        "--no-cache", "-j", "1"])
    assert result.exit_code == 0, result.output
    assert "detector: exemplar" in result.output and "wrote 3 rows" in result.output
    reader = ShardReader(out)
    assert reader.manifest.info["detector_options"]["model"] == str(offline["owlv2"])
    annotated = list(reader.iter_records())
    assert len(annotated) == 3
    for row in annotated:
        assert row.box is not None and 0 <= row.box.x1 < row.box.x2 <= 320
        assert 0 <= row.box.y1 < row.box.y2 <= 240
        assert row.provenance.detector == "exemplar"
        assert row.provenance.model_id == str(offline["owlv2"])
        assert row.provenance.revision.startswith("sha256:")
        assert len(row.candidates) == 5 and {c.query for c in row.candidates} == {"poster"}


def test_statuses_choose_which_boxes_are_exemplars(reviewed):
    from ovla_data.detect.exemplar import ExemplarDetector

    default = ExemplarDetector(exemplars=reviewed)
    assert sorted(default.exemplars) == ["poster"]
    trusting = ExemplarDetector(exemplars=reviewed, statuses="auto,accepted")
    assert sorted(trusting.exemplars) == ["cup", "poster"]
    assert trusting.settings()["statuses"] == ["accepted", "auto"]
    assert trusting.revision.startswith("sha256:") and trusting.revision != default.revision
    with pytest.raises(DetectorError, match="statuses must be some of"):
        ExemplarDetector(exemplars=reviewed, statuses="needs_review")
