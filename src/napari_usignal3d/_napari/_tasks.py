"""Run core computations off the GUI thread, with progress, warnings and a Cancel button.

The core functions report progress through plain callbacks (``progress(done, total)``), so a
task runs the function in a plain helper thread, and the GUI thread polls the thread's queue
with a ``QTimer`` (every 50 ms) to show progress, stage names and the result.  Nothing else runs
in the GUI thread while the core computes: no napari progress bar (creating one repaints the
whole window, ~2 s with 3D volumes shown), no relay thread, and progress that reaches the dock
at most ten times a second, so the computation gets the cores.

A cancel request sets a :class:`threading.Event`: the result is dropped at once, the next
progress callback raises :class:`Cancelled` inside the core, and core functions that take a
``cancel`` argument get the event itself (:meth:`Reporter.core_options`), so they can stop
worker processes without waiting for the next report: ``compute_basis`` terminates its
eigensolver processes within ~50 ms and frees their shared memory.  :class:`Cancelled` is an
eigensolver :class:`~napari_usignal3d.harmonics.eigen.SolveCancelled`, so a progress report
that raises it inside a solve also ends every worker of that solve.

Some core steps hold Python's global interpreter lock for a long time (mesh decimation: 0.25 s
on the sample cell, more on a loaded machine), which would freeze the GUI thread however the
work is scheduled.  Such tasks run in a forked child process instead (``start(...,
process=True)``, Linux; :class:`napari_usignal3d.child_process.ChildProcess`, the runner the
batch's time-limited cells use too): the child inherits the task's inputs, sends progress,
warnings and the pickled result back through a pipe, and Cancel kills its whole process
group at once (the eigensolver's worker processes included).

Warnings the core issues in the task thread are collected (not printed to the terminal) and
shown as napari notifications in the GUI thread (:class:`WarningCollector`).
"""

from __future__ import annotations

import inspect
import queue
import threading
import time
import warnings
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Protocol

from napari.utils.notifications import Notification, show_error, show_info, show_warning

from napari_usignal3d.child_process import CAN_FORK, ChildCancelled, ChildDied, ChildProcess
from napari_usignal3d.harmonics.eigen.errors import SolveCancelled

if TYPE_CHECKING:
    from qtpy.QtCore import QTimer

_POLL_MS = 50
_PROGRESS_EVERY_S = 0.1


class Cancelled(SolveCancelled):
    """Raised inside a task's progress callback once the user pressed Cancel.

    A :class:`SolveCancelled`: raised from a progress report inside ``compute_basis``, the
    eigensolver treats it as its own cancel (every worker process of the solve ends, none is
    kept for the next solve).
    """


# -- warnings ----------------------------------------------------------------------------------
@dataclass(frozen=True)
class CaughtWarning:
    """One warning a core function issued during a task: its class, code and text."""

    category: type[Warning]
    message: str

    @property
    def code(self) -> str:
        """The warning class's stable ``code`` (``"other"`` for warnings of other packages)."""
        return str(getattr(self.category, "code", "other"))


