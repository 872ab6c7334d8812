"""Reading a study out of a recording: a SQLite file, a PostgreSQL URL or a table export folder.

Owns the raw tables the analysis needs (`sessions`, the `task:stage_end` marks of `events`, and the
study tables of schema v4: `study_participants`, `study_answers`, `study_steps`) and writing them
back out as CSV (`export_tables`), one file per table, which `load` reads again.
"""

from __future__ import annotations

import json
import sqlite3
from dataclasses import dataclass, field
from pathlib import Path

import pandas as pd


@dataclass(frozen=True)
class Table:
    """A table the analysis reads: the columns an export's CSV must have, then those it may lack."""

    required: tuple[str, ...]
    optional: tuple[str, ...] = ()

    @property
    def columns(self) -> list[str]:
        return [*self.required, *self.optional]


# `sessions` and the marks of `events` (exported as events.csv), then the study tables of schema v4.
SESSIONS = Table(("session_id", "participant", "condition"),
                 ("session_label", "mode", "started_ms", "ended_ms", "end_reason"))
MARKS = Table(("session_id", "label", "data"), ("time_ms", "client_time_ms"))
STUDY_TABLES = {
    "study_participants": Table(("participant", "order_json"), ("study", "created_ms", "region_scale", "notes")),
    # Also the columns of the dashboard's answers.csv (ANSWER_COLUMNS in server/src/study/mod.rs).
    "study_answers": Table(("participant", "form", "condition", "item", "section", "value"), ("answered_ms",)),
    "study_steps": Table(("participant", "step_index", "kind"), ("condition", "ref", "started_ms", "ended_ms")),
}
SESSION_COLUMNS = SESSIONS.columns
MARK_COLUMNS = MARKS.columns
# The `task:stage_end` mark's fields, as typed by `StageEnd` in proto/src/stage_end.rs (its test
# keeps the file the same).
STAGE_END = json.loads((Path(__file__).parent / "stage_end.json").read_text())
# The marks the analysis reads (task metrics); other events stay in the recording.
MARK_LABELS = (STAGE_END["label"],)

SESSIONS_SQL = f"SELECT {', '.join(SESSION_COLUMNS)} FROM sessions ORDER BY started_ms, session_id"
MARKS_SQL = (f"SELECT {', '.join(MARK_COLUMNS)} FROM events WHERE kind = 'mark' AND label IN "
             f"({', '.join(repr(label) for label in MARK_LABELS)}) ORDER BY session_id, time_ms, event_id")


class StudyInputError(Exception):
    """The input cannot be read as a recording or an export (the message says what and why)."""


@dataclass
class RawStudy:
    """The tables as read, untouched (strings stay strings); `missing` names the study tables absent."""

    source: str
    kind: str  # "sqlite" | "postgres" | "export"
    sessions: pd.DataFrame
    marks: pd.DataFrame
    tables: dict[str, pd.DataFrame] = field(default_factory=dict)
    missing: list[str] = field(default_factory=list)


def load(source: str) -> RawStudy:
    """Reads `source`: a postgres:// URL, a folder written by `export_tables`, or a SQLite file."""
    if source.startswith(("postgres://", "postgresql://")):
        return _load_postgres(source)
    path = Path(source)
    if path.is_dir():
        return _load_export(path)
    if not path.exists():
        raise StudyInputError(f"{source}: no such file or folder (expected a SQLite recording, a postgres:// URL "
                              "or an export folder)")
    return _load_sqlite(path)


def _frame(rows, columns) -> pd.DataFrame:
    return pd.DataFrame([tuple(r) for r in rows], columns=columns, dtype=object)


def _load_sqlite(path: Path) -> RawStudy:
    with open(path, "rb") as f:
        if f.read(16) != b"SQLite format 3\x00":
            raise StudyInputError(f"{path}: not a SQLite file (expected a recording such as recording.db, a "
                                  "postgres:// URL or an export folder)")
    try:
        db = sqlite3.connect(f"file:{path}?mode=ro", uri=True)
    except sqlite3.Error as e:
        raise StudyInputError(f"{path}: cannot open the SQLite file: {e}") from e
    try:
        names = {r[0] for r in db.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}
        return _read_tables(str(path), "sqlite", names, lambda sql: db.execute(sql).fetchall())
    except sqlite3.Error as e:
        raise StudyInputError(f"{path}: reading the recording failed: {e}") from e
    finally:
        db.close()


