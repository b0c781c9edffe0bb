import pytest

from ovla_data.review.errors import ReviewError
from ovla_data.review.queue import (
    Prefetcher,
    QueueSpec,
    SampleLoader,
    build_queue,
    load_sample,
    read_items,
    select,
)
from ovla_data.shards import ShardReader

from review_rows import make_robot_row, make_row, write_set


def _indices(queue):
    return [item.index for item in queue]


def test_the_default_queue_is_needs_review_lowest_confidence_first(annotated):
    queue = build_queue(ShardReader(annotated), QueueSpec())
    assert _indices(queue) == [4, 1, 3, 0]  # no detection, then .2 .3 .4
    assert queue[0].score is None and queue[1].score == 0.2
    assert not any(item.spot_check for item in queue)


@pytest.mark.parametrize(("spec", "expected"), [
    (QueueSpec(mode="all"), [4, 1, 3, 0, 5, 2]),
    (QueueSpec(mode="low-score", score_below=0.35), [4, 1, 3]),
    (QueueSpec(mode="object=pear"), [1, 5]),
    (QueueSpec(objects=("apple",)), [4, 3, 0]),
    (QueueSpec(sources=("sim",)), [1]),
    (QueueSpec(reasons=("ambiguous", "no_detection")), [4, 1]),
    (QueueSpec(mode="needs_review", objects=("pear",), reasons=("low_score",)), []),
])
def test_modes_and_filters(annotated, spec, expected):
    assert _indices(build_queue(ShardReader(annotated), spec)) == expected


@pytest.mark.parametrize(("kwargs", "message"), [
    ({"mode": "uncertain"}, "unknown queue 'uncertain'"),
    ({"mode": "object="}, "unknown queue"),
    ({"sample_accepted": 1.5}, "--sample-accepted must be a share"),
    ({"score_below": -1}, "--score-below"),
])
def test_bad_specs_are_one_line_errors(kwargs, message):
    with pytest.raises(ReviewError, match=message):
        QueueSpec(**kwargs)


def test_spot_checks_are_seeded_auto_rows_mixed_in(tmp_path):
    rows = [make_row(i, score=0.1 + i / 100) for i in range(10)]
    rows += [make_row(100 + i, status="auto", score=0.9) for i in range(20)]
    reader = ShardReader(write_set(tmp_path / "s", rows))
    items = read_items(reader)
    spec = QueueSpec(sample_accepted=0.25, seed=3)
    queue = select(items, spec)
    spots = [item for item in queue if item.spot_check]
    assert len(queue) == 15 and len(spots) == 5
    assert all(item.status == "auto" for item in spots)
    assert [it.index for it in queue if not it.spot_check] == list(range(10))
    assert queue == select(items, spec), "the same seed gives the same queue"
    assert queue != select(items, QueueSpec(sample_accepted=0.25, seed=4))
    positions = [k for k, item in enumerate(queue) if item.spot_check]
    assert positions != list(range(10, 15)), "spot checks were all put at the end"
    assert len(select(items, QueueSpec(sample_accepted=0.01))) == 11, "a share rounds up to 1"


def test_an_unannotated_set_is_refused(shard_set_factory):
    with pytest.raises(ReviewError, match="run ovla-data annotate first"):
        build_queue(ShardReader(shard_set_factory(2, kind="captured")), QueueSpec())


def test_a_sample_holds_its_image_candidates_and_truth(annotated):
    reader = ShardReader(annotated)
    queue = build_queue(reader, QueueSpec())
    sample = load_sample(reader, queue, 3)
    assert sample.item.index == 0 and sample.position == 3
    assert sample.views[0].data[:2] == b"\xff\xd8" and (sample.width, sample.height) == (64, 48)
    assert len(sample.candidates) == 2 and sample.model_box == sample.candidates[0].box
    assert sample.has_truth and sample.truth.x1 == 17
    not_visible = load_sample(reader, queue, 1)
    assert not_visible.has_truth and not_visible.truth is None
    prefetch = Prefetcher(lambda k: load_sample(reader, queue, k))
    prefetch.prefetch(2)
    assert prefetch.get(2).position == 2 and prefetch.get(0).position == 0
    prefetch.close()


def test_robot_steps_queue_in_their_annotated_camera(tmp_path):
    rows = [make_robot_row(0, f, score=0.5 - f / 10) for f in range(3)]
    reader = ShardReader(write_set(tmp_path / "robot", rows))
    queue = build_queue(reader, QueueSpec())
    assert [it.frame_index for it in queue] == [2, 1, 0]
    assert queue[0].camera == "right" and queue[0].episode_id == "episode_000000"
    sample = load_sample(reader, queue, 0)
    assert sample.is_robot and sample.annotated == "right"
    assert [v.name for v in sample.views] == ["left", "right"]
    assert (sample.width, sample.height) == (32, 24)


def test_the_sample_loader_keeps_recent_row_groups(tmp_path):
    rows = [make_row(i, score=(i * 7 % 10) / 10 + 0.01) for i in range(10)]
    reader = ShardReader(write_set(tmp_path / "s", rows))  # row groups of 4 rows
    queue = build_queue(reader, QueueSpec())
    loader = SampleLoader(reader, queue, cache_groups=2)
    for k in range(len(queue)):
        got, want = loader(k), load_sample(reader, queue, k)
        assert got.record == want.record and got.position == k
    assert len(loader._tables) == 2
