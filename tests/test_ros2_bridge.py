"""The ROS 2 bridge: rmw_zenoh's wire format (hashes, keys, attachment, tokens), the pure core,
and the bridge on a loopback router between a client writing exactly what rmw_zenoh writes and
a curtain planner."""

from __future__ import annotations

import itertools
import threading
import time

import numpy as np
import pytest
import zenoh
import zenoh.ext

from common import rmw_zenoh as rz
from common.bus import Bus, Shutdown, now_ns, wait_for_liveliness
from common.config import load_cell
from common.errors import ConfigError
from common.messages import ArbiterState, Incident, JointState, Permit, RobotStatus, SafetyCurtain, decode
from common.rmw_node import reply
from common.runtime import run
from common.signing import SigningKey, sign_permit
from conftest import wait_until
from deploy.ros2cell import write_ros2_cell
from services.curtain_planner.core import CurtainPlanner
from services.curtain_planner.node import NodeOptions, PlannerService
from services.ros2_bridge.core import BridgeConfig, BridgeCore
from services.ros2_bridge.node import BridgeService

ROBOT = "gp4-b2"
# the bridge's last ROS entities are its service clients: once their tokens exist, everything does
BRIDGE_READY = "@ros2_lv/0/*/0/*/SC/%/%gp4_b2/plcsafe_bridge/**"
SENSOR = "plc-red"  # guards gp4-b1 and gp4-b2
Q = np.array([0.2, 0.3, 0.1, 0.0, 0.5, 0.0])
# The names a MotoROS2 / Yaskawa driver publishes, mapped onto the URDF's in the cell below.
ROS_NAMES = ["joint_1_s_ros", "joint_2_l_ros", "joint_3_u_ros", "joint_4_r_ros", "joint_5_b_ros", "joint_6_t_ros"]
KEY = SigningKey.generate()  # the arbiter's permit key in these tests; the bridge trusts only it
TRUSTED = KEY.keyring()
SEQ = itertools.count(1)


@pytest.fixture(scope="module")
def cell(tmp_path_factory):
    """The testbed with gp4-b2 on ROS 2, its joints renamed and its stop/enable services set."""
    path = tmp_path_factory.mktemp("ros2") / "cell.toml"
    write_ros2_cell("testbed", [ROBOT], path, services=True)
    text = path.read_text()
    mapping = ", ".join(f'{r} = "{u}"' for r, u in zip(ROS_NAMES, load_cell("testbed").robot_models[ROBOT].joint_names))
    text = text.replace('topic = "/gp4_b2/joint_states"', f'topic = "/gp4_b2/joint_states"\njoint_names = {{ {mapping} }}\nservice_timeout_s = 1.0')
    path.write_text(text)
    return load_cell(path)


def ros_joint_state(stamp_ns: int, names=ROS_NAMES, position=Q, velocity=None, extra: bool = True):
    """A sensor_msgs/msg/JointState as a ROS driver fills it (a gripper joint the URDF lacks, last)."""
    names, position = list(names), list(position)
    vel = list(np.zeros(len(names)) if velocity is None else velocity)
    if extra:
        names, position, vel = names + ["gripper_finger"], position + [0.01], vel + [0.0]
    return rz.message(
        rz.JOINT_STATE, header=rz.message("std_msgs/msg/Header", stamp=rz.stamp(stamp_ns), frame_id=""),
        name=names, position=np.array(position, dtype=np.float64), velocity=np.array(vel, dtype=np.float64),
        effort=np.array([], dtype=np.float64),
    )


# --------------------------------------------------------------------------- the wire format


def test_type_hashes_are_the_ones_ros2_publishes():
    # as captured from real rmw_zenoh traffic and ROS 2 installs (public sources)
    assert rz.type_hash(rz.JOINT_STATE) == "RIHS01_a13ee3a330e346c9d87b5aa18d24e11690752bd33a0350f11c5882bc9179260e"
    assert rz.type_hash(rz.STRING) == "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18"
    assert rz.type_hash(rz.TRIGGER) == "RIHS01_eeff2cd6fa5ad9d27cdf4dec64818317839b62f212a91e6b5304b634b2062c5f"
    assert rz.type_hash(rz.BOOL) == "RIHS01_feb91e995ff9ebd09c0cb3d2aed18b11077585839fb5db80193b62d74528f6c9"


