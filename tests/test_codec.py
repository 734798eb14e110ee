import dataclasses

import msgpack
import numpy as np
import pytest

from shared import codec
from shared.messages import (MESSAGE_TYPES, ArmCommand, ArmState, ErrorReport, FeatureMap, Goal, Heartbeat,
                             InstanceMasks, KeypointSet, MessageError, Plan, PoolStats, RgbdFrame, SafetyEvent, Track,
                             EpisodeOutcome, LoopStatus)


def _pose():
    t = np.eye(4)
    t[:3, 3] = [0.1, -0.2, 0.7]
    return t


def _k(h, w, f=60.0):
    """Pinhole intrinsics (3, 3) pixels with the principal point at the centre of an (h, w) image."""
    return np.array([[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1]])


def sample_messages():
    rng = np.random.default_rng(0)
    hdr = dict(rig="lab1", seq=7, stamp_ns=1_700_000_000_000_000_000)
    return [
        RgbdFrame(**hdr, camera_id="0", color=rng.integers(0, 255, (48, 64, 3), dtype=np.uint8),
                  depth=rng.uniform(0.3, 2, (48, 64)).astype(np.float32), intrinsics=_k(48, 64),
                  world_to_camera=_pose()),
        RgbdFrame(**hdr, camera_id="1", color=np.zeros((4, 5, 3), np.uint8),
                  depth=np.full((4, 5), 800, np.uint16), depth_scale_m=0.001, intrinsics=_k(4, 5),
                  world_to_camera=_pose()),
        FeatureMap(**hdr, camera_id="0", frame_seq=7, backend="classical", scale=10.0,
                   feats=rng.standard_normal((5, 6, 32)).astype(np.float16)),
        InstanceMasks(**hdr, camera_id="0", backend="geometry", labels=["mug", "fork"],
                      label_map=rng.integers(0, 3, (6, 8)).astype(np.int32),
                      scores=np.array([0.9, 0.8], np.float32), instance_ids=np.array([1, 2], np.int32)),
        InstanceMasks(**hdr, camera_id="0", backend="grounded-sam", labels=["mug"],
                      probs=rng.uniform(0, 1, (2, 6, 8)).astype(np.float32),
                      scores=np.array([0.9], np.float32), instance_ids=np.array([1], np.int32)),
        KeypointSet(**hdr, labels=["mug"], points=rng.standard_normal((10, 3)).astype(np.float32),
                    instance=np.ones(10, np.int32), feats=rng.standard_normal((10, 8)).astype(np.float32)),
        KeypointSet(**hdr, points=np.zeros((0, 3), np.float32), instance=np.zeros(0, np.int32)),
        Track(**hdr, source_seq=3, loss=0.25, points=np.zeros((4, 3)), instance=np.zeros(4, np.int32),
              transforms=np.stack([np.eye(4)] * 2)),
        Goal(**hdr, labels=["mug"], image=np.zeros((6, 8, 3), np.uint8), intrinsics=_k(6, 8),
             world_to_camera=_pose()),
        Plan(**hdr, action_type="push_xy_m", cost=1.5, actions=np.zeros((5, 4)),
             predicted_points=np.zeros((5, 10, 3))),
        ArmCommand(**hdr, kind="joint_position", joint_positions=np.zeros(7), max_velocity_scale=0.5),
        ArmCommand(**hdr, kind="cartesian_pose", pose=np.eye(4)),
        ArmState(**hdr, mode="moving", estop=False, gripper_opening_m=0.04, joint_positions=np.zeros(7),
                 joint_velocities=np.zeros(7), tcp_pose=np.eye(4)),
        SafetyEvent(**hdr, event="estop_engaged", source="operator (uid 1000, pid 42)", reason="button"),
        ErrorReport(**hdr, source="fusion", key="d3f/lab1/camera/0/rgbd", message="bad"),
        Heartbeat(**hdr, service="fusion", status="ok", uptime_s=12.5),
        PoolStats(**hdr, pool="features", workers=["a", "b"], received=10, dropped_stale=3, completed=7,
                  latency_median_ms=12.5, cameras=["0", "1"], dropped_per_camera=np.array([1, 2], np.int64)),
        Track(**hdr, source_seq=3, points=np.zeros((4, 3)), instance=np.array([1, 1, 2, 2], np.int32),
              transforms=np.stack([np.eye(4)] * 2), instance_ids=np.array([1, 2], np.int32),
              feats=np.zeros((4, 3), np.float32), source_instance_ids=np.array([7, 9], np.int32)),
        Goal(**hdr, labels=["mug"], image=np.zeros((6, 8, 3), np.uint8), intrinsics=_k(6, 8),
             world_to_camera=_pose(), label_map=np.zeros((6, 8), np.int32)),
        LoopStatus(**hdr, state="executing", actions_executed=1, max_actions=3, cost_px2=100.0, rms_px=10.0,
                   reason="action 2", set_aside=np.array([3], np.int32)),
        EpisodeOutcome(**hdr, task="rearrange", episode_seed=11, iou_start=0.1, iou=0.4, final=True,
                       loop_state="limit", actions_executed=3, reason="3 actions executed",
                       objects=["fork_1", "box_2"], object_iou=np.array([0.75, 0.05]), set_aside=["box_2"]),
    ]


