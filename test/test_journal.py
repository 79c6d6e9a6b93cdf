"""The association node's votes journal (byenc_ros.journal): resume, a line cut short by a crash, another model,
a closed trial."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from byenc_ros.journal import VotesJournal, model_key
from byenc_ros.wire import votes_payload


def votes_text(sec: int) -> str:
    return json.dumps(votes_payload(sec, 0, 2, [1, 2], np.array([[3, 4], [4, 4]]), np.array([[0.1, 0.2], [0.3, 0.4]]),
                                    [100, 80]), indent=1)  # several lines: journaled as one


def test_a_journal_resumes_with_every_votes_message_and_drops_a_line_cut_short(tmp_path: Path):
    path = tmp_path / "state" / "association.votes.jsonl"
    journal = VotesJournal(path, "model-a")
    assert journal.resume() is None
    for sec in (10, 11, 12):
        journal.append(votes_text(sec), sec * 10**9)
    contents = VotesJournal(path, "model-a").resume()
    assert contents.trial_ns == 10 * 10**9
    assert [json.loads(text) for text in contents.votes] == [json.loads(votes_text(s)) for s in (10, 11, 12)]
    whole = path.read_bytes()
    path.write_bytes(whole + b'{"schema": "byenc_ros/votes/1", "stamp": {"se')  # killed while writing
    resumed = VotesJournal(path, "model-a")
    assert len(resumed.resume().votes) == 3 and path.read_bytes() == whole  # truncated after the last whole line
    resumed.append(votes_text(13), 13 * 10**9)
    assert len(VotesJournal(path, "model-a").resume().votes) == 4


def test_a_journal_of_another_model_is_set_aside_and_a_final_one_is_closed(tmp_path: Path):
    path = tmp_path / "association.votes.jsonl"
    journal = VotesJournal(path, "model-a")
    journal.append(votes_text(1), 10**9)
    assert VotesJournal(path, "model-b").resume() is None
    assert not path.exists() and path.with_name(path.name + ".old").exists()
    journal = VotesJournal(path, "model-a")
    journal.append(votes_text(2), 2 * 10**9)
    journal.mark_final()
    assert VotesJournal(path, "model-a").resume() is None  # the trial ended: start afresh
    journal.append(votes_text(3), 3 * 10**9)  # more votes after the final reopen it
    assert [json.loads(t)["stamp"]["sec"] for t in VotesJournal(path, "model-a").resume().votes] == [2, 3]
    path.write_text("not a journal\n")
    assert VotesJournal(path, "model-a").resume() is None and not path.exists()


def test_the_model_key_is_the_bank_files_content(tmp_path: Path):
    a, b = tmp_path / "a.npz", tmp_path / "b.npz"
    a.write_bytes(b"bank one")
    b.write_bytes(b"bank one")
    assert model_key(a) == model_key(b)
    b.write_bytes(b"bank two")
    assert model_key(a) != model_key(b)
