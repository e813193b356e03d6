"""ROS 2 bags (spa.io.ros2) and Motive CSV takes (spa.io.motive): written and read back, units, the
bench map's checks, and Motive files as Motive writes them."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

from models.series import Series
from spa import io as logs
from spa.io import motive, ros2

ROOT = Path(__file__).resolve().parents[3]
EXAMPLE_MAP = ROOT / "docs" / "examples" / "bench-map.toml"
STORE = get_typestore(Stores.ROS2_HUMBLE)
T = STORE.types


def stamp(ns: int):
    sec, nsec = divmod(ns, 1_000_000_000)
    return T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec), frame_id="x")


def write_bag(path: Path, messages: dict[str, tuple[str, list[tuple[int, object]]]]) -> Path:
    """A bag of ``topic -> (msgtype, [(receive_ns, message)])`` (a topic with no messages stays empty)."""
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        for topic, (msgtype, items) in messages.items():
            connection = writer.add_connection(topic, msgtype, typestore=STORE)
            for receive_ns, message in items:
                writer.write(connection, receive_ns, STORE.serialize_cdr(message, msgtype))
    return path


def test_a_native_log_through_a_bag_comes_back_bit_for_bit(run_log, tmp_path):
    log = logs.read_log(run_log)
    written = ros2.write_bag(tmp_path / "bag", log)
    assert "/mocap/marker/pose" in written.topics and not written.notes
    got = ros2.read_bag(tmp_path / "bag", ros2.BenchMap.load(EXAMPLE_MAP), 101325.0)
    assert sorted(got.channels) == sorted(t for t in log.channels if t.startswith(("/bench", "/imu", "/camera")))
    for topic, series in got.channels.items():
        native = log.channels[topic]
        assert np.array_equal(series.sample_time_s, native.sample_time_s), topic
        assert np.array_equal(series.arrival_time_s, native.arrival_time_s), topic
        assert sorted(series.fields) == sorted(native.fields), topic
        for name, values in native.fields.items():
            assert np.array_equal(series.fields[name], values, equal_nan=True), (topic, name)


def test_gauge_kpa_pressures_one_imu_topic_and_a_header_less_valve_command(tmp_path):
    """Chambers in one Float64MultiArray [kPa gauge] with the atmosphere from the parameters, one Imu topic
    with all parts, a camera in mm: converted to SI and absolute; a header-less message's time is its receive time."""
    imu_type, array = T["sensor_msgs/msg/Imu"], T["std_msgs/msg/Float64MultiArray"]
    layout = T["std_msgs/msg/MultiArrayLayout"](dim=[], data_offset=0)
    v3, quat = T["geometry_msgs/msg/Vector3"], T["geometry_msgs/msg/Quaternion"]
    no_part = np.array([-1.0] + [0.0] * 8)
    imu = [(10_000_000 * k + 3_000_000, imu_type(
        header=stamp(10_000_000 * k), orientation=quat(x=0.0, y=0.0, z=0.6, w=0.8), orientation_covariance=np.zeros(9),
        angular_velocity=v3(x=0.1 * k, y=0.0, z=0.0), angular_velocity_covariance=no_part if k == 2 else np.zeros(9),
        linear_acceleration=v3(x=0.0, y=0.0, z=9.8), linear_acceleration_covariance=np.zeros(9))) for k in range(4)]
    pressures = [(1_000_000 * k + 500_000, array(layout=layout, data=np.array([100.0, 50.0 + k, 0.0])))
                 for k in range(40)]
    pose = T["geometry_msgs/msg/PoseStamped"](header=stamp(5_000_000), pose=T["geometry_msgs/msg/Pose"](
        position=T["geometry_msgs/msg/Point"](x=1.0, y=-2.0, z=160.0), orientation=quat(x=0.0, y=0.0, z=0.0, w=1.0)))
    bag = write_bag(tmp_path / "bag", {"/p": ("std_msgs/msg/Float64MultiArray", pressures),
                                       "/imu/data": ("sensor_msgs/msg/Imu", imu),
                                       "/mocap": ("geometry_msgs/msg/PoseStamped", [(6_000_000, pose)])})
    bench_map = ros2.BenchMap.from_dict({
        "pressure": {"chambers": {"topic": "/p", "field": "data[0:3]"}, "units": "kPa", "reference": "gauge"},
        "imu": {"orientation": {"topic": "/imu/data", "field": "orientation"},
                "angular_velocity": {"topic": "/imu/data", "field": "angular_velocity"}},
        "camera": {"position": {"topic": "/mocap", "field": "pose.position"}, "units": "mm"}})
    got = ros2.read_bag(bag, bench_map, 100_000.0)
    assert any("atmosphere_pa = 100000 Pa" in note for note in got.notes)
    p = got.channels["/bench/pressure"]
    assert np.allclose(p.fields["chamber_pa"][3], [200_000.0, 153_000.0, 100_000.0], rtol=0, atol=1e-9)
    assert np.all(np.isnan(p.fields["supply_pa"]))
    assert np.allclose(p.sample_time_s, p.arrival_time_s) and p.sample_time_s[1] == pytest.approx(1.5e-3)
    gyro = got.channels["/imu/gyro"]  # message 2 marks its rate as missing (covariance[0] = -1)
    assert np.allclose(gyro.fields["angular_velocity_rad_s.x"], [0.0, 0.1, 0.3])
    assert np.allclose(gyro.sample_time_s, [0.0, 0.01, 0.03]) and np.allclose(gyro.arrival_time_s, [0.003, 0.013,
                                                                                                     0.033])
    assert len(got.channels["/imu/orientation"]) == 4
    cam = got.channels["/camera/marker"]
    assert cam.vector("position_m")[0] == pytest.approx([1e-3, -2e-3, 0.16])
    assert cam.sample_time_s[0] == 0.005 and cam.arrival_time_s[0] == 0.006


