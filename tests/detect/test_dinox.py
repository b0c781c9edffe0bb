"""The DINO-X backend against a scripted stub of the V2 API on 127.0.0.1 (no real network)."""

from __future__ import annotations

import base64
import json
import socket
import threading
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Any

import numpy as np
import pytest

from ovla_data.detect import DetectionRequest, DetectorError, make_detector
from ovla_data.detect.dinox import DEFAULT_ENDPOINT, ENDPOINT_ENV, TOKEN_ENV, DinoXDetector

TOKEN = "tok-SECRET-0123456789abcdef"
TASK = "task-0001"

# -- the stub server -------------------------------------------------------------------------


@dataclass
class Reply:
    """One scripted answer: a dict body is sent as JSON, bytes as they are."""

    status: int = 200
    body: Any = None
    delay_s: float = 0.0
    headers: dict[str, str] = field(default_factory=dict)


def ok(data: dict[str, Any]) -> Reply:
    return Reply(200, {"code": 0, "msg": "ok", "data": data})


def created(task_uuid: str = TASK) -> Reply:
    return ok({"task_uuid": task_uuid})


def status(state: str, objects: list[dict[str, Any]] | None = None, **extra: Any) -> Reply:
    data: dict[str, Any] = {"uuid": TASK, "status": state, **extra}
    if state == "success":
        data["result"] = {"objects": objects or []}
    return ok(data)


def obj(category: str, bbox: list[float], score: float = 0.9) -> dict[str, Any]:
    return {"category": category, "bbox": bbox, "score": score}


@dataclass
class Seen:
    method: str
    path: str
    headers: dict[str, str]
    body: Any


class Stub:
    """Records every request; answers from a per-method script (the last reply repeats)."""

    def __init__(self) -> None:
        self.seen: list[Seen] = []
        self.script: dict[str, list[Reply]] = {"POST": [], "GET": []}
        self.lock = threading.Lock()
        self.url = ""

    def on(self, method: str, *replies: Reply) -> Stub:
        self.script[method].extend(replies)
        return self

    def next_reply(self, method: str) -> Reply:
        with self.lock:
            queue = self.script[method]
            if not queue:
                return Reply(500, {"code": 500, "msg": f"unscripted {method}"})
            return queue.pop(0) if len(queue) > 1 else queue[0]

    def calls(self, method: str) -> list[Seen]:
        return [s for s in self.seen if s.method == method]


def _handler(stub: Stub) -> type[BaseHTTPRequestHandler]:
    class Handler(BaseHTTPRequestHandler):
        def _answer(self) -> None:
            length = int(self.headers.get("Content-Length") or 0)
            raw = self.rfile.read(length) if length else b""
            body = json.loads(raw) if raw else None
            with stub.lock:
                stub.seen.append(Seen(self.command, self.path, dict(self.headers), body))
            reply = stub.next_reply(self.command)
            if reply.delay_s:
                threading.Event().wait(reply.delay_s)
            payload = (reply.body if isinstance(reply.body, bytes)
                       else json.dumps(reply.body).encode())
            try:
                self.send_response(reply.status)
                for key, value in reply.headers.items():
                    self.send_header(key, value)
                self.send_header("Content-Type", "application/json")
                self.send_header("Content-Length", str(len(payload)))
                self.end_headers()
                self.wfile.write(payload)
            except (BrokenPipeError, ConnectionResetError):  # the client timed out and left
                pass

        do_GET = do_POST = _answer

        def log_message(self, *args: Any) -> None:  # keep pytest output clean
            pass

    return Handler


@pytest.fixture
def stub() -> Iterator[Stub]:
    state = Stub()
    server = ThreadingHTTPServer(("127.0.0.1", 0), _handler(state))
    server.daemon_threads = True
    thread = threading.Thread(target=server.serve_forever, kwargs={"poll_interval": 0.01},
                              daemon=True)
    thread.start()
    state.url = f"http://127.0.0.1:{server.server_address[1]}"
    try:
        yield state
    finally:
        server.shutdown()
        server.server_close()
        thread.join(timeout=5)


@pytest.fixture(autouse=True)
def _loopback_only(monkeypatch: pytest.MonkeyPatch) -> None:
    for name in ("http_proxy", "HTTP_PROXY", "https_proxy", "HTTPS_PROXY", "all_proxy",
                 "ALL_PROXY", TOKEN_ENV, ENDPOINT_ENV):
        monkeypatch.delenv(name, raising=False)
    monkeypatch.setenv("no_proxy", "127.0.0.1,localhost")
    monkeypatch.setenv("NO_PROXY", "127.0.0.1,localhost")


@pytest.fixture
def sleeps() -> list[float]:
    return []