def _equal(a, b):
    if isinstance(a, np.ndarray):
        return isinstance(b, np.ndarray) and a.dtype == b.dtype and a.shape == b.shape and np.array_equal(a, b)
    return a == b


@pytest.mark.parametrize("msg", sample_messages(), ids=lambda m: m.TYPE)
def test_round_trip(msg):
    out = codec.decode(codec.encode(msg))
    assert type(out) is type(msg)
    for name in vars(msg):
        assert _equal(getattr(msg, name), getattr(out, name)), name


def test_every_message_type_is_covered():
    assert {m.TYPE for m in sample_messages()} == set(MESSAGE_TYPES)


def test_decoded_arrays_are_zero_copy_views():
    msg = sample_messages()[0]
    payload = codec.encode(msg)
    out = codec.decode(payload)
    assert not out.color.flags.writeable  # a view into the payload, not a copy
    assert np.shares_memory(out.color, np.frombuffer(payload, np.uint8))


def test_depth_units():
    msg = codec.decode(codec.encode(sample_messages()[1]))
    np.testing.assert_allclose(msg.depth_m(), 0.8, rtol=1e-6)


def _header_and_body(payload):
    n = int.from_bytes(payload[4:8], "little")
    return msgpack.unpackb(payload[8:8 + n], raw=False), payload[8 + n:]


def _repack(header, body):
    h = msgpack.packb(header, use_bin_type=True)
    return b"D3FM" + len(h).to_bytes(4, "little") + h + body


def _expect(payload, field):
    with pytest.raises(MessageError, match=f"^{field}: ") as err:
        codec.decode(payload)
    assert err.value.field == field, str(err.value)
    return err.value


def test_random_bytes():
    rng = np.random.default_rng(5)
    for _ in range(200):
        with pytest.raises(MessageError,
                           match=r"^payload: (not a d3f message \(bad magic bytes\)|too short \(\d+ bytes\))"):
            codec.decode(rng.integers(0, 256, rng.integers(0, 300), dtype=np.uint8).tobytes())
    _expect(b"", "payload")


def test_random_bytes_after_magic():
    rng = np.random.default_rng(6)
    for _ in range(200):
        with pytest.raises(MessageError,
                           match=r"^(header: header length \d+ exceeds|header: truncated|payload: too short)"):
            codec.decode(b"D3FM" + rng.integers(0, 256, rng.integers(0, 300), dtype=np.uint8).tobytes())


