"""Zenoh key expressions of the topics in docs/architecture.md, all under `compvla/<robot>`."""

from __future__ import annotations

import re
from dataclasses import dataclass

DEFAULT_ROBOT = "fr3"
ROOT = "compvla"
# A chunk of a key: no separators or zenoh wildcard / verbatim characters.
_CHUNK = re.compile(r"^[A-Za-z0-9_.\-]+$")


def check_chunk(value: str, what: str) -> str:
    if not _CHUNK.match(value or ""):
        raise ValueError(f"{what} {value!r} must be letters, digits, '_', '-' or '.' (no '/', '*', '$', '?', '#')")
    return value


@dataclass(frozen=True)
class Keys:
    """Key builder; `prefix` is `compvla/<robot>` unless given whole (e.g. "lab2/compvla/fr3")."""

    prefix: str

    @classmethod
    def for_robot(cls, robot: str = DEFAULT_ROBOT) -> Keys:
        return cls(f"{ROOT}/{check_chunk(robot, 'robot name')}")

    def __post_init__(self) -> None:
        for part in self.prefix.split("/"):
            check_chunk(part, "key prefix part")

    def key(self, *parts: str) -> str:
        return "/".join((self.prefix, *parts))

    def resolve(self, key: str) -> str:
        """A key as a user typed it: taken whole if it starts with the prefix, else joined under it."""
        key = key.strip("/")
        return key if key == self.prefix or key.startswith(self.prefix + "/") else self.key(key)

    def relative(self, key: str) -> str:
        return key[len(self.prefix) + 1 :] if key.startswith(self.prefix + "/") else key

    @property
    def robot_state(self) -> str:
        return self.key("robot", "state")

    def camera(self, name: str) -> str:
        return self.key("camera", check_chunk(name, "camera name"))

    @property
    def cameras(self) -> str:
        return self.key("camera", "*")

    @property
    def policy_chunk(self) -> str:
        return self.key("policy", "chunk")

    @property
    def controller_status(self) -> str:
        return self.key("controller", "status")

    @property
    def task_command(self) -> str:
        return self.key("task", "command")

    @property
    def task_status(self) -> str:
        return self.key("task", "status")

    def sim(self, *parts: str) -> str:
        return self.key("sim", *parts)

    def teleop(self, *parts: str) -> str:
        return self.key("teleop", *parts)

    @property
    def teleop_target(self) -> str:
        return self.key("teleop", "target")

    @property
    def scene_objects(self) -> str:
        return self.key("scene", "objects")

    @property
    def ft_raw(self) -> str:
        return self.key("ft", "raw")

    def alive(self, service: str) -> str:
        return self.key("alive", check_chunk(service, "service name"))

    def health(self, service: str) -> str:
        return self.key("health", check_chunk(service, "service name"))

    @property
    def everything(self) -> str:
        return self.key("**")