def test_topic_key_layout():
    assert rz.topic_key(0, "/gp4_a1/joint_states", rz.JOINT_STATE) == (
        "0/gp4_a1/joint_states/sensor_msgs::msg::dds_::JointState_/RIHS01_a13ee3a330e346c9d87b5aa18d24e11690752bd33a0350f11c5882bc9179260e")
    assert rz.topic_key(7, "/stop", rz.TRIGGER).startswith("7/stop/std_srvs::srv::dds_::Trigger_/RIHS01_eeff")
    for bad in ("gp4/joint_states", "/a//b", "/a/*", "/a/"):
        with pytest.raises(ValueError):
            rz.topic_key(0, bad, rz.JOINT_STATE)
    with pytest.raises(ValueError):
        rz.topic_key(233, "/a", rz.BOOL)


def test_attachment_is_zenoh_ext_serialization_of_seq_stamp_gid():
    gid = bytes(range(16))
    att = rz.Attachment(41, 1_700_000_000_123_456_789, gid)
    wire = att.encode()
    # zenoh-ext writes an int64 as 8 bytes LE and a 16-byte array as a sequence: length, bytes
    assert wire == zenoh.ext.z_serialize((zenoh.ext.Int64(41), zenoh.ext.Int64(1_700_000_000_123_456_789), gid)).to_bytes()
    assert len(wire) == 33 and rz.Attachment.decode(wire) == att
    for bad in (None, wire[:-1], wire + b"\0", wire[:16] + b"\x0f" + wire[17:]):
        with pytest.raises(rz.RosWireError):
            rz.Attachment.decode(bad)


def test_liveliness_key_as_rmw_zenoh_writes_it():
    key = rz.liveliness_key(0, "aac3178e146ba6f1fc6e6a4085e77f21", 0, 11, "MP", "/", "joint_state_publisher", "/joint_states", rz.JOINT_STATE)
    assert key == ("@ros2_lv/0/aac3178e146ba6f1fc6e6a4085e77f21/0/11/MP/%/%/joint_state_publisher/%joint_states/"
                   "sensor_msgs::msg::dds_::JointState_/RIHS01_a13ee3a330e346c9d87b5aa18d24e11690752bd33a0350f11c5882bc9179260e/::,10:,:,:,,")
    assert rz.liveliness_key(3, "z", 0, 0, "NN", "/gp4_b2", "plcsafe_bridge") == "@ros2_lv/3/z/0/0/NN/%/%gp4_b2/plcsafe_bridge"
    assert len(rz.entity_gid(key)) == 16 and rz.entity_gid(key) != rz.entity_gid(key + "x")


def test_cdr_round_trip_and_malformed_cdr_is_a_typed_error():
    msg = ros_joint_state(1_700_000_000_000_000_001)
    cdr = rz.serialize(rz.JOINT_STATE, msg)
    assert cdr[:4] == b"\x00\x01\x00\x00"  # CDR little-endian encapsulation
    back = rz.deserialize(rz.JOINT_STATE, cdr)
    assert list(back.name) == ROS_NAMES + ["gripper_finger"] and back.header.stamp.nanosec == 1
    for bad in (b"", b"garbage!", cdr[:30], b"\x00\x01\x00\x00" + b"\xff" * 40):
        with pytest.raises(rz.RosWireError):
            rz.deserialize(rz.JOINT_STATE, bad)


def test_a_ros2_robot_in_the_cell_is_validated(tmp_path):
    path = tmp_path / "c.toml"
    write_ros2_cell("testbed", [ROBOT], path)
    text = path.read_text()
    for old, new, field in [
        ('topic = "/gp4_b2/joint_states"', 'topic = "gp4_b2/joint_states"', "robots[gp4-b2].ros2.topic"),
        ("domain_id = 0", "domain_id = 300", "robots[gp4-b2].ros2.domain_id"),
        ('source = "ros2"', 'source = "plcsafe"', "robots[gp4-b2].source"),
        ('topic = "/gp4_b2/joint_states"', 'topic = "/gp4_b2/joint_states"\njoint_names = { j1 = "no_such_joint" }', "robots[gp4-b2].ros2.joint_names.j1"),
    ]:
        bad = tmp_path / "bad.toml"
        bad.write_text(text.replace(old, new))
        with pytest.raises(ConfigError) as exc:
            load_cell(bad).robot_models  # noqa: B018
        assert exc.value.field == field and str(bad) in str(exc.value)
    with pytest.raises(ConfigError) as exc:
        BridgeConfig.from_cell(load_cell("testbed"), ROBOT)
    assert exc.value.field == "robots[gp4-b2].source"


