import os
import socket
from pathlib import Path

# Idle OpenMP threads sleep instead of spinning: the suite runs numeric work in several threads and processes
# at once on two cores, where spinning workers of one starve the others (a 1 s fusion took 40 s that way).
# Set before torch is imported, which reads it once.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import numpy as np
import pytest

# The shared data folder beside the checkout (../shared/data); D3F_DATA names it for a checkout elsewhere.
DATA_ROOT = Path(os.environ.get("D3F_DATA") or Path(__file__).resolve().parents[1].parent / "shared" / "data")
SEVEN_SCENES = DATA_ROOT / "7scenes"


def wait_for(pred, timeout_s: float = 5.0, poll_s: float = 0.01) -> bool:
    """Poll `pred` until it is true or `timeout_s` passes; returns its last value."""
    import time

    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(poll_s)
    return bool(pred())


def wait_subscribed(session, *key_exprs: str, timeout_s: float = 15.0) -> bool:
    """Wait until `session` knows, for every key, a subscriber in another session: from then on a put of this
    session on that key is delivered there. Zenoh's matching status of a publisher, not a pause."""
    import zenoh

    pubs = [session.declare_publisher(k, allowed_destination=zenoh.Locality.REMOTE) for k in key_exprs]
    try:
        return wait_for(lambda: all(p.matching_status.matching for p in pubs), timeout_s)
    finally:
        for p in pubs:
            p.undeclare()


def put_blocking(session, key: str, msg) -> None:
    """Put one message so that it is not lost: Bus.publish lets sensor streams (frames, masks, features) drop
    under congestion, latest wins, and a test host loaded by other jobs congests; a test that needs every one of
    its frames blocks instead."""
    import zenoh

    from shared.codec import encode

    session.put(key, encode(msg), congestion_control=zenoh.CongestionControl.BLOCK)


class Lossless:
    """A publisher (`publish(key, msg)`, as a Bus has) whose puts block rather than drop when the link is busy:
    for a test's one-off frame sets, which `shared.node.publish_frame` would otherwise send as a droppable
    sensor stream (a camera's stream may drop frames, a test that waits for its one set may not). Takes a
    Bus or a zenoh session."""

    def __init__(self, bus_or_session):
        self.session = getattr(bus_or_session, "session", bus_or_session)

    def publish(self, key: str, msg) -> None:
        put_blocking(self.session, key, msg)


def wait_meshed(session, hub_session, timeout_s: float = 15.0) -> bool:
    """Wait until a peer `session` that connected to `hub_session` has its own link to the hub and to every
    other peer the hub has (gossip builds these links). Before that, a subscription it heard of through the
    hub may have no link to deliver on yet."""
    me = str(session.info.zid())

    def meshed() -> bool:
        want = {str(z) for z in hub_session.info.peers_zid()} - {me} | {str(hub_session.info.zid())}
        return want <= {str(z) for z in session.info.peers_zid()}

    return wait_for(meshed, timeout_s)


def wait_queryable(session, key_expr: str, timeout_s: float = 15.0) -> bool:
    """Wait until `session` knows a queryable on `key_expr` in another session (a querier's matching status)."""
    import zenoh

    querier = session.declare_querier(key_expr, allowed_destination=zenoh.Locality.REMOTE)
    try:
        return wait_for(lambda: querier.matching_status.matching, timeout_s)
    finally:
        querier.undeclare()


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def sim_rig_arm_limits() -> dict:
    """The state checks deploy/sim.yaml gives its arm (ArmServiceConfig.limits). The bus-simulated arm's samples
    are timed by their arrival, so a busy host that delays one makes the next seem to move faster than the arm
    can; the rig's window and slack absorb that. Tests that move the simulated arm over the bus at full speed use
    them; tests of forged state keep the strict defaults."""
    from shared.apps.deployment import effective_config, load_deployment

    arm = load_deployment(Path(__file__).resolve().parents[1] / "deploy" / "sim.yaml").process("arm")
    limits = effective_config(arm).limits
    assert limits.get("state_window_s", 0) >= 0.2, limits  # the reason for using them
    return limits


