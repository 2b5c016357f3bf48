"""The sim's recording writer thread: everything handed over is written, in order, stamped at its drain."""

from __future__ import annotations

import json
import threading

from mcap.reader import make_reader

from protocol import encode
from protocol.messages import Clock
from services.sim.config import make_config
from services.sim.recording import BackgroundRecorder, McapRecorder

SCHEMA = {"title": "test.record", "type": "object"}


def _messages(path):
    with open(path, "rb") as f:
        return [
            (ch.topic, ch.metadata.get("source"), msg.log_time, msg.data)
            for _, ch, msg in make_reader(f).iter_messages(log_time_order=False)
        ]


def test_samples_wait_for_their_drain_and_everything_keeps_its_order(tmp_path):
    path = tmp_path / "run.mcap"
    rec = BackgroundRecorder(McapRecorder(path, make_config("complex")))
    rec.call(McapRecorder.write_json, "sim/applied", SCHEMA["title"], SCHEMA, {"n": 0}, 1.0)
    rec.sample("fleet/r/sim/clock", encode(Clock(step=1, stamp_s=2.0, episode=0, done=False)), "")  # no source info
    rec.call(McapRecorder.write_json, "sim/applied", SCHEMA["title"], SCHEMA, {"n": 1}, 2.0)
    rec.drain(2.0, own_zid="abc")
    rec.sample("fleet/r/raw", b"not a fleet frame", "")
    rec.close()  # a sample never drained is not written: the sim drains once more before it closes
    got = _messages(path)
    ours = [
        (t, json.loads(d)["n"] if t == "sim/applied" else None, ns)
        for t, _, ns, d in got
        if not t.startswith("/foxglove/")
    ]
    # the sample held until its drain, after the record handed over before the drain
    assert ours == [
        ("sim/applied", 0, 1_000_000_000),
        ("sim/applied", 1, 2_000_000_000),
        ("fleet/r/sim/clock", None, 2_000_000_000),
    ]
    assert rec.recorder.count == len(got) and rec.errors == 0


def test_many_threads_hand_over_at_once_and_nothing_is_lost(tmp_path):
    path = tmp_path / "run.mcap"
    rec = BackgroundRecorder(McapRecorder(path, make_config("complex")))
    payload = encode(Clock(step=3, stamp_s=6.0, episode=0, done=False))

    def burst(k: int) -> None:
        for _ in range(200):
            rec.sample(f"fleet/r/t{k}", payload, "")

    threads = [threading.Thread(target=burst, args=(k,)) for k in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    rec.drain(6.0, own_zid="")
    rec.close()
    rec.close()  # idempotent
    counts = {}
    for topic, _, ns, _ in _messages(path):
        if topic.startswith("fleet/r/t"):
            counts[topic] = counts.get(topic, 0) + 1
            assert ns == 6_000_000_000
    assert counts == {f"fleet/r/t{k}": 200 for k in range(4)}


def test_a_record_that_fails_is_counted_and_the_rest_is_still_written(tmp_path):
    path = tmp_path / "run.mcap"
    rec = BackgroundRecorder(McapRecorder(path, make_config("complex")))

    def broken(_recorder):
        raise RuntimeError("a view that cannot be built")

    rec.call(broken)
    rec.call(McapRecorder.write_json, "sim/applied", SCHEMA["title"], SCHEMA, {"n": 7}, 3.0)
    rec.close()
    assert rec.errors == 1
    assert [json.loads(d)["n"] for t, _, _, d in _messages(path) if t == "sim/applied"] == [7]


def test_in_real_time_the_writer_waits_for_the_ticks_slack_but_never_longer_than_its_bound(tmp_path):
    """hold() (the tick's samples go out) pauses the writer; release() (the last action is in) lets it
    write; a hold nobody releases lasts at most `max_hold_s`, so a fleet without slack is still recorded."""
    rec = BackgroundRecorder(McapRecorder(tmp_path / "run.mcap", make_config("complex")), max_hold_s=5.0)
    written = threading.Event()
    rec.hold()
    rec.call(lambda _r: written.set())
    assert not written.wait(0.3)  # the tick is on: nothing written
    rec.release()
    assert written.wait(2.0)  # its slack: written at once
    short = BackgroundRecorder(McapRecorder(tmp_path / "short.mcap", make_config("complex")), max_hold_s=0.2)
    late = threading.Event()
    short.hold()
    short.call(lambda _r: late.set())
    assert late.wait(3.0)  # never released: written after the bound
    for r in (rec, short):
        r.close()
        assert r.errors == 0
