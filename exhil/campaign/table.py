"""The results table of a campaign: one CSV row per sample, appended and flushed as each sample
completes, so that a campaign stopped at any point (Ctrl-C, a killed process, a lost connection to the
cluster) keeps every finished sample and the next invocation runs only the others.

Why CSV and not Parquet: a row is on disk the moment it is written (a Parquet file is only readable once
its footer is, at the end), any tool reads it, and a campaign's few thousand rows are small. Floats are
written with repr(), so a row read back holds the very numbers the run gave.

Next to it, campaign.json records which campaign wrote it (its fingerprint: the definition that decides
every sample's numbers); a table is only resumed by the same campaign.
"""

from __future__ import annotations

import csv
import io
import json
import math
from pathlib import Path

from exhil_lib.errors import BadValue

IDENTITY = ("sample", "draw", "scenario", "controller", "seed", "mode", "status", "reason")
TRAILER = ("wall_s", "worker")
_INTS = ("sample", "draw")
_STRINGS = ("scenario", "controller", "mode", "status", "reason", "worker")


def columns(campaign) -> list[str]:
    from exhil.campaign.runner import METRICS

    return [*IDENTITY, *METRICS, *(p.path for p in campaign.parameters), *TRAILER]


def _text(v) -> str:
    if v is None:
        return ""
    if isinstance(v, float):
        return repr(v)
    return str(v)


def _value(column: str, s: str):
    if column in _STRINGS:
        return s
    if column in _INTS:
        return int(s)
    if s in ("True", "False"):
        return s == "True"
    try:
        return int(s)
    except ValueError:
        pass
    try:
        return float(s)
    except ValueError:
        return s


def read_rows(path: str | Path) -> list[dict]:
    """The complete rows of a table (a last line cut short by a stop mid-write is left out)."""
    text = Path(path).read_text()
    if text and not text.endswith("\n"):
        text = text[: text.rfind("\n") + 1]
    reader = csv.reader(io.StringIO(text))
    header = next(reader, None)
    if header is None:
        return []
    rows = []
    for n, fields in enumerate(reader, start=2):
        if len(fields) != len(header):
            raise BadValue(f"{path}: line {n} has {len(fields)} fields, the header {len(header)}")
        rows.append({c: _value(c, s) for c, s in zip(header, fields)})
    return rows


class ResultTable:
    """samples.csv and campaign.json in `folder`; open() gives the rows already there."""

    def __init__(self, folder: str | Path, campaign):
        self.folder = Path(folder)
        self.path = self.folder / "samples.csv"
        self.meta_path = self.folder / "campaign.json"
        self.campaign = campaign
        self.columns = columns(campaign)
        self._fh = None

    def open(self) -> dict[int, dict]:
        """Start or resume: {sample index: row} of the samples already done."""
        self.folder.mkdir(parents=True, exist_ok=True)
        definition = self.campaign.definition()
        fp = self.campaign.fingerprint(definition)
        runs = []
        if self.meta_path.exists():
            meta = json.loads(self.meta_path.read_text())
            if meta.get("fingerprint") != fp:
                raise BadValue(mismatch(self.folder, meta, fp, definition))
            runs = meta.get("runs", [])
        done: dict[int, dict] = {}
        if self.path.exists() and self.path.stat().st_size:
            text = self.path.read_text()
            header = next(csv.reader(io.StringIO(text.split("\n", 1)[0])), [])
            if header != self.columns:
                raise BadValue(f"{self.path}: its columns are not this campaign's: give another --out")
            if not text.endswith("\n"):            # stopped in the middle of a row: drop the part
                self.path.write_text(text[: text.rfind("\n") + 1])
            for row in read_rows(self.path):
                done.setdefault(row["sample"], row)
        self._meta = {"name": self.campaign.name, "fingerprint": fp, "source": _shown(self.campaign.source),
                      "description": self.campaign.description, "definition": definition,
                      "columns": self.columns, "runs": runs}
        self._write_meta()
        new = not self.path.exists() or self.path.stat().st_size == 0
        self._fh = open(self.path, "a", newline="")
        self._writer = csv.writer(self._fh)
        if new:
            self._writer.writerow(self.columns)
            self._fh.flush()
        return done

    def _write_meta(self) -> None:
        self.meta_path.write_text(json.dumps(self._meta, indent=2, default=str) + "\n")

    def record_run(self, run: dict) -> None:
        """Append one invocation's account (samples run, workers lost) to campaign.json's `runs`."""
        self._meta["runs"].append(run)
        self._write_meta()

    def append(self, row: dict) -> None:
        self._writer.writerow([_text(row.get(c)) for c in self.columns])
        self._fh.flush()

    def close(self) -> None:
        if self._fh is not None:
            self._fh.close()
            self._fh = None


def _shown(source: str) -> str:
    """A campaign file's path as written down: relative to the working directory when it is under it."""
    try:
        return str(Path(source).resolve().relative_to(Path.cwd().resolve()))
    except ValueError:
        return source


def mismatch(folder, meta: dict, fp: str, definition: dict) -> str:
    """Why a folder's table is not this campaign's, in one line."""
    there = meta.get("definition") or {}
    tail = "its rows would not reproduce with this code: give another --out, or delete the folder to recompute"
    if {k: v for k, v in there.items() if k not in ("code", "data")} == \
            {k: v for k, v in definition.items() if k not in ("code", "data")}:
        if "code" not in there:
            return f"{folder} was computed before campaigns recorded their code version: {tail}"
        what = [f"other code (version {there['code']} there, {definition['code']} here: the simulation path, "
                f"exhil/campaign/version.py)"] if there.get("code") != definition["code"] else []
        if there.get("data") != definition["data"]:
            what.append(f"other data (version {there.get('data')} there, {definition['data']} here: its "
                        f"scenarios, gains, profile or machine)")
        return f"{folder} was computed by {' and '.join(what)}: {tail}"
    return (f"{folder} holds the results of another campaign definition ({meta.get('name')}, fingerprint "
            f"{meta.get('fingerprint')}; this one is {fp}): give another --out, or delete it")


def finite(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
