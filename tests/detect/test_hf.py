"""The transformers backend on tiny random OWLv2, OWL-ViT, Grounding DINO and MM-Grounding-DINO.

The weights are random, so nothing here asks for good boxes: the checks are shapes, pixel
coordinates, clipping, query bookkeeping, thresholds, batching and errors, which run the real
loading and post-processing code. The three traps of the module docstring each have tests, on
hand-made model outputs and end to end.
"""

from __future__ import annotations

import shutil
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("transformers", reason="the transformers backend needs the 'hf' extra")

from ovla_data.detect import DetectionRequest, Detections, DetectorError, make_detector  # noqa: E402
from ovla_data.detect.hf import (  # noqa: E402
    TransformersDetector,
    grounding_prompt,
    grounding_to_detections,
    owl_to_detections,
    token_queries,
)
from ovla_data.errors import MissingDependencyError  # noqa: E402

import tiny_models  # noqa: E402

ARCHS = ("owlv2", "owlvit", "grounding-dino", "mm-grounding-dino")


@pytest.fixture(scope="session")
def checkpoints(tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("tiny-detectors")
    return {
        "owlv2": tiny_models.build_tiny_owlv2(root / "owlv2"),
        "owlvit": tiny_models.build_tiny_owlvit(root / "owlvit"),
        "grounding-dino": tiny_models.build_tiny_grounding_dino(root / "gdino"),
        "mm-grounding-dino": tiny_models.build_tiny_grounding_dino(
            root / "mm-gdino", model_type="mm-grounding-dino"),
        "bert": tiny_models.build_tiny_bert(root / "bert"),
        "owlv2-bin": tiny_models.build_tiny_owlv2(root / "owlv2-bin", safe_serialization=False),
    }


@pytest.fixture(autouse=True)
def offline(monkeypatch) -> list:
    """Hub offline, and any attempt to open a network connection recorded (and refused)."""
    import huggingface_hub.constants

    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    monkeypatch.setattr(huggingface_hub.constants, "HF_HUB_OFFLINE", True)
    attempts: list = []

    def refuse(sock, address, *args):
        attempts.append(address)
        raise OSError(f"test refused a network connection to {address}")

    monkeypatch.setattr(socket.socket, "connect", refuse)
    return attempts


@pytest.fixture(scope="session")
def detectors(checkpoints) -> dict[str, TransformersDetector]:
    """One detector per architecture at threshold 0 (every box with a score above 0)."""
    return {arch: TransformersDetector(str(checkpoints[arch]), threshold=0.0, text_threshold=0.0,
                                       device="cpu") for arch in ARCHS}


def image(height: int, width: int, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (height, width, 3), dtype=np.uint8)


def assert_valid(found: Detections, request: DetectionRequest) -> None:
    assert found.xyxy.shape == (len(found), 4)
    assert (found.xyxy[:, [0, 1]] >= 0).all()
    assert (found.xyxy[:, 2] <= request.width).all()
    assert (found.xyxy[:, 3] <= request.height).all()
    assert (found.xyxy[:, 2:] > found.xyxy[:, :2]).all(), "no zero-area boxes"
    assert ((found.scores >= 0) & (found.scores <= 1)).all()
    assert (np.diff(found.scores) <= 0).all(), "sorted by score, best first"
    assert ((found.query_ids >= 0) & (found.query_ids < len(request.queries))).all()


def assert_same(a: list[Detections], b: list[Detections]) -> None:
    assert len(a) == len(b)
    for x, y in zip(a, b, strict=True):
        assert len(x) == len(y)
        np.testing.assert_allclose(x.xyxy, y.xyxy, atol=1e-3)
        np.testing.assert_allclose(x.scores, y.scores, atol=1e-4)
        np.testing.assert_array_equal(x.query_ids, y.query_ids)


# -- import and dependencies ------------------------------------------------------------------


def test_import_does_not_import_torch_or_transformers():
    code = ("import sys, ovla_data.detect.hf, ovla_data.detect.registry; "
            "print(sorted({'torch', 'transformers'} & set(sys.modules)))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


def test_missing_transformers_names_the_extra(monkeypatch, checkpoints):
    monkeypatch.setitem(sys.modules, "transformers", None)
    with pytest.raises(MissingDependencyError, match=r"pip install 'ovla-data\[hf\]'"):
        TransformersDetector(str(checkpoints["owlv2"]))


def test_registry_builds_it(checkpoints):
    detector = make_detector("transformers", model=str(checkpoints["owlv2"]), device="cpu")
    assert isinstance(detector, TransformersDetector) and detector.name == "transformers"


# -- loading errors: one line each ------------------------------------------------------------


@pytest.mark.parametrize(
    ("model", "match"),
    [
        ("{tmp}/nowhere", "does not exist"),
        ("./no/such/dir", "does not exist"),
        ("{bert}", "is a 'bert' model, not a zero-shot detector"),
        ("{bin}", "no .safetensors weights"),
        ("{empty}", "no config.json"),
        ("{file}", "is a file"),
        ("ovla-data-tests/not-cached", "neither a local directory nor in the Hugging Face cache"),
        ("", "needs a model directory or Hub id"),
    ],
)
def test_bad_models_raise_one_line_errors(model, match, checkpoints, tmp_path, offline):
    (tmp_path / "empty").mkdir()
    (tmp_path / "weights.safetensors").write_bytes(b"")
    model = model.format(tmp=tmp_path, bert=checkpoints["bert"], bin=checkpoints["owlv2-bin"],
                         empty=tmp_path / "empty", file=tmp_path / "weights.safetensors")
    with pytest.raises(DetectorError, match=match) as info:
        TransformersDetector(model, device="cpu")
    assert "\n" not in str(info.value)
    assert offline == [], "allow_download=False must never open a connection"


@pytest.mark.parametrize(
    ("options", "match"),
    [
        ({"threshold": 1.5}, "threshold must be a number in"),
        ({"text_threshold": -0.1}, "text_threshold must be a number in"),
        ({"batch_size": 0}, "batch_size must be a positive integer"),
        ({"device": "tpu"}, "device must be"),
    ],
)
def test_bad_options(options, match, checkpoints):
    with pytest.raises(DetectorError, match=match):
        TransformersDetector(str(checkpoints["owlv2"]), **options)


def test_cuda_without_gpu_is_refused(checkpoints, monkeypatch):
    import torch

    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)  # as on a CPU-only machine
    with pytest.raises(DetectorError, match="no CUDA GPU"):
        TransformersDetector(str(checkpoints["owlv2"]), device="cuda")


# -- provenance -------------------------------------------------------------------------------


def test_model_id_revision_and_settings(detectors, checkpoints, offline):
    owl, gdino = detectors["owlv2"], detectors["grounding-dino"]
    assert owl.model_id == str(checkpoints["owlv2"])
    assert owl.revision.startswith("sha256:") and len(owl.revision) == 7 + 64
    assert owl.revision != gdino.revision
    again = TransformersDetector(str(checkpoints["owlv2"]), device="cpu")
    assert again.revision == owl.revision, "the fingerprint is stable across loads"
    assert offline == []
    assert owl.settings() == {"threshold": 0.0, "dtype": "float32"}
    assert gdino.settings() == {"threshold": 0.0, "text_threshold": 0.0, "dtype": "float32"}


def test_revision_is_the_commit_of_a_hub_cache_snapshot(checkpoints, tmp_path):
    commit = "0123456789abcdef0123456789abcdef01234567"
    snapshot = tmp_path / "models--o--n" / "snapshots" / commit
    shutil.copytree(checkpoints["owlv2"], snapshot)
    assert TransformersDetector(str(snapshot), device="cpu").revision == commit


# -- trap 1: OWL's blank padding queries -------------------------------------------------------


def test_owl_drops_blank_padding_queries_before_choosing():
    # 3 boxes x 3 query columns; this image has 1 real query, columns 1-2 are blank padding
    logits = np.array([[0.0, 5.0, 5.0], [2.0, -1.0, 9.0], [-3.0, 0.0, 0.0]])
    boxes = np.tile([0.5, 0.5, 0.2, 0.2], (3, 1))
    found = owl_to_detections(logits, boxes, 1, 100, 100, square_pad=True, threshold=0.0)
    assert found.query_ids.tolist() == [0, 0, 0]
    np.testing.assert_allclose(found.scores, 1 / (1 + np.exp(-np.array([2.0, 0.0, -3.0]))))


def test_owl_short_query_list_in_a_batch_never_answers_padding(detectors):
    owl = detectors["owlv2"]
    a = DetectionRequest(image(48, 64, 1), ("red cup",))
    b = DetectionRequest(image(48, 64, 2), ("red cup", "blue mug", "a can"))
    found_a, found_b = owl.detect([a, b])
    assert len(found_a) > 0 and set(found_a.query_ids.tolist()) == {0}
    assert set(found_b.query_ids.tolist()) <= {0, 1, 2}
    assert_same([found_a], owl.detect([a]))


# -- trap 2: OWL boxes relative to the padded square, unclipped --------------------------------


def test_owlv2_boxes_scale_by_the_padded_square_and_clip():
    boxes = np.array([[0.5, 0.5, 0.2, 0.2], [0.5, 0.35, 0.2, 0.2], [0.5, 0.9, 0.2, 0.2],
                      [0.95, 0.1, 0.2, 0.2]])
    found = owl_to_detections(np.zeros((4, 1)), boxes, 1, 100, 40, square_pad=True,
                              threshold=0.0)
    # the square is 100 x 100: boxes 0 and 2 lie in its padding below the image (dropped), box 1
    # crosses the bottom edge and box 3 the right edge (clipped); scaled by (100, 40) instead,
    # box 1 would be [40, 10, 60, 18]
    np.testing.assert_allclose(found.xyxy, [[40, 25, 60, 40], [85, 0, 100, 20]])


def test_owlvit_boxes_scale_by_width_and_height():
    found = owl_to_detections(np.zeros((1, 1)), np.array([[0.5, 0.5, 0.2, 0.2]]), 1, 100, 40,
                              square_pad=False, threshold=0.0)
    assert found.xyxy.tolist() == [[40, 16, 60, 24]]


def test_owlv2_end_to_end_on_a_wide_image(detectors):
    # the tiny model's boxes are its 4 x 4 patch grid (tiny_models._grid_boxes): cells of a
    # quarter of the padded 100 x 100 square, so 25 x 25 px, clipped to the 100 x 40 image
    request = DetectionRequest(image(40, 100), ("red cup",))
    (found,) = detectors["owlv2"].detect([request])
    assert_valid(found, request)
    sizes = found.xyxy[:, 2:] - found.xyxy[:, :2]
    inside = (found.xyxy[:, 2] < 100) & (found.xyxy[:, 3] < 40)
    assert inside.any() and np.allclose(sizes[inside], 25, atol=0.01), "square cells: max side"
    assert np.isclose(found.xyxy[:, 3], 40).any(), "cells crossing the bottom edge are clipped"
    assert len(found) == 8, "the 8 cells lying in the padding are dropped"


def test_owlvit_end_to_end_on_a_wide_image(detectors):
    request = DetectionRequest(image(40, 100), ("red cup",))
    (found,) = detectors["owlvit"].detect([request])
    assert_valid(found, request)
    sizes = found.xyxy[:, 2:] - found.xyxy[:, :2]
    inside = (found.xyxy[:, 2] < 100) & (found.xyxy[:, 3] < 40)
    assert inside.any() and np.allclose(sizes[inside], [25, 10], atol=0.01), "stretched cells"


# -- trap 3: Grounding DINO prompts and token -> query mapping ---------------------------------


@pytest.mark.parametrize(
    ("queries", "prompt"),
    [
        (["a red cup", "a can"], "a red cup. a can."),
        (["A Red Cup", "CAN"], "a red cup. can."),
        (["  red   cup "], "red cup."),
        (["st. john's wort?", "mug"], "st john's wort. mug."),
    ],
)
def test_grounding_prompt_is_lower_case_with_periods(queries, prompt):
    built, spans = grounding_prompt(queries)
    assert built == prompt
    names = [built[s:e] for s, e in spans]
    assert names == [p.strip() for p in prompt.split(".") if p.strip()]


def test_grounding_prompt_refuses_a_query_of_separators_only():
    with pytest.raises(DetectorError, match="no words left"):
        grounding_prompt(["cup", " ?. "])


def test_token_owners_from_the_real_tokenizer(checkpoints):
    from transformers import AutoTokenizer

    tokenizer = AutoTokenizer.from_pretrained(checkpoints["grounding-dino"], local_files_only=True)
    prompt, spans = grounding_prompt(["a red cup", "bananas"])
    encoded = tokenizer(prompt, return_offsets_mapping=True)
    tokens = tokenizer.convert_ids_to_tokens(encoded["input_ids"])
    assert tokens == ["[CLS]", "a", "red", "cup", ".", "banana", "##s", ".", "[SEP]"]
    assert token_queries(encoded["offset_mapping"], spans).tolist() == [-1, 0, 0, 0, -1, 1, 1, -1,
                                                                       -1]


# tokens of "red cup. can." as Grounding DINO sees them, with their owning query
GD_TOKENS = ["[CLS]", "red", "cup", ".", "can", ".", "[SEP]", "[PAD]"]
GD_OWNERS = np.array([-1, 0, 0, -1, 1, -1, -1])  # one column fewer than probs: padding


@pytest.mark.parametrize(
    ("hot", "query_id", "score"),
    [
        ({"red": 0.8, "cup": 0.7}, 0, 0.8),  # the whole phrase "red cup"
        ({"cup": 0.6}, 0, 0.6),  # a partial phrase "cup"
        ({"red": 0.5, "cup": 0.6, "can": 0.9}, 1, 0.9),  # merged "red cup can", can hottest
        ({"red": 0.5, "cup": 0.95, "can": 0.9}, 0, 0.95),  # merged, cup hottest
        ({"[CLS]": 0.99, ".": 0.99, "[SEP]": 0.99, "can": 0.4}, 1, 0.4),  # specials own nothing
        ({"[PAD]": 0.99, "red": 0.3}, 0, 0.3),  # columns past the prompt are padding
        ({".": 0.9, "[SEP]": 0.9}, None, None),  # no query token clears text_threshold
        ({"cup": 0.2}, None, None),  # below text_threshold: an empty phrase, no box
    ],
)
def test_grounding_box_answers_the_query_owning_its_hottest_token(hot, query_id, score):
    probs = np.full((1, len(GD_TOKENS)), 0.01)
    for token, p in hot.items():
        probs[0, GD_TOKENS.index(token)] = p
    found = grounding_to_detections(probs, np.array([[0.5, 0.5, 0.5, 0.5]]), GD_OWNERS, 100, 40,
                                    threshold=0.1, text_threshold=0.25)
    if query_id is None:
        assert len(found) == 0
    else:
        assert found.query_ids.tolist() == [query_id]
        assert found.scores.tolist() == pytest.approx([score])
        assert found.xyxy.tolist() == [[25, 10, 75, 30]]


def test_grounding_repeated_words_stay_apart_by_position():
    # "red cup. blue cup." : the second "cup" belongs to "blue cup" although the words match
    owners = np.array([-1, 0, 0, -1, 1, 1, -1, -1])
    probs = np.array([[0.0, 0.1, 0.3, 0.0, 0.2, 0.9, 0.0, 0.0]])
    found = grounding_to_detections(probs, np.array([[0.5, 0.5, 1.2, 0.2]]), owners, 100, 40,
                                    threshold=0.1, text_threshold=0.25)
    assert found.query_ids.tolist() == [1]
    assert found.xyxy.tolist() == [[0, 16, 100, 24]], "clipped to the image"


def test_grounding_thresholds():
    owners = np.array([-1, 0, -1, 1, -1])
    probs = np.array([[0, 0.5, 0, 0.2, 0], [0, 0.3, 0, 0.9, 0], [0, 0.05, 0, 0.05, 0]])
    boxes = np.tile([0.5, 0.5, 0.5, 0.5], (3, 1))
    every = grounding_to_detections(probs, boxes, owners, 10, 10, threshold=0, text_threshold=0)
    assert every.scores.tolist() == [0.9, 0.5, 0.05] and every.query_ids.tolist() == [1, 0, 0]
    box = grounding_to_detections(probs, boxes, owners, 10, 10, threshold=0.4, text_threshold=0)
    assert box.scores.tolist() == [0.9, 0.5]
    text = grounding_to_detections(probs, boxes, owners, 10, 10, threshold=0, text_threshold=0.6)
    assert text.scores.tolist() == [0.9]


# -- end to end on every architecture ----------------------------------------------------------


@pytest.mark.parametrize("arch", ARCHS)
def test_threshold_zero_returns_valid_boxes(arch, detectors):
    requests = [DetectionRequest(image(40, 100, 1), ("red cup",)),
                DetectionRequest(image(60, 50, 2), ("red cup", "a can", "blue mug")),
                DetectionRequest(image(33, 33, 3), ("banana",))]
    results = detectors[arch].detect(requests)
    assert len(results) == 3
    for found, request in zip(results, requests, strict=True):
        assert len(found) > 0
        assert_valid(found, request)
    assert detectors[arch].detect([]) == []


@pytest.mark.parametrize("arch", ["owlv2", "grounding-dino"])
def test_thresholds_filter(arch, checkpoints, detectors, offline):
    request = DetectionRequest(image(48, 64), ("red cup", "a can"))
    (every,) = detectors[arch].detect([request])
    cut = float(np.median(every.scores))
    strict = TransformersDetector(str(checkpoints[arch]), threshold=cut, text_threshold=0.0,
                                  device="cpu")
    (kept,) = strict.detect([request])
    assert 0 < len(kept) < len(every) and (kept.scores > cut).all()
    above = every.scores > cut
    assert_same([kept], [Detections(every.xyxy[above], every.scores[above],
                                    every.query_ids[above])])
    none = TransformersDetector(str(checkpoints[arch]), threshold=1.0, device="cpu")
    assert len(none.detect([request])[0]) == 0
    assert offline == [], "loading and detecting never open a connection"


def test_grounding_text_threshold_filters(checkpoints, detectors):
    request = DetectionRequest(image(48, 64), ("red cup", "a can"))
    (every,) = detectors["grounding-dino"].detect([request])
    cut = float(np.median(every.scores))
    text = TransformersDetector(str(checkpoints["grounding-dino"]), threshold=0.0,
                                text_threshold=cut, device="cpu")
    (kept,) = text.detect([request])
    assert 0 < len(kept) < len(every) and (kept.scores > cut).all()


@pytest.mark.parametrize("arch", ARCHS)
def test_batch_size_does_not_change_answers(arch, checkpoints, detectors):
    # Grounding DINO pads a batch's images to a common size, so one size here; OWL resizes
    # each image on its own, so it gets mixed sizes
    sizes = [(48, 64)] * 5 if "grounding" in arch else [(48, 64), (40, 100), (64, 30), (50, 50),
                                                        (20, 90)]
    queries = [("red cup",), ("red cup", "a can"), ("blue mug", "banana", "a can"),
               ("toy robot",), ("green box", "plate")]
    requests = [DetectionRequest(image(h, w, i), q)
                for i, ((h, w), q) in enumerate(zip(sizes, queries, strict=True))]
    one = TransformersDetector(str(checkpoints[arch]), threshold=0.0, text_threshold=0.0,
                               batch_size=1, device="cpu")
    four = TransformersDetector(str(checkpoints[arch]), threshold=0.0, text_threshold=0.0,
                                batch_size=4, device="cpu")
    assert_same(one.detect(requests), four.detect(requests))


def test_grounding_splits_a_long_vocabulary_into_prompts(detectors):
    # the tiny model reads 32 tokens; 12 two-word names need 12 * 3 + 2 = 38
    names = tuple(f"{c} {o}" for c in ("red", "blue", "green")
                  for o in ("cup", "can", "mug", "bowl"))
    request = DetectionRequest(image(48, 64), names)
    gdino = detectors["grounding-dino"]
    assert len(gdino._grounding_parts([request])) == 2
    (found,) = gdino.detect([request])
    assert_valid(found, request)
    assert found.query_ids.max() >= 8, "queries of the second prompt keep their own ids"
    with pytest.raises(DetectorError, match="more than"):
        gdino.detect([DetectionRequest(image(48, 64), ("x" * 40,))])


def test_close_is_idempotent_and_final(checkpoints):
    detector = TransformersDetector(str(checkpoints["owlv2"]), device="cpu")
    with detector:
        assert len(detector.detect([DetectionRequest(image(20, 20), ("cup",))])) == 1
    detector.close()
    with pytest.raises(DetectorError, match="closed"):
        detector.detect([DetectionRequest(image(20, 20), ("cup",))])


@pytest.mark.parametrize("shape", [(300, 400), (61, 45), (40, 64), (1000, 700)])
def test_owlv2_pixels_with_opencv_match_the_processor(checkpoints, shape):
    from PIL import Image
    from transformers import AutoProcessor

    from ovla_data.detect.hf import owlv2_pixel_values

    processor = AutoProcessor.from_pretrained(checkpoints["owlv2"]).image_processor
    rng = np.random.default_rng(1)
    image = (rng.random((*shape, 3)) * 255).astype(np.uint8)
    reference = processor([Image.fromarray(image)], return_tensors="np")["pixel_values"]
    got = owlv2_pixel_values([image], processor)
    assert got is not None and got.shape == reference.shape and got.dtype == np.float32
    np.testing.assert_allclose(got, reference, atol=1e-4)
    processor.do_pad = False
    assert owlv2_pixel_values([image], processor) is None