# --------------------------------------------------------------------------- the core


def att(seq: int, stamp_ns: int, gid: bytes = b"G" * 16) -> bytes:
    return rz.Attachment(seq, stamp_ns, gid).encode()


def test_core_maps_names_and_order_and_drops_what_it_cannot_trust(cell):
    core = BridgeCore(BridgeConfig.from_cell(cell, ROBOT), cell.keys, cell.robot_models[ROBOT], trusted=TRUSTED)
    urdf = list(cell.robot_models[ROBOT].joint_names)
    t = 1_700_000_000_000_000_000
    # the ROS order shuffled: the bridge puts them in the URDF's order
    order = [3, 0, 5, 1, 4, 2]
    msg = ros_joint_state(t, names=[ROS_NAMES[i] for i in order], position=Q[order], velocity=0.1 * Q[order])
    out = core.on_ros_joints(rz.serialize(rz.JOINT_STATE, msg), att(0, t), t)
    (js,) = out.joints
    assert js.robot == ROBOT and js.names == urdf and js.stamp_ns == t
    np.testing.assert_array_equal(js.position, Q)
    np.testing.assert_allclose(js.velocity, 0.1 * Q)
    assert out.status and out.status[0].mode == "stopping"  # moving without a permit
    good = rz.serialize(rz.JOINT_STATE, ros_joint_state(t))
    cases = {
        "cdr": (b"\x00\x01\x00\x00" + b"\x07" * 12, att(1, t)),
        "attachment": (good, None),
        "missing_joint": (rz.serialize(rz.JOINT_STATE, ros_joint_state(t, names=ROS_NAMES[:5], position=Q[:5], extra=False)), att(2, t)),
        "not_finite": (rz.serialize(rz.JOINT_STATE, ros_joint_state(t, position=[np.nan, *Q[1:]])), att(3, t)),
    }
    for cause, (payload, attachment) in cases.items():
        assert not core.on_ros_joints(payload, attachment, t).joints, cause
        assert core.errors[cause] == 1, cause
    assert core.counters == {"received": 5, "published": 1}
    # seq 0 then 3 of the same writer, the ones between dropped above, then 9: 5 missed
    core.on_ros_joints(good, att(9, t + 1), t + 1)
    assert core.seq_gaps == 5


def test_core_finite_difference_when_the_driver_sends_no_velocities(cell):
    core = BridgeCore(BridgeConfig.from_cell(cell, ROBOT), cell.keys, trusted=TRUSTED)
    t = 1_700_000_000_000_000_000
    first = ros_joint_state(t, velocity=[], extra=False)
    first.velocity = np.array([], dtype=np.float64)
    assert not core.on_ros_joints(rz.serialize(rz.JOINT_STATE, first), att(0, t), t).joints
    assert core.errors == {"no_velocity_yet": 1}
    second = ros_joint_state(t + 25_000_000, position=Q + 0.01, extra=False)
    second.velocity = np.array([], dtype=np.float64)
    (js,) = core.on_ros_joints(rz.serialize(rz.JOINT_STATE, second), att(1, t), t).joints
    np.testing.assert_allclose(js.velocity, np.full(6, 0.4))


def permit(allowed: bool, t: int, robot: str = ROBOT, valid_s: float = 0.1, key: SigningKey = KEY, cell: str = "testbed") -> Permit:
    """A permit as the arbiter signs it (a new, larger seq each time)."""
    return sign_permit(key, cell, stamp_ns=t, seq=next(SEQ), robot=robot, allowed=allowed, reason="ok" if allowed else "intrusion",
                       valid_until_ns=t + int(valid_s * 1e9))


