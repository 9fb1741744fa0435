"""A rewritten episode (annotate, predict) has data-section CRC 0 ("not available" in the MCAP
spec) and keeps a CRC on every chunk: mcap's own readers validate it, and a flipped byte in any
chunk is caught. No CRC-checkpoint metadata record is written (contract version 3)."""

from __future__ import annotations

from pathlib import Path

import pytest
from conftest import RULES, run_app
from mcap.reader import NonSeekingReader, SeekingReader
from mcap.records import Chunk, DataEnd, Metadata
from mcap.stream_reader import CRCValidationError, StreamReader

from mcaptools import contract


def _records(path: Path) -> list[object]:
    with open(path, "rb") as f:
        return list(StreamReader(f, validate_crcs=True, emit_chunks=True).records)


def _data_end_crc(path: Path) -> int:
    return next(r.data_section_crc for r in _records(path) if isinstance(r, DataEnd))


def _validate(path: Path) -> int:
    """What an independent reader checks: every record streamed with CRCs on, chunk contents
    included, and the indexed reader's summary and messages; returns the message count."""
    with open(path, "rb") as f:
        streamed = sum(1 for _ in NonSeekingReader(f, validate_crcs=True).iter_messages())
    with open(path, "rb") as f:
        reader = SeekingReader(f, validate_crcs=True)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        indexed = sum(1 for _ in reader.iter_messages(log_time_order=False))
        assert streamed == indexed == summary.statistics.message_count
    return streamed


def test_annotated_file_has_no_data_crc_and_checked_chunks(converted_copy: Path, tmp_path: Path) -> None:
    path = converted_copy / "episode_0.mcap"
    assert _data_end_crc(path) != 0  # convert writes the data-section CRC of a fresh file
    before = _validate(path)
    for _ in range(2):  # a re-run cuts at the old annotation and appends again
        res = run_app("annotate", path, "--rules", RULES / "cabinet.toml")
        assert res.returncode == 0, res.stderr
        assert _data_end_crc(path) == 0
        assert _validate(path) == before + 151  # 150 progress messages + the segment
    records = _records(path)
    chunks = [r for r in records if isinstance(r, Chunk)]
    assert chunks and all(c.uncompressed_crc != 0 for c in chunks)
    names = {r.name for r in records if isinstance(r, Metadata)}
    assert names == {contract.EPISODE_METADATA, contract.ANNOTATION_METADATA}

    # a flipped byte inside the first image chunk's records fails its CRC
    first = chunks[0]
    data = bytearray(path.read_bytes())
    at = data.index(first.data[-64:])
    data[at + 10] ^= 0xFF
    broken = tmp_path / "broken.mcap"
    broken.write_bytes(bytes(data))
    with open(broken, "rb") as f, pytest.raises(CRCValidationError):
        for _ in NonSeekingReader(f, validate_crcs=True).iter_messages():
            pass


def test_rewrite_drops_a_legacy_checkpoint_record(converted_copy: Path) -> None:
    from mcaptools.episode.rewrite import Rewrite

    path = converted_copy / "episode_1.mcap"
    legacy = "mcapprog.crc_checkpoints"
    with Rewrite(path, drop_topics=[], drop_metadata=[]) as rw:  # a version-2 file carried one
        rw.commit([], {legacy: {"checkpoints": "[]"}})
    assert legacy in {r.name for r in _records(path) if isinstance(r, Metadata)}
    res = run_app("annotate", path, "--rules", RULES / "cabinet.toml")
    assert res.returncode == 0, res.stderr
    assert legacy not in {r.name for r in _records(path) if isinstance(r, Metadata)}
    assert _data_end_crc(path) == 0
