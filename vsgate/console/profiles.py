"""Which profile each robot runs, its tool kinematics for the live 3-D view, and its example programs.

A robot's profile is its name (``vsgate serve`` names the robot after its profile) unless the console is
told otherwise (``--profile ROBOT=PROFILE``). Profiles are loaded once, lazily; a robot whose profile
cannot be loaded is still shown, without tool point and without local validation (its error says why).
Examples: the ``*.json`` requests of the examples directory whose ``profile`` is the robot's, plus ``demo``,
the program ``vsgate demo`` runs on that profile.
"""
from __future__ import annotations

import json
import threading
from pathlib import Path

from vsgate.errors import ProfileError, VsgateError
from vsgate.profile import Profile, load_profile

#: the repository's examples/ (an editable install), the default examples directory
DEFAULT_EXAMPLES = Path(__file__).resolve().parents[2] / "examples"
DEMO = "demo"


class ProfileBook:
    """Profiles by robot name (see the module docstring). Thread-safe."""

    def __init__(self, names: dict[str, str] | None = None):
        self.names = dict(names or {})
        self._lock = threading.Lock()
        self._profiles: dict[str, Profile | VsgateError] = {}
        self._tools: dict[str, object] = {}

    def profile(self, robot: str) -> Profile:
        """The robot's loaded profile; raises :class:`ProfileError` naming the robot and the profile."""
        name = self.names.get(robot, robot)
        with self._lock:
            got = self._profiles.get(name)
            if got is None:
                try:
                    got = load_profile(name)
                except VsgateError as exc:
                    got = ProfileError(f"robot {robot!r}: profile {name!r} not loadable here ({exc}); start the "
                                       f"console with --profile {robot}=PROFILE")
                self._profiles[name] = got
        if isinstance(got, VsgateError):
            raise got
        return got

    def tool_point(self, robot: str, q: list[float]) -> list[float] | None:
        """The tool point (m, base frame) at joint positions q (rad); None without the robot's profile."""
        with self._lock:
            tool = self._tools.get(robot)
        if tool is None:
            try:
                profile = self.profile(robot)
            except VsgateError:
                return None
            from vsgate.commands.output.program_figures import ToolPoints

            tool = ToolPoints(profile)
            with self._lock:
                tool = self._tools.setdefault(robot, tool)
        with self._lock:  # one Pinocchio data object per robot: one caller at a time
            return [round(float(v), 6) for v in tool.points(q)[0]]

    def examples(self, robot: str, directory: Path | None = None) -> list[dict]:
        """``[{"name", "label"}]`` of the robot's examples: ``demo`` first, then the files by name."""
        try:
            profile_name = self.profile(robot).name
        except VsgateError:
            profile_name = self.names.get(robot, robot)
        out = [{"name": DEMO, "label": f"the demo's program on {profile_name}"}]
        for path in sorted((directory or DEFAULT_EXAMPLES).glob("*.json")):
            try:
                body = json.loads(path.read_text())
            except (OSError, ValueError):
                continue
            if isinstance(body, dict) and body.get("profile") == profile_name:
                out.append({"name": path.name, "label": str(body.get("label") or path.stem)})
        return out

    def example(self, robot: str, name: str, directory: Path | None = None) -> dict:
        """The request of example ``name`` (a file name from :meth:`examples`, or ``demo``)."""
        if name == DEMO:
            from vsgate.commands.demo import demo_requests

            return demo_requests(self.profile(robot), 1000)[0][1]
        known = {e["name"] for e in self.examples(robot, directory)}
        if name not in known:
            raise VsgateError(f"no example {name!r} for robot {robot!r}")
        return json.loads(((directory or DEFAULT_EXAMPLES) / name).read_text())
