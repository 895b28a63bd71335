"""Camera streams on zenoh: one publisher per camera, subscribers that keep the newest frames.

Keys (docs/protocol.md, "Cameras"): `<root>/camera/<name>/image` carries CDR
`sensor_msgs/msg/CompressedImage` (JPEG) with the project attachment; `<root>/camera/<name>/info`
is a queryable answering the camera's `CameraInfo` as JSON (size, rate, intrinsics, pose).

`CameraPublisher` is what any image producer uses: the `ar-puppeteer camera` process (a UVC
device or any FFmpeg input), and a renderer thread in a simulated follower. It is not
thread-safe: one owner thread publishes. Images go out at priority DATA with congestion control
DROP, below `command`/`state` (REAL_TIME / INTERACTIVE_HIGH): zenoh sends higher priorities
first, so a 30 kB JPEG never queues ahead of a joint sample, and a slow link drops frames
instead of blocking the producer.
"""

from __future__ import annotations

import json
import math
import threading
import time
from collections import deque
from dataclasses import dataclass, field, replace

import zenoh

from ar_puppeteer.core.errors import ConfigError
from ar_puppeteer.transport.link import session_sender
from ar_puppeteer.wire import PROTOCOL_VERSION, image
from ar_puppeteer.wire.attachment import Attachment, AttachmentError
from ar_puppeteer.wire.joint_state import DecodeError
from ar_puppeteer.wire.keys import Keys, camera_name

IMAGE_PRIORITY = zenoh.Priority.DATA


def parse_size(text: str) -> tuple[int, int]:
    """'320x240' -> (320, 240): even sizes of at least 16 (what yuv420p video needs)."""
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise ConfigError(f"camera size {text!r}: use WIDTHxHEIGHT, e.g. 320x240") from None
    if w % 2 or h % 2 or w < 16 or h < 16:
        raise ConfigError(f"camera size {text!r}: width and height must be even and at least 16")
    return w, h


@dataclass(frozen=True)
class CameraPose:
    """Where the camera's optical frame is (x right, y down, z forward, as ROS optical frames)."""

    parent: str                                  # "base" (robot base) or a link, e.g. the wrist
    position_m: tuple[float, float, float]
    wxyz: tuple[float, float, float, float]

    def __post_init__(self):
        if len(self.position_m) != 3 or len(self.wxyz) != 4 or not self.parent:
            raise ConfigError("a camera pose needs a parent frame, 3 position values and a wxyz quaternion")
        values = (*self.position_m, *self.wxyz)
        if not all(isinstance(v, (int, float)) and math.isfinite(v) for v in values):
            raise ConfigError(f"camera pose values must be finite numbers, got {values}")
        norm = math.sqrt(sum(v * v for v in self.wxyz))
        if abs(norm - 1.0) > 1e-3:
            raise ConfigError(f"camera pose quaternion {self.wxyz} is not unit length ({norm:.4f})")


