"""Long engine work off Blender's main thread (the dream-textures pattern).

An operator gathers its inputs (arrays, file paths) on the main thread, hands the engine a step
generator (core.progress) to run in a worker thread, polls it from a modal timer (progress bar,
Esc cancels, the UI stays live) and applies the result on the main thread, which makes it one undo
step. With `bpy.app.background` (no event loop, no timers) the same steps run synchronously and
print their progress. The worker never touches bpy.
"""
from __future__ import annotations

import threading
from typing import Any, Callable

import bpy

from ..core.progress import Progress, Steps
from .base import HardenedOperator

ACTIVE_JOB: "Job | None" = None  # one long job at a time, drawn by the panels
ACTIVE_TIMER: tuple | None = None  # (window manager, timer, workspace) polling it, for stop_active_job
STOP_WAIT = 10.0  # s to let a cancelled job's current step end (a step is well under that)


class Job:
    """Runs a step generator in a thread; `progress`, `done`, `result`, `error` are read by the
    main thread."""

    def __init__(self, label: str, steps: Steps) -> None:
        self.label = label
        self.progress: Progress | None = None
        self.result: Any = None
        self.error: BaseException | None = None
        self.cancelled = False
        self.awaiting_apply = False  # done, and a modal operator has its result still to apply
        self._steps = steps
        self._cancel = threading.Event()
        self._done = threading.Event()
        self._thread = threading.Thread(target=self._work, name=f"editable_humans:{label}", daemon=True)
        self._thread.editable_humans_job = self  # for busy_message, which finds jobs by their threads

    def start(self) -> "Job":
        self._thread.start()
        return self

    def cancel(self) -> None:
        self._cancel.set()

    @property
    def cancel_requested(self) -> bool:
        return self._cancel.is_set()

    @property
    def cancelled_but_running(self) -> bool:
        return self._cancel.is_set() and not self.done

    @property
    def done(self) -> bool:
        return self._done.is_set()

    def wait(self, timeout: float | None = None) -> bool:
        return self._done.wait(timeout)

    def _work(self) -> None:
        try:
            while True:
                if self._cancel.is_set():
                    self._steps.close()  # GeneratorExit inside the step: it keeps nothing
                    self.cancelled = True
                    return
                try:
                    self.progress = next(self._steps)
                except StopIteration as stop:
                    if self._cancel.is_set():  # asked for during the last step: keep nothing
                        self.cancelled = True
                    else:
                        self.result = stop.value
                    return
        except BaseException as error:  # reported on the main thread
            self.error = error
        finally:
            self._done.set()


def stop_active_job() -> None:
    """Cancel the running job, wait for its step to end, and take its timer and progress bar
    away: for the extension being disabled or updated, when Blender frees a modal operator
    without calling its `cancel` (the worker ran on, the timer stayed, and a second job could
    start beside it once the extension was back)."""
    global ACTIVE_JOB, ACTIVE_TIMER
    if ACTIVE_JOB is not None and not ACTIVE_JOB.done:
        ACTIVE_JOB.cancel()
        ACTIVE_JOB.wait(STOP_WAIT)
    if ACTIVE_TIMER is not None:
        window_manager, timer, workspace = ACTIVE_TIMER
        window_manager.event_timer_remove(timer)
        window_manager.progress_end()
        if workspace is not None:
            workspace.status_text_set(None)  # else the job's last progress stays in the status bar
    ACTIVE_JOB = ACTIVE_TIMER = None


def unfinished_job() -> "Job | None":
    """The job whose worker still runs, found by its thread: one cancelled when Blender ended its
    operator (a file opened) or by a disable (which reloads this module) is no longer ACTIVE_JOB
    once its step outlasts STOP_WAIT (a UV atlas can take a minute), and runs on to its step's end."""
    for thread in threading.enumerate():
        job = getattr(thread, "editable_humans_job", None)
        if job is not None and not job.done:
            return job
    return None


def busy_message() -> str | None:
    """Why no operator may run now (a long job is running), or None."""
    job = unfinished_job()
    if job is None and ACTIVE_JOB is not None and ACTIVE_JOB.awaiting_apply:
        job = ACTIVE_JOB  # done, but what ran before its apply would be overwritten by it
    if job is None:
        return None
    if job.cancelled_but_running:
        return f"'{job.label}' was cancelled and is ending its current step, which changes nothing: try again in " \
               f"a moment"
    return f"'{job.label}' is still running: wait for it or cancel it (Esc) first"


