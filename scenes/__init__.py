"""Objects, task scenes and scripted operators.

`SCENES` maps a task name to "module:Class"; modules import on first use, so
asking for one scene does not build the others. Each scene module also
defines `OPERATORS: dict[str, type[Operator]]` for its task.
"""

from __future__ import annotations

import importlib

from hands.errors import CatStudioError
from scenes.base import Operator, OperatorCommand, Scene, SceneCommand

SCENES: dict[str, str] = {
    "grasp": "scenes.grasp:GraspScene",
    "free_space": "scenes.grasp:FreeSpaceScene",
    "cup_stack": "scenes.cup_stack:CupStackScene",
    "bottle_hold": "scenes.bottle_hold:BottleHoldScene",
    "board_wipe": "scenes.board_wipe:BoardWipeScene",
    "card_pick": "scenes.card_pick:CardPickScene",
}


def _object_names() -> str:
    from scenes.objects import OBJECTS

    return ", ".join(OBJECTS)


# what the commands' --help says --task and --object accept (their validate() checks the same tables)
TASK_HELP = "sim task scene, one of: " + ", ".join(SCENES)
OBJECT_HELP = f"object of a task that takes one (grasp), one of: {_object_names()} (default: foam_cup)"


class UnknownSceneError(CatStudioError, KeyError):
    def __str__(self) -> str:
        return str(self.args[0])


def _load(target: str):
    module, cls = target.split(":")
    return getattr(importlib.import_module(module), cls)


def scene_class(name: str) -> type[Scene]:
    try:
        return _load(SCENES[name])
    except KeyError:
        raise UnknownSceneError(f"unknown task {name!r}; available: {', '.join(SCENES)}") from None


def scene_kwargs(
    task: str, hand: str | None = None, object: str | None = None, source: str | None = None
) -> dict:
    """Constructor arguments of scene `task` for a hand (a spec name: "leap", "dex3_right"), an
    object and a hand model source ("builtin", "menagerie": hands.models.SOURCES), given where the
    scene takes them; an object, or a model other than the built-in one, for a task without that
    argument is an error."""
    import inspect

    params = inspect.signature(scene_class(task).__init__).parameters
    kwargs = {}
    if hand is not None and "hand" in params:
        kwargs["hand"] = hand
    if object is not None:
        if "object" not in params:
            raise UnknownSceneError(f"task {task!r} takes no --object (got {object!r})")
        kwargs["object"] = object
    if source is not None:
        if "source" in params:
            kwargs["source"] = source
        elif source != "builtin":
            raise UnknownSceneError(f"task {task!r} has only the built-in hand model (got --model {source})")
    return kwargs


def make_scene(name: str, seed: int = 0, **kwargs) -> Scene:
    """Build task `name` and reset it with `seed`. kwargs go to the scene's constructor."""
    scene = scene_class(name)(**kwargs)
    scene.reset(seed)
    return scene


def make_operator(kind: str, scene: Scene) -> Operator:
    """The scripted operator `kind` ("demonstrator", "novice", "skilled") for `scene`'s task."""
    module = importlib.import_module(SCENES[scene.name].split(":")[0])
    table: dict[str, type[Operator]] = module.OPERATORS
    try:
        return table[kind]()
    except KeyError:
        raise UnknownSceneError(
            f"task {scene.name} has no operator {kind!r}; available: {', '.join(table)}"
        ) from None


__all__ = [
    "SCENES",
    "Operator",
    "OperatorCommand",
    "Scene",
    "SceneCommand",
    "scene_kwargs",
    "UnknownSceneError",
    "make_operator",
    "make_scene",
    "scene_class",
]
