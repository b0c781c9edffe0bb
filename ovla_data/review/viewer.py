"""The Rerun display of a review: what the terminal decides, the viewer shows at once.

Nothing a person does in a Rerun viewer comes back to Python, so the terminal takes the
decisions and this module only logs, through an explicit ``RecordingStream`` (never the global
one). Entity paths:

- image rows: ``image`` (``rr.EncodedImage``, the stored bytes as they are),
  ``image/candidates`` (``rr.Boxes2D`` XYXY, labels ``"1 0.87"``, class id = the number; the
  box in force drawn thicker in amber) and ``image/decision`` (the decided or draft box, green
  for accepted/corrected, magenta for a draft, red for a rejected model box; cleared for
  "not visible");
- robot steps: ``cameras/<name>`` for every camera, the boxes under the annotated camera's;
  the episode's keyframes as ``episode/keyframes/<frame>`` (the annotated camera's stored
  image, logged once per episode, also on a ``frame`` timeline at its frame index) with
  ``episode/keyframes/<frame>/box`` (the box in force there: the decision's, green, or the
  model's, blue; red for a rejected one; thicker on the step being reviewed; re-logged only
  when it changes, cleared for "not visible");
- ``prompt``: an ``rr.TextDocument`` (markdown) with the object, status, reasons, the numbered
  candidates, the decision, progress and the keys.

Two timelines: ``step`` counts display events (so the viewer, following the newest data, shows
the sample in front of the reviewer, also after ``back``) and ``sample`` is the queue position.
The blueprint has one 2D view per camera, for a robot step a row of keyframe views under them,
and the prompt panel.

Sinks: ``save`` streams to an ``.rrd`` (read back with ``read_rrd``/``rrd_boxes``); ``serve``
starts the bundled ``rerun`` binary with ``--serve-web --bind 127.0.0.1`` (its own default,
like ``rr.serve_grpc``'s and ``rr.spawn``'s, is 0.0.0.0) and prints the URL; ``spawn`` starts a
native viewer the same way, only when a display exists (else it says so and serves instead).
"""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import sys
import tempfile
import time
import uuid
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import quote

import numpy as np

from ovla_data.records import Box, ReviewDecision
from ovla_data.review.errors import ReviewError
from ovla_data.review.queue import IMAGE_VIEW, Keyframe, ReviewSample

VIEWER_MODES = ("spawn", "serve", "save", "none")
APPLICATION_ID = "ovla-data-review"
KEYS_HELP = ("a accept · r reject · 1-9 choose · e edit/nudge · n not visible · u undo · "
             "b back · s skip · q quit")

CANDIDATE = (80, 160, 255)
IN_FORCE = (255, 190, 0)
DECIDED = (40, 220, 90)
DRAFT = (255, 0, 255)
REJECTED = (230, 40, 40)


def has_display() -> bool:
    """Whether a native window can open (X11 or Wayland on Linux; always on macOS, Windows)."""
    if sys.platform in ("darwin", "win32"):
        return True
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port nobody listens on at ``host`` right now."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return s.getsockname()[1]


def port_in_use(host: str, port: int) -> bool:
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as s:
        try:
            s.bind((host, port))
        except OSError:
            return True
    return False


def _connect_host(bind: str) -> str:
    return "127.0.0.1" if bind in ("0.0.0.0", "::", "") else bind


def _listening(host: str, port: int) -> bool:
    try:
        with socket.create_connection((host, port), timeout=0.2):
            return True
    except OSError:
        return False


def rerun_command() -> list[str]:
    """The bundled ``rerun`` viewer binary of the installed rerun-sdk, run directly (its
    ``rerun`` console script is a Python wrapper that would outlive a terminate)."""
    override = os.environ.get("RERUN_CLI_PATH")
    if override:
        return [override]
    try:
        import rerun_cli
    except ImportError:
        rerun_cli = None
    if rerun_cli is not None:
        folder = Path(rerun_cli.__file__).parent
        suffix = ".exe" if sys.platform.startswith("win") else ""
        for candidate in (folder / "Rerun.app" / "Contents" / "MacOS" / "Rerun",
                          folder / f"rerun{suffix}"):
            if candidate.is_file():
                return [str(candidate)]
    exe = shutil.which("rerun", path=os.path.dirname(sys.executable)) or shutil.which("rerun")
    if exe is None:
        raise ReviewError("the rerun viewer binary is not installed: pip install "
                          "'rerun-sdk==0.41.*'")
    return [exe]