class WarningCollector:
    """Collect the warnings issued in chosen threads, leave every other thread's alone.

    ``warnings.catch_warnings`` is process-wide: two overlapping tasks (two docks computing at
    once) would restore each other's state and lose warnings for good.  This collector installs
    one ``showwarning`` hook and one ``"always"`` filter for user warnings while any thread
    collects (so that a warning repeated on a second run is shown again, and an ``"error"``
    filter does not turn it into a failed task), routes each warning by thread, and removes only
    its own hook and filter when the last thread stops.
    """

    _ENTRY = ("always", None, UserWarning, None, 0)

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._sinks: dict[int, list[list[CaughtWarning]]] = {}
        self._previous: Any = None

    @contextmanager
    def collect(self) -> Iterator[list[CaughtWarning]]:
        """``with COLLECTOR.collect() as caught:`` warnings of this thread go to ``caught``."""
        sink: list[CaughtWarning] = []
        ident = threading.get_ident()
        with self._lock:
            if not self._sinks:
                self._previous = warnings.showwarning
                warnings.showwarning = self._show
                _filters().insert(0, self._ENTRY)
                warnings._filters_mutated()  # type: ignore[attr-defined]
            self._sinks.setdefault(ident, []).append(sink)
        try:
            yield sink
        finally:
            with self._lock:
                stack = self._sinks.get(ident, [])
                if sink in stack:
                    stack.remove(sink)
                if not stack:
                    self._sinks.pop(ident, None)
                if not self._sinks:
                    if warnings.showwarning == self._show:
                        warnings.showwarning = self._previous
                    if self._ENTRY in warnings.filters:
                        _filters().remove(self._ENTRY)
                        warnings._filters_mutated()  # type: ignore[attr-defined]

    def _show(self, message, category, filename, lineno, file=None, line=None) -> None:
        stack = self._sinks.get(threading.get_ident())
        if stack:
            stack[-1].append(CaughtWarning(category, str(message)))
            return
        previous = self._previous or warnings._showwarning_orig  # type: ignore[attr-defined]
        previous(message, category, filename, lineno, file, line)


COLLECTOR = WarningCollector()


def _filters() -> list:
    """The warnings filter list itself (typeshed declares it a read-only sequence)."""
    return warnings.filters  # type: ignore[return-value]


def notify_warnings(title: str, caught: list[CaughtWarning], translate=None) -> list[str]:
    """Show the collected warnings as one napari warning notification (each text once).

    ``translate(w)`` may return a GUI wording (``str``), a ``(message, actions)`` pair for a
    notification with buttons, or None to keep the core's message.  One notification for all
    of a task's warnings: each toast animates over napari's canvas, and every frame of a 3D
    scene costs ~0.3 s.  The first warning's text follows the title on the first line (a
    notification shows one line until expanded); returns the texts shown.
    """
    texts: list[str] = []
    actions: list = []
    for w in caught:
        out = translate(w) if translate is not None else None
        if isinstance(out, tuple):
            text, acts = out
            actions += list(acts)
        else:
            text = out or w.message
        if text not in texts:
            texts.append(text)
    if not texts:
        return texts
    body = texts[0] if len(texts) == 1 else "\n".join(f"({i}) {t}" for i, t in enumerate(texts, 1))
    message = f"{title}: {body}"
    if actions:
        notify(message, "warning", actions=actions)
    else:
        show_warning(message)
    _expand_toast(message)
    return texts


def _expand_toast(message: str) -> None:
    """Open napari's toast of ``message`` to its whole text (it shows one line until asked).

    The toast is napari's own widget: if its interface changes, it stays folded (the dock's
    message box has the whole text anyway).
    """
    try:
        from napari._qt.dialogs.qt_notification import NapariQtNotification
    except ImportError:  # pragma: no cover - napari without Qt
        return
    for toast in reversed(list(getattr(NapariQtNotification, "_instances", []))):
        try:
            if toast.message.text() == message and not toast.property("expanded"):
                toast.expand()
                return
        except (AttributeError, RuntimeError):
            return


class _PluginNotification(Notification):
    """A notification whose source is the plugin.

    napari's toast prints ``Source: ...`` under a notification with buttons; an event's source
    is the object that emitted it (napari's notification manager, shown as its repr).
    """

    @property
    def source(self) -> str:
        return "napari-usignal3d"


def notify(message: str, severity: str = "warning", *, actions=()) -> None:
    """A napari notification, with buttons ``actions = [(text, callback), ...]``."""
    from napari.utils.notifications import notification_manager

    notification_manager.dispatch(_PluginNotification(message, severity=severity, actions=actions))


# -- progress ----------------------------------------------------------------------------------
class _Sink(Protocol):
    """What a :class:`Reporter` puts its messages into (a queue, or a child's pipe)."""

    def put(self, item: Any) -> None: ...


