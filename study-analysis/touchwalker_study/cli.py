"""The `touchwalker-study` command line: `analyze` (the report) and `export` (the tables as CSV)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from .load import StudyInputError, export_tables, load


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="touchwalker-study", description="TouchWalker study analysis "
                                     "(docs/study-analysis.md)")
    commands = parser.add_subparsers(dest="command", required=True)
    analyze = commands.add_parser("analyze", help="write the report: the paper's tests, box plots, participants")
    analyze.add_argument("source", help="a SQLite recording, a postgres:// URL or a folder written by `export`")
    analyze.add_argument("--out", required=True, type=Path, help="the folder for report.md, figures/, tables/")
    export = commands.add_parser("export", help="write sessions, task marks and the study tables as CSV")
    export.add_argument("source", help="a SQLite recording or a postgres:// URL")
    export.add_argument("--out", required=True, type=Path, help="the folder to write the CSV files into")
    args = parser.parse_args(argv)
    try:
        raw = load(args.source)
        if args.command == "export":
            for path in export_tables(raw, args.out):
                print(path)
            return 0
        from .analysis import analyse, prepare
        from .report import write

        study = prepare(raw)
        results = analyse(study)
        report = write(study, results, args.out)
    except StudyInputError as e:
        print(f"touchwalker-study: error: {e}", file=sys.stderr)
        return 1
    except OSError as e:
        print(f"touchwalker-study: error: {e}", file=sys.stderr)
        return 1
    print(f"report: {report} ({results['participants']} participants, {len(results['tasks'])} task metrics, "
          f"{len(results['notes'])} note(s) on what was left out)")
    return 0