@dataclass(frozen=True)
class CameraInfo:
    """What the info queryable answers. Intrinsics are pinhole in pixels (`K` = [[fx, 0, cx],
    [0, fy, cy], [0, 0, 1]]); `distortion` is ROS `plumb_bob` (k1, k2, t1, t2, k3) or empty."""

    name: str
    width: int
    height: int
    fps: float
    frame_id: str = ""
    intrinsics: tuple[float, float, float, float] | None = None    # fx, fy, cx, cy (px)
    distortion: tuple[float, ...] = ()
    pose: CameraPose | None = None
    source: str = ""                                               # e.g. "/dev/video0", "mujoco"
    delivered_fps: float | None = None      # frames actually published per second (None: unmeasured)

    def __post_init__(self):
        camera_name(self.name)
        if self.width <= 0 or self.height <= 0 or not (self.fps > 0 and math.isfinite(self.fps)):
            raise ConfigError(f"camera '{self.name}': size {self.width}x{self.height} at {self.fps} "
                              "fps is not valid")
        if self.intrinsics is not None and (len(self.intrinsics) != 4 or
                                            not all(math.isfinite(v) for v in self.intrinsics)):
            raise ConfigError(f"camera '{self.name}': intrinsics are fx, fy, cx, cy (4 finite values)")
        if self.distortion and len(self.distortion) != 5:
            raise ConfigError(f"camera '{self.name}': distortion is k1, k2, t1, t2, k3 (5 values) or none")

    @property
    def optical_frame(self) -> str:
        return self.frame_id or f"{self.name}_optical_frame"

    def to_json(self) -> dict:
        k = None
        if self.intrinsics is not None:
            fx, fy, cx, cy = self.intrinsics
            k = [fx, 0.0, cx, 0.0, fy, cy, 0.0, 0.0, 1.0]
        return {
            "v": PROTOCOL_VERSION, "name": self.name, "width": self.width, "height": self.height,
            "fps": self.fps, "encoding": "jpeg", "frame_id": self.optical_frame, "k": k,
            "distortion_model": "plumb_bob" if self.distortion else None,
            "d": list(self.distortion),
            "pose": None if self.pose is None else {
                "parent": self.pose.parent, "position": list(self.pose.position_m),
                "wxyz": list(self.pose.wxyz)},
            "source": self.source,
            "delivered_fps": None if self.delivered_fps is None else round(self.delivered_fps, 2),
        }

    @staticmethod
    def from_json(obj: dict) -> "CameraInfo":
        try:
            if obj.get("v") != PROTOCOL_VERSION:
                raise ConfigError(f"camera info version {obj.get('v')!r}, this build speaks {PROTOCOL_VERSION}")
            k = obj.get("k")
            pose = obj.get("pose")
            return CameraInfo(
                name=obj["name"], width=int(obj["width"]), height=int(obj["height"]),
                fps=float(obj["fps"]), frame_id=str(obj.get("frame_id") or ""),
                intrinsics=None if k is None else (float(k[0]), float(k[4]), float(k[2]), float(k[5])),
                distortion=tuple(float(v) for v in obj.get("d") or ()),
                pose=None if pose is None else CameraPose(
                    str(pose["parent"]), tuple(float(v) for v in pose["position"]),
                    tuple(float(v) for v in pose["wxyz"])),
                source=str(obj.get("source", "")),
                delivered_fps=None if obj.get("delivered_fps") is None else float(obj["delivered_fps"]))
        except (KeyError, TypeError, ValueError, IndexError) as exc:
            raise ConfigError(f"camera info is malformed: {exc!r}") from None


class CameraPublisher:
    """Publishes one camera's JPEG frames and answers its info queryable."""

    def __init__(self, session: zenoh.Session, keys: Keys, info: CameraInfo, jpeg_qscale: int = 4):
        self.keys, self.info = keys, info
        self.key = keys.camera_image(info.name)
        self.sender = session_sender(session)
        self.jpeg_qscale = jpeg_qscale
        self._seq = 0
        self._encoder = None
        self.bytes_published = 0
        self._pub = session.declare_publisher(self.key, priority=IMAGE_PRIORITY,
                                              congestion_control=zenoh.CongestionControl.DROP)
        self._info_json = json.dumps(info.to_json())
        self._queryable = session.declare_queryable(keys.camera_info(info.name), self._on_query)

    def _on_query(self, query: zenoh.Query) -> None:
        query.reply(query.key_expr, self._info_json)

    def set_delivered_fps(self, fps: float) -> None:
        """What the info answers as `delivered_fps` from now on (a producer measures its rate)."""
        self.info = replace(self.info, delivered_fps=float(fps))
        self._info_json = json.dumps(self.info.to_json())

    @property
    def has_subscribers(self) -> bool:
        """Whether any subscriber (a viewer, the recorder) matches this camera's key now: a
        renderer skips frames nobody would receive."""
        return bool(self._pub.matching_status.matching)

    @property
    def seq(self) -> int:
        """The last sequence number used (0 before the first frame)."""
        return self._seq

    def publish_jpeg(self, jpeg: bytes, stamp_ns: int | None = None) -> int:
        """Publish an already-compressed frame. `stamp_ns`: capture time, ns since the epoch
        (default now); it goes into both the CDR header and the attachment."""
        stamp = time.time_ns() if stamp_ns is None else int(stamp_ns)
        self._seq += 1
        payload = image.encode_fields(jpeg, stamp, self.info.optical_frame)
        self._pub.put(payload, attachment=Attachment(self._seq, stamp, self.sender).encode())
        self.bytes_published += len(payload)
        return self._seq

    def publish_image(self, image, stamp_ns: int | None = None) -> int:
        """JPEG-encode an (H, W, 3) uint8 RGB array or an `av.VideoFrame` (any pixel format,
        scaled to the info's size) and publish it: the path of renderers and raw cameras."""
        if self._encoder is None:
            from ar_puppeteer.transport.jpeg import JpegEncoder

            self._encoder = JpegEncoder(self.info.width, self.info.height, self.jpeg_qscale)
        stamp = time.time_ns() if stamp_ns is None else stamp_ns
        return self.publish_jpeg(self._encoder.encode(image), stamp)

    def close(self) -> None:
        self._queryable.undeclare()
        self._pub.undeclare()