def _die_with_parent():
    """A ``preexec_fn`` that makes the viewer get SIGTERM when this process dies (even by
    SIGKILL), so a killed review leaves no viewer holding its ports. Linux only; libc is
    loaded here, in the parent, so the child only makes one call before exec."""
    if not sys.platform.startswith("linux"):
        return None
    try:
        import ctypes
        import signal

        prctl = ctypes.CDLL(None, use_errno=True).prctl
    except (OSError, AttributeError):
        return None
    term = int(signal.SIGTERM)

    def preexec() -> None:  # pragma: no cover - runs in the child
        prctl(1, term)  # PR_SET_PDEATHSIG

    return preexec


@dataclass
class ViewerProcess:
    """A ``rerun`` viewer this review started: its gRPC proxy URL and, when served, the web
    viewer's URL. ``stop`` ends it (by its process id)."""

    process: subprocess.Popen
    bind: str
    port: int
    grpc_url: str
    web_url: str | None
    log_path: Path

    @classmethod
    def start(cls, *, serve_web: bool, bind: str = "127.0.0.1", port: int | None = None,
              web_port: int | None = None, timeout: float = 30.0) -> ViewerProcess:
        host = _connect_host(bind)
        if port is None:
            port = 9876 if not port_in_use(bind, 9876) else free_port(bind)
        elif port_in_use(bind, port):
            raise ReviewError(f"port {port} is in use on {bind}: pass another --port")
        args = rerun_command() + ["--bind", bind, "--port", str(port)]
        if serve_web:
            if web_port is None:
                web_port = 9090 if not port_in_use(bind, 9090) else free_port(bind)
            elif port_in_use(bind, web_port):
                raise ReviewError(f"port {web_port} is in use on {bind}: pass another "
                                  "--web-port")
            args += ["--serve-web", "--web-viewer-port", str(web_port)]
        else:
            args += ["--hide-welcome-screen"]
        log = tempfile.NamedTemporaryFile(prefix="ovla-rerun-", suffix=".log", delete=False)
        process = subprocess.Popen(
            args, stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT,
            preexec_fn=_die_with_parent())
        log.close()
        viewer = cls(process, bind, port, f"rerun+http://{host}:{port}/proxy", None,
                     Path(log.name))
        ports = [port] + ([web_port] if serve_web else [])
        deadline = time.monotonic() + timeout
        while not all(_listening(host, p) for p in ports):
            if process.poll() is not None or time.monotonic() > deadline:
                tail = viewer.output().strip().splitlines()[-1:] or ["no output"]
                viewer.stop()
                raise ReviewError(f"the rerun viewer did not start ({' '.join(args[-6:])}): "
                                  f"{tail[0]}")
            time.sleep(0.05)
        if serve_web:
            shown = socket.gethostname() if bind in ("0.0.0.0", "::") else host
            proxy = f"rerun+http://{shown}:{port}/proxy"
            viewer.web_url = f"http://{shown}:{web_port}/?url={quote(proxy, safe='')}"
        return viewer

    def output(self) -> str:
        try:
            return self.log_path.read_text(encoding="utf-8", errors="replace")
        except OSError:
            return ""

    def stop(self) -> None:
        if self.process.poll() is None:
            self.process.terminate()
            try:
                self.process.wait(timeout=5)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait(timeout=5)
        self.log_path.unlink(missing_ok=True)


def _media_type(data: bytes) -> str | None:
    if data[:2] == b"\xff\xd8":
        return "image/jpeg"
    if data[:8] == b"\x89PNG\r\n\x1a\n":
        return "image/png"
    return None


def _xyxy(box: Box) -> list[float]:
    return [box.x1, box.y1, box.x2, box.y2]


def _same(a: Box | None, b: Box | None) -> bool:
    if a is None or b is None:
        return False
    return bool(np.allclose(_xyxy(a), _xyxy(b), atol=1e-6))