class Reporter:
    """Thread-safe progress callback handed to the task function: ``report(done, total, text)``.

    Parameters
    ----------
    q : queue.SimpleQueue or _Sink
        Where progress goes (read by the GUI thread, or sent up a child process's pipe).
    cancel : threading.Event
        Set when the user presses Cancel.
    """

    def __init__(self, q: _Sink, cancel: threading.Event) -> None:
        self._q = q
        self.cancel_event = cancel
        self.stage: str | None = None

    def __call__(self, done: int, total: int | None = None, text: str | None = None) -> None:
        if self.cancel_event.is_set():
            raise Cancelled()
        if text:
            self.stage = text
        self._q.put(("progress", int(done), None if total is None else int(total), self.stage))

    def sub(self, offset: int, scale_total: int, text: str | None = None) -> Callable:
        """A ``progress(done, total)`` callback for one step of a task with several steps.

        Step ``j`` of ``n`` steps of ``total`` units each reports ``j * total + done`` out of
        ``n * total``; pass ``offset=j`` and ``scale_total=n``.
        """

        def progress(done: int, total: int, stage: str | None = None) -> None:
            self(offset * total + done, scale_total * total, text or stage)

        return progress

    @property
    def cancelled(self) -> bool:
        return self.cancel_event.is_set()

    def check(self) -> None:
        """Raise :class:`Cancelled` if the user asked to stop."""
        if self.cancel_event.is_set():
            raise Cancelled()

    def core_options(self, fn: Callable) -> dict:
        """``{"cancel": event}`` when the core function ``fn`` takes a ``cancel`` argument.

        Only an explicit parameter counts (a ``**kwargs`` catch-all does not), so a function
        that does not know the argument never receives it.
        """
        try:
            params = inspect.signature(fn).parameters
        except (TypeError, ValueError):  # pragma: no cover - builtins
            return {}
        p = params.get("cancel")
        if p is None or p.kind in (p.VAR_KEYWORD, p.VAR_POSITIONAL):
            return {}
        return {"cancel": self.cancel_event}


