"""Errors a user can act on: every input error names the file and the field."""

from __future__ import annotations

from pathlib import Path


class InputError(ValueError):
    """Bad input (a capture file, a rig, a scene), naming the file and the field.

    ``str(err)`` reads ``"<path>: <field>: <message>"`` so that one line on stderr or in the
    Dagster log tells a user what to fix.

    Attributes:
        path: the offending file (or folder), as given.
        field: the field inside it (``"baseline_m"``, ``"left.png"``, ``"pose.txt[2][3]"``),
            or ``None`` when the whole file is at fault.
        reason: the message without path and field.
    """

    def __init__(self, path: str | Path, field: str | None, reason: str) -> None:
        self.path = str(path)
        self.field = field
        self.reason = reason
        where = self.path if field is None else f"{self.path}: {field}"
        super().__init__(f"{where}: {reason}")