def _load_postgres(url: str) -> RawStudy:
    try:
        import psycopg
    except ImportError as e:
        raise StudyInputError("reading a PostgreSQL recording needs psycopg (bash scripts/setup.sh installs it)") from e
    try:
        with psycopg.connect(url, connect_timeout=10) as db:
            names = {r[0] for r in db.execute(
                "SELECT table_name FROM information_schema.tables WHERE table_schema = current_schema()")}
            return _read_tables(_redact(url), "postgres", names, lambda sql: db.execute(sql).fetchall())
    except psycopg.Error as e:
        raise StudyInputError(f"{_redact(url)}: reading the PostgreSQL recording failed: {e}") from e


def _redact(url: str) -> str:
    """The URL without a password."""
    head, sep, rest = url.partition("://")
    if "@" in rest:
        user, _, host = rest.rpartition("@")
        return f"{head}{sep}{user.split(':', 1)[0]}@{host}"
    return url


def _read_tables(source: str, kind: str, names: set[str], query) -> RawStudy:
    for needed in ("sessions", "events"):
        if needed not in names:
            raise StudyInputError(f"{source}: no `{needed}` table: not a TouchWalker recording (schema v2 or later)")
    raw = RawStudy(source, kind, _frame(query(SESSIONS_SQL), SESSION_COLUMNS), _frame(query(MARKS_SQL), MARK_COLUMNS))
    for name, table in STUDY_TABLES.items():
        if name in names:
            raw.tables[name] = _frame(query(f"SELECT {', '.join(table.columns)} FROM {name}"), table.columns)
        else:
            raw.missing.append(name)
    return raw


def _read_csv(path: Path, table: Table) -> pd.DataFrame:
    try:
        frame = pd.read_csv(path, dtype=str, keep_default_na=False, na_values=[""])
    except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError) as e:
        raise StudyInputError(f"{path}: not a readable CSV table: {e}") from e
    absent = [c for c in table.required if c not in frame.columns]
    if absent:
        raise StudyInputError(f"{path}: missing column(s) {', '.join(absent)} (it has {', '.join(frame.columns)})")
    for column in table.optional:
        if column not in frame.columns:
            frame[column] = None
    frame = frame[table.columns].astype(object)
    return frame.where(frame.notna(), None)


def _load_export(folder: Path) -> RawStudy:
    sessions, marks = folder / "sessions.csv", folder / "events.csv"
    if not sessions.exists() or not marks.exists():
        frames_only = any(folder.glob("*.csv")) or any(folder.glob("*.bvh"))
        hint = (" (`touchwalker-server recordings export` writes each session's frames, not the sessions and "
                "their marks)" if frames_only else "")
        raise StudyInputError(f"{folder}: an export folder needs sessions.csv and events.csv{hint}; write them "
                              "with `touchwalker-study export RECORDING --out FOLDER`")
    raw = RawStudy(str(folder), "export", _read_csv(sessions, SESSIONS), _read_csv(marks, MARKS))
    raw.marks = raw.marks[raw.marks["label"].isin(MARK_LABELS)].reset_index(drop=True)
    for name, table in STUDY_TABLES.items():
        path = folder / f"{name}.csv"
        if path.exists():
            raw.tables[name] = _read_csv(path, table)
        else:
            raw.missing.append(name)
    return raw


def export_tables(raw: RawStudy, out: Path) -> list[Path]:
    """Writes sessions.csv, events.csv (the marks read) and each study table present as CSV."""
    out.mkdir(parents=True, exist_ok=True)
    written = []
    for name, frame in [("sessions", raw.sessions), ("events", raw.marks), *raw.tables.items()]:
        path = out / f"{name}.csv"
        frame.to_csv(path, index=False)
        written.append(path)
    return written