def test_core_permits_become_bools_and_stop_enable_calls(cell):
    core = BridgeCore(BridgeConfig.from_cell(cell, ROBOT), cell.keys, trusted=TRUSTED)
    t = 1_700_000_000_000_000_000
    out = core.on_permit(permit(False, t), t)  # every robot starts stopped: the first stop is called too
    assert [s.msg.data for s in out.ros] == [False, "intrusion"] and [c.kind for c in out.calls] == ["stop"]
    assert not core.on_service_reply(out.calls[0].call_id, rz.trigger_response(True, "stopped"), None, t)
    out = core.on_permit(permit(True, t + 1), t + 1)
    assert out.ros[0].msg.data is True and [(c.kind, c.service) for c in out.calls] == [("enable", "/gp4_b2/enable")]
    assert not core.on_permit(permit(True, t + 2), t + 2).calls  # no edge, no call
    # the permit runs out unrenewed: withdrawn on the ROS side, stop called
    out = core.on_tick(t + 200_000_000)
    assert out.ros[0].msg.data is False and "expired" in out.ros[1].msg.data and out.calls[0].kind == "stop"
    # ... and the stop service says no: a fault, reported in the robot's status
    out = core.on_service_reply(out.calls[0].call_id, rz.trigger_response(False, "controller busy"), None, t + 3)
    assert out.faults and out.status[-1].mode == "fault" and "controller busy" in core.stop_fault
    # the stop is tried again; once it succeeds the fault clears
    assert not core.on_tick(t + 4).calls
    (retry,) = core.on_tick(t + 3 + 1_000_000_000).calls
    assert retry.kind == "stop" and not core.on_tick(t + 3 + 1_000_000_001).calls  # one at a time
    # while the retry is out, the next deadline is its reply's timeout, not the retry time gone by (no busy loop)
    assert core.next_deadline_ns() > t + 3 + 1_000_000_001
    out = core.on_service_reply(retry.call_id, rz.trigger_response(True, ""), None, t + 3 + 1_000_000_002)
    assert core.stop_fault is None and out.status[-1].mode != "fault"
    # a permit for another robot on this robot's key withdraws it
    out = core.on_permit(permit(True, t + 4, robot="gp4-b1"), t + 4)
    assert out.ros[0].msg.data is False and core.errors["permit_other_robot"] == 1
    # an enable then a stop that never gets an answer: a fault once the timeout passes
    core.on_permit(permit(True, t + 5), t + 5)
    out = core.on_permit(permit(False, t + 6), t + 6)
    assert out.calls[0].kind == "stop"
    assert core.on_tick(t + 6 + 1_000_000_000).faults


def test_core_a_permit_the_verifier_refuses_never_becomes_true(cell):
    """The Bool has no signature: the bridge is where the arbiter's is checked. A forged,
    tampered, replayed, expired, other cell's or other robot's permit is a withdrawal."""
    core = BridgeCore(BridgeConfig.from_cell(cell, ROBOT), cell.keys, trusted=TRUSTED)
    t = 1_700_000_000_000_000_000
    good = permit(True, t)
    assert [s.msg.data for s in core.on_permit(good, t).ros] == [True, "ok"]
    stop = permit(False, t + 1)
    refused = {  # each made after the grant before it, so its seq is newer
        "unknown_key": lambda: permit(True, t + 2, key=SigningKey.generate()),  # forged: a key the bridge does not trust
        "not_a_permit": lambda: ArbiterState(stamp_ns=t, seq=0, robots=[ROBOT], states=["RUNNING"], causes=[""]),
        "bad_signature": lambda: stop.model_copy(update={"allowed": True, "valid_until_ns": t + 10**9, "seq": next(SEQ)}),  # a stop made a go
        "other_robot": lambda: permit(True, t + 3, robot="gp4-b1"),
        "expired": lambda: permit(True, t + 4, valid_s=-0.001),
    }
    for reason, make in refused.items():
        assert core.on_permit(permit(True, t + 5), t + 5).ros[0].msg.data is True  # granted before each
        out = core.on_permit(make(), t + 6)
        assert [s.msg.data for s in out.ros][0] is False and reason in out.ros[1].msg.data, reason
        assert core.errors[f"permit_{reason}"] == 1 and core.verifier.refused[reason] == 1, reason
    # a replay of a permit it accepted, and a genuine one of another cell
    core.on_permit(permit(True, t + 7), t + 7)
    assert core.on_permit(good, t + 8).ros[0].msg.data is False and core.verifier.refused["not_newer"] == 1
    assert core.on_permit(permit(True, t + 9, cell="another-cell"), t + 9).ros[0].msg.data is False
    assert core.on_bad_permit(t + 10).ros[0].msg.data is False and core.errors["permit_undecodable"] == 1
    assert core.on_permit(permit(True, t + 11), t + 11).ros[0].msg.data is True  # a genuine permit still works


