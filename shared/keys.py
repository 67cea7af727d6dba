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


class _Topic:
    """A fixed topic of `Keys`: its key under the instance's prefix, read as an attribute."""

    def __init__(self, *parts: str) -> None:
        self.parts = parts

    def __get__(self, keys: Keys | None, owner: type) -> str | _Topic:
        return self if keys is None else keys.key(*self.parts)


@dataclass(frozen=True)
class Keys:
    """Key builder; `prefix` is `compvla/<robot>` unless given whole (e.g. "lab2/compvla/fr3")."""

    prefix: str

    # The fixed topics (docs/architecture.md); the per-name ones are the methods below.
    robot_state = _Topic("robot", "state")
    cameras = _Topic("camera", "*")
    policy_chunk = _Topic("policy", "chunk")
    controller_status = _Topic("controller", "status")
    task_command = _Topic("task", "command")
    task_status = _Topic("task", "status")
    teleop_target = _Topic("teleop", "target")
    scene_objects = _Topic("scene", "objects")
    ft_raw = _Topic("ft", "raw")
    everything = _Topic("**")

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

    def camera(self, name: str) -> str:
        return self.key("camera", check_chunk(name, "camera name"))

    def sim(self, *parts: str) -> str:
        return self.key("sim", *parts)

    def teleop(self, *parts: str) -> str:
        return self.key("teleop", *parts)

    def alive(self, service: str) -> str:
        return self.key("alive", check_chunk(service, "service name"))

    def health(self, service: str) -> str:
        return self.key("health", check_chunk(service, "service name"))