@dataclass(frozen=True)
class CameraFrame:
    jpeg: bytes
    stamp_ns: int            # source (capture) time, ns since the epoch
    received_ns: int         # wall clock at reception
    seq: int
    sender_hex: str
    frame_id: str


@dataclass
class CameraCounters:
    received: int = 0
    rejected: dict[str, int] = field(default_factory=lambda: {
        "attachment": 0, "payload": 0, "format": 0, "sequence": 0})


def parse_frame(sample: zenoh.Sample) -> "CameraFrame | str":
    """One untrusted image sample -> a frame, or the reason it is refused ("attachment",
    "payload", "format"): the one place camera samples are checked. No JPEG decoding."""
    now = time.time_ns()
    try:
        att = Attachment.decode(None if sample.attachment is None else sample.attachment.to_bytes())
    except AttachmentError:
        return "attachment"
    try:
        msg = image.decode(sample.payload.to_bytes())
    except DecodeError:
        return "payload"
    if not msg.is_jpeg:
        return "format"
    return CameraFrame(msg.data, att.stamp_ns, now, att.seq, att.sender_hex, msg.frame_id)


class CameraSubscriber:
    """Keeps the newest `keep` frames of one camera (no JPEG decoding on zenoh's thread).

    Frames are refused (and counted) without an attachment, with a payload that is not a CDR
    CompressedImage, in a format other than JPEG, or out of order from their sender.
    """

    def __init__(self, session: zenoh.Session, keys: Keys, name: str, keep: int = 8):
        self.session, self.keys, self.name = session, keys, camera_name(name)
        self._frames: deque[CameraFrame] = deque(maxlen=max(1, keep))
        self._last_seq: dict[str, int] = {}
        self._lock = threading.Lock()
        self.counters = CameraCounters()
        self._sub = session.declare_subscriber(keys.camera_image(name), self._on_sample)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        frame = parse_frame(sample)
        if isinstance(frame, str):
            self._reject(frame)
            return
        with self._lock:
            if frame.seq <= self._last_seq.get(frame.sender_hex, 0):
                self.counters.rejected["sequence"] += 1
                return
            self._last_seq[frame.sender_hex] = frame.seq
            self._frames.append(frame)
            self.counters.received += 1

    def _reject(self, reason: str) -> None:
        with self._lock:
            self.counters.rejected[reason] += 1

    def latest(self) -> CameraFrame | None:
        with self._lock:
            return self._frames[-1] if self._frames else None

    def frames(self) -> tuple[CameraFrame, ...]:
        """The kept frames, oldest first."""
        with self._lock:
            return tuple(self._frames)

    @property
    def senders(self) -> int:
        """How many publishers were heard on this camera's key (more than one is a misconfiguration)."""
        with self._lock:
            return len(self._last_seq)

    def nearest(self, wall_ns: int) -> CameraFrame | None:
        """The kept frame whose capture stamp is closest to `wall_ns`."""
        frames = self.frames()
        if not frames:
            return None
        return min(frames, key=lambda f: abs(f.stamp_ns - wall_ns))

    def at_or_before(self, wall_ns: int) -> CameraFrame | None:
        """The newest kept frame captured at or before `wall_ns` (None if all are newer): what a
        camera could have shown at that instant. The recorder pairs it with that instant's joints."""
        best = None
        for f in self.frames():
            if f.stamp_ns <= wall_ns and (best is None or f.stamp_ns > best.stamp_ns):
                best = f
        return best

    def query_info(self, timeout_s: float = 2.0) -> CameraInfo | None:
        """Ask the camera's info queryable; None if nobody answers in time."""
        for reply in self.session.get(self.keys.camera_info(self.name), timeout=timeout_s):
            try:
                return CameraInfo.from_json(json.loads(reply.ok.payload.to_bytes()))
            except (AttributeError, ValueError, ConfigError):
                continue
        return None

    def close(self) -> None:
        self._sub.undeclare()