# -- the runner --------------------------------------------------------------------------------
class TaskRunner:
    """One task at a time for a widget: start, progress, cancel, result or notification.

    Parameters
    ----------
    title : str
        Prefix of notifications ("Cellular harmonics: ...").
    set_busy : callable(bool), optional
        Called with True when a task starts and False when it ends (enable/disable buttons).
    set_status : callable(str), optional
        Shows a one-line status in the widget ("surface: done in 2.1 s").
    set_progress : callable(done, total, text), optional
        Shows the progress in the widget (``total`` 0: busy, no known length).
    translate_warning : callable(CaughtWarning), optional
        GUI wording of a core warning (see :func:`notify_warnings`).
    """

    def __init__(
        self,
        title: str,
        set_busy=None,
        set_status=None,
        set_progress=None,
        translate_warning=None,
    ) -> None:
        self.title = title
        self._set_busy = set_busy or (lambda busy: None)
        self._set_status = set_status or (lambda text: None)
        self._set_progress = set_progress or (lambda done, total, text: None)
        self.translate_warning = translate_warning
        self._job: _Job | None = None
        self.n_yields = 0
        self.last_error: BaseException | None = None
        self.last_seconds: float | None = None
        self.last_result_seconds: float | None = None  # GUI-thread time of on_result
        self.last_done_at: float | None = None  # perf_counter() when the result arrived
        self.last_done_cpu: float | None = None  # thread_time() of the GUI thread then
        self.last_warnings: list[CaughtWarning] = []
        self.last_thread: threading.Thread | None = None
        # the dock's GUI wording of an error message, and its box of messages in full
        self.translate_error: Callable[[str], str] | None = None
        self.show_messages: Callable[[list[str], str], None] | None = None
        self.last_error_text: str | None = None

    @property
    def running(self) -> bool:
        return self._job is not None

    @property
    def worker(self):
        """The running job (None when idle); kept for code that checks ``task.worker``."""
        return self._job

    def start(
        self,
        fn: Callable[[Reporter], Any],
        on_result: Callable[[Any], str | None],
        *,
        desc: str,
        total: int = 0,
        process: bool = False,
    ) -> None:
        """Run ``fn(report)`` in a thread; call ``on_result(value)`` in the GUI thread.

        ``on_result`` may return a short text for the status line ("642 vertices, ...").
        ``process=True`` runs ``fn`` in a forked child process (where ``fork`` exists), for
        work that holds the interpreter lock: its result must pickle, and it must not touch
        napari or Qt objects.
        """
        from qtpy.QtCore import QTimer

        if self._job is not None:
            show_info(f"{self.title}: a computation is already running; cancel it first")
            return
        self.last_error = None
        self.last_warnings = []
        self.n_yields = 0
        job = _Job(fn, desc, on_result, process=process and CAN_FORK)
        self._job = job
        timer = QTimer()
        timer.setInterval(_POLL_MS)
        timer.timeout.connect(lambda: self._poll(job))
        job.timer = timer
        self._set_busy(True)
        self._set_status(f"{desc} ...")
        self._set_progress(0, total, desc)
        job.thread.start()
        self.last_thread = job.thread
        timer.start()

    def _poll(self, job: _Job) -> None:
        if job is not self._job:
            if job.timer is not None:
                job.timer.stop()
            return
        self.n_yields += 1
        latest = None
        finished = False
        while True:
            try:
                item = job.q.get_nowait()
            except queue.Empty:
                break
            if item[0] == "done":
                finished = True
            else:
                latest = item
        now = time.perf_counter()
        if latest is not None and (finished or now - job.shown_at >= _PROGRESS_EVERY_S):
            _, done, tot, text = latest
            job.shown_at = now
            self._set_progress(done, tot or 0, text or job.desc)
            if tot:
                self._set_status(f"{text or job.desc}: {done}/{tot}")
        if finished:
            self._done(job)

    def _done(self, job: _Job) -> None:
        self.last_done_at = time.perf_counter()
        self.last_done_cpu = time.thread_time()  # the GUI thread's own clock
        box = job.box
        self._finish()
        self.last_seconds = box.get("seconds")
        self.last_warnings = list(box.get("warnings", []))
        if "error" in box:
            self._notify_later(self.last_warnings)
            self._report_error(box["error"])
            return
        caught: list[CaughtWarning] = []
        t0 = time.perf_counter()
        try:
            with COLLECTOR.collect() as caught:
                extra = job.on_result(box["result"])
                self.last_result_seconds = time.perf_counter() - t0
        except Exception as exc:  # a failure while adding layers is still a user message
            self._report_error(exc)
            return
        finally:
            self.last_warnings += caught
            # the result shows first; the toast (it animates over the canvas) a turn later
            self._notify_later(self.last_warnings)
        done = f"{job.desc}: done in {self.last_seconds:.1f} s"
        self._set_progress(1, 1, done)
        self._set_status(done + (f"; {extra}" if isinstance(extra, str) and extra else ""))

    def _notify_later(self, caught: list[CaughtWarning]) -> None:
        from qtpy.QtCore import QTimer

        if caught:
            warned = list(caught)

            def show() -> None:
                texts = notify_warnings(self.title, warned, self.translate_warning)
                if texts and self.show_messages is not None:
                    self.show_messages(texts, "warning")

            QTimer.singleShot(0, show)

    def cancel(self) -> None:
        """Drop the running task's result; the core stops at its next progress report."""
        job = self._job
        if job is None:
            return
        from qtpy.QtCore import QTimer

        job.cancel.set()
        job.kill()
        self._finish()
        self._set_progress(0, 1, "cancelled")
        self._set_status("cancelled")
        # the toast a turn later: Cancel itself returns at once (a toast over a 3D canvas
        # costs frames)
        QTimer.singleShot(0, lambda: show_info(f"{self.title}: cancelled"))

    def _finish(self) -> None:
        job = self._job
        self._job = None
        if job is not None and job.timer is not None:
            job.timer.stop()
        self._set_busy(False)

    def _report_error(self, exc: BaseException) -> None:
        if isinstance(exc, SolveCancelled):  # ours, or the core's after our cancel hook
            return
        # the message is what is kept: a traceback would hold the dock (and the viewer) alive
        exc.__traceback__ = None
        self.last_error = exc
        msg = str(exc) or type(exc).__name__
        if self.translate_error is not None:
            msg = self.translate_error(msg)
        self.last_error_text = msg
        self._set_status(f"error: {msg.splitlines()[0]}")
        self._set_progress(0, 1, "error")
        if self.show_messages is not None:
            self.show_messages([msg], "error")
        show_error(f"{self.title}: {msg}")