@pytest.fixture
def make(stub: Stub, sleeps: list[float]) -> Callable[..., DinoXDetector]:
    def factory(**options: Any) -> DinoXDetector:
        options = {"token": TOKEN, "endpoint": stub.url, "sleep": sleeps.append,
                   "timeout_s": 2.0, **options}
        return DinoXDetector(**options)

    return factory


def request(width: int = 64, height: int = 48, queries: tuple[str, ...] = ("red cup", "can")
            ) -> DetectionRequest:
    image = np.random.default_rng(0).integers(0, 255, (height, width, 3), dtype=np.uint8)
    return DetectionRequest(image, queries)


def sent_image(seen: Seen) -> np.ndarray:
    import cv2

    header, _, data = seen.body["image"].partition(",")
    assert header == "data:image/jpeg;base64"
    decoded = cv2.imdecode(np.frombuffer(base64.b64decode(data), np.uint8), cv2.IMREAD_COLOR)
    assert decoded is not None
    return decoded


# -- success ----------------------------------------------------------------------------------


def test_success_sends_the_v2_request_and_maps_categories(stub, make, capsys):
    stub.on("POST", created()).on("GET", status("success", [
        obj("can", [1, 2, 11, 12], 0.5), obj(" Red  Cup ", [3, 4, 20, 30], 0.8),
        obj("banana", [0, 0, 5, 5], 0.99)]))
    (result,) = make().detect([request()])

    (post,) = stub.calls("POST")
    assert post.path == "/v2/task/dinox/detection"
    assert post.headers["Token"] == TOKEN
    assert post.headers["Content-Type"] == "application/json"
    assert post.headers["Idempotency-Key"]
    assert post.body["model"] == "DINO-X-1.0"
    assert post.body["prompt"] == {"type": "text", "text": "red cup.can"}
    assert post.body["targets"] == ["bbox"]
    assert post.body["bbox_threshold"] == 0.25 and post.body["iou_threshold"] == 0.8
    assert sent_image(post).shape == (48, 64, 3)
    (get,) = stub.calls("GET")
    assert get.path == f"/v2/task_status/{TASK}" and get.headers["Token"] == TOKEN

    assert result.query_ids.tolist() == [0, 1]  # sorted by score; banana is not a query
    assert result.xyxy.tolist() == [[3, 4, 20, 30], [1, 2, 11, 12]]
    assert result.scores.tolist() == [0.8, 0.5]
    assert result.extra["unmapped"] == 1
    assert capsys.readouterr() == ("", "")


def test_running_then_success_polls_with_the_interval(stub, make, sleeps):
    stub.on("POST", created()).on("GET", status("waiting"), status("running"),
                                  status("success", [obj("can", [0, 0, 4, 4])]))
    (result,) = make(poll_interval_s=0.5).detect([request()])
    assert len(stub.calls("GET")) == 3
    assert sleeps == [0.5, 0.5]
    assert result.query_ids.tolist() == [1]


def test_each_request_is_one_task_in_order(stub, make):
    stub.on("POST", created("a"), created("b"))
    stub.on("GET", status("success", [obj("can", [0, 0, 4, 4])]),
            status("success", [obj("red cup", [0, 0, 8, 8]), obj("can", [0, 0, 2, 2], 0.1)]))
    first, second = make().detect([request(), request()])
    assert [s.path for s in stub.calls("GET")] == ["/v2/task_status/a", "/v2/task_status/b"]
    assert len(first) == 1 and len(second) == 2


def test_queries_with_dots_and_duplicates(stub, make):
    stub.on("POST", created()).on("GET", status("success", [obj("st john", [0, 0, 4, 4])]))
    (result,) = make().detect([request(queries=("St. John", "st john", "mug"))])
    assert stub.calls("POST")[0].body["prompt"]["text"] == "St John.mug"
    assert result.query_ids.tolist() == [0]


def test_large_image_is_resized_and_boxes_come_back_on_the_original(stub, make):
    stub.on("POST", created()).on("GET", status("success", [
        obj("can", [0, 0, 1536, 1024], 0.7), obj("red cup", [768, 512, 2000, 1100], 0.9),
        obj("can", [1600, 1100, 1700, 1200], 0.8)]))  # wholly outside the sent image
    (result,) = make().detect([request(3000, 2000)])
    assert sent_image(stub.calls("POST")[0]).shape == (1024, 1536, 3)
    np.testing.assert_allclose(result.xyxy, [[1500, 1000, 3000, 2000], [0, 0, 3000, 2000]])
    assert result.query_ids.tolist() == [0, 1]


def test_max_side_option_is_used_and_reported(stub, make):
    stub.on("POST", created()).on("GET", status("success"))
    detector = make(max_side=100, threshold=0.4, iou_threshold=0.5)
    (result,) = detector.detect([request(300, 150)])
    post = stub.calls("POST")[0]
    assert sent_image(post).shape == (50, 100, 3)
    assert post.body["bbox_threshold"] == 0.4 and post.body["iou_threshold"] == 0.5
    assert len(result) == 0 and result.extra["unmapped"] == 0
    assert detector.settings() == {"threshold": 0.4, "iou_threshold": 0.5, "max_side": 100}