def test_truncated_payloads():
    payload = codec.encode(sample_messages()[0])
    for cut in (3, 8, 20, len(payload) // 2, len(payload) - 1):
        with pytest.raises(MessageError, match=r"^\w+: (too short|truncated)"):
            codec.decode(payload[:cut])
    _expect(payload[:-1], "world_to_camera")  # the last array in the payload


def test_schema_version_wrong_or_missing():
    header, body = _header_and_body(codec.encode(sample_messages()[0]))
    header["schema"] = 99
    assert "99" in str(_expect(_repack(header, body), "schema"))
    del header["schema"]
    _expect(_repack(header, body), "schema")


def test_unknown_type():
    header, body = _header_and_body(codec.encode(sample_messages()[0]))
    header["type"] = "teleport"
    _expect(_repack(header, body), "type")


def test_dtype_not_allowed():
    header, body = _header_and_body(codec.encode(sample_messages()[0]))
    header["a"]["depth"][0] = "int64"
    header["a"]["depth"][3] = 48 * 64 * 8
    _expect(_repack(header, body + bytes(48 * 64 * 4)), "depth")
    header["a"]["depth"][0] = "object"
    _expect(_repack(header, body), "depth")


def test_shape_byte_count_mismatch():
    header, body = _header_and_body(codec.encode(sample_messages()[0]))
    header["a"]["color"][1] = [48, 64, 4]
    _expect(_repack(header, body), "color")
    header, body = _header_and_body(codec.encode(sample_messages()[0]))
    header["a"]["color"][3] -= 1
    _expect(_repack(header, body), "color")


def test_absurd_dimensions_are_refused_before_allocation():
    header, body = _header_and_body(codec.encode(sample_messages()[0]))
    header["a"]["color"][1] = [31623, 31623, 3]  # ~1e9 pixels
    header["a"]["color"][3] = 31623 * 31623 * 3
    err = _expect(_repack(header, body), "color")
    assert "limit" in str(err)
    header["a"]["color"][1] = [10_000, 10_000, 3]  # 3e8 elements: each axis fine, the total is not
    header["a"]["color"][3] = 10_000 * 10_000 * 3
    _expect(_repack(header, body), "color")


def test_nan_and_inf_refused_where_not_allowed():
    msg = sample_messages()[0]
    msg.depth = msg.depth.copy()
    payload = bytearray(codec.encode(msg))
    header, body = _header_and_body(bytes(payload))
    off = header["a"]["depth"][2]
    body = bytearray(body)
    body[off:off + 4] = np.float32(np.nan).tobytes()
    _expect(_repack(header, bytes(body)), "depth")
    body[off:off + 4] = np.float32(np.inf).tobytes()
    _expect(_repack(header, bytes(body)), "depth")
    with pytest.raises(MessageError, match="^joint_positions: contains NaN or inf$"):
        bad = sample_messages()[10]
        bad.joint_positions = np.array([0, 0, np.nan, 0, 0, 0, 0.0])
        codec.encode(bad)


def test_float16_nan_and_inf_refused_and_every_finite_value_kept():
    """float16 arrays are checked by their exponent bits: every NaN and ±inf bit pattern is refused, on encode
    and on decode, and every finite value (subnormals, ±0, ±65504) passes and round-trips bit for bit."""
    finite = np.arange(2 ** 16, dtype=np.uint32).astype(np.uint16).view(np.float16)
    finite = finite[np.isfinite(finite)]
    assert len(finite) == 2 ** 16 - 2 ** 11  # 2 × 1024 patterns have every exponent bit set
    msg = dataclasses.replace(sample_messages()[2], feats=finite.reshape(31, 64, 32))
    back = codec.decode(codec.encode(msg))
    np.testing.assert_array_equal(back.feats.view(np.uint16), msg.feats.view(np.uint16))
    for value in (np.inf, -np.inf, np.nan, -np.nan):
        bad = msg.feats.copy()
        bad[17, 23, 5] = value
        with pytest.raises(MessageError, match="feats"):
            codec.encode(dataclasses.replace(msg, feats=bad))
    header, body = _header_and_body(codec.encode(msg))
    off = header["a"]["feats"][2]
    for bits in (0x7C00, 0xFC00, 0x7E00, 0x7C01, 0xFFFF):  # +inf, -inf, NaN, signalling NaN, -NaN
        body = bytearray(body)
        body[off + 2 * 777:off + 2 * 778] = np.uint16(bits).tobytes()
        _expect(_repack(header, bytes(body)), "feats")
    # A view that is not contiguous (a slice) is checked too.
    strided = np.ones((4, 6, 32), np.float16)[:, ::2]
    strided[1, 1, 3] = np.inf
    with pytest.raises(MessageError, match="feats"):
        codec.encode(dataclasses.replace(msg, feats=strided))


def test_wrong_fixed_axis_and_missing_fields():
    header, body = _header_and_body(codec.encode(sample_messages()[0]))
    header["a"]["intrinsics"][1] = [9]
    _expect(_repack(header, body), "intrinsics")
    header, body = _header_and_body(codec.encode(sample_messages()[0]))
    del header["a"]["depth"]
    _expect(_repack(header, body), "depth")
    header, body = _header_and_body(codec.encode(sample_messages()[0]))
    del header["f"]["camera_id"]
    _expect(_repack(header, body), "camera_id")
    header, body = _header_and_body(codec.encode(sample_messages()[0]))
    header["f"]["camera_id"] = 5
    _expect(_repack(header, body), "camera_id")
    header["f"]["camera_id"] = "0"
    header["f"]["surprise"] = 1
    _expect(_repack(header, body), "surprise")


def test_header_fields_validated():
    header, body = _header_and_body(codec.encode(sample_messages()[0]))
    header["seq"] = -1
    _expect(_repack(header, body), "seq")
    header["seq"] = 1
    header["rig"] = ""
    _expect(_repack(header, body), "rig")


def test_cross_field_validation():
    msg = sample_messages()[0]
    msg.depth = np.zeros((10, 10), np.float32)
    with pytest.raises(MessageError, match=r"^depth: shape \(10, 10\) differs from color") as err:
        codec.encode(msg)
    assert err.value.field == "depth"
    msg = sample_messages()[0]
    msg.world_to_camera = np.diag([1.0, 1.0, 2.0, 1.0])
    with pytest.raises(MessageError, match="^world_to_camera: rotation part is not orthonormal"):
        codec.encode(msg)
    cmd = ArmCommand(kind="fly")
    with pytest.raises(MessageError, match="^kind: unknown arm command kind 'fly'") as err:
        codec.encode(cmd)
    assert err.value.field == "kind"
    with pytest.raises(MessageError, match="^joint_positions: required for a joint_position command$"):
        codec.encode(ArmCommand(kind="joint_position"))


# -- strictness: one payload, one reading ---------------------------------------------------------------------
def test_schema_must_be_an_integer_not_a_bool_or_float():
    header, body = _header_and_body(codec.encode(sample_messages()[0]))
    for fake in (True, 1.0, "1"):
        header["schema"] = fake
        _expect(_repack(header, body), "schema")


def test_unknown_header_key_is_named():
    header, body = _header_and_body(codec.encode(sample_messages()[0]))
    header["priority"] = "urgent"
    err = _expect(_repack(header, body), "priority")
    assert "unknown header key" in str(err)


def test_overlapping_arrays_rejected():
    header, body = _header_and_body(codec.encode(sample_messages()[1]))  # black image, uint16 depth
    # depth re-reads the start of color's zero bytes: a valid depth map, every descriptor in range.
    header["a"]["depth"][2] = 0
    _expect(_repack(header, body), "depth")


def test_gap_between_arrays_rejected():
    header, body = _header_and_body(codec.encode(sample_messages()[0]))
    start = header["a"]["intrinsics"][2]
    smuggled = body[:start] + b"hidden!!" + body[start:]
    header["a"]["intrinsics"][2] += 8
    header["a"]["world_to_camera"][2] += 8
    _expect(_repack(header, smuggled), "intrinsics")


def test_arrays_out_of_field_order_rejected():
    header, body = _header_and_body(codec.encode(sample_messages()[0]))
    k_off, k_len = header["a"]["intrinsics"][2:]
    t_off, t_len = header["a"]["world_to_camera"][2:]
    assert t_off == k_off + k_len and t_off + t_len == len(body)
    swapped = body[:k_off] + body[t_off:] + body[k_off:t_off]  # world_to_camera bytes first, then intrinsics
    header["a"]["world_to_camera"][2] = k_off
    header["a"]["intrinsics"][2] = k_off + t_len
    _expect(_repack(header, swapped), "intrinsics")


def test_trailing_bytes_rejected():
    payload = codec.encode(sample_messages()[0])
    err = _expect(payload + b"\x00" * 16, "payload")
    assert "16 trailing bytes" in str(err)
    # A message without arrays has an empty array section: any byte after the header is trailing.
    _expect(codec.encode(sample_messages()[-1]) + b"x", "payload")


def test_offset_and_byte_count_must_be_integers():
    header, body = _header_and_body(codec.encode(sample_messages()[0]))
    header["a"]["color"][2] = False  # bool is an int in Python; as an offset it is malformed
    _expect(_repack(header, body), "color")


# -- semantic validation at decode -----------------------------------------------------------------------------
def _unchecked_payload(msg, monkeypatch):
    """Encode `msg` with its cross-field checks switched off, as a faulty or hostile producer would send it."""
    with monkeypatch.context() as m:
        m.setattr(type(msg), "validate", lambda self: None)
        return codec.encode(msg)


def _with_k(msg, **entries):
    """A copy of msg whose intrinsics have these (row, col) entries replaced, e.g. k00=0."""
    k = msg.intrinsics.copy()
    for name, value in entries.items():
        k[int(name[1]), int(name[2])] = value
    return dataclasses.replace(msg, intrinsics=k)


_RGBD, _FEATS, _MASKS, _PROBS, _GOAL = (sample_messages()[i] for i in (0, 2, 3, 4, 8))
BAD_MESSAGES = {
    "rgbd zero fx": (_with_k(_RGBD, k00=0.0), "intrinsics"),
    "rgbd negative fy": (_with_k(_RGBD, k11=-60.0), "intrinsics"),
    "rgbd cx right of the image": (_with_k(_RGBD, k02=64.0), "intrinsics"),
    "rgbd cy above the image": (_with_k(_RGBD, k12=-0.6), "intrinsics"),
    "rgbd last row not 0 0 1": (_with_k(_RGBD, k22=2.0), "intrinsics"),
    "rgbd projective last row": (_with_k(_RGBD, k20=0.01), "intrinsics"),
    "rgbd K10 not zero": (_with_k(_RGBD, k10=3.0), "intrinsics"),
    "rgbd not rigid": (dataclasses.replace(_RGBD, world_to_camera=np.diag([1.0, 1.0, 2.0, 1.0])), "world_to_camera"),
    "rgbd empty image": (dataclasses.replace(_RGBD, color=np.zeros((0, 64, 3), np.uint8),
                                             depth=np.zeros((0, 64), np.float32)), "color"),
    "rgbd empty camera id": (dataclasses.replace(_RGBD, camera_id=""), "camera_id"),
    "features empty map": (dataclasses.replace(_FEATS, feats=np.zeros((5, 0, 32), np.float16)), "feats"),
    "features no channels": (dataclasses.replace(_FEATS, feats=np.zeros((5, 6, 0), np.float16)), "feats"),
    "features empty camera id": (dataclasses.replace(_FEATS, camera_id=""), "camera_id"),
    "masks empty label map": (dataclasses.replace(_MASKS, label_map=np.zeros((0, 8), np.int32)), "label_map"),
    "masks empty probs": (dataclasses.replace(_PROBS, probs=np.zeros((2, 6, 0), np.float32)), "probs"),
    "masks empty camera id": (dataclasses.replace(_MASKS, camera_id=""), "camera_id"),
    "masks label without instance": (dataclasses.replace(_MASKS, label_map=np.full((6, 8), 3000, np.int32)),
                                     "label_map"),
    "masks duplicate ids": (dataclasses.replace(_MASKS, instance_ids=np.array([4, 4], np.int32)), "instance_ids"),
    "masks zero id": (dataclasses.replace(_MASKS, instance_ids=np.array([0, 2], np.int32)), "instance_ids"),
    "masks negative id": (dataclasses.replace(_PROBS, instance_ids=np.array([-1], np.int32)), "instance_ids"),
    "goal zero fy": (_with_k(_GOAL, k11=0.0), "intrinsics"),
    "goal cx outside its image": (_with_k(_GOAL, k02=8.0), "intrinsics"),
    "goal empty image": (dataclasses.replace(_GOAL, image=np.zeros((6, 0, 3), np.uint8)), "image"),
    "goal empty camera id": (dataclasses.replace(_GOAL, camera_id=""), "camera_id"),
    "goal not rigid": (dataclasses.replace(_GOAL, world_to_camera=np.eye(4) * 2), "world_to_camera"),
}


@pytest.mark.parametrize("case", sorted(BAD_MESSAGES))
def test_semantic_checks_at_decode_name_the_field(case, monkeypatch):
    msg, field_name = BAD_MESSAGES[case]
    err = _expect(_unchecked_payload(msg, monkeypatch), field_name)
    with pytest.raises(MessageError, match=f"^{field_name}: "):  # and the producer side refuses to send it too
        codec.encode(msg)
    assert err.reason


def test_valid_variants_still_decode():
    skewed = _with_k(_RGBD, k01=0.5)  # skew is allowed: still a pinhole
    edge = _with_k(_GOAL, k02=-0.5, k12=5.5)  # principal point on the outer edge of the first/last pixel
    sparse = dataclasses.replace(_MASKS, label_map=np.where(_MASKS.label_map == 2, 17, _MASKS.label_map * 5),
                                 instance_ids=np.array([5, 17], np.int32))
    for msg in (skewed, edge, sparse):
        out = codec.decode(codec.encode(msg))
        assert _equal(out.intrinsics if hasattr(msg, "intrinsics") else out.label_map,
                      msg.intrinsics if hasattr(msg, "intrinsics") else msg.label_map)


def test_new_message_fields_are_checked():
    hdr = dict(rig="lab1", seq=1, stamp_ns=1)
    with pytest.raises(MessageError, match="state"):
        codec.decode(codec.encode(LoopStatus(**hdr, state="sleeping")))
    with pytest.raises(MessageError, match="iou"):
        codec.decode(codec.encode(EpisodeOutcome(**hdr, iou=1.5)))
    with pytest.raises(MessageError, match="object_iou"):
        codec.decode(codec.encode(EpisodeOutcome(**hdr, objects=["fork_1", "box_2"], object_iou=np.array([0.5]))))
    with pytest.raises(MessageError, match="object_iou"):
        codec.decode(codec.encode(EpisodeOutcome(**hdr, objects=["fork_1"], object_iou=np.array([1.5]))))
    with pytest.raises(MessageError, match="set_aside.*shoe_0"):
        codec.decode(codec.encode(EpisodeOutcome(**hdr, objects=["fork_1"], object_iou=np.array([0.5]),
                                                 set_aside=["shoe_0"])))
    with pytest.raises(MessageError, match="set_aside"):
        codec.decode(codec.encode(LoopStatus(**hdr, set_aside=np.array([0.5]))))
    with pytest.raises(MessageError, match="label_map"):
        codec.decode(codec.encode(Goal(**hdr, image=np.zeros((6, 8, 3), np.uint8), intrinsics=_k(6, 8), world_to_camera=_pose(),
                           label_map=np.zeros((5, 8), np.int32))))
    with pytest.raises(MessageError, match="feats"):
        codec.decode(codec.encode(Track(**hdr, points=np.zeros((4, 3)), instance=np.zeros(4, np.int32),
                            transforms=np.eye(4)[None], feats=np.zeros((3, 3), np.float32))))