def test_core_arbiter_state_and_incidents_as_diagnostics(cell):
    core = BridgeCore(BridgeConfig.from_cell(cell, ROBOT), cell.keys, trusted=TRUSTED)
    state = ArbiterState(stamp_ns=5, seq=0, robots=["gp4-b1", ROBOT], states=["RUNNING", "STOPPED"], causes=["", "intrusion"])
    (s,) = core.on_arbiter_state(state, 5).ros
    assert s.topic == "/gp4_b2/plcsafe/state" and s.msg.level == 2 and s.msg.message == "STOPPED"
    assert {kv.key: kv.value for kv in s.msg.values}["cause"] == "intrusion"
    inc = Incident(stamp_ns=6, seq=0, incident_id="x-1", robot=ROBOT, cause="intrusion", sensor=SENSOR, first_hit_capture_ns=1,
                   detection_ns=2, permit_withdrawn_ns=3, robot_stopped_ns=0, hit_points_world=np.zeros((2, 3), np.float32))
    (i,) = core.on_incident(inc, 6).ros
    assert i.topic == "/gp4_b2/plcsafe/incident" and {kv.key: kv.value for kv in i.msg.values}["hits"] == "2"
    assert not core.on_incident(inc.model_copy(update={"robot": "gp4-b1"}), 6)


# --------------------------------------------------------------------------- on the bus


@pytest.fixture
def bridge(router, cell):
    shutdown = Shutdown(install=False)
    result = {}
    thread = threading.Thread(target=lambda: result.setdefault("rc", run(BridgeService(cell, ROBOT, trusted=TRUSTED), router.client(), shutdown=shutdown)), daemon=True)
    thread.start()
    try:
        yield
    finally:
        shutdown.set()
        thread.join(timeout=5)
        assert not thread.is_alive() and result.get("rc") == 0


class RosClient:
    """What a ROS 2 driver on rmw_zenoh_cpp puts: its tokens, then samples on the exact key with
    the exact attachment, CDR payloads — written out here by hand, not through the bridge's code."""

    ZID = "5f1b2c3d4e5f60718293a4b5c6d7e8f9"

    def __init__(self, session):
        self.session = session
        self.key = ("0/gp4_b2/joint_states/sensor_msgs::msg::dds_::JointState_/"
                    "RIHS01_a13ee3a330e346c9d87b5aa18d24e11690752bd33a0350f11c5882bc9179260e")
        lv = f"@ros2_lv/0/{self.ZID}/0"
        self.tokens = [session.liveliness().declare_token(f"{lv}/0/NN/%/%gp4_b2/motoros2"),
                       session.liveliness().declare_token(f"{lv}/10/MP/%/%gp4_b2/motoros2/%gp4_b2%joint_states/"
                                                          f"sensor_msgs::msg::dds_::JointState_/{self.key.rsplit('/', 1)[1]}/::,10:,:,:,,")]
        self.pub = session.declare_publisher(self.key)
        self.gid = bytes.fromhex("00112233445566778899aabbccddeeff")
        self.seq = 0

    def put(self, payload: bytes) -> None:
        stamp = time.time_ns()
        attachment = self.seq.to_bytes(8, "little", signed=True) + stamp.to_bytes(8, "little", signed=True) + b"\x10" + self.gid
        self.pub.put(payload, attachment=attachment)
        self.seq += 1

    def put_joints(self, q=Q) -> None:
        self.put(rz.serialize(rz.JOINT_STATE, ros_joint_state(time.time_ns(), position=q)))


def test_a_ros_driver_drives_the_planner_through_the_bridge(router, cell, bridge):
    planner = CurtainPlanner.from_cell(cell, SENSOR)
    shutdown = Shutdown(install=False)
    thread = threading.Thread(target=lambda: run(PlannerService(cell, SENSOR, planner, NodeOptions(rate_hz=50)), router.client(), shutdown=shutdown), daemon=True)
    thread.start()
    curtains: list[SafetyCurtain] = []
    joints: list[JointState] = []
    try:
        with Bus(router.client(), cell.keys, "test", "ros") as bus:
            assert wait_for_liveliness(bus.session, BRIDGE_READY, 10.0)
            assert wait_for_liveliness(bus.session, cell.keys.alive("curtain_planner", SENSOR), 10.0)
            subs = [bus.session.declare_subscriber(cell.keys.curtain(SENSOR), lambda s: curtains.append(decode(s.payload.to_bytes()))),
                    bus.session.declare_subscriber(cell.keys.joints(ROBOT), lambda s: joints.append(decode(s.payload.to_bytes())))]
            b1 = bus.publisher(cell.keys.joints("gp4-b1"), {})
            ros = RosClient(bus.session)
            i_b2 = planner.robot_ids.index(ROBOT)

            def owned() -> bool:
                b1.put(JointState(stamp_ns=now_ns(), seq=0, robot="gp4-b1", names=list(cell.robot_models["gp4-b1"].joint_names), position=Q, velocity=np.zeros(6)))
                ros.put_joints()
                time.sleep(0.02)
                return any(not c.flagged_robots and np.any(c.owners == i_b2) for c in list(curtains))

            assert wait_until(owned, 15.0, 0.0)
            js = joints[-1]
            assert js.names == list(cell.robot_models[ROBOT].joint_names)
            np.testing.assert_array_equal(js.position, Q)

            # only malformed CDR from now on: counted, no joints published, the planner flags b2
            t_bad = now_ns()
            bad_from = len(curtains)

            def flagged() -> bool:
                b1.put(JointState(stamp_ns=now_ns(), seq=0, robot="gp4-b1", names=list(cell.robot_models["gp4-b1"].joint_names), position=Q, velocity=np.zeros(6)))
                ros.put(b"\x00\x01\x00\x00" + b"\xff" * 64)
                time.sleep(0.02)
                return any(c.flagged_robots == [ROBOT] for c in curtains[bad_from:])

            assert wait_until(flagged, 10.0, 0.0)
            assert all(j.stamp_ns < t_bad for j in joints)
            # the bridge survived: good joints clear the flag again
            again = len(curtains)
            assert wait_until(lambda: owned() and any(not c.flagged_robots for c in curtains[again:]), 10.0, 0.0)
            for s in subs:
                s.undeclare()
    finally:
        shutdown.set()
        thread.join(timeout=5)