class CameraFeed:
    """Every camera under `<root>/camera/*/image` through one wildcard subscriber: each accepted
    frame goes to `callback(name, frame)` on zenoh's thread (no decoding; the callback only
    stores it). The viewers' path (the desktop and headset views of the leader); the same checks
    as `CameraSubscriber`, per camera and sender."""

    def __init__(self, session: zenoh.Session, keys: Keys, callback):
        self._callback = callback
        self._prefix, self._suffix = f"{keys.root}/camera/", "/image"
        self._last_seq: dict[tuple[str, str], int] = {}
        self._lock = threading.Lock()
        self.counters = CameraCounters()
        self.counters.rejected["name"] = 0      # a key segment that is no camera name
        self._sub = session.declare_subscriber(f"{keys.root}/camera/*/image", self._on_sample)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        name = key[len(self._prefix):-len(self._suffix)]
        try:
            camera_name(name)       # viewers print it: letters, digits, '_' and '-' only
        except ConfigError:
            frame = "name"
        else:
            frame = parse_frame(sample)
        with self._lock:
            if isinstance(frame, str):
                self.counters.rejected[frame] += 1
                return
            at = (name, frame.sender_hex)
            if frame.seq <= self._last_seq.get(at, 0):
                self.counters.rejected["sequence"] += 1
                return
            self._last_seq[at] = frame.seq
            self.counters.received += 1
        self._callback(name, frame)

    def close(self) -> None:
        try:
            self._sub.undeclare()
        except zenoh.ZError:        # the session closed first
            pass


class CameraFeedSlot:
    """A `CameraFeed` declared only while someone wants images, on a session that may open
    later (the leader's link opens its session in the background): `subscribe(callback)` returns
    the unsubscribe call; `attach(session, keys)` is called once the session is up. While no
    viewer is connected the leader subscribes to no camera, so a simulated camera that renders
    only for subscribers stays idle."""

    def __init__(self):
        self._lock = threading.Lock()
        self._session: zenoh.Session | None = None
        self._keys: Keys | None = None
        self._callback = None
        self._feed: CameraFeed | None = None

    def _update(self) -> None:      # with the lock held
        want = self._callback is not None and self._session is not None
        if want and self._feed is None:
            self._feed = CameraFeed(self._session, self._keys, self._deliver)
        elif not want and self._feed is not None:
            self._feed.close()
            self._feed = None

    def _deliver(self, name: str, frame: CameraFrame) -> None:
        callback = self._callback
        if callback is not None:
            callback(name, frame)

    def attach(self, session: zenoh.Session, keys: Keys) -> None:
        with self._lock:
            self._session, self._keys = session, keys
            self._update()

    def subscribe(self, callback):
        with self._lock:
            self._callback = callback
            self._update()

        def unsubscribe() -> None:
            with self._lock:
                if self._callback is callback:
                    self._callback = None
                    self._update()
        return unsubscribe

    def close(self) -> None:
        with self._lock:
            self._callback = None
            self._update()
            self._session = None