class _SendSink:
    """The queue interface :class:`Reporter` uses, on a child process's message channel."""

    def __init__(self, send: Callable[..., None]) -> None:
        self._send = send

    def put(self, item) -> None:
        self._send(*item)


def _task_in_child(send: Callable[..., None], fn: Callable[[Reporter], Any]) -> Any:
    """Body of a task's child process: ``fn`` with a reporter that sends its progress up."""
    return fn(Reporter(_SendSink(send), threading.Event()))  # a cancel kills this process


class _Job:
    """A task's thread (and child process), queue, cancel event and result box."""

    def __init__(
        self, fn: Callable[[Reporter], Any], desc: str, on_result, *, process: bool = False
    ) -> None:
        self.q: queue.SimpleQueue = queue.SimpleQueue()
        self.cancel = threading.Event()
        self.desc = desc
        self.on_result = on_result
        self.box: dict[str, Any] = {}
        self.timer: QTimer | None = None
        self.shown_at = 0.0
        self.process = process
        self.child: ChildProcess | None = None
        self.report = Reporter(self.q, self.cancel)
        self.thread = threading.Thread(target=self._target, args=(fn,), daemon=True)
        self.thread.name = "usignal3d-task"

    def _target(self, fn) -> None:
        t0 = time.perf_counter()
        try:
            with COLLECTOR.collect() as caught:
                try:
                    if self.process:
                        self.box["result"] = self._forked(fn, caught)
                    else:
                        self.box["result"] = fn(self.report)
                finally:
                    self.box["warnings"] = caught
        except BaseException as exc:  # handed to the GUI thread, shown as a notification
            self.box["error"] = exc
        finally:
            self.box["seconds"] = time.perf_counter() - t0
            self.q.put(("done",))

    def _forked(self, fn, caught: list[CaughtWarning]):
        child = ChildProcess(_task_in_child, (fn,), method="fork")
        self.child = child
        if self.cancel.is_set():
            child.kill()

        def on_message(kind: str, *payload) -> None:
            if kind == "progress":
                self.report(*payload)  # raises Cancelled after a Cancel: the child is killed
            elif kind == "warning":
                caught.append(CaughtWarning(*payload))

        try:
            return child.start().wait(on_message)
        except ChildCancelled:
            raise Cancelled() from None
        except ChildDied:
            if self.cancel.is_set():
                raise Cancelled() from None
            raise RuntimeError(
                "the computation's process ended without a result (out of memory?); try"
                " again with a smaller image or mesh"
            ) from None

    @property
    def pid(self) -> int | None:
        """The child process's id (None for a thread task, or before it started)."""
        return None if self.child is None else self.child.pid

    def kill(self) -> None:
        """Kill the child process and everything it started (no-op for a thread task)."""
        if self.child is not None:
            self.child.kill()
