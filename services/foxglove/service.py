"""``graspq foxglove``: a live Foxglove WebSocket server for one rig (foxglove-sdk).

Zenoh callbacks only keep each stream's newest sample; one thread sends at most ``rate`` updates
a second per channel, so a 1 kHz force stream costs the viewer what a 50 Hz one does and never
holds up Zenoh. docs/foxglove.md.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import foxglove
import zenoh
from foxglove.channels import FrameTransformsChannel, SceneUpdateChannel

from common.messages import Forces, Joints, MessageError, Metrics, Pose
from common.service import Service, ServiceConfig
from services.foxglove import scene
from services.quality.core.contacts import ContactModel
from services.recorder.mcapio import NotRecordable, to_json
from services.recorder.schemas import load as load_schema
from services.recorder.schemas import schema_name

#: the key paths sent as JSON channels (Foxglove's Plot panel reads their fields), with their messages
DECODERS: dict[str, type[Metrics | Forces | Joints | Pose]] = {
    "quality/metrics": Metrics,
    "tactile/forces": Forces,
    "hand/joints": Joints,
    "tracker/pose": Pose,
}
PLOTTED = tuple(DECODERS)


@dataclass
class FoxgloveConfig(ServiceConfig):
    host: str = "127.0.0.1"
    port: int = 8765  # 0: any free port (the status and the first line say which)
    rate: float = 50.0  # Hz: most updates a second per channel
    contact: ContactModel = field(default_factory=ContactModel)
    ready_file: Path | None = None  # written with the port once the server listens


class Latest:
    """The newest sample of each key, taken by the sending thread (older ones are not wanted)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._items: dict[str, bytes] = {}

    def put(self, path: str, payload: bytes) -> None:
        with self._lock:
            self._items[path] = payload

    def take(self) -> dict[str, bytes]:
        with self._lock:
            items, self._items = self._items, {}
        return items


class Viewer:
    """The Foxglove channels of one rig and what feeds them."""

    def __init__(self, svc: Service, config: FoxgloveConfig, context: foxglove.Context) -> None:
        self.svc = svc
        self.config = config
        self.tf = FrameTransformsChannel("/tf", context=context)
        self.contacts = SceneUpdateChannel("/contacts", context=context)
        self.plotted = {
            path: foxglove.Channel(
                f"/{svc.keys.root}/{path}",
                schema=foxglove.Schema(
                    name=load_schema(schema_name(path))[0],
                    encoding="jsonschema",
                    data=load_schema(schema_name(path))[1],
                ),
                message_encoding="json",
                context=context,
            )
            for path in PLOTTED
        }

    def send(self, path: str, payload: bytes) -> None:
        """One sample of ``path`` onto its channels, once its message decodes (a bad one is counted
        and dropped, never shown)."""
        name = path.replace("/", "_")
        try:
            msg = DECODERS[path].decode(payload)
            converted = to_json(payload)
        except MessageError as exc:
            self.svc.counters.drop(f"malformed_{name}", str(exc), self.svc.log)
            return
        except NotRecordable as exc:
            self.svc.counters.drop(f"{exc.reason}_{name}", str(exc), self.svc.log)
            return
        log_time = time.time_ns()
        self.plotted[path].log(converted.data, log_time=log_time)
        contact = self.config.contact
        if isinstance(msg, Joints):
            update = scene.hand_transforms(
                msg.stamp, msg.position, contact.hand, contact.mounts, contact.palm_in_tracker
            )
            self.tf.log(update, log_time=log_time)
        elif isinstance(msg, Pose):
            self.tf.log(scene.pose_transforms(msg.stamp, msg.position, msg.orientation), log_time=log_time)
        elif isinstance(msg, Metrics):
            self.contacts.log(scene.contacts_scene({"stamp": msg.stamp, **msg.data}), log_time=log_time)
        self.svc.counters.inc("sent")


def main(config: FoxgloveConfig) -> int:
    """Serve until SIGINT/SIGTERM (or ``config.stop``)."""
    context = foxglove.Context()
    server = foxglove.start_server(name=f"graspq {config.rig}", host=config.host, port=config.port, context=context)
    try:
        url = f"ws://{config.host}:{server.port}"
        print(f"foxglove: {url} (rig {config.rig}); open it in Foxglove: Open connection", flush=True)
        with Service("foxglove", config) as svc:
            viewer = Viewer(svc, config, context)
            latest = Latest()
            for path in PLOTTED:
                key = f"{svc.keys.root}/{path}"

                def on_sample(sample: zenoh.Sample, path: str = path) -> None:
                    latest.put(path, sample.payload.to_bytes())

                svc.subscribe(key, on_sample, name=path.replace("/", "_"), max_bytes=256 * 1024)
            svc.set_device(url=url, port=server.port, channels=["/tf", "/contacts", *viewer.plotted])
            svc.set_state("running", f"serving {url}")
            if config.ready_file is not None:
                config.ready_file.write_text(str(server.port))
            period = 1.0 / config.rate
            while not svc.wait(period):
                for path, payload in latest.take().items():
                    viewer.send(path, payload)
    finally:
        server.stop()
    return 0