def test_psi_and_bar_are_the_units_they_say():
    assert ros2.PRESSURE_UNITS_PA["psi"] == pytest.approx(6894.757293168, rel=1e-12)
    assert ros2.PRESSURE_UNITS_PA["bar"] == 1e5


@pytest.mark.parametrize(("table", "message"), [
    ({}, "needs a [pressure] table"),
    ({"pressure": {"chambers": [{"topic": "/a", "field": "x"}] * 2}}, "one source of 3 numbers or a list of 3"),
    ({"pressure": {"chambers": {"topic": "/a", "field": "x"}, "units": "mbar"}}, "units must be one of"),
    ({"pressure": {"chambers": {"topic": "/a", "field": "x"}, "reference": "relative"}}, "absolute or gauge"),
    ({"pressure": {"chambers": {"topic": "/a", "field": "x"}, "chamber": 1}}, "unknown key 'chamber'"),
    ({"pressure": {"chambers": {"topic": "/a", "field": "data[0"}}}, "not a dotted path"),
    ({"pressure": {"chambers": {"topic": "/a"}}}, "must be { topic"),
    ({"pressure": {"chambers": {"topic": "/a", "field": "x"}}, "imus": {}}, "unknown table [imus]"),
    ({"pressure": {"chambers": {"topic": "/a", "field": "x"}, "supply_pa": -1}}, "positive number of Pa"),
    ({"pressure": {"chambers": {"topic": "/a", "field": "x"}}, "camera": {"units": "cm"}}, "[camera] units"),
])
def test_a_map_that_does_not_fit_is_one_line_naming_the_key(table, message):
    with pytest.raises(logs.LogError, match=None) as caught:
        ros2.BenchMap.from_dict(table, "map.toml")
    assert message in str(caught.value) and str(caught.value).startswith("map.toml: ")


# --- Motive ------------------------------------------------------------------------------------------

# The opening of a take as Motive 2.x writes it (CRLF, two rigid bodies, a marker of one, quality
# statistics, a dropped frame of RB1 as empty cells), in millimetres.
MOTIVE_TAKE = (
    "Format Version,1.23,Take Name,Take 2024-03-01 10.15.22 AM,Take Notes,,Capture Frame Rate,120.000000,"
    "Export Frame Rate,120.000000,Capture Start Time,2024-03-01 10.15.22.517 AM,Capture Start Frame,0,"
    "Total Frames in Take,4,Total Exported Frames,4,Rotation Type,Quaternion,Length Units,Millimeters,"
    "Coordinate Space,Global\r\n"
    "\r\n"
    ",Type,Rigid Body,Rigid Body,Rigid Body,Rigid Body,Rigid Body,Rigid Body,Rigid Body,Rigid Body,"
    "Rigid Body Marker,Rigid Body Marker,Rigid Body Marker,Rigid Body Marker,Rigid Body,Rigid Body,Rigid Body\r\n"
    ",Name,Tip,Tip,Tip,Tip,Tip,Tip,Tip,Tip,Tip:Marker1,Tip:Marker1,Tip:Marker1,Tip:Marker1,Base,Base,Base\r\n"
    ",ID,1,1,1,1,1,1,1,1,1,1,1,1,2,2,2\r\n"
    ",,Rotation,Rotation,Rotation,Rotation,Position,Position,Position,Mean Marker Error,Position,Position,"
    "Position,Marker Quality,Position,Position,Position\r\n"
    "Frame,Time (Seconds),X,Y,Z,W,X,Y,Z,,X,Y,Z,,X,Y,Z\r\n"
    "0,0.000000,0.01,0.02,0.03,0.99,1.5,-2.25,160.125,0.05,1.4,-2.2,160.1,1,0,0,0\r\n"
    "1,0.008333,,,,,,,,,,,,,0,0,0\r\n"
    "2,0.016667,0.01,0.02,0.03,0.99,1.75,-2.5,160.25,0.05,1.6,-2.4,160.2,1,0,0,0\r\n"
    "3,0.025000,0.01,0.02,0.03,0.99,2.0,-2.75,160.5,0.05,1.9,-2.7,160.4,1,0,0,0\r\n"
)


