"""The one base every Editable Humans operator derives from (the MPFB pattern): errors become a
report in Blender's status bar and CANCELLED, never a traceback for users. Tests set
EDITABLE_HUMANS_RAISE_ERRORS=1 to get the exception itself."""
from __future__ import annotations

import os
import traceback

import bpy

from .. import dependencies


def raise_errors() -> bool:
    return os.environ.get("EDITABLE_HUMANS_RAISE_ERRORS", "") not in ("", "0")


class UserError(Exception):
    """Bad input the user can fix; its message says what to do."""


class HardenedOperator(bpy.types.Operator):
    """Subclasses implement `run(context) -> set`; `needs_engine` operators first check that
    torch and friends import."""

    bl_options = {"REGISTER", "UNDO"}
    needs_engine = True

    @classmethod
    def poll(cls, context):
        # Nothing starts beside a long job: its result, applied when it ends, would overwrite what
        # ran in between (the panels grey out; this covers F3 search and scripts).
        from .long_job import busy_message

        message = busy_message()
        if message is not None:
            cls.poll_message_set(message)
        return message is None

    def run(self, context):
        raise NotImplementedError

    def execute(self, context):
        try:
            self.check_engine()
            return self.run(context)
        except Exception as error:
            return self.fail(error)

    def check_engine(self) -> None:
        """Refuse to start beside a long job (poll covers the buttons, but Blender runs an
        operator confirmed in a file browser without polling it again), then check the engine's
        packages."""
        from .long_job import busy_message

        message = busy_message()
        if message is not None:
            raise UserError(message)
        if self.needs_engine:
            dependencies.require()

    def fail(self, error: BaseException) -> set:
        """Report an error to the user (or re-raise it under tests) and cancel."""
        if raise_errors():
            raise error
        if not isinstance(error, (UserError, dependencies.MissingDependency, ValueError)):
            traceback.print_exception(error)  # a bug: keep the trace in the console for reports
        self.report({"ERROR"}, str(error))
        return {"CANCELLED"}
