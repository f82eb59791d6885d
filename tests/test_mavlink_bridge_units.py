"""The MAVLink bridge's pure parts, without processes: setpoint semantics and frames, the safe message,
framing and signing, the static safe set, the fence comparison and the written service config."""

from __future__ import annotations

import math
import tomllib

import numpy as np
import pytest

from rta_mavlink import fence_download, geometry
from rta_mavlink import setpoints as S
from rta_mavlink.mavlink_io import LinkError, Signer, frame, mavlink, payload_of, read_key

VEL = 0b110111000111
ACC = 0b110000111111
POS = 0b110111111000


def local(frame_=1, mask=VEL, x=0.0, y=0.0, z=0.0, vx=0.0, vy=0.0, vz=0.0, ax=0.0, ay=0.0, az=0.0):
    return mavlink.MAVLink_set_position_target_local_ned_message(7, 1, 1, frame_, mask, x, y, z, vx, vy, vz,
                                                                 ax, ay, az, 0.25, 0.0)


def test_kinds_from_the_type_mask():
    assert S.kind_of(VEL) == S.VELOCITY and S.kind_of(ACC) == S.ACCELERATION and S.kind_of(POS) == S.POSITION
    for mask, reason in ((VEL | 32, "partial_mask"), (VEL | 512, "force"), (0b110000000000, "mixed_mask"),
                         (0b110111111111, "mixed_mask")):
        with pytest.raises(S.SetpointRefused) as e:
            S.kind_of(mask)
        assert e.value.reason == reason


def test_heading_frame_rotates_by_yaw_and_back():
    yaw = math.radians(90.0)  # facing east: forward is east
    sp = S.parse(local(8, vx=2.0, vy=1.0), np.zeros(3), yaw, None)
    np.testing.assert_allclose(sp.vector, [-1.0, 2.0, 0.0], atol=1e-12)  # right of east is south
    out = S.safe_message(sp, S.VELOCITY, np.array([0.0, 1.0, 0.5]))  # 1 m/s east, 0.5 down, in NED
    assert out.coordinate_frame == 8 and out.type_mask == VEL and out.yaw == 0.25 and out.time_boot_ms == 7
    np.testing.assert_allclose([out.vx, out.vy, out.vz], [1.0, 0.0, 0.5], atol=1e-12)  # forward again


def test_offset_frames_are_relative_to_the_vehicle():
    p = np.array([10.0, -5.0, -3.0])
    sp = S.parse(local(7, POS, x=1.0, y=2.0, z=-1.0), p, 0.0, None)
    np.testing.assert_allclose(sp.vector, [11.0, -3.0, -4.0])
    sp = S.parse(local(9, POS, x=1.0), p, math.pi, None)  # body offset, facing south
    np.testing.assert_allclose(sp.vector, [9.0, -5.0, -3.0], atol=1e-12)
    with pytest.raises(S.SetpointRefused) as e:
        S.parse(local(8, vx=1.0), p, None, None)  # heading frame without a yaw
    assert e.value.reason == "no_attitude"


@pytest.mark.parametrize("field, value, reason", [("vx", float("nan"), "nonfinite"), ("yaw_rate", float("inf"), "nonfinite"),
                                                   ("x", float("nan"), "nonfinite"), ("vx", 51.0, "out_of_range")])
def test_refused_fields(field, value, reason):
    msg = local(vx=1.0)
    setattr(msg, field, value)
    with pytest.raises(S.SetpointRefused) as e:
        S.parse(msg, np.zeros(3), 0.0, None)
    assert e.value.reason == reason


@pytest.mark.parametrize("frame_", [0, 2, 3, 4, 5, 6, 10, 11, 20, 21])
def test_wrong_local_frames_refused(frame_):
    with pytest.raises(S.SetpointRefused) as e:
        S.parse(local(frame_, vx=1.0), np.zeros(3), 0.0, None)
    assert e.value.reason == "wrong_frame"


def test_global_position_through_home():
    home = S.Home(47.0, 8.0, 500.0, (1.0, 2.0, 0.5))
    lat = 47.0 + math.degrees(100.0 / S.EARTH_RADIUS)
    msg = mavlink.MAVLink_set_position_target_global_int_message(0, 1, 1, 6, POS, int(round(lat * 1e7)), int(8.0 * 1e7),
                                                                 10.0, 0, 0, 0, 0, 0, 0, 0, 0)
    sp = S.parse(msg, np.zeros(3), 0.0, home)
    np.testing.assert_allclose(sp.vector, [101.0, 2.0, -9.5], atol=0.02)  # 10 m above home
    msg.coordinate_frame = 5  # AMSL: 10 m AMSL is 490 m below home
    np.testing.assert_allclose(S.parse(msg, np.zeros(3), 0.0, home).vector[2], 490.5, atol=1e-9)
    with pytest.raises(S.SetpointRefused) as e:
        S.parse(msg, np.zeros(3), 0.0, None)
    assert e.value.reason == "no_home"
    msg.coordinate_frame = 11  # terrain
    with pytest.raises(S.SetpointRefused) as e:
        S.parse(msg, np.zeros(3), 0.0, home)
    assert e.value.reason == "wrong_frame"


