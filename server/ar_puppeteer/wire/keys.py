"""Key expressions. All keys live under `<prefix>/<robot>/`; see docs/protocol.md."""

from __future__ import annotations

import re
from dataclasses import dataclass

from ar_puppeteer.core.errors import ConfigError

_SEGMENT = re.compile(r"^[A-Za-z0-9_\-]+(/[A-Za-z0-9_\-]+)*$")


@dataclass(frozen=True)
class Keys:
    prefix: str = "puppeteer"
    robot: str = "panda"

    def __post_init__(self):
        for label, value in (("prefix", self.prefix), ("robot", self.robot)):
            if not _SEGMENT.match(value):
                raise ConfigError(f"{label} '{value}' is not a valid key segment: use letters, "
                                  "digits, '_', '-' and '/' between segments (no '*', '$', '#')")

    @property
    def root(self) -> str:
        return f"{self.prefix}/{self.robot}"

    @property
    def command(self) -> str:
        return f"{self.root}/command"

    @property
    def state(self) -> str:
        return f"{self.root}/state"

    @property
    def follower_status(self) -> str:
        return f"{self.root}/follower/status"

    @property
    def follower_recover(self) -> str:
        """Queryable: clear a real arm's fault (reply JSON {"ok", "detail"})."""
        return f"{self.root}/follower/recover"

    @property
    def follower_reset_scene(self) -> str:
        """Queryable, leader only: re-place a simulated scene's objects (payload JSON {"seed": n}
        or empty for a fresh seed; reply JSON {"ok", "seed", "generation", "detail"})."""
        return f"{self.root}/follower/reset_scene"

    @property
    def follower_target(self) -> str:
        """The follower's smoothed, limited target (only with `follower --publish-target`)."""
        return f"{self.root}/follower/target"

    @property
    def follower_bind(self) -> str:
        """Queryable: a leader asks the follower to bind it (docs/protocol.md, binding)."""
        return f"{self.root}/follower/bind"

    @property
    def follower_alive(self) -> str:
        return f"{self.root}/alive/follower"

    def leader_alive(self, sender_hex: str) -> str:
        return f"{self.root}/alive/leader/{sender_hex}"

    @property
    def leader_alive_any(self) -> str:
        return f"{self.root}/alive/leader/*"

    @property
    def leader_input(self) -> str:
        return f"{self.root}/leader/input"

    @property
    def leader_status(self) -> str:
        return f"{self.root}/leader/status"

    @property
    def recorder_control(self) -> str:
        return f"{self.root}/recorder/control"

    @property
    def recorder_status(self) -> str:
        return f"{self.root}/recorder/status"

    # cameras (wire/image.py, transport/camera.py): one image stream and one info queryable each
    def camera_image(self, name: str) -> str:
        return f"{self.root}/camera/{camera_name(name)}/image"

    def camera_info(self, name: str) -> str:
        return f"{self.root}/camera/{camera_name(name)}/info"

    @property
    def camera_info_any(self) -> str:
        return f"{self.root}/camera/*/info"

    # scene (follower/scene_publisher.py): object poses and the scene description
    @property
    def scene_poses(self) -> str:
        """Object poses of a simulated (or tracked) scene: CDR tf2_msgs/msg/TFMessage."""
        return f"{self.root}/scene/poses"

    @property
    def scene_description(self) -> str:
        """The scene's bodies (shapes, sizes, colours): JSON, published and a queryable."""
        return f"{self.root}/scene/description"

    @property
    def scene_contacts(self) -> str:
        """Per object: touching the robot, linear and angular speed (JSON, with the poses)."""
        return f"{self.root}/scene/contacts"


_CAMERA = re.compile(r"^[A-Za-z0-9_\-]{1,64}$")


def camera_name(name: str) -> str:
    """A camera name is one key segment (it also names the dataset feature)."""
    if not isinstance(name, str) or not _CAMERA.match(name):
        raise ConfigError(f"camera name {name!r} is not valid: use 1-64 letters, digits, '_' or '-'")
    return name