# -- failures and retries ---------------------------------------------------------------------


def test_failed_task_raises_with_the_server_error(stub, make):
    stub.on("POST", created()).on("GET", status("failed", error="image too small"))
    with pytest.raises(DetectorError, match=f"task {TASK} failed: image too small"):
        make().detect([request()])


def test_gives_up_polling_after_max_wait(stub, make, sleeps):
    stub.on("POST", created()).on("GET", status("running"))
    with pytest.raises(DetectorError, match=r"still running after 3.0 s and 4 polls \(max_wait"):
        make(poll_interval_s=1.0, max_wait_s=3.0).detect([request()])
    assert len(stub.calls("GET")) == 4 and sleeps == [1.0, 1.0, 1.0]  # polls at t = 0, 1, 2, 3


@pytest.mark.parametrize(("first", "expected_sleeps"), [
    (Reply(429, {"code": 429, "msg": "too many requests"}), [1.0]),
    (Reply(429, b"slow down", headers={"Retry-After": "3"}), [3.0]),
    (Reply(500, b"<html>oops</html>"), [1.0]),
    (Reply(502, {"code": 502, "msg": "bad gateway"}), [1.0]),
    (Reply(200, {"code": 429, "msg": "rate limit exceeded", "data": None}), [1.0]),
])
def test_retryable_errors_are_retried_then_succeed(stub, make, sleeps, first, expected_sleeps):
    stub.on("POST", first, created()).on("GET", status("success", [obj("can", [0, 0, 4, 4])]))
    (result,) = make().detect([request()])
    posts = stub.calls("POST")
    assert len(posts) == 2 and len(result) == 1
    assert posts[0].headers["Idempotency-Key"] == posts[1].headers["Idempotency-Key"]
    assert sleeps == expected_sleeps


def test_retries_on_the_status_poll_too(stub, make, sleeps):
    stub.on("POST", created()).on("GET", Reply(503, b"busy"), status("success"))
    make().detect([request()])
    assert len(stub.calls("GET")) == 2 and sleeps == [1.0]


def test_503_forever_gives_up_after_max_retries(stub, make, sleeps):
    stub.on("POST", Reply(503, {"code": 503, "msg": "service unavailable"}))
    with pytest.raises(DetectorError) as info:
        make(max_retries=3, backoff_s=0.5).detect([request()])
    message = str(info.value)
    assert "after 4 attempts" in message and "HTTP 503" in message
    assert "service unavailable" in message and "\n" not in message
    assert len(stub.calls("POST")) == 4 and sleeps == [0.5, 1.0, 2.0]


@pytest.mark.parametrize(("reply", "needle"), [
    (Reply(401, {"code": 401, "msg": f"invalid token {TOKEN}"}), "HTTP 401"),
    (Reply(400, {"code": 400, "msg": "prompt is empty"}), "HTTP 400.*prompt is empty"),
    (Reply(404, b"no such route"), "HTTP 404.*no such route"),
    (Reply(200, {"code": 40001, "msg": "quota used up"}), "API code 40001: quota used up"),
    (Reply(302, b"", headers={"Location": "http://127.0.0.1:9/steal"}), "HTTP 302"),
])
def test_non_retryable_errors_fail_at_once(stub, make, sleeps, reply, needle):
    stub.on("POST", reply)
    with pytest.raises(DetectorError, match=needle) as info:
        make().detect([request()])
    assert TOKEN not in str(info.value)
    assert len(stub.calls("POST")) == 1 and sleeps == []


def test_401_names_the_token_variable(stub, make):
    stub.on("POST", Reply(401, {"code": 401, "msg": "unauthorized"}))
    with pytest.raises(DetectorError, match=TOKEN_ENV):
        make().detect([request()])


def test_timeout_is_retried(stub, make, sleeps):
    stub.on("POST", Reply(delay_s=2.0, body={"code": 0, "data": {"task_uuid": "late"}}),
            created())
    stub.on("GET", status("success"))
    make(timeout_s=0.5).detect([request()])
    posts = stub.calls("POST")
    assert len(posts) == 2 and sleeps == [1.0]
    assert posts[0].headers["Idempotency-Key"] == posts[1].headers["Idempotency-Key"]
    assert stub.calls("GET")[0].path == f"/v2/task_status/{TASK}"


def test_timeouts_forever_give_up(stub, make):
    stub.on("POST", Reply(delay_s=2.0, body={"code": 0}))
    with pytest.raises(DetectorError, match="after 2 attempts: timed out"):
        make(timeout_s=0.5, max_retries=1).detect([request()])


