"""Evaluation scenarios for multi-camera recordings, as data (scenegen/recording.py renders them).

Each scenario says which objects stand in the central area of the room, how far each one moves
over the recording, and what the people do. The room, its materials, lights, distractors, the
exact object instances (drawn from the catalogue's test split), start poses and camera mounts
are drawn from the scenario's seed, so `(scenario, seed)` fixes a recording.

They follow the paper's evaluation sequences: a chair moved by a person's hand (pushed), a
person sitting on a chair, two different chair models, a pushed table, and a lab with five
chairs, a table and two people; `far` puts chairs and a table 4-7 m from the cameras, where
stereo depth noise (growing with the square of the range) is largest.

Seeds: every scenario's own `seed` (1-99) is the one used while developing the generator and
the runtime. HELD_OUT_SEEDS (1000 and up) are never used for tuning anything; report final
figures on them (`--seed 1000`, `--seed 1001`, ...).
"""
from __future__ import annotations

from dataclasses import dataclass

HELD_OUT_SEEDS = range(1000, 1100)


@dataclass(frozen=True)
class ObjectSpec:
    """One target object: class, catalogue style (None: any style of the class), and the
    range of the distance (m) its footprint centre travels over the whole recording."""

    cls: str
    style: str | None = None
    move_m: tuple[float, float] = (0.0, 0.0)
    max_turn_deg: float = 30.0


@dataclass(frozen=True)
class PersonSpec:
    """What one person does: push (walks behind a moving object, hands on it), sit (on an
    unmoved chair for the whole recording), walk (crosses the room), stand. `target` is the
    index into Scenario.objects for push and sit. `dressed_like_target`: the clothes take the
    target's colours (a seated person the camera can hardly tell from the chair by colour)."""

    action: str
    target: int | None = None
    dressed_like_target: bool = False


@dataclass(frozen=True)
class Scenario:
    name: str
    action: str  # the BEHAVE sequence name suffix: <Date>_<Sub>_<obj>_<action>
    description: str
    seed: int
    objects: tuple[ObjectSpec, ...]
    people: tuple[PersonSpec, ...]
    area_half_m: float = 1.0  # the objects start inside this half-size square around the room centre
    room_m: tuple[float, float] | None = None  # room width and depth range; None: the config's scene.room


SCENARIOS: dict[str, Scenario] = {s.name: s for s in (
    Scenario("chair_hand", "hand", "one chair pushed across the floor by a person's hands", 1,
             (ObjectSpec("chair", None, (0.8, 1.3), 45.0),),
             (PersonSpec("push", 0),)),
    Scenario("chair_sit", "sit", "a person sitting on a chair that stays put", 2,
             (ObjectSpec("chair", None, (0.0, 0.0)),),
             (PersonSpec("sit", 0),)),
    Scenario("chair_sit_alike", "sitalike", "a person dressed in the chair's colours sitting on it", 6,
             (ObjectSpec("chair", None, (0.0, 0.0)),),
             (PersonSpec("sit", 0, dressed_like_target=True),)),
    Scenario("two_chairs", "two", "two different chair models, one pushed, a person walking by", 3,
             (ObjectSpec("chair", None, (0.6, 1.0), 40.0), ObjectSpec("chair", None, (0.0, 0.0))),
             (PersonSpec("push", 0), PersonSpec("walk")), 1.2),
    Scenario("table_moved", "move", "a table pushed by a person", 4,
             (ObjectSpec("table", None, (0.6, 1.0), 25.0),),
             (PersonSpec("push", 0),), 1.0),
    Scenario("lab", "lab", "five chairs and a table, one chair pushed, one person seated", 5,
             (ObjectSpec("chair", None, (0.7, 1.1), 40.0), ObjectSpec("chair"), ObjectSpec("chair"),
              ObjectSpec("chair"), ObjectSpec("chair"), ObjectSpec("table")),
             (PersonSpec("push", 0), PersonSpec("sit", 1)), 2.0, (6.0, 7.5)),
    Scenario("far", "far", "three chairs and a table 4-7 m from the corner cameras of a large room, one chair pushed",
             7,
             (ObjectSpec("chair", None, (0.6, 1.0), 40.0), ObjectSpec("chair"), ObjectSpec("chair"),
              ObjectSpec("table")),
             (PersonSpec("push", 0), PersonSpec("walk")), 1.3, (7.5, 8.0)),
)}

ACTIONS = ("push", "sit", "walk", "stand")


def get_scenario(name: str) -> Scenario:
    if name not in SCENARIOS:
        raise SystemExit(f"--scenario {name!r}: unknown; choose one of {', '.join(SCENARIOS)}")
    return SCENARIOS[name]


def check_scenario(s: Scenario) -> None:
    """ValueError naming the scenario and field if a person refers to no object or a wrong one."""
    for i, p in enumerate(s.people):
        if p.action not in ACTIONS:
            raise ValueError(f"scenario {s.name}: people[{i}].action {p.action!r} not in {ACTIONS}")
        if p.action in ("push", "sit"):
            if p.target is None or not 0 <= p.target < len(s.objects):
                raise ValueError(f"scenario {s.name}: people[{i}].target must index objects (0..{len(s.objects) - 1})")
            o = s.objects[p.target]
            if p.action == "push" and o.move_m[1] <= 0.2:
                raise ValueError(f"scenario {s.name}: people[{i}] pushes objects[{p.target}], which does not move")
            if p.dressed_like_target and p.target is None:
                raise ValueError(f"scenario {s.name}: people[{i}].dressed_like_target needs a target")
            if p.action == "sit" and (o.cls != "chair" or o.move_m[1] > 0):
                raise ValueError(f"scenario {s.name}: people[{i}] sits on objects[{p.target}], not an unmoved chair")
