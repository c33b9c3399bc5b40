"""Small helpers for the closed-loop tests: load a shipped scenario and tweak it."""

from importlib import resources

import msgspec

from sim.scenario import Scenario, parse_scenario


def shipped(name: str) -> Scenario:
    return parse_scenario((resources.files("sim.scenarios") / f"{name}.toml").read_bytes(), name)


def with_camera(scn: Scenario, **camera) -> Scenario:
    return msgspec.structs.replace(scn, camera=msgspec.structs.replace(scn.camera, **camera))


def with_controller(scn: Scenario, **ctrl) -> Scenario:
    return msgspec.structs.replace(scn, controller=msgspec.structs.replace(scn.controller, **ctrl))
