"""The bus helpers over real Zenoh sessions on loopback (multicast scouting off, random free ports)."""

import threading
import time

import numpy as np
import pytest

from shared import keys
from shared.bus import Bus
from shared.config import BusConfig
from shared.messages import ErrorReport, Heartbeat, RgbdFrame
from tests.conftest import free_port, wait_for

RIG = "testrig"


@pytest.fixture
def pair():
    port = free_port()
    a = Bus(BusConfig(listen=[f"tcp/127.0.0.1:{port}"]), RIG, "alpha")
    b = Bus(BusConfig(listen=["tcp/127.0.0.1:0"], connect=[f"tcp/127.0.0.1:{port}"]), RIG, "beta")
    assert wait_for(lambda: len(list(a.session.info.peers_zid())) > 0)
    yield a, b
    b.close()
    a.close()


def _frame(seq):
    return RgbdFrame(rig=RIG, seq=seq, stamp_ns=time.time_ns(), camera_id="0",
                     color=np.full((48, 64, 3), seq % 256, np.uint8), depth=np.full((48, 64), 0.5, np.float32),
                     intrinsics=np.eye(3), world_to_camera=np.eye(4))



def test_typed_publish_subscribe_and_errors_key(pair):
    a, b = pair
    got, errors = [], []
    b.subscribe(keys.all_rgbd(RIG), lambda k, m: got.append((k, m)), expected=RgbdFrame)
    a.subscribe(keys.all_errors(RIG), lambda k, m: errors.append(m), expected=ErrorReport)
    key = keys.rgbd(RIG, "0")
    assert wait_for(lambda: (a.publish(key, _frame(0)), len(got) > 0)[1] if not got else True)
    got.clear()
    a.publish(key, _frame(1))
    a.session.put(key, b"\x00garbage that is not a message")
    a.publish(key, Heartbeat(rig=RIG, service="x"))  # valid message, wrong type for this key
    a.publish(key, _frame(2))
    assert wait_for(lambda: len([1 for _, m in got if m.seq > 0]) >= 2 and len(errors) >= 2)
    got = [(k, m) for k, m in got if m.seq > 0]  # late copies of the warm-up frame may still arrive
    seqs = [m.seq for _, m in got]
    assert seqs == [1, 2]  # the bad samples were dropped, the subscriber kept going
    assert got[0][0] == key and np.array_equal(got[0][1].color, _frame(1).color)
    assert all(e.source == "beta" and e.key == key for e in errors)
    assert "malformed" in errors[0].message and "payload" in errors[0].message
    assert "expected rgbd_frame" in errors[1].message


def test_handler_exceptions_are_reported_not_fatal(pair):
    a, b = pair
    errors, calls = [], []

    def handler(k, m):
        calls.append(m.seq)
        if m.seq == 1:
            raise RuntimeError("boom")

    b.subscribe(keys.heartbeat(RIG, "x"), handler)
    a.subscribe(keys.all_errors(RIG), lambda k, m: errors.append(m))
    key = keys.heartbeat(RIG, "x")
    assert wait_for(lambda: (a.publish(key, Heartbeat(rig=RIG, seq=0, service="x")), bool(calls))[1])
    a.publish(key, Heartbeat(rig=RIG, seq=1, service="x"))
    a.publish(key, Heartbeat(rig=RIG, seq=2, service="x"))
    assert wait_for(lambda: 2 in calls and errors)
    assert "boom" in errors[0].message


def test_latest_reader_keeps_only_the_newest(pair):
    a, b = pair
    key = keys.rgbd(RIG, "1")
    reader = b.latest(key, RgbdFrame, capacity=1)
    assert wait_for(lambda: (a.publish(key, _frame(0)), reader.get(timeout_s=0.05))[1] is not None)
    for i in range(1, 30):
        a.publish(key, _frame(i))
    time.sleep(0.3)
    # Sensor streams may drop under congestion, so the last frame of the burst is sent again on its own.
    a.publish(key, _frame(100))
    time.sleep(0.3)
    got = reader.get(timeout_s=2)
    assert got is not None and got[1].seq == 100  # the burst did not queue up in front of it
    assert reader.get(timeout_s=0.1) is None


def test_liveliness_join_and_leave(pair):
    a, b = pair
    joined, left = [], []
    a.watch_liveliness(keys.all_workers(RIG, "features"), joined.append, left.append)
    token_key = keys.worker_token(RIG, "features", "w1")
    token = b.token(token_key)
    assert wait_for(lambda: token_key in joined)
    token.undeclare()
    assert wait_for(lambda: token_key in left)


def test_slow_consumer_does_not_block_other_subscribers(pair):
    a, b = pair
    fast = []
    slow_reader = b.latest(keys.rgbd(RIG, "2"), RgbdFrame)
    b.subscribe(keys.heartbeat(RIG, "h"), lambda k, m: fast.append(m.seq))
    stop = threading.Event()

    def slow():
        while not stop.is_set():
            if slow_reader.get(timeout_s=0.05):
                time.sleep(0.2)  # a heavy consumer

    t = threading.Thread(target=slow, daemon=True)
    t.start()
    try:
        assert wait_for(lambda: (a.publish(keys.heartbeat(RIG, "h"), Heartbeat(rig=RIG, seq=0)), bool(fast))[1])
        for i in range(10):
            a.publish(keys.rgbd(RIG, "2"), _frame(i))
            a.publish(keys.heartbeat(RIG, "h"), Heartbeat(rig=RIG, seq=i + 1))
        assert wait_for(lambda: 10 in fast, timeout_s=1.5), fast
    finally:
        stop.set()
        t.join(2)


def test_node_heartbeats_say_which_input_is_stale_and_its_liveliness_comes_and_goes(pair):
    from shared.node import Node

    watcher, other = pair
    beats, alive, gone = [], [], []
    watcher.subscribe(keys.heartbeat(RIG, "probe"), lambda k, m: beats.append(m), expected=Heartbeat)
    watcher.watch_liveliness(keys.all_alive(RIG), alive.append, gone.append)
    node = Node("probe", RIG, bus=other, heartbeat_period_s=0.1)
    node.subscribe(keys.rgbd(RIG, "0"), lambda k, m: None, expected=RgbdFrame, input="rgbd", stale_after_s=0.2)
    # Not ready yet: `starting`, whatever its inputs say, until the service declares it is.
    assert wait_for(lambda: any(b.status == "starting" for b in beats))
    assert all(b.status == "starting" for b in beats)
    node.ready()
    assert wait_for(lambda: any(b.status == "degraded" and "rgbd stale" in b.detail for b in beats))
    assert wait_for(lambda: any("/alive/probe/" in k for k in alive))
    stop = threading.Event()

    def feed():
        while not stop.is_set():
            watcher.publish(keys.rgbd(RIG, "0"), _frame(1))
            time.sleep(0.05)

    t = threading.Thread(target=feed, daemon=True)
    t.start()
    try:
        n = len(beats)
        assert wait_for(lambda: any(b.status == "ok" for b in beats[n:]))
        node.fail("backend lost")
        n = len(beats)
        assert wait_for(lambda: any(b.status == "error" and b.detail == "backend lost" for b in beats[n:]))
    finally:
        stop.set()
        t.join()
    node.close()
    assert wait_for(lambda: any("/alive/probe/" in k for k in gone))
