"""State files replaced whole (shared/jsonlog.write_json_atomic), here an actuator's e-stop latch."""

from __future__ import annotations

import json
import threading

from rainbot.shared.latch import LatchFile


def test_racing_writers_of_one_latch_each_replace_it_whole(tmp_path):
    """An e-stop and a reset landing together (two threads, or the guardian and the service) must
    never fail a write: each replaces the file whole, it always parses, no temporary file is left."""
    latch = LatchFile(tmp_path / "cell-pipette.latch.json")
    latch.starting()
    errors: list[BaseException] = []
    go = threading.Barrier(6)

    def writer(k: int) -> None:
        go.wait(timeout=10)
        for i in range(40):
            try:
                latch.latch(f"e-stop {k}.{i}") if (k + i) % 2 else latch.clear()
            except BaseException as e:  # every failure is the finding
                errors.append(e)

    threads = [threading.Thread(target=writer, args=(k,)) for k in range(6)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=30)
    assert not errors, errors[:3]
    assert not any(t.is_alive() for t in threads)
    assert set(json.loads(latch.path.read_text())) == {"latched", "reason", "clean", "since"}
    assert [p.name for p in tmp_path.iterdir()] == [latch.path.name]
    assert (latch.path.stat().st_mode & 0o777) == 0o644