def test_the_bridge_outputs_decode_with_rosbags_and_follow_the_key_layout(router, cell, bridge):
    got: dict[str, list] = {}

    def collect(sample):
        got.setdefault(str(sample.key_expr), []).append((sample.payload.to_bytes(), sample.attachment.to_bytes()))

    with Bus(router.client(), cell.keys, "test", "arbiter") as bus:
        assert wait_for_liveliness(bus.session, BRIDGE_READY, 10.0)
        sub = bus.session.declare_subscriber("0/gp4_b2/plcsafe/**", collect)
        tokens = [str(r.ok.key_expr) for r in bus.session.liveliness().get("@ros2_lv/0/**", timeout=2.0) if r.ok is not None]
        node = [t for t in tokens if "/NN/" in t]
        assert len(node) == 1 and node[0].endswith("/NN/%/%gp4_b2/plcsafe_bridge")
        kinds = sorted(t.split("/")[5] for t in tokens)
        assert kinds == ["MP"] * 4 + ["MS", "NN"] + ["SC"] * 2
        assert any(t.endswith("/%gp4_b2%joint_states/sensor_msgs::msg::dds_::JointState_/" + rz.type_hash(rz.JOINT_STATE) + "/::,10:,:,:,,") for t in tokens)

        t = now_ns()
        bus.put(cell.keys.permit(ROBOT), permit(True, t, valid_s=5.0), {})
        bus.put(cell.keys.arbiter_state, ArbiterState(stamp_ns=t, seq=0, robots=[ROBOT], states=["RUNNING"], causes=[""]), {})
        bool_key = "0/gp4_b2/plcsafe/permit/std_msgs::msg::dds_::Bool_/" + rz.type_hash(rz.BOOL)
        reason_key = "0/gp4_b2/plcsafe/permit_reason/std_msgs::msg::dds_::String_/" + rz.type_hash(rz.STRING)
        state_key = "0/gp4_b2/plcsafe/state/diagnostic_msgs::msg::dds_::DiagnosticStatus_/" + rz.type_hash(rz.DIAGNOSTIC_STATUS)
        assert wait_until(lambda: bool_key in got and reason_key in got and state_key in got, 5.0)
        payload, attachment = got[bool_key][-1]
        assert rz.deserialize(rz.BOOL, payload).data is True
        a = rz.Attachment.decode(attachment)
        assert abs(a.source_timestamp_ns - t) < 5e9
        mp = next(k for k in tokens if "%permit/" in k)
        assert a.gid == rz.entity_gid(mp)
        assert rz.deserialize(rz.STRING, got[reason_key][-1][0]).data == "ok"
        assert rz.deserialize(rz.DIAGNOSTIC_STATUS, got[state_key][-1][0]).message == "RUNNING"
        # a permit signed by a key the bridge does not trust, and one naming its key but not signed by it: false
        n = len(got[bool_key])
        bus.put(cell.keys.permit(ROBOT), permit(True, now_ns(), valid_s=5.0, key=SigningKey.generate()), {})
        bus.put(cell.keys.permit(ROBOT), Permit(stamp_ns=now_ns(), seq=next(SEQ), robot=ROBOT, allowed=True, reason="ok",
                                                valid_until_ns=now_ns() + 5 * 10**9, key_id=KEY.key_id, signature=bytes(64)), {})
        assert wait_until(lambda: len(got[bool_key]) >= n + 2, 5.0)
        assert [rz.deserialize(rz.BOOL, p).data for p, _ in got[bool_key][n:]] == [False, False]
        assert "refused" in rz.deserialize(rz.STRING, got[reason_key][-1][0]).data
        sub.undeclare()