def test_connection_refused_is_retried_then_reported(sleeps):
    with socket.socket() as sock:  # a port nothing listens on
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    detector = DinoXDetector(token=TOKEN, endpoint=f"http://127.0.0.1:{port}",
                             sleep=sleeps.append, max_retries=2, timeout_s=1.0)
    with pytest.raises(DetectorError, match="after 3 attempts: connection error"):
        detector.detect([request()])
    assert sleeps == [1.0, 2.0]


@pytest.mark.parametrize(("post", "get", "needle"), [
    (Reply(200, b"<html>maintenance</html>"), None, "non-JSON"),
    (Reply(200, b"[1, 2]"), None, "JSON list, not an object"),
    (ok({"id": 3}), None, "without data.task_uuid"),
    (Reply(200, {"code": 0, "msg": "ok"}), None, "without a data object"),
    (created(), ok({"status": "success"}), "without data.result.objects"),
    (created(), ok({"status": "paused"}), "unknown status 'paused'"),
    (created(), status("success", [{"category": "can", "score": 0.5}]), "malformed object #0"),
    (created(), status("success", [obj("can", [0, 0, 1], 0.5)]), "malformed object #0"),
])
def test_bad_answers_are_one_line_errors(stub, make, sleeps, post, get, needle):
    stub.on("POST", post)
    if get is not None:
        stub.on("GET", get)
    with pytest.raises(DetectorError, match=needle) as info:
        make().detect([request()])
    assert "\n" not in str(info.value) and len(str(info.value)) < 400
    assert sleeps == []


# -- the token stays secret -------------------------------------------------------------------


@pytest.mark.parametrize(("post", "get"), [
    (Reply(401, f"bad Token: {TOKEN}".encode()), None),
    (Reply(200, f"echo {TOKEN}".encode()), None),
    (Reply(200, {"code": 7, "msg": f"token {TOKEN} banned"}), None),
    (created(), status("failed", error=f"header Token={TOKEN}")),
    (created(), status("success", [{"category": TOKEN, "bbox": "x", "score": 1}])),
    (Reply(503, {"code": 503, "msg": TOKEN}), None),
])
def test_token_never_appears_in_errors(stub, make, post, get):
    stub.on("POST", post)
    if get is not None:
        stub.on("GET", get)
    with pytest.raises(DetectorError) as info:
        make(max_retries=1).detect([request()])
    assert TOKEN not in str(info.value) and "***" in str(info.value)


def test_token_not_in_repr_or_settings(make):
    detector = make()
    for text in (repr(detector), str(detector), json.dumps(detector.settings())):
        assert TOKEN not in text
    assert detector.model_id == "DINO-X-1.0" and detector.revision is None


# -- configuration ----------------------------------------------------------------------------


def test_token_and_endpoint_from_the_environment(stub, monkeypatch, sleeps):
    monkeypatch.setenv(TOKEN_ENV, TOKEN)
    monkeypatch.setenv(ENDPOINT_ENV, stub.url + "/")
    stub.on("POST", created()).on("GET", status("success"))
    detector = make_detector("dinox", sleep=sleeps.append)
    assert isinstance(detector, DinoXDetector) and detector.endpoint == stub.url
    detector.detect([request()])
    assert stub.calls("POST")[0].headers["Token"] == TOKEN


@pytest.mark.parametrize(("env", "expected"), [
    (None, DEFAULT_ENDPOINT),
    ("api.example.com", "https://api.example.com"),  # the SDK's form: a bare host name
    ("http://10.0.0.2:8080/", "http://10.0.0.2:8080"),
])
def test_endpoint_resolution(monkeypatch, env, expected):
    if env is not None:
        monkeypatch.setenv(ENDPOINT_ENV, env)
    assert DinoXDetector(token=TOKEN).endpoint == expected
    assert DinoXDetector(token=TOKEN, endpoint="https://x.test").endpoint == "https://x.test"


def test_missing_token_names_the_variable():
    with pytest.raises(DetectorError, match=TOKEN_ENV):
        DinoXDetector()
    with pytest.raises(DetectorError, match=TOKEN_ENV):
        DinoXDetector(token="   ")


@pytest.mark.parametrize("options", [
    {"threshold": 1.5}, {"iou_threshold": -0.1}, {"timeout_s": 0}, {"max_wait_s": -1},
    {"poll_interval_s": -1}, {"max_retries": -1}, {"max_retries": 1.5}, {"max_side": 8},
    {"endpoint": "ftp://x"}, {"token": "two words"}, {"token": "tok\nInjected: 1"},
])
def test_bad_options_are_rejected(options):
    with pytest.raises(DetectorError) as info:
        DinoXDetector(**{"token": TOKEN, **options})
    assert TOKEN not in str(info.value)
    for bad_token in ("two words", "tok\nInjected: 1"):
        assert bad_token not in str(info.value)
