"""MCAP in and out, with files written by the official writers (mcap, mcap-ros2-support,
mcap-protobuf-support).

Frame k is a flat colour (R = 20 k + 10), so its order and content survive the lossy video of the
imported dataset; actions are exact.
"""

from __future__ import annotations

import base64
import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from ghvae.data.frame_cache import decode_all
from ghvae.data.lerobot_io import open_layout, read_columns
from ghvae.data.mcap_import import import_mcap
from ghvae.data.mcap_read import iter_decoded, list_topics
from ghvae.data.mcap_write import write_episode_mcap
from ghvae.data.windows import WindowDataset
from ghvae.errors import DataError

BASE = 1_700_000_000_000_000_000  # ns
H, W = 24, 32

TIME = "int32 sec\nuint32 nanosec\n"
HEADER = "builtin_interfaces/Time stamp\nstring frame_id\n"
SEP = "=" * 80 + "\n"


def _deps(*blocks: tuple[str, str]) -> str:
    return "".join(f"{SEP}MSG: {name}\n{text}" for name, text in blocks)


COMPRESSED = "std_msgs/Header header\nstring format\nuint8[] data\n" + _deps(
    ("std_msgs/Header", HEADER), ("builtin_interfaces/Time", TIME)
)
RAW = (
    "std_msgs/Header header\nuint32 height\nuint32 width\nstring encoding\nuint8 is_bigendian\nuint32 step\n"
    "uint8[] data\n" + _deps(("std_msgs/Header", HEADER), ("builtin_interfaces/Time", TIME))
)
FLOAT64_ARRAY = "MultiArrayLayout layout\nfloat64[] data\n" + _deps(
    ("std_msgs/MultiArrayLayout", "MultiArrayDimension[] dim\nuint32 data_offset\n"),
    ("std_msgs/MultiArrayDimension", "string label\nuint32 size\nuint32 stride\n"),
)
TWIST = "Vector3 linear\nVector3 angular\n" + _deps(
    ("geometry_msgs/Vector3", "float64 x\nfloat64 y\nfloat64 z\n")
)


def frame(k: int, shape: tuple[int, int] = (H, W)) -> np.ndarray:
    image = np.zeros((*shape, 3), np.uint8)
    image[..., 0], image[..., 1], image[..., 2] = 20 * k + 10, 220 - 18 * k, 90
    return image


def png(rgb: np.ndarray) -> bytes:
    return cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))[1].tobytes()


