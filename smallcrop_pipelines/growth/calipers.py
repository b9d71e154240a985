"""Hand-caliper readings: the CSV of ``smallcrop run calipers`` (CONTRACTS.md §7).

The file has a header row naming the columns ``day, tag_id, fruit, diameter_mm`` (in any order;
names are matched after trimming spaces, case-insensitively; more columns, e.g. ``notes``, are
allowed and ignored), then one row per caliper reading::

    day,tag_id,fruit,diameter_mm
    2021-05-21,12,a,7.6
    2021-05-21,12,b,8.1
    2021-05-25,12,a,11.2

:func:`read_caliper_csv` turns it into the measurements :func:`~smallcrop_pipelines.growth.model.
fruitlet_growth` takes, with ``track_id = '<tag_id>/<fruit>'`` (the grower's ``fruit`` label is
unique within a tag; CONTRACTS.md §7), and checks every row. Pure Python and pandas.
"""

from __future__ import annotations

import csv
import datetime as dt
import io
import math
import re
from pathlib import Path

import pandas as pd

from smallcrop_pipelines.errors import InputError

#: The columns the CSV must have (CONTRACTS.md §7).
CALIPER_COLUMNS: tuple[str, ...] = ("day", "tag_id", "fruit", "diameter_mm")
#: The ``source`` value of the growth rows made from caliper readings (CONTRACTS.md §7).
CALIPER_SOURCE = "caliper"
#: A reading above this is a typo (a fruitlet during thinning is ~5-20 mm; an apple at harvest
#: stays below ~110 mm), not a diameter.
MAX_DIAMETER_MM = 150.0
_INT32_MAX = 2**31 - 1  # tag_id is an INTEGER column

_DAY = re.compile(r"\d{4}-\d{2}-\d{2}\Z")
_INTEGER = re.compile(r"\+?\d+\Z")
_NUMBER = re.compile(r"[+-]?(\d+\.?\d*|\.\d+)([eE][+-]?\d+)?\Z")