def _fmt(box: Box | None) -> str:
    if box is None:
        return "none"
    return " ".join(f"{v:g}" for v in (round(c, 1) for c in _xyxy(box)))


def _keyframe_state(keyframe: Keyframe, decision: ReviewDecision | None,
                    here: bool) -> tuple:
    """(xyxy or None, label, color, radius) of a keyframe's box in force."""
    radius = 2.0 if here else 1.0
    if decision is None:
        box, word, color = keyframe.box, "model", CANDIDATE
    elif decision.action == "reject":
        box, word, color = decision.replaced or keyframe.box, "rejected", REJECTED
    else:
        box, word, color = decision.box, DECISION_WORDS[decision.action], DECIDED
    xyxy = tuple(_xyxy(box)) if box is not None else None
    return (xyxy, f"{keyframe.frame_index} {word}", color, radius)


DECISION_WORDS = {"accept": "accepted", "choose": "chose", "edit": "edited",
                  "reject": "rejected", "not_visible": "not visible"}


def describe(decision: ReviewDecision | None) -> str:
    """A decision in a few words: ``edited 10 20 30 40 by ana``."""
    if decision is None:
        return "not decided yet"
    word = DECISION_WORDS.get(decision.action, decision.action)
    if decision.action == "choose" and decision.candidate is not None:
        word = f"chose candidate {decision.candidate + 1}"
    if decision.box is not None:
        word += f" [{_fmt(decision.box)}]"
    if decision.reason:
        word += f" ({decision.reason})"
    return f"{word} by {decision.reviewer}"


def prompt_markdown(sample: ReviewSample, *, total: int, decision: ReviewDecision | None,
                    draft: Box | None, progress: str = "") -> str:
    """The prompt panel: what is asked, the numbered candidates, the decision and the keys."""
    item, record = sample.item, sample.record
    where = f"camera `{sample.annotated}`" if sample.is_robot else (
        f"camera `{item.camera}`" if item.camera else f"source `{item.source}`")
    lines = [f"## {item.object or '(no object)'}",
             f"**{sample.position + 1} / {total}** · {where} · {sample.width}×{sample.height} · "
             f"`{item.sample_id}`"]
    if sample.is_robot:
        lines.append(f"episode `{record.episode_id}` frame {record.frame_index}: "
                     f"*{record.instruction}*")
        if sample.keyframes:
            frames = " ".join(f"**{k.frame_index}**" if k.frame_index == record.frame_index
                              else str(k.frame_index) for k in sample.keyframes)
            lines.append(f"keyframes {frames}")
    reasons = f" ({', '.join(item.reasons)})" if item.reasons else ""
    lines.append(f"status `{item.status}`{reasons}")
    current = decision.box if decision is not None else sample.model_box
    if sample.candidates:
        lines += ["", "| # | score | x1 y1 x2 y2 |", "|---|---|---|"]
        for k, cand in enumerate(sample.candidates, start=1):
            mark = " ★" if _same(cand.box, current) else ""
            lines.append(f"| {k}{mark} | {cand.score:.2f} | {_fmt(cand.box)} |")
    else:
        lines += ["", "*no candidates: edit a box or mark not visible*"]
    lines += ["", f"**model box:** {_fmt(sample.model_box)}",
              f"**decision:** {describe(decision)}"]
    if draft is not None:
        lines.append(f"**draft:** {_fmt(draft)} (a saves it)")
    if progress:
        lines += ["", progress]
    lines += ["", f"`{KEYS_HELP}`"]
    return "\n".join(lines)