class LongJobOperator(HardenedOperator):
    """Subclasses implement `prepare(context) -> (steps, apply)`: `steps` a core step generator
    that reads only arrays, `apply(context, result)` the main-thread change to Blender data."""

    # No redo panel: redoing would run the whole job again synchronously, with no Esc (and
    # Import Scan would add a second avatar). The result is still one undo step.
    bl_options = {"UNDO"}
    _job: Job | None = None
    _timer = None
    _apply: Callable | None = None

    def prepare(self, context) -> tuple[Steps, Callable]:
        raise NotImplementedError

    def run(self, context):
        """Synchronous: scripts, `blender --background`, and the redo panel."""
        steps, apply = self.prepare(context)
        while True:
            try:
                progress = next(steps)
            except StopIteration as stop:
                result = stop.value
                break
            print(f"{self.bl_label}: {progress}", flush=True)
        apply(context, result)
        return {"FINISHED"}

    def invoke(self, context, event):
        if bpy.app.background:
            return self.execute(context)
        return self.start_modal(context)

    def start_modal(self, context):
        """Run the job in a worker thread, polled by a modal timer (the interactive path)."""
        try:
            self.check_engine()
            steps, self._apply = self.prepare(context)
        except Exception as error:
            return self.fail(error)
        global ACTIVE_JOB, ACTIVE_TIMER
        self._job = ACTIVE_JOB = Job(self.bl_label, steps)
        self._job.awaiting_apply = True
        self._job.start()
        window_manager = context.window_manager
        self._timer = window_manager.event_timer_add(0.1, window=context.window)
        ACTIVE_TIMER = (window_manager, self._timer, context.workspace)
        window_manager.modal_handler_add(self)
        window_manager.progress_begin(0.0, 1.0)
        return {"RUNNING_MODAL"}

    def modal(self, context, event):
        job = self._job
        if event.type == "ESC" and event.value == "PRESS":
            job.cancel()
            return {"RUNNING_MODAL"}  # ours: it does not also stop playback or close a menu
        if event.type != "TIMER":
            return {"PASS_THROUGH"}
        # Timer events pass on: Blender cannot say whose timer fired, and other handlers wait for theirs.
        if job.progress is not None:
            context.window_manager.progress_update(job.progress.fraction)
            context.workspace.status_text_set(f"{self.bl_label}: {job.progress}  (Esc to cancel)")
        redraw_panels(context)
        if not job.done:
            return {"PASS_THROUGH"}
        if not job.cancel_requested and job.error is None and _tool_in_use(context):
            context.workspace.status_text_set(f"{self.bl_label}: done, applied when the tool in use ends")
            return {"PASS_THROUGH"}
        self._finish_modal(context)
        # Esc after the last step counts too (the result waits for this timer, or for a tool in use);
        # a job that stopped itself was asked to
        if job.cancel_requested:
            self.report({"WARNING"}, f"{self.bl_label} cancelled: nothing was changed")
            return {"CANCELLED"}
        if job.error is not None:
            return self.fail(job.error)
        try:
            self._apply(context, job.result)
        except Exception as error:
            return self.fail(error)
        return {"FINISHED"}

    def cancel(self, context):
        """Blender ends the modal handler itself (a file opened, a new one, quit): stop the job,
        which then changes nothing. Also called when a file browser opened by invoke is closed
        before any job started."""
        if self._job is None:
            return
        self._job.cancel()
        self._job.wait(STOP_WAIT)  # its step ends before Blender goes on (quitting tears Python down)
        self._finish_modal(context)

    def _finish_modal(self, context) -> None:
        global ACTIVE_TIMER
        self._job.awaiting_apply = False
        window_manager = context.window_manager
        window_manager.event_timer_remove(self._timer)
        ACTIVE_TIMER = None
        window_manager.progress_end()
        if context.workspace is not None:
            context.workspace.status_text_set(None)
        redraw_panels(context)


def _tool_in_use(context) -> bool:
    """Whether another modal operator (a transform, a circle select) runs outside Object Mode:
    the apply leaves Edit Mode (or rebuilds the mode) for its writes, which would free the mesh
    data such a tool still works on."""
    obj, window = context.active_object, context.window
    if obj is None or obj.mode == "OBJECT" or window is None:
        return False
    return any(not op.bl_idname.lower().startswith("editable_humans") for op in window.modal_operators)


def redraw_panels(context) -> None:
    screen = getattr(context, "screen", None)
    for area in screen.areas if screen else ():
        if area.type in {"VIEW_3D", "IMAGE_EDITOR"}:
            area.tag_redraw()


class EDITABLE_HUMANS_OT_cancel_job(bpy.types.Operator):
    """Stop the running Editable Humans job (nothing it would have changed is changed)"""

    bl_idname = "editable_humans.cancel_job"
    bl_label = "Cancel"

    @classmethod
    def poll(cls, context):
        job = unfinished_job()
        return job is not None and not job.cancelled_but_running

    def execute(self, context):
        unfinished_job().cancel()
        return {"FINISHED"}