def test_the_stop_path_calls_trigger_services_and_a_failed_stop_is_a_fault(router, cell, bridge):
    calls: list[tuple[str, bytes, bytes]] = []
    answer = {"stop": True}
    statuses: list[RobotStatus] = []

    def serve(name):
        def on_query(query):
            calls.append((name, query.payload.to_bytes(), query.attachment.to_bytes()))
            reply(query, rz.trigger_response(answer.get(name, True), f"{name} done"))
        return on_query

    with Bus(router.client(), cell.keys, "test", "arbiter") as bus:
        qs = [bus.session.declare_queryable(rz.topic_key(0, f"/gp4_b2/{n}", rz.TRIGGER), serve(n), complete=True) for n in ("stop", "enable")]  # as rmw_zenoh declares a service
        bus.session.declare_subscriber(cell.keys.status(ROBOT), lambda s: statuses.append(decode(s.payload.to_bytes())))
        assert wait_for_liveliness(bus.session, BRIDGE_READY, 10.0)
        t = now_ns()
        bus.put(cell.keys.permit(ROBOT), permit(False, t), {})
        assert wait_until(lambda: [c[0] for c in calls] == ["stop"], 5.0)
        name, payload, attachment = calls[0]
        assert payload == b"\x00\x01\x00\x00\x00"  # an empty request: one uint8 member
        assert rz.Attachment.decode(attachment).sequence_number == 0
        bus.put(cell.keys.permit(ROBOT), permit(True, now_ns(), valid_s=5.0), {})
        assert wait_until(lambda: [c[0] for c in calls] == ["stop", "enable"], 5.0)
        answer["stop"] = False  # the controller refuses the next stop
        bus.put(cell.keys.permit(ROBOT), permit(False, now_ns()), {})
        assert wait_until(lambda: any(s.mode == "fault" for s in statuses), 5.0)
        for q in qs:
            q.undeclare()
        # no service at all: the next stop fails too (no reply), the fault stays
        bus.put(cell.keys.permit(ROBOT), permit(True, now_ns(), valid_s=5.0), {})
        bus.put(cell.keys.permit(ROBOT), permit(False, now_ns()), {})
        n = len(statuses)
        assert wait_until(lambda: any(s.mode == "fault" for s in statuses[n:]), 5.0)


# --------------------------------------------------------------------------- access control