@pytest.fixture(scope="session")
def synth_scene():
    from shared.core.synth import SynthScene

    scene = SynthScene.random(seed=3, num_objects=3)
    views, segs = scene.views()
    return scene, views, segs


@pytest.fixture(scope="session")
def seven_scenes():
    if not SEVEN_SCENES.is_dir():
        pytest.skip(f"real data folder {SEVEN_SCENES} is absent")
    return SEVEN_SCENES


QUICK_DESCRIPTOR_EVAL = dict(gap=30, every=8, n=1000, tol_px=20.0)  # the descriptor benchmark's quick suite


@pytest.fixture(scope="session")
def seven_scenes_descriptors(seven_scenes, tmp_path_factory):
    """DAISY and the classical descriptor on the 7-Scenes pairs of the quick descriptor suite (every 8th pair
    30 frames apart, 1000 points each, correct within 20 px), evaluated once for the tests that read it:
    (pairs, {name: DescriptorScores}, pose disagreement per pair). Under pytest-xdist the tests that read it
    sit in two files, so possibly on two workers: the first to get here evaluates, the other reads its result
    from the run's shared temporary folder."""
    from shared.perception.descriptor_eval import evaluate_pairs, seven_scenes_pairs
    from shared.perception.features import ClassicalFeatures, DaisyFeatures

    q = QUICK_DESCRIPTOR_EVAL
    pairs = seven_scenes_pairs(seven_scenes, gap=q["gap"])[::q["every"]]

    def evaluate():
        return evaluate_pairs(seven_scenes, pairs, {"daisy": DaisyFeatures(), "classical": ClassicalFeatures()},
                              n=q["n"], tol_px=q["tol_px"])

    if not os.environ.get("PYTEST_XDIST_WORKER"):
        return (pairs, *evaluate())
    return (pairs, *_once_per_run(tmp_path_factory, "seven_scenes_descriptors", evaluate))


@pytest.fixture(scope="session")
def recorded_push_episode(tmp_path_factory):
    """A short closed-loop episode in process (push, seed 11, the deployment's loop, at most three actions),
    recorded as the services would have put it on the bus (`d3f eval --record`): (EpisodeResult, the .mcap).
    Once per run: tests/test_evaluation.py scores it, tests/test_viewer_foxglove.py reads its recording (named to
    come after it, so that its worker finds the episode made rather than waits for it)."""
    from shared.apps import evaluation

    folder = tmp_path_factory.getbasetemp().parent / "recorded-episodes"

    def run():
        res = evaluation.run_episode("push", 11, "same", "d3fields", evaluation.EvalConfig(
            sets=["planner.max_actions=3"], record=str(folder)))
        return res, folder / "push-same-d3fields-11.mcap"

    if not os.environ.get("PYTEST_XDIST_WORKER"):
        return run()
    return _once_per_run(tmp_path_factory, "recorded_push_episode", run)


def _once_per_run(tmp_path_factory, name: str, compute):
    """compute()'s value, computed by one xdist worker of this run and read by the others (pickled beside
    the workers' temporary folders, which belong to this run only)."""
    import fcntl
    import pickle

    shared = tmp_path_factory.getbasetemp().parent
    with open(shared / f"{name}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        path = shared / f"{name}.pkl"
        if path.exists():
            return pickle.loads(path.read_bytes())
        value = compute()
        path.write_bytes(pickle.dumps(value))
        return value


@pytest.fixture
def rng():
    return np.random.default_rng(1234)


# Before any test module imports mujoco (tests/test_sim.py does at collection): what `d3f` chooses by itself
# on a host without a display (shared.sim.gl; tests/test_runtime.py checks that choice in fresh processes).
if not os.environ.get("MUJOCO_GL"):
    os.environ["MUJOCO_GL"] = "egl"
