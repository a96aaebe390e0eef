"""Live fusion: integrate a rotation's frames while it is being captured, so the Scan is ready a few
seconds after the platter stops, and the surface fused so far can be shown during the turn.

:class:`LiveFusion` is the ``on_frame`` consumer of :func:`station.capture.capture_rotation`.  For
each frame the capture has written, it hard-links the frame's depth PNG and colour JPEG into a
spool folder; once the turntable's status reports settle the frame's angle
(:class:`station.capture.LiveAngles`), it sends the frame to a fusion process, which reads the
files and integrates them in order (:class:`pipeline.fusion.Fusion`).  When the Rotation is
written, :meth:`LiveFusion.finish` sends the manifest's final angles: the process integrates the
frames still waiting, re-integrates only if the provisional angles were off by more than
``Fusion.reangle``'s tolerance, extracts the mesh and writes the Scan.  It reads the very files the
Rotation holds, so the Scan is the one ``station fuse`` would make from the Rotation afterwards.

A process, not a thread: Open3D holds the interpreter lock while it integrates (tens of
milliseconds per frame), which would stall the capture loop, the turntable's reader and the web
service in the same process.  The camera never waits for the fusion: frames queue when it falls
behind (a time-scaled virtual booth), and :meth:`finish` works off the queue first.

Units: metres, degrees, host seconds.
"""

from __future__ import annotations

import collections
import dataclasses
import logging
import multiprocessing
import os
import queue
import shutil
import threading
import time
from pathlib import Path

import numpy as np

from pipeline.fusion import FusionSettings

log = logging.getLogger(__name__)


_SPAWN_ENV = threading.Lock()  # the environment a spawned fusion process starts with is set under it


class LiveFusionError(RuntimeError):
    """The live fusion failed or does not match the written rotation; fuse it from disk instead."""


def _orphan_watch(parent: int) -> None:
    """In the fusion process: exit at once when the daemon is gone, whatever the main thread is
    blocked on (a half-written message from a parent killed mid-send, a long integration)."""
    while True:
        time.sleep(1.0)
        if os.getppid() != parent:
            os._exit(0)


def _fusion_process(K, width, height, T, settings: dict, inbox, outbox, preview_every: float, parent: int) -> None:
    """The fusion process: ("frame", depth path, colour path, angle) messages in order, then
    ("finish", final angles, scan path, extra metadata) or ("close",); answers go to ``outbox``
    (the write end of a pipe)."""
    from pipeline.fusion import Fusion, write_scan
    from pipeline.formats.rotation import Rotation
    from pipeline.progress import part

    threading.Thread(target=_orphan_watch, args=(parent,), name="orphan-watch", daemon=True).start()
    try:
        fusion = Fusion(K, width, height, T, FusionSettings(**settings))
        files = Rotation(Path("."), np.asarray(K), width, height, np.asarray(T), [], {})
        last_preview = time.monotonic()

        busy = [0.0, 0.0]  # wall and CPU seconds spent reading and integrating frames

        def add(depth_path: str, color_path: str | None, angle: float) -> None:
            t0, c0 = time.perf_counter(), time.process_time()
            if fusion.wants_next():
                depth, color = (
                    files.read_depth(Path(depth_path)),
                    files.read_color(Path(color_path) if color_path else None),
                )
            else:
                depth = color = None
            fusion.add(depth, color, angle)
            for p in (depth_path, color_path):
                if p:
                    Path(p).unlink(missing_ok=True)
            busy[0] += time.perf_counter() - t0
            busy[1] += time.process_time() - c0

        while True:
            try:
                msg = inbox.get(timeout=1.0)
            except queue.Empty:
                msg = ("idle",)
            if os.getppid() != parent:
                os._exit(0)  # the daemon died (SIGKILL leaves no chance to say so): nothing to fuse for
            if msg[0] == "frame":
                add(*msg[1:])
                if preview_every and time.monotonic() - last_preview >= preview_every:
                    V, F = fusion.preview()
                    outbox.send(("preview", fusion.frames_seen, V, F))
                    last_preview = time.monotonic()
            elif msg[0] == "finish":
                _, angles, pending, scan_path, extra = msg
                t0 = time.perf_counter()
                n_live = fusion.frames_seen
                work = _FinishWork(lambda f, m: outbox.send(("progress", f, m)), n_live, len(pending))
                moved = fusion.reangle(np.asarray(angles[:n_live]), progress=work.reintegrating) if n_live else 0.0
                for i, ((depth_path, color_path), a) in enumerate(zip(pending, angles[n_live:])):
                    add(depth_path, color_path, float(a))
                    work.frame(f"fusing the frames that came after the turn: {i + 1} of {len(pending)}")
                scan = fusion.finish(part(work.report, work.fraction, 1.0))
                scan.meta["live"] = {"frames_fused_during_turn": n_live, "frames_fused_after": len(angles) - n_live,
                                     "provisional_angle_error_max_deg": round(moved, 5), "reintegrated_for_angles": bool(moved > 0.02),
                                     "finish_after_turn_seconds": round(time.perf_counter() - t0, 3), "frame_seconds": round(busy[0], 3), "frame_cpu_seconds": round(busy[1], 3)}  # fmt: skip
                meta = write_scan(scan, scan_path, extra)
                outbox.send(("done", meta, int(len(scan.faces))))
                return
            elif msg[0] == "close":
                return
    except BaseException as e:  # reported to the parent
        try:
            outbox.send(("error", f"{type(e).__name__}: {e}"))
        except OSError:
            pass


