"""Scenes: initial conditions + the physics they need + a reference solution."""

from . import sod, uniform  # noqa: F401  (registers the scenes)
from .base import SCENES, Scene, SceneSpec, make_scene, scene_parameters

__all__ = ["SCENES", "Scene", "SceneSpec", "make_scene", "scene_parameters"]