def read_caliper_csv(path: str | Path) -> pd.DataFrame:
    """Read and check a caliper CSV.

    Row numbers in errors count **data rows from 1**: ``row 1`` is the first line under the
    header (in a spreadsheet that shows the header as row 1, it is sheet row 2; the message also
    gives the file line). Blank lines are skipped but counted, so row numbers keep matching the
    sheet. Errors read ``"<path>: row N.<column>: <what is wrong> (file line L)"``.

    Checks, each an :class:`~smallcrop_pipelines.errors.InputError` naming the file and, for a
    row, ``row N.<column>``:

    - the file exists, is UTF-8 text (a BOM as Excel writes it is fine) and has a header with
      every column of :data:`CALIPER_COLUMNS`, each once (field ``header``);
    - a row has no more cells than the header (field ``row N``);
    - ``day``: a calendar date written ``YYYY-MM-DD``;
    - ``tag_id``: a whole number, ``0 <= tag_id <= 2**31 - 1``;
    - ``fruit``: a non-empty label (spaces around it are trimmed);
    - ``diameter_mm``: a finite number (decimal point, not comma), ``0 < d <= 150``;
    - no two rows with the same ``day``, ``tag_id`` and ``fruit``: a fruitlet is read once per
      day in the caliper method (thesis §5.1), so a second reading is taken for a typo in the
      label or the day and **rejected** (field ``row N.fruit``, naming the earlier row) rather
      than averaged.

    Args:
        path: the CSV file.

    Returns:
        One row per reading, in file order, with columns ``track_id`` (``'<tag_id>/<fruit>'``,
        text), ``tag_id`` (int64), ``day`` (:class:`datetime.date`), ``diameter_mm`` (float64)
        and ``fruit`` (the label, text). A file with a header and no rows gives an empty frame
        with these columns.

    Raises:
        InputError: as above.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8-sig")
    except FileNotFoundError:
        raise InputError(path, None, "caliper file not found") from None
    except IsADirectoryError:
        raise InputError(path, None, "is a folder, not a caliper CSV file") from None
    except UnicodeDecodeError as err:
        raise InputError(path, None, f"not UTF-8 text ({err.reason} at byte {err.start})") from None
    except OSError as err:
        raise InputError(path, None, f"cannot read caliper file ({err.strerror or err})") from None

    reader = csv.reader(io.StringIO(text, newline=""))
    try:
        header = next(reader, None)
        while header is not None and not any(cell.strip() for cell in header):
            header = next(reader, None)
        if header is None:
            raise InputError(path, None, f"empty file: expected a header row {','.join(CALIPER_COLUMNS)}")
        index = _header_index(path, header)
        header_line = reader.line_num

        track_ids: list[str] = []
        tag_ids: list[int] = []
        days: list[dt.date] = []
        diameters: list[float] = []
        fruits: list[str] = []
        seen: dict[tuple[dt.date, int, str], int] = {}
        row = 0  # data rows (CSV records) counted from 1, blank ones included
        next_line = header_line + 1  # the file line where the next record starts
        for cells in reader:
            row += 1
            line, next_line = next_line, reader.line_num + 1
            if not any(cell.strip() for cell in cells):
                continue
            if len(cells) > len(header):
                raise InputError(
                    path,
                    f"row {row}",
                    f"has {len(cells)} cells but the header has {len(header)} columns (file line {line})",
                )

            def cell(column: str, cells: list[str] = cells) -> str:
                i = index[column]
                return cells[i].strip() if i < len(cells) else ""

            def fail(column: str, reason: str, row: int = row, line: int = line) -> InputError:
                return InputError(path, f"row {row}.{column}", f"{reason} (file line {line})")

            day = _parse_day(cell("day"), fail)
            tag_id = _parse_tag(cell("tag_id"), fail)
            fruit = cell("fruit")
            if not fruit:
                raise fail(
                    "fruit", "empty fruit label (each reading needs the grower's label of the fruitlet)"
                )
            diameter = _parse_diameter(cell("diameter_mm"), fail)
            key = (day, tag_id, fruit)
            if key in seen:
                raise fail(
                    "fruit",
                    f"duplicate reading: row {seen[key]} already has day {day.isoformat()}, tag_id {tag_id}, "
                    f"fruit {fruit!r} (one reading per fruitlet and day; fix the label or the day)",
                )
            seen[key] = row
            track_ids.append(f"{tag_id}/{fruit}")
            tag_ids.append(tag_id)
            days.append(day)
            diameters.append(diameter)
            fruits.append(fruit)
    except csv.Error as err:
        raise InputError(
            path, None, f"not a readable CSV file ({err}, file line {reader.line_num})"
        ) from None

    return pd.DataFrame(
        {
            "track_id": pd.Series(track_ids, dtype=str),
            "tag_id": pd.Series(tag_ids, dtype="int64"),
            "day": pd.Series(days, dtype=object),
            "diameter_mm": pd.Series(diameters, dtype="float64"),
            "fruit": pd.Series(fruits, dtype=str),
        }
    )


def _header_index(path: Path, header: list[str]) -> dict[str, int]:
    names = [name.strip().lower() for name in header]
    for column in CALIPER_COLUMNS:
        count = names.count(column)
        if count > 1:
            raise InputError(path, "header", f"column {column!r} appears {count} times")
    missing = [c for c in CALIPER_COLUMNS if c not in names]
    if missing:
        hint = " (the file must be comma-separated)" if len(header) == 1 and ";" in header[0] else ""
        raise InputError(
            path,
            "header",
            f"missing column(s) {', '.join(repr(c) for c in missing)}: the header must name "
            f"{', '.join(CALIPER_COLUMNS)} (got {', '.join(repr(h) for h in header)}){hint}",
        )
    return {column: names.index(column) for column in CALIPER_COLUMNS}


def _parse_day(value: str, fail) -> dt.date:
    if not value:
        raise fail("day", "empty day (expected a date YYYY-MM-DD)")
    if not _DAY.match(value):
        raise fail("day", f"bad date {value!r}: expected YYYY-MM-DD, e.g. 2021-05-21")
    try:
        return dt.date.fromisoformat(value)
    except ValueError as err:
        raise fail("day", f"bad date {value!r}: {err}") from None


def _parse_tag(value: str, fail) -> int:
    if not value:
        raise fail("tag_id", "empty tag_id (expected the cluster's tag number)")
    if not _INTEGER.match(value):
        raise fail("tag_id", f"must be a whole number >= 0, like 12 (got {value!r})")
    tag = int(value)
    if tag > _INT32_MAX:
        raise fail("tag_id", f"must be at most {_INT32_MAX} (got {value})")
    return tag


def _parse_diameter(value: str, fail) -> float:
    if not value:
        raise fail("diameter_mm", "empty diameter_mm (expected millimetres, e.g. 7.6)")
    if not _NUMBER.match(value):
        try:
            special = float(value)
        except ValueError:
            special = None
        if special is not None and not math.isfinite(special):
            raise fail("diameter_mm", f"must be a finite number of millimetres (got {value!r})")
        hint = " (use a decimal point, not a comma)" if re.fullmatch(r"\d+,\d+", value) else ""
        raise fail("diameter_mm", f"must be a number of millimetres, like 7.6 (got {value!r}){hint}")
    diameter = float(value)
    if not math.isfinite(diameter):  # e.g. 1e999
        raise fail("diameter_mm", f"must be a finite number of millimetres (got {value!r})")
    if diameter <= 0:
        raise fail("diameter_mm", f"must be > 0 mm (got {value})")
    if diameter > MAX_DIAMETER_MM:
        raise fail("diameter_mm", f"{value} mm is not a fruitlet diameter (at most {MAX_DIAMETER_MM:g} mm)")
    return diameter