def test_the_access_control_lets_only_the_robots_bridge_speak_for_it_on_the_ros_side(tmp_path, cell):
    """A TLS router with the cell's access control: gp4-b2's bridge may put its ROS topics,
    declare its node's tokens and call its services; an operator may do none of it, and the
    bridge nothing for another robot's namespace."""
    from common.bus import free_loopback_port, loopback, zenoh_config
    from deploy.certs import Pki

    pki = Pki(tmp_path / "pki")
    pki.init(str(cell.path))
    pki.issue("router", "main", hosts=["127.0.0.1"])
    for role, name in (("bridge", ROBOT), ("operator", "alice"), ("observer", "viewer"), ("sim", "main")):
        pki.issue(role, name)
    port = free_loopback_port()
    mine = "0/gp4_b2/plcsafe/permit/std_msgs::msg::dds_::Bool_/" + rz.type_hash(rz.BOOL)
    other = "0/gp4_a1/plcsafe/permit/std_msgs::msg::dds_::Bool_/" + rz.type_hash(rz.BOOL)
    node_token = rz.liveliness_key(0, "abc", 0, 0, "NN", "/gp4_b2", rz.BRIDGE_NODE)
    open_as = lambda cn: zenoh.open(zenoh_config(loopback(port, tls_dir=str(pki.identity_dir(cn)))))
    # the robot's service is the simulator's (it plays the ROS driver, as in the demo)
    with zenoh.open(zenoh_config(loopback(port, mode="router", tls_dir=str(pki.identity_dir("router.main"))))):
        with open_as("observer.viewer") as obs, open_as(f"bridge.{ROBOT}") as br, open_as("operator.alice") as op, open_as("sim.main") as robot:
            got: list[tuple[str, bytes]] = []
            tokens: list[str] = []
            obs.declare_subscriber("0/**", lambda s: got.append((str(s.key_expr), s.payload.to_bytes())))
            obs.liveliness().declare_subscriber("@ros2_lv/**", lambda s: tokens.append(str(s.key_expr)))
            queries: list[str] = []
            robot.declare_queryable(rz.topic_key(0, "/gp4_b2/stop", rz.TRIGGER), lambda q: (queries.append(str(q.selector)), q.reply(q.key_expr, rz.trigger_response(True, ""))), complete=True)
            time.sleep(0.3)  # no readiness signal for a declaration reaching the router
            op.put(mine, b"operator")
            op.liveliness().declare_token(node_token.replace("/abc/", "/op/"))
            list(op.get(rz.topic_key(0, "/gp4_b2/stop", rz.TRIGGER), timeout=1.0))
            br.put(other, b"not its robot")
            br.put(mine, b"bridge")
            br.liveliness().declare_token(node_token)
            replies = [r for r in br.get(rz.topic_key(0, "/gp4_b2/stop", rz.TRIGGER), payload=rz.trigger_request(), timeout=2.0) if r.ok is not None]
            assert wait_until(lambda: (mine, b"bridge") in got and node_token in tokens, 5.0), (got, tokens)
            time.sleep(0.3)  # what the operator sent had longer than the bridge's to arrive
            assert got == [(mine, b"bridge")] and set(tokens) == {node_token}, (got, tokens)
            assert len(replies) == 1 and len(queries) == 1


# --------------------------------------------------------------------------- the simulator's ROS robot


def test_the_simulators_ros_robot_moves_only_on_the_bridges_permit_and_stops_on_its_service(router, cell, bridge):
    """testbed_sim plays gp4-b2 the rmw_zenoh way: its joints reach plcsafe only through the
    bridge, it moves only on the bridge's permit Bool, and the stop service holds it."""
    from common.messages import encode
    from services.testbed_sim.node import SimOptions, SimService
    from services.testbed_sim.scenario import parse_scenario

    scenario = parse_scenario({"seed": 1, "duration_s": 30.0, "actors": []})
    shutdown = Shutdown(install=False)
    sim = threading.Thread(target=lambda: run(SimService(cell, scenario, SimOptions(), trusted=TRUSTED), router.client(), shutdown=shutdown), daemon=True)
    joints: list[JointState] = []
    ros_keys: list[str] = []
    try:
        with Bus(router.client(), cell.keys, "test", "arbiter") as bus:
            bus.session.declare_subscriber(cell.keys.joints(ROBOT), lambda s: joints.append(decode(s.payload.to_bytes())))
            bus.session.declare_subscriber("0/gp4_b2/joint_states/**", lambda s: ros_keys.append(str(s.key_expr)))
            assert wait_for_liveliness(bus.session, BRIDGE_READY, 10.0)
            sim.start()
            assert wait_for_liveliness(bus.session, "@ros2_lv/0/*/0/*/SS/%/%gp4_b2/testbed_sim_controller/**", 20.0)
            assert wait_until(lambda: len(joints) >= 5, 10.0)
            assert set(ros_keys) == {rz.topic_key(0, "/gp4_b2/joint_states", rz.JOINT_STATE)}
            assert all((j.position == joints[0].position).all() for j in joints)  # no permit yet: at rest
            pub = bus.session.declare_publisher(cell.keys.permit(ROBOT))
            moved = lambda: len(joints) > 2 and not (joints[-1].position == joints[-2].position).all()

            def grant() -> bool:
                t = now_ns()
                pub.put(encode(permit(True, t)))
                time.sleep(0.02)
                return moved()

            assert wait_until(grant, 10.0, 0.0)  # the bridge's Bool moves it (and its enable call)
            pub.put(encode(permit(False, now_ns())))  # withdrawn: Bool false and a stop call
            t_stop = now_ns()
            assert wait_until(lambda: joints[-1].stamp_ns > t_stop and not moved(), 5.0)  # at rest again
            # permits again, but the controller was stopped through its service: it waits for an
            # enable, which the bridge sends on the withdrawn -> granted edge
            assert wait_until(grant, 10.0, 0.0)
            assert any(j.stamp_ns > t_stop for j in joints)
    finally:
        shutdown.set()
        sim.join(timeout=10)
