"""Issue: a recording cut by ``kill -9`` reads with flexserve's reader, but the indexed MCAP reader
refuses it. ``flexserve recover`` writes an indexed copy that every MCAP reader opens."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
from mcap.reader import make_reader

from flexserve.record.mcap_io import Recording
from flexserve.record.recover import recover
from tests.record.factories import killed_recording

pytestmark = pytest.mark.live
def _indexed_messages(path: Path) -> int:
    with open(path, "rb") as f:
        reader = make_reader(f)
        assert reader.get_summary() is not None
        return sum(1 for _ in reader.iter_messages())


def test_recover_makes_a_killed_recording_indexed(tmp_path):
    cut = tmp_path / "killed.mcap"
    killed_recording(cut)
    ours = [m.decode() for m in Recording(cut).messages()]
    with pytest.raises(Exception):
        _indexed_messages(cut)  # no summary: the seeking reader refuses the file as it is
    fixed = tmp_path / "recovered.mcap"
    result = recover(cut, fixed)
    assert result.truncated and result.messages >= len(ours) >= 200
    assert _indexed_messages(fixed) == result.messages
    again = [m.decode() for m in Recording(fixed).messages()]
    assert again[: len(ours)] == ours and not Recording(fixed).truncated  # same content, now complete


def test_the_command_says_what_it_did(tmp_path):
    cut = tmp_path / "killed.mcap"
    killed_recording(cut)
    out = subprocess.run([sys.executable, "-m", "flexserve", "recover", str(cut), str(tmp_path / "ok.mcap")],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and "messages on" in out.stdout and "cut off" in out.stdout, out.stderr
