"""The association node's journal: every accepted votes message of a trial, appended and fsynced before it is
counted, so that a node killed at any instant resumes with the same tallies.

One file of JSON lines: a header {"schema", "model", "trial"} (the model's key, and the stamp of the trial's first
votes), then each votes message's JSON text as received, and {"final": true} whenever the final assignment was
published (a journal ending in it is a closed trial: a restart starts fresh; votes after it reopen the trial). A
line cut short by a crash is dropped on load and the file truncated after the last whole line; a journal of
another model, another schema or an unreadable header is set aside (renamed to `*.old`).
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO

JOURNAL_SCHEMA = "byenc_ros/association_journal/1"
FINAL_LINE = json.dumps({"final": True})


def model_key(bank_file: Path) -> str:
    """What identifies a trained model: the sha256 of its memory bank file."""
    digest = hashlib.sha256()
    with Path(bank_file).open("rb") as stream:
        for block in iter(lambda: stream.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


@dataclass(frozen=True)
class JournalContents:
    """What a journal held: its trial key (the first votes' stamp in ns) and the votes texts, in order."""

    trial_ns: int
    votes: list[str]


def _write_line(stream: BinaryIO, text: str) -> None:
    stream.write(text.encode() + b"\n")
    stream.flush()
    os.fsync(stream.fileno())


class VotesJournal:
    """Appends a trial's votes texts to `path`; `resume()` reads an open journal of the same model back."""

    def __init__(self, path: Path, model: str):
        self.path = Path(path)
        self.model = model
        self._stream: BinaryIO | None = None

    def resume(self) -> JournalContents | None:
        """The votes of an open journal of this model (None: no journal, a closed one, or one of another model,
        set aside). A line cut short by a crash is dropped and the file truncated after the last whole line."""
        if not self.path.exists():
            return None
        data = self.path.read_bytes()
        whole = data[:data.rfind(b"\n") + 1]
        lines = whole.decode(errors="replace").splitlines()
        try:
            header = json.loads(lines[0]) if lines else None
        except json.JSONDecodeError:
            header = None
        if (not isinstance(header, dict) or header.get("schema") != JOURNAL_SCHEMA
                or header.get("model") != self.model or not isinstance(header.get("trial"), int)):
            self.set_aside()
            return None
        if lines[-1] == FINAL_LINE:
            return None
        if len(whole) < len(data):
            with self.path.open("r+b") as stream:
                stream.truncate(len(whole))
        self._stream = self.path.open("ab")
        return JournalContents(int(header["trial"]), [line for line in lines[1:] if line != FINAL_LINE])

    def append(self, votes_text: str, stamp_ns: int) -> None:
        """Journal one votes message (its JSON text, one line), starting the journal with it if none is open."""
        if self._stream is None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._stream = self.path.open("wb")
            _write_line(self._stream, json.dumps({"schema": JOURNAL_SCHEMA, "model": self.model, "trial": stamp_ns}))
        _write_line(self._stream, " ".join(votes_text.splitlines()))

    def mark_final(self) -> None:
        """The final assignment was published: a node started now begins afresh (unless more votes follow)."""
        if self._stream is not None:
            _write_line(self._stream, FINAL_LINE)

    def set_aside(self) -> None:
        """Keep the journal as `<name>.old` (the last one only); the next votes start a new one."""
        if self._stream is not None:
            self._stream.close()
            self._stream = None
        if self.path.exists():
            self.path.replace(self.path.with_name(self.path.name + ".old"))