def header(t: int) -> dict:
    return {"stamp": {"sec": t // 10**9, "nanosec": t % 10**9}, "frame_id": "cam"}


def raw_image(rgb: np.ndarray, encoding: str) -> tuple[int, bytes]:
    """(row step, bytes) of a sensor_msgs/Image in `encoding`; bgr8 rows are padded to a wider step, and
    any other encoding gets 2 bytes a pixel of zeros (a format the importer must refuse)."""
    if encoding == "rgb8":
        return W * 3, rgb.tobytes()
    if encoding == "bgr8":
        padded = np.zeros((H, W * 3 + 8), np.uint8)
        padded[:, : W * 3] = rgb[:, :, ::-1].reshape(H, -1)
        return W * 3 + 8, padded.tobytes()
    if encoding == "mono8":
        return W, rgb[:, :, 0].tobytes()
    return W * 2, bytes(H * W * 2)


def write_ros2(
    path: Path, n: int = 6, image_rate: int = 10, action_rate: int = 10, raw: str | None = None
) -> None:
    from mcap_ros2.writer import Writer

    with open(path, "wb") as f, Writer(f) as writer:
        image_schema = writer.register_msgdef(
            "sensor_msgs/msg/Image" if raw else "sensor_msgs/msg/CompressedImage", RAW if raw else COMPRESSED
        )
        array = writer.register_msgdef("std_msgs/msg/Float64MultiArray", FLOAT64_ARRAY)
        twist = writer.register_msgdef("geometry_msgs/msg/Twist", TWIST)
        for k in range(n):
            t = BASE + k * 10**9 // image_rate
            rgb = frame(k)
            if raw:
                msg = {"header": header(t), "height": H, "width": W, "encoding": raw, "is_bigendian": 0}
                msg["step"], msg["data"] = raw_image(rgb, raw)
            else:
                msg = {"header": header(t), "format": "png", "data": png(rgb)}
            writer.write_message("/camera/image/compressed", image_schema, msg, log_time=t, publish_time=t)
        for j in range(n * action_rate // image_rate):
            t = BASE + j * 10**9 // action_rate
            layout = {"dim": [], "data_offset": 0}
            writer.write_message("/cmd", array, {"layout": layout, "data": [float(j), 2.0 * j]}, log_time=t)
            vel = {
                "linear": {"x": float(j), "y": 0.5, "z": -1.0},
                "angular": {"x": 0.0, "y": 0.0, "z": 0.25 * j},
            }
            writer.write_message("/cmd_vel", twist, vel, log_time=t)


def _decoded(root: Path) -> np.ndarray:
    layout = open_layout(root)
    feature = layout.features[layout.image_keys()[0]]
    out = np.zeros((layout.num_frames, 3, *feature["shape"][:2]), np.uint8)
    decode_all(layout, layout.image_keys()[0], tuple(feature["shape"][:2]), out, progress=False)
    return out


def _assert_frames(root: Path, ks: list[int], tolerance: float = 4.0) -> None:
    decoded = _decoded(root)
    assert len(decoded) == len(ks)
    for got, k in zip(decoded, ks, strict=True):
        assert np.abs(got.transpose(1, 2, 0).astype(int) - frame(k)).mean() < tolerance, k


def test_ros2_compressed_images_and_array_actions(tmp_path: Path) -> None:
    bag = tmp_path / "ros2.mcap"
    write_ros2(bag)
    report = import_mcap(
        [bag],
        tmp_path / "ds",
        image_topic="/camera/image/compressed",
        action_topic="/cmd",
        fps=10,
        progress=False,
    )
    assert report.episodes == 1 and report.frames == 6 and report.image_key == "observation.images.camera"
    _assert_frames(tmp_path / "ds", list(range(6)))
    actions = read_columns(open_layout(tmp_path / "ds"), ["action"])["action"]
    np.testing.assert_array_equal(actions, [[k, 2 * k] for k in range(6)])
    ds = WindowDataset(
        tmp_path / "ds", context=2, horizon=3, split="all", expected_action_dim=2, progress=False
    )
    np.testing.assert_array_equal(ds[1]["actions"].numpy(), [[k, 2 * k] for k in range(1, 5)])


@pytest.mark.parametrize("encoding", ["rgb8", "bgr8", "mono8"])
def test_ros2_raw_images_resampled_with_twist_actions(tmp_path: Path, encoding: str) -> None:
    bag = tmp_path / "raw.mcap"
    write_ros2(bag, n=12, image_rate=20, action_rate=40, raw=encoding)
    import_mcap(
        [bag],
        tmp_path / "ds",
        image_topic="/camera/image/compressed",
        action_topic="/cmd_vel",
        fps=10,
        progress=False,
    )
    layout = open_layout(tmp_path / "ds")
    assert layout.num_frames == 6  # 12 images at 20 Hz -> 6 frames at 10 Hz
    decoded = _decoded(tmp_path / "ds")
    for i, got in enumerate(decoded):
        expected = frame(2 * i)
        if encoding == "mono8":
            expected = np.repeat(expected[:, :, :1], 3, axis=2)
        assert np.abs(got.transpose(1, 2, 0).astype(int) - expected).mean() < 4
    actions = read_columns(layout, ["action"])["action"]
    # at frame i (t = 100 ms * i) the last twist is number 4 i (40 Hz)
    expected = [[4 * i, 0.5, -1.0, 0.0, 0.0, 0.25 * 4 * i] for i in range(6)]
    np.testing.assert_array_equal(actions, np.array(expected, np.float32))


def _foxglove_file(path: Path, *, json_images: bool = False, raw: bool = False, actions: bool = True) -> None:
    from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
    from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
    from mcap.writer import Writer
    from mcap_protobuf.schema import register_schema

    with open(path, "wb") as f:
        writer = Writer(f)
        writer.start()
        if json_images:
            schema = writer.register_schema("foxglove.CompressedImage", "jsonschema", b"{}")
            images = writer.register_channel("/cam", "json", schema)
        else:
            schema = register_schema(writer, RawImage if raw else CompressedImage)
            images = writer.register_channel("/cam", "protobuf", schema)
        action_schema = writer.register_schema("Command", "jsonschema", b"{}")
        action_channel = writer.register_channel("/command", "json", action_schema)
        for k in range(5):
            t = BASE + k * 100_000_000
            rgb = frame(k)
            if json_images:
                body = {
                    "timestamp": {"sec": 0, "nsec": 0},
                    "frame_id": "cam",
                    "format": "png",
                    "data": base64.b64encode(png(rgb)).decode(),
                }
                data = json.dumps(body).encode()
            elif raw:
                msg = RawImage(
                    width=W, height=H, encoding="rgb8", step=W * 3, data=rgb.tobytes(), frame_id="cam"
                )
                data = msg.SerializeToString()
            else:
                data = CompressedImage(format="png", data=png(rgb), frame_id="cam").SerializeToString()
            writer.add_message(images, log_time=t, publish_time=t, data=data)
            if actions:
                command = {"timestamp": {"sec": 1, "nsec": 2}, "dx": 0.1 * k, "dy": -0.1 * k, "grip": k % 2}
                writer.add_message(
                    action_channel, log_time=t, publish_time=t, data=json.dumps(command).encode()
                )
        writer.finish()


@pytest.mark.parametrize("kind", ["protobuf-compressed", "protobuf-raw", "json-compressed"])
def test_foxglove_schemas(tmp_path: Path, kind: str) -> None:
    path = tmp_path / "fox.mcap"
    _foxglove_file(path, json_images=kind.startswith("json"), raw=kind.endswith("raw"))
    report = import_mcap([path], tmp_path / "ds", image_topic="/cam", action_topic="/command", progress=False)
    assert report.fps == 10 and report.frames == 5  # rate estimated from the image log times
    _assert_frames(tmp_path / "ds", list(range(5)))
    actions = read_columns(open_layout(tmp_path / "ds"), ["action"])["action"]
    expected = np.array([[0.1 * k, -0.1 * k, k % 2] for k in range(5)], np.float32)  # timestamp skipped
    np.testing.assert_array_equal(actions, expected)
    picked = import_mcap(
        [path],
        tmp_path / "picked",
        image_topic="/cam",
        action_topic="/command",
        action_fields=["grip", "dx"],
        progress=False,
    )
    assert picked.action_dim == 2


def test_no_action_topic_gives_an_action_free_dataset(tmp_path: Path) -> None:
    path = tmp_path / "fox.mcap"
    _foxglove_file(path, actions=False)
    import_mcap([path], tmp_path / "ds", image_topic="/cam", progress=False)
    layout = open_layout(tmp_path / "ds")
    assert "action" not in layout.features
    ds = WindowDataset(tmp_path / "ds", action_key=None, context=1, horizon=2, split="all", progress=False)
    assert ds[0]["actions"].shape == (2, 0)
    with pytest.raises(DataError, match="action key 'action' is not a feature"):
        WindowDataset(tmp_path / "ds", split="all", progress=False)


def test_export_then_import_round_trips(tmp_path: Path) -> None:
    from ghvae.data.mcap_export import export_dataset_mcap

    bags = []
    for i in range(2):
        bags.append(tmp_path / f"bag{i}.mcap")
        write_ros2(bags[-1], n=4 + i)
    source = tmp_path / "source"
    import_mcap(
        bags, source, image_topic="/camera/image/compressed", action_topic="/cmd", fps=10, progress=False
    )
    exported = tmp_path / "out.mcap"
    result = export_dataset_mcap(source, exported)
    assert result["episodes"] == 2 and result["frames"] == 9
    topics = {t.topic: t for t in list_topics(exported)}
    assert topics["/camera/image"].schema == "foxglove.CompressedImage" and topics["/camera/image"].count == 9
    assert topics["/action"].count == 9
    # lossless at the MCAP level: PNG frames equal the dataset's decoded frames, actions are exact
    from ghvae.data.mcap_messages import image_from_message

    images = [image_from_message(m, "test") for _, _, m in iter_decoded(exported, "/camera/image")]
    np.testing.assert_array_equal(np.stack(images).transpose(0, 3, 1, 2), _decoded(source))
    source_actions = read_columns(open_layout(source), ["action"])["action"]
    sent = np.array([m["data"] for _, _, m in iter_decoded(exported, "/action")], np.float32)
    np.testing.assert_array_equal(sent, source_actions)
    # and back: the episode boundaries come from the file's metadata
    back = tmp_path / "back"
    report = import_mcap(
        [exported], back, image_topic="/camera/image", action_topic="/action", progress=False
    )
    assert report.episodes == 2 and [e.length for e in open_layout(back).episodes] == [4, 5]
    np.testing.assert_array_equal(read_columns(open_layout(back), ["action"])["action"], source_actions)
    assert np.abs(_decoded(back).astype(int) - _decoded(source)).mean() < 3
    with pytest.raises(DataError, match=r"episodes \[7\] are not in"):
        export_dataset_mcap(source, tmp_path / "x.mcap", episodes="0,7")


def test_write_episode_mcap_for_planning_trials(tmp_path: Path) -> None:
    frames = [frame(k) for k in range(4)]
    path = write_episode_mcap(
        tmp_path / "trial.mcap",
        frames,
        actions=np.zeros((3, 4), np.float32),
        states=np.ones((4, 2), np.float32),
        fps=5,
        extra_images={"/prediction/image": frames[1:]},
        action_names=["dx", "dy", "dz", "gripper"],
    )
    counts = {t.topic: t.count for t in list_topics(path)}
    assert counts == {"/camera/image": 4, "/action": 3, "/state": 4, "/prediction/image": 3}
    times = [t for t, _, _ in iter_decoded(path, "/camera/image")]
    assert np.diff(times).tolist() == [200_000_000] * 3
    assert not list(tmp_path.glob(".*.tmp"))
    with pytest.raises(DataError, match="uint8"):
        write_episode_mcap(tmp_path / "bad.mcap", [np.zeros((4, 4), np.float32)])
    assert not (tmp_path / "bad.mcap").exists() and not list(tmp_path.glob(".*.tmp"))


def test_bad_input_is_a_clear_error_and_writes_nothing(tmp_path: Path) -> None:
    bag = tmp_path / "ros2.mcap"
    write_ros2(bag)
    out = tmp_path / "ds"
    with pytest.raises(DataError, match=r"no image topic '/nope'; its topics: .*/camera/image/compressed"):
        import_mcap([bag], out, image_topic="/nope", progress=False)
    with pytest.raises(DataError, match="no action topic '/act'"):
        import_mcap([bag], out, image_topic="/camera/image/compressed", action_topic="/act", progress=False)
    odd = tmp_path / "yuv.mcap"
    write_ros2(odd, raw="yuv422")
    with pytest.raises(DataError, match="encoding 'yuv422' is not supported"):
        import_mcap([odd], out, image_topic="/camera/image/compressed", progress=False)
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"this is not an mcap file at all")
    with pytest.raises(DataError, match="not a readable MCAP file"):
        import_mcap([junk], out, image_topic="/cam", progress=False)
    with pytest.raises(DataError, match="does not exist"):
        import_mcap([tmp_path / "missing.mcap"], out, image_topic="/cam", progress=False)
    mixed = tmp_path / "mixed.mcap"
    from mcap_ros2.writer import Writer

    with open(mixed, "wb") as f, Writer(f) as writer:
        schema = writer.register_msgdef("sensor_msgs/msg/CompressedImage", COMPRESSED)
        for k, shape in enumerate([(H, W), (H, W), (H * 2, W)]):
            writer.write_message(
                "/cam",
                schema,
                {"header": header(0), "format": "png", "data": png(frame(k, shape))},
                log_time=BASE + k * 10**8,
            )
    with pytest.raises(DataError, match="a dataset holds one image size"):
        import_mcap([mixed], out, image_topic="/cam", progress=False)
    assert not out.exists()
    (tmp_path / "taken").mkdir()
    (tmp_path / "taken" / "keep.txt").write_text("x")
    with pytest.raises(DataError, match="holds something else"):
        import_mcap([bag], tmp_path / "taken", image_topic="/camera/image/compressed", progress=False)
    assert (tmp_path / "taken" / "keep.txt").read_text() == "x"


def test_cli(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from ghvae_cli.main import main

    bag = tmp_path / "ros2.mcap"
    write_ros2(bag)
    out = tmp_path / "ds"
    assert (
        main(
            [
                "import-mcap",
                str(bag),
                "--image-topic",
                "/camera/image/compressed",
                "--action-topic",
                "/cmd",
                "--fps",
                "10",
                "--out",
                str(out),
                "--quiet",
            ]
        )
        == 0
    )
    assert "imported 1 episodes (6 frames" in capsys.readouterr().out
    assert main(["export-mcap", str(out), "--episodes", "0", "--out", str(tmp_path / "e.mcap")]) == 0
    assert "wrote 1 episodes (6 frames" in capsys.readouterr().out
    assert (
        main(["import-mcap", str(bag), "--image-topic", "/x", "--out", str(tmp_path / "y"), "--quiet"]) == 2
    )
    assert "no image topic '/x'" in capsys.readouterr().err


def _lagging_actions_file(path: Path, n: int, lag_ns: int, first_action: int = 0) -> None:
    """n images at 10 Hz, action k logged lag_ns after image k (from image first_action on)."""
    from mcap.writer import Writer

    with open(path, "wb") as f:
        writer = Writer(f)
        writer.start()
        schema = writer.register_schema("foxglove.CompressedImage", "jsonschema", b"{}")
        images = writer.register_channel("/cam", "json", schema)
        commands = writer.register_channel(
            "/command", "json", writer.register_schema("C", "jsonschema", b"{}")
        )
        for k in range(n):
            t = BASE + k * 100_000_000
            body = {"format": "png", "data": base64.b64encode(png(frame(k))).decode()}
            writer.add_message(images, log_time=t, publish_time=t, data=json.dumps(body).encode())
            if k >= first_action:
                t += lag_ns
                writer.add_message(commands, log_time=t, publish_time=t, data=json.dumps({"dx": k}).encode())
        writer.finish()


def test_actions_logged_just_after_their_images_keep_every_frame(tmp_path: Path) -> None:
    path = tmp_path / "lag.mcap"
    _lagging_actions_file(path, 12, 1_000_000)
    report = import_mcap([path], tmp_path / "ds", image_topic="/cam", action_topic="/command", progress=False)
    assert report.frames == 12 and report.dropped == {} and "not taken" not in report.summary()
    actions = read_columns(open_layout(tmp_path / "ds"), ["action"])["action"]
    np.testing.assert_array_equal(actions[:, 0], np.arange(12))  # each frame with its own action
    _assert_frames(tmp_path / "ds", list(range(12)))


def test_images_before_the_first_action_are_named_in_the_summary(tmp_path: Path) -> None:
    path = tmp_path / "late.mcap"
    _lagging_actions_file(path, 8, 1_000_000, first_action=3)
    report = import_mcap([path], tmp_path / "ds", image_topic="/cam", action_topic="/command", progress=False)
    assert report.frames == 5 and report.dropped == {"before the first action or state message": 3}
    assert "images not taken as frames: 3 before the first action" in report.summary()
    _assert_frames(tmp_path / "ds", list(range(3, 8)))