class ReviewViewer:
    """Logs review samples to a Rerun ``RecordingStream`` (``rec=None`` logs nothing)."""

    def __init__(self, rec=None, process: ViewerProcess | None = None, *,
                 save: Path | None = None) -> None:
        self.rec = rec
        self.process = process
        self.save = save
        self._step = 0
        self._views: tuple = ()
        self._boxed: set[str] = set()
        self._episode: str | None = None
        self._keyframes: dict[int, tuple] = {}
        self.url = process.web_url if process else None

    @property
    def enabled(self) -> bool:
        return self.rec is not None

    @classmethod
    def open(cls, mode: str, *, save: str | Path | None = None, bind: str = "127.0.0.1",
             port: int | None = None, web_port: int | None = None,
             notify: Callable[[str], None] = lambda _: None,
             recording_id: str | None = None) -> ReviewViewer:
        """A viewer for ``mode`` (spawn, serve, save, none); ``save`` adds an .rrd sink."""
        if mode not in VIEWER_MODES:
            raise ReviewError(f"unknown viewer {mode!r}: use one of {', '.join(VIEWER_MODES)}")
        if mode == "save" and save is None:
            raise ReviewError("--viewer save needs the .rrd path (--save FILE)")
        if mode == "none" and save is None:
            return cls()
        save_path = Path(save) if save is not None else None
        if save_path is not None:
            if save_path.is_dir():
                raise ReviewError(f"{save_path} is a directory; --save wants an .rrd file path")
            save_path.parent.mkdir(parents=True, exist_ok=True)
            if save_path.exists():
                notify(f"replacing {save_path} (the corrections log keeps every session)")
        process = None
        if mode == "spawn" and not has_display():
            notify("no display ($DISPLAY and $WAYLAND_DISPLAY are unset): serving the web "
                   "viewer instead")
            mode = "serve"
        if mode in ("spawn", "serve"):
            if bind not in ("127.0.0.1", "localhost", "::1"):
                notify(f"the viewer listens on {bind}: anyone who can reach this machine can "
                       "see the images")
            try:
                process = ViewerProcess.start(serve_web=mode == "serve", bind=bind, port=port,
                                              web_port=web_port)
            except ReviewError as err:
                if mode != "spawn":
                    raise
                notify(f"the native viewer did not open ({err}): serving the web viewer "
                       "instead")
                process = ViewerProcess.start(serve_web=True, bind=bind, port=port,
                                              web_port=web_port)
        import rerun as rr

        rec = rr.RecordingStream(APPLICATION_ID,
                                 recording_id=recording_id or f"review-{uuid.uuid4().hex[:12]}",
                                 send_properties=False)
        sinks = []
        if save_path is not None:
            sinks.append(rr.FileSink(str(save_path)))
        if process is not None:
            sinks.append(rr.GrpcSink(process.grpc_url))
        try:
            rec.set_sinks(*sinks)
        except Exception:
            if process is not None:
                process.stop()
            raise
        viewer = cls(rec, process, save=save_path)
        if process is not None and process.web_url:
            notify(f"viewer: {process.web_url}")
        elif process is not None:
            notify(f"viewer: native window (gRPC {process.grpc_url})")
        return viewer

    def _blueprint(self, sample: ReviewSample):
        import rerun.blueprint as rrb

        if sample.is_robot:
            views = [rrb.Spatial2DView(origin=f"cameras/{v.name}", name=v.name)
                     for v in sample.views]
            main = views[0] if len(views) == 1 else rrb.Grid(*views)
            if sample.keyframes:
                strip = [rrb.Spatial2DView(origin=self.keyframe_entity(k.frame_index),
                                           name=f"keyframe {k.frame_index}")
                         for k in sample.keyframes]
                main = rrb.Vertical(main, rrb.Grid(*strip, grid_columns=min(len(strip), 8),
                                                   name="keyframes"), row_shares=[3, 1])
        else:
            main = rrb.Spatial2DView(origin=IMAGE_VIEW, name="sample")
        return rrb.Blueprint(
            rrb.Horizontal(main, rrb.TextDocumentView(origin="prompt", name="review"),
                           column_shares=[3, 1]),
            rrb.TimePanel(timeline="step"),
        )

    @staticmethod
    def entity(sample: ReviewSample, view: str | None = None) -> str:
        """The entity path of a sample's view (default: the annotated one)."""
        name = view or sample.annotated
        return IMAGE_VIEW if not sample.is_robot else f"cameras/{name}"

    @staticmethod
    def keyframe_entity(frame: int) -> str:
        """The entity path of an episode's keyframe image (its box is under ``/box``)."""
        return f"episode/keyframes/{frame}"

    def _tick(self, sample: ReviewSample) -> None:
        self._step += 1
        self.rec.set_time("step", sequence=self._step)
        self.rec.set_time("sample", sequence=sample.position)

    def show(self, sample: ReviewSample, *, total: int, decision: ReviewDecision | None = None,
             draft: Box | None = None, progress: str = "",
             decisions: Mapping[str, ReviewDecision] | None = None) -> None:
        """Log a sample: its images, the numbered candidates, any decision, the prompt, and for
        a robot step its episode's keyframes (``decisions``: the final ones, by sample)."""
        if self.rec is None:
            return
        import rerun as rr

        views = tuple(v.name for v in sample.views) if sample.is_robot else (IMAGE_VIEW,)
        views += tuple(k.frame_index for k in sample.keyframes)
        if views != self._views:
            self.rec.send_blueprint(self._blueprint(sample))
            self._views = views
        self._tick(sample)
        for view in sample.views:
            self.rec.log(self.entity(sample, view.name),
                         rr.EncodedImage(contents=view.data, media_type=_media_type(view.data)))
        target = self.entity(sample)
        for stale in sorted(self._boxed - {target}):
            self.rec.log(f"{stale}/candidates", rr.Clear(recursive=False))
            self.rec.log(f"{stale}/decision", rr.Clear(recursive=False))
        self._boxed = {target}
        self._log_keyframe_images(sample)
        self._log_keyframe_boxes(sample, decision, decisions)
        self._log_boxes(sample, decision, draft)
        self._log_prompt(sample, total, decision, draft, progress)

    def update(self, sample: ReviewSample, *, total: int, decision: ReviewDecision | None,
               draft: Box | None = None, progress: str = "",
               decisions: Mapping[str, ReviewDecision] | None = None) -> None:
        """Re-log a sample's boxes and prompt after a decision or a nudge (not its images)."""
        if self.rec is None:
            return
        self._tick(sample)
        self._log_keyframe_boxes(sample, decision, decisions)
        self._log_boxes(sample, decision, draft)
        self._log_prompt(sample, total, decision, draft, progress)

    def _log_keyframe_images(self, sample: ReviewSample) -> None:
        """The episode's keyframe images, once per episode (stale frames cleared)."""
        import rerun as rr

        episode = sample.record.episode_id if sample.is_robot and sample.keyframes else None
        if episode == self._episode:
            return
        frames = {k.frame_index for k in sample.keyframes} if episode else set()
        for stale in sorted(set(self._keyframes) - frames):
            self.rec.log(self.keyframe_entity(stale), rr.Clear(recursive=True))
        self._episode, self._keyframes = episode, {}
        if episode is None:
            return
        for keyframe in sample.keyframes:
            data = keyframe.view.data
            self.rec.set_time("frame", sequence=keyframe.frame_index)
            self.rec.log(self.keyframe_entity(keyframe.frame_index),
                         rr.EncodedImage(contents=data, media_type=_media_type(data)))
            self._keyframes[keyframe.frame_index] = ()
        self.rec.disable_timeline("frame")

    def _log_keyframe_boxes(self, sample: ReviewSample, decision: ReviewDecision | None,
                            decisions: Mapping[str, ReviewDecision] | None) -> None:
        """Each keyframe's box in force, logged only where it changed since last shown."""
        import rerun as rr

        if self._episode is None or not sample.is_robot or decisions is None:
            return
        for keyframe in sample.keyframes:
            here = keyframe.sample_id == sample.sample_id
            decided = decision if here and decision is not None else decisions.get(
                keyframe.sample_id)
            state = _keyframe_state(keyframe, decided, here)
            if self._keyframes.get(keyframe.frame_index) == state:
                continue
            self._keyframes[keyframe.frame_index] = state
            entity = f"{self.keyframe_entity(keyframe.frame_index)}/box"
            xyxy, label, color, radius = state
            if xyxy is None:
                self.rec.log(entity, rr.Clear(recursive=False))
            else:
                self.rec.log(entity, rr.Boxes2D(
                    array=[list(xyxy)], array_format=rr.Box2DFormat.XYXY, labels=[label],
                    colors=[color], radii=[radius]))

    def _log_boxes(self, sample: ReviewSample, decision: ReviewDecision | None,
                   draft: Box | None) -> None:
        import rerun as rr

        target = self.entity(sample)
        current = decision.box if decision is not None else sample.model_box
        if sample.candidates:
            boxes = [_xyxy(c.box) for c in sample.candidates]
            chosen = [_same(c.box, current) for c in sample.candidates]
            self.rec.log(f"{target}/candidates", rr.Boxes2D(
                array=boxes, array_format=rr.Box2DFormat.XYXY,
                labels=[f"{k} {c.score:.2f}" for k, c in enumerate(sample.candidates, 1)],
                class_ids=list(range(1, len(boxes) + 1)),
                colors=[IN_FORCE if c else CANDIDATE for c in chosen],
                radii=[2.0 if c else 1.0 for c in chosen]))
        else:
            self.rec.log(f"{target}/candidates", rr.Clear(recursive=False))
        if draft is not None:
            box, label, color = draft, "draft", DRAFT
        elif decision is None:
            box = None
        elif decision.action == "reject":
            box, label, color = decision.replaced, "rejected", REJECTED
        elif decision.box is not None:
            box, label, color = decision.box, DECISION_WORDS[decision.action], DECIDED
        else:
            box = None
        if box is None:
            self.rec.log(f"{target}/decision", rr.Clear(recursive=False))
        else:
            self.rec.log(f"{target}/decision", rr.Boxes2D(
                array=[_xyxy(box)], array_format=rr.Box2DFormat.XYXY, labels=[label],
                colors=[color], radii=[2.0]))

    def _log_prompt(self, sample, total, decision, draft, progress) -> None:
        import rerun as rr

        text = prompt_markdown(sample, total=total, decision=decision, draft=draft,
                               progress=progress)
        self.rec.log("prompt", rr.TextDocument(text, media_type=rr.MediaType.MARKDOWN))

    def close(self) -> None:
        """Flush and end the recording (the .rrd gets its footer), stop a started viewer."""
        if self.rec is not None:
            self.rec.flush()
            self.rec.disconnect()
            self.rec = None
        if self.process is not None:
            self.process.stop()
            self.process = None