def test_a_replaced_position_setpoint_becomes_velocity_keeping_yaw_bits():
    sp = S.parse(local(1, POS, x=5.0), np.zeros(3), 0.0, None)
    out = S.safe_message(sp, S.VELOCITY, np.array([1.0, 0.0, 0.0]))
    assert S.kind_of(out.type_mask) == S.VELOCITY and out.type_mask & (S.YAW_IGNORE | S.YAW_RATE_IGNORE) == POS & 0xC00
    assert (out.vx, out.x) == (1.0, 5.0)


def test_hold_is_zero_velocity_local_ned():
    h = S.hold_message(3, 1)
    assert (h.coordinate_frame, S.kind_of(h.type_mask), h.vx, h.vy, h.vz, h.yaw_rate) == (1, S.VELOCITY, 0, 0, 0, 0)
    assert (h.target_system, h.target_component) == (3, 1)


def test_frame_keeps_the_header_and_signs():
    msg = mavlink.MAVLink_command_long_message(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)
    packer = mavlink.MAVLink(None, srcSystem=42, srcComponent=7)
    packer.seq = 200
    original = msg.pack(packer)
    again = frame(type(msg).id, 200, 42, 7, payload_of(original), type(msg).crc_extra)
    assert again == original  # unsigned: byte for byte what pymavlink packs
    key = bytes(range(32))
    signed = frame(type(msg).id, 200, 42, 7, payload_of(original), type(msg).crc_extra, Signer(key))
    rx = mavlink.MAVLink(None)
    rx.signing.secret_key = key
    m = rx.decode(bytearray(signed))
    assert m.get_signed() and (m.get_seq(), m.get_srcSystem(), m.get_srcComponent()) == (200, 42, 7)
    other = mavlink.MAVLink(None)
    other.signing.secret_key = bytes(32)
    with pytest.raises(mavlink.MAVError):
        other.decode(bytearray(signed))  # another key
    with pytest.raises(mavlink.MAVError):
        rx.decode(bytearray(original))  # unsigned, where signing is required


def test_key_files(tmp_path):
    (tmp_path / "hex").write_text("ab" * 32 + "\n")
    (tmp_path / "raw").write_bytes(bytes(range(32)))
    (tmp_path / "short").write_text("abcd")
    assert read_key(str(tmp_path / "hex")) == b"\xab" * 32
    assert read_key(str(tmp_path / "raw")) == bytes(range(32))
    for name in ("short", "missing"):
        with pytest.raises(LinkError) as e:
            read_key(str(tmp_path / name), "--offboard-key")
        assert "--offboard-key" in str(e.value)


def test_static_safe_set_for_paths():
    check = geometry.path_checker({"fence_box": [-10, 10, -10, 10], "alt_min": 1.0, "alt_max": 20.0,
                                   "keep_outs": [[5.0, 0.0, 2.0]], "margin": 0.5})
    p0 = np.array([0.0, 0.0, -5.0])
    assert check(p0, np.array([0.0, 8.0, -5.0])) is None
    assert "keep-out" in check(p0, np.array([8.0, 0.0, -5.0]))  # the target is clear, the path is not
    assert "fence" in check(p0, np.array([9.8, 8.0, -5.0]))  # within the margin of the fence
    assert "floor" in check(p0, np.array([0.0, 1.0, -1.2]))
    poly = geometry.path_checker({"fence_polygon": [[0, 0], [10, 0], [10, 10], [0, 10]]})
    assert poly(np.array([1.0, 1.0, -2.0]), np.array([9.0, 9.0, -2.0])) is None
    assert "fence" in poly(np.array([1.0, 1.0, -2.0]), np.array([11.0, 5.0, -2.0]))


def test_fence_comparison_and_written_config():
    a = {"fence_polygon": [[0.0, 0.0], [10.0, 0.0], [10.0, 10.0]], "keep_outs": [[5.0, 5.0, 1.0]], "k_v": 2.0}
    assert fence_download.fence_mismatch(a, {**a, "k_v": 3.0}) is None  # only the fence is compared
    assert fence_download.fence_mismatch(a, {**a, "keep_outs": [[5.0, 5.2, 1.0]]}).startswith("keep_outs")
    assert fence_download.fence_mismatch(a, {"fence_polygon": a["fence_polygon"]}).startswith("keep_outs")
    text = fence_download.service_config_text({**a, "n_vehicles": 3, "margin": 0.5}, header="from a test")
    data = tomllib.loads(text)
    assert data["scenario"]["name"] == "multirotor" and data["scenario"]["options"]["keep_outs"] == a["keep_outs"]
    with pytest.raises(ValueError):
        fence_download.toml_value(float("nan"))