def test_a_take_as_motive_writes_it_gives_the_rigid_body_in_metres(tmp_path):
    path = tmp_path / "take.csv"
    path.write_bytes(MOTIVE_TAKE.encode())
    take = motive.read_motive(path, "Tip", time_offset_s=10.0)
    assert (take.frames, take.dropped) == (4, 1)
    assert take.info["Export Frame Rate"] == "120.000000" and take.info["Length Units"] == "Millimeters"
    assert np.allclose(take.series.sample_time_s, [10.0, 10.016667, 10.025], rtol=0, atol=1e-12)
    assert np.array_equal(take.series.arrival_time_s, take.series.sample_time_s)
    assert np.allclose(take.series.vector("position_m"), [[1.5e-3, -2.25e-3, 0.160125], [1.75e-3, -2.5e-3, 0.16025],
                                                          [2e-3, -2.75e-3, 0.1605]], rtol=0, atol=1e-15)
    assert np.allclose(motive.read_motive(path, "Base").series.vector("position_m"), 0.0)


@pytest.mark.parametrize(("edit", "message"), [
    (lambda t: t.replace("Millimeters", "Inches"), "Length Units 'Inches' is not one of"),
    (lambda t: t.replace(",Length Units,Millimeters", ""), "names no Length Units"),
    (lambda t: t.replace("Coordinate Space,Global", "Coordinate Space,Local"), "needs Global coordinates"),
    (lambda t: t.replace("Format Version", "Version"), "not a Motive CSV export"),
    (lambda t: t.replace("Frame,Time (Seconds)", "Frame,Time"), "no 'Frame, Time (Seconds)"),
    (lambda t: t.replace("160.25", "abc"), "is not numbers"),
])
def test_a_take_that_does_not_fit_is_one_line(tmp_path, edit, message):
    path = tmp_path / "take.csv"
    path.write_text(edit(MOTIVE_TAKE), newline="")
    with pytest.raises(logs.LogError) as caught:
        motive.read_motive(path, "Tip")
    assert message in str(caught.value) and "\n" not in str(caught.value)


def test_a_missing_rigid_body_names_the_ones_there(tmp_path):
    path = tmp_path / "take.csv"
    path.write_text(MOTIVE_TAKE, newline="")
    with pytest.raises(logs.LogError, match=r"no rigid body 'Marker' .* \(rigid bodies: Base, Tip\)"):
        motive.read_motive(path, "Marker")


@pytest.mark.parametrize("units", ["Meters", "Millimeters"])
def test_the_camera_through_a_take_comes_back(run_log, tmp_path, units):
    camera = logs.read_log(run_log).channels["/camera/marker"]
    p = camera.vector("position_m")
    p[3] = np.nan  # a dropped frame
    dropped = logs.read_log(run_log).channels["/camera/marker"]
    dropped.fields["position_m.x"] = p[:, 0]
    (tmp_path / "take.csv").write_text(motive.motive_text(dropped, "marker", units), newline="")
    take = motive.read_motive(tmp_path / "take.csv", "marker")
    keep = np.ones(len(camera), bool)
    keep[3] = False
    assert take.dropped == 1 and take.frames == len(camera)
    assert np.array_equal(take.series.sample_time_s, camera.sample_time_s[keep])
    back, sent = take.series.vector("position_m"), camera.vector("position_m")[keep]
    if units == "Meters":
        assert np.array_equal(back, sent)
    else:
        assert np.allclose(back, sent, rtol=1e-15, atol=0)


def test_a_log_with_an_empty_channel_round_trips_through_a_bag(run_log, tmp_path):
    """The export declares the empty channel's topic (as a recorder declares a topic that never published);
    the import reads it back as an empty channel with a warning instead of refusing the bag. Empty chambers
    stay an error: they are the rows of /bench/pressure."""
    log = logs.read_log(run_log)
    camera = log.channels["/camera/marker"]
    log.channels["/camera/marker"] = Series(camera.sample_time_s[:0], camera.arrival_time_s[:0],
                                            {k: v[:0] for k, v in camera.fields.items()})
    ros2.write_bag(tmp_path / "bag", log)
    got = ros2.read_bag(tmp_path / "bag", ros2.BenchMap.load(EXAMPLE_MAP), 101325.0)
    assert len(got.channels["/camera/marker"]) == 0
    assert sorted(got.channels["/camera/marker"].fields) == sorted(camera.fields)
    assert got.notes == ["topic /mocap/marker/pose (the map's [camera] position) has no messages in the bag: "
                         "its channel is empty"]
    np.testing.assert_array_equal(got.channels["/imu/gyro"].sample_time_s, log.channels["/imu/gyro"].sample_time_s)
    pressure = log.channels["/bench/pressure"]
    log.channels["/bench/pressure"] = Series(pressure.sample_time_s[:0], pressure.arrival_time_s[:0],
                                             {k: v[:0] for k, v in pressure.fields.items()})
    ros2.write_bag(tmp_path / "no_pressure", log)
    with pytest.raises(logs.LogError, match=r"topic /bench/chamber1/pressure \(the map's \[pressure\] chambers\[0\]\) "
                                            "has no messages in the bag"):
        ros2.read_bag(tmp_path / "no_pressure", ros2.BenchMap.load(EXAMPLE_MAP), 101325.0)