# ---- reading a saved review back ---------------------------------------------------------


def read_rrd(path: str | Path) -> dict[str, list[dict]]:
    """Every row logged to a saved review ``.rrd``, by entity path (``/image/candidates``...),
    as plain dicts of the Arrow columns (``Boxes2D:centers``, ``step``, ``sample``...)."""
    from rerun.chunk import RrdReader

    rows: dict[str, list[dict]] = {}
    for chunk in RrdReader(str(path)).stream():
        batch = chunk.to_record_batch()
        rows.setdefault(str(chunk.entity_path), []).extend(batch.to_pylist())
    for entity_rows in rows.values():
        entity_rows.sort(key=lambda r: (r.get("step") or 0))
    return rows


@dataclass(frozen=True)
class LoggedBoxes:
    """Boxes as logged at one step: pixel xyxy (Rerun stores centers and half sizes)."""

    step: int
    sample: int
    xyxy: np.ndarray
    labels: list[str]


def rrd_boxes(path: str | Path, entity: str) -> list[LoggedBoxes]:
    """The ``Boxes2D`` logged at ``entity`` (e.g. ``/image/decision``), in step order; a
    ``Clear`` shows as an empty box list."""
    out = []
    for row in read_rrd(path).get(entity if entity.startswith("/") else f"/{entity}", []):
        centers = row.get("Boxes2D:centers")
        halves = row.get("Boxes2D:half_sizes")
        if centers is None or halves is None:
            xyxy = np.zeros((0, 4))
        else:
            c, h = np.asarray(centers, dtype=np.float64), np.asarray(halves, dtype=np.float64)
            xyxy = np.concatenate([c - h, c + h], axis=1).reshape(-1, 4)
        out.append(LoggedBoxes(int(row.get("step") or 0), int(row.get("sample") or 0), xyxy,
                               list(row.get("Boxes2D:labels") or [])))
    return out


def logged_entities(path: str | Path) -> list[str]:
    return sorted(read_rrd(path))