class _FinishWork:
    """The progress of the live fusion's finish (pipeline.progress, in frame integrations): the
    frames still waiting, the live ones again if their angles moved, then ``Fusion.finish``,
    whose share of a whole fusion is ``1 - FRAMES_SHARE``."""

    def __init__(self, report, n_live: int, n_pending: int):
        from pipeline.fusion import FRAMES_SHARE
        from pipeline.progress import Work

        self.report = report
        self._n_live = n_live
        self._finish = (n_live + n_pending) * (1.0 - FRAMES_SHARE) / FRAMES_SHARE
        self._work = Work(report, max(n_pending + self._finish, 1.0))
        self._again = 0.0

    @property
    def fraction(self) -> float:
        return self._work.fraction

    def reintegrating(self, fraction: float, message: str) -> None:
        """``Fusion.reangle``'s progress: the live frames integrated again (their units added once)."""
        if self._again == 0.0:
            self._work.revise(self._work.total + self._n_live)
        units = fraction * self._n_live
        self._work.advance(units - self._again, message)
        self._again = units

    def frame(self, message: str) -> None:
        self._work.advance(1.0, message)


class LiveFusion:
    """Streaming fusion, in its own process, of the rotation being captured.

    Args:
        spool: a folder (created; removed by :meth:`finish`/:meth:`close`) for the frame links,
            on the same file system as the capture.
        K: (3, 3) intrinsics; width, height: image size, pixels.
        camera_to_turntable: (4, 4) camera pose in the turntable frame.
        settings: the fusion settings (the fuse stage's, so the Scans agree).
        preview_every: host seconds between two live previews of the fused surface (0 = none).
        threads: OpenMP threads of the fusion process.
    """

    def __init__(self, spool: Path, K: np.ndarray, width: int, height: int, camera_to_turntable: np.ndarray,
                 settings: FusionSettings = FusionSettings(), preview_every: float = 1.5, threads: int = 1):  # fmt: skip
        self.spool = Path(spool)
        self.spool.mkdir(parents=True, exist_ok=False)
        ctx = multiprocessing.get_context("spawn")  # the daemon has threads: fork would copy held locks
        # Frames go out through a queue (its feeder thread buffers them: the capture never waits
        # on the fusion); answers come back on a pipe whose write end only the fusion process
        # holds, read by a thread of ours: if the process dies, even halfway through a message,
        # the reader gets end-of-file instead of waiting for the rest of it for ever.
        self._inbox = ctx.Queue()
        self._inbox.cancel_join_thread()  # never wait at exit for frames a dead process will not read
        self._outbox, child_end = ctx.Pipe(duplex=False)
        self._proc = ctx.Process(target=_fusion_process, name="layerscan-live-fusion", daemon=True,
                                 args=(np.asarray(K, float), int(width), int(height), np.asarray(camera_to_turntable, float),
                                       dataclasses.asdict(settings), self._inbox, child_end, preview_every, os.getpid()))  # fmt: skip
        # OpenMP threads of the fusion process, fixed before it loads Open3D: one integrates a
        # 640x400 frame in 19 ms here, two take 26-35 ms (their hand-offs cost more than the split
        # gains on a frame this small), and one leaves the other core to the camera and service.
        with _SPAWN_ENV:
            saved = os.environ.get("OMP_NUM_THREADS")
            os.environ["OMP_NUM_THREADS"] = str(int(threads))
            try:
                self._proc.start()
            finally:
                if saved is None:
                    os.environ.pop("OMP_NUM_THREADS", None)
                else:
                    os.environ["OMP_NUM_THREADS"] = saved
                child_end.close()  # the child has its own copy now; ours would keep the pipe open
        self._waiting: collections.deque = (
            collections.deque()
        )  # (t_host, depth link, colour link) without a settled angle
        self._sent_t: list[float] = []  # host times of the frames sent, in order
        self._live = None
        self._n = 0
        self._lock = threading.Lock()
        self._preview: tuple[int, np.ndarray, np.ndarray] | None = None
        self._error: str | None = None
        self._result: tuple[dict, int] | None = None
        self._on_progress = None  # finish()'s progress callback, called by the reader thread
        self._ended = False  # the pipe reached end-of-file: the process is gone
        self._abandoned: str | None = None
        self._changed = threading.Condition()
        self._stop = threading.Event()
        self._reader = threading.Thread(target=self._read, name="live-fusion-read", daemon=True)
        self._reader.start()
        self._feeder = threading.Thread(target=self._feed, name="live-fusion-feed", daemon=True)
        self._feeder.start()

    # --- the capture's side -----------------------------------------------------------------

    def on_frame(self, frame, files: tuple[Path, Path | None], live) -> None:
        """``capture_rotation``'s ``on_frame``: link the frame's files into the spool (returns at once)."""
        self._live = live
        links = []
        for src in files:
            if src is None:
                links.append(None)
                continue
            dst = self.spool / f"{self._n:06d}{Path(src).suffix}"
            try:
                os.link(src, dst)
            except OSError:  # another file system, or one without hard links
                shutil.copyfile(src, dst)
            links.append(str(dst))
        self._n += 1
        with self._lock:
            self._waiting.append((frame.t_host, *links))

    @property
    def frames_sent(self) -> int:
        """Frames handed to the fusion process so far."""
        return len(self._sent_t)

    @property
    def pid(self) -> int | None:
        """The fusion process's id."""
        return self._proc.pid

    def preview(self) -> tuple[int, np.ndarray, np.ndarray] | None:
        """(frames fused, vertices (V, 3) float32 metres, faces (F, 3) int32) of the newest live
        preview of the fused surface, or None before the first."""
        return self._preview

    def _read(self) -> None:
        """The reader thread: the fusion process's answers, until end-of-file (previews are kept,
        the result and errors recorded, and whoever waits in :meth:`finish` woken)."""
        try:
            while True:
                msg = self._outbox.recv()
                with self._changed:
                    if msg[0] == "progress":
                        on_progress = self._on_progress
                        if on_progress is not None:
                            try:
                                on_progress(float(msg[1]), str(msg[2]))
                            except Exception:  # the caller's; the fusion goes on
                                log.exception("live fusion progress callback")
                    elif msg[0] == "preview":
                        self._preview = (msg[1], msg[2], msg[3])
                    elif msg[0] == "error":
                        self._error = msg[1]
                    elif msg[0] == "done":
                        self._result = (msg[1], msg[2])
                    self._changed.notify_all()
        except (EOFError, OSError, ValueError):
            pass
        except Exception as e:  # an answer that does not unpickle: the process is not to be trusted
            self._error = f"unreadable answer from the fusion process ({type(e).__name__}: {e})"
        finally:
            with self._changed:
                self._ended = True
                self._changed.notify_all()

    # --- sending settled frames -------------------------------------------------------------

    def _feed(self) -> None:
        while not self._stop.wait(0.05):
            live = self._live
            if live is None:
                continue
            try:
                self._send_settled(live)
            except Exception as e:
                log.exception("live fusion feed")
                self._error = f"{type(e).__name__}: {e}"
                return

    def _send_settled(self, live) -> None:
        with self._lock:
            t0 = live.t_start
            while self._waiting and self._waiting[0][0] < t0:
                self._unlink(self._waiting.popleft())  # exposed before the turn began: not part of the rotation
            if not self._waiting:
                return
            angles = live.at(np.array([w[0] for w in self._waiting]))
            for a in angles:
                if not np.isfinite(a):
                    break  # in order: the rest wait for more status reports
                t, depth, color = self._waiting.popleft()
                self._inbox.put(("frame", depth, color, float(a)))
                self._sent_t.append(t)

    @staticmethod
    def _unlink(entry) -> None:
        for p in entry[1:]:
            if p:
                Path(p).unlink(missing_ok=True)

    # --- the end ----------------------------------------------------------------------------

    def finish(
        self, manifest: dict, scan_path: Path, extra: dict | None = None, timeout: float = 300.0, progress=None
    ) -> tuple[dict, int]:
        """Write the Scan of the written rotation from the frames fused live and the manifest's
        final angles; returns (the Scan's metadata as :func:`pipeline.fusion.write_scan` wrote
        it, faces).  ``timeout``: host seconds from now; the deadline holds whatever the fusion
        process does (it is killed when it passes).  ``progress(fraction, message)``
        (pipeline.progress) is called from the reader thread as the process works off the frames
        still waiting and finishes the mesh; it must not raise and must return quickly.

        Raises:
            LiveFusionError: the live fusion failed, died, missed the deadline, was abandoned
                (:meth:`abandon`), or its frames are not the manifest's.
        """
        deadline = time.monotonic() + timeout
        self._on_progress = progress
        self._stop.set()
        self._feeder.join(timeout=5)
        try:
            live = self._live
            if live is None:
                raise LiveFusionError("no frame reached the live fusion")
            self._raise_if_failed()
            start = live.t_start
            scale = float(manifest.get("turntable", {}).get("time_scale", 1.0))
            final = manifest["frames"]
            # The manifest keeps the frames from the turn's start to its last status report, in
            # order: the ones sent first, then some of those still waiting (later ones have no angle).
            pending = [w for w in self._waiting if w[0] >= start]
            n_sent = len(self._sent_t)
            if not n_sent <= len(final) <= n_sent + len(pending):
                raise LiveFusionError(
                    f"the rotation keeps {len(final)} frames, the live fusion had {n_sent} + {len(pending)} waiting"
                )
            pending = pending[: len(final) - n_sent]
            t_live = (np.array(self._sent_t + [w[0] for w in pending]) - start) * scale
            if len(final) and np.max(np.abs(t_live - np.array([f["t"] for f in final]))) > 1e-3:
                raise LiveFusionError("the live fusion's frames are not the rotation's (time stamps differ)")
            self._inbox.put(
                (
                    "finish",
                    [float(f["angle_deg"]) for f in final],
                    [(d, c) for _, d, c in pending],
                    str(scan_path),
                    extra or {},
                )
            )
            with self._changed:
                while self._result is None:
                    self._raise_if_failed()
                    left = deadline - time.monotonic()
                    if left <= 0:
                        raise LiveFusionError(f"the live fusion did not finish within {timeout:.0f} s")
                    self._changed.wait(min(left, 0.5))
                    if self._result is None and not self._proc.is_alive() and not self._reader.is_alive():
                        self._ended = True
            return self._result
        finally:
            self.close()

    def _raise_if_failed(self) -> None:
        if self._abandoned:
            raise LiveFusionError(f"the live fusion was abandoned: {self._abandoned}")
        if self._error:
            raise LiveFusionError(f"live fusion failed: {self._error}")
        if self._ended and self._result is None:
            self._proc.join(timeout=1)
            raise LiveFusionError(f"the live fusion process ended (exit code {self._proc.exitcode})")

    def abandon(self, reason: str) -> None:
        """From any thread: give up on this fusion now (its session was deleted, the daemon is
        stopping); a :meth:`finish` waiting on it raises, and the process is killed."""
        with self._changed:
            self._abandoned = reason
            self._changed.notify_all()
        if self._proc.is_alive():
            self._proc.kill()

    def close(self) -> None:
        """Stop the process and remove the spool (also after :meth:`finish`)."""
        self._stop.set()
        if self._feeder.is_alive() and threading.current_thread() is not self._feeder:
            self._feeder.join(timeout=5)
        if self._proc.is_alive():
            try:
                self._inbox.put(("close",))
            except (OSError, ValueError):
                pass
            self._proc.join(timeout=5)
            if self._proc.is_alive():
                self._proc.kill()
                self._proc.join(timeout=5)
        self._reader.join(timeout=2)
        try:
            self._outbox.close()
        except OSError:
            pass
        self._inbox.close()
        shutil.rmtree(self.spool, ignore_errors=True)
