"""Rendered multi-scene datasets with exact poses, in 7Scenes' and Cambridge's own layouts.

``write_dataset`` renders and writes a dataset; ``plan_dataset`` (same arguments, no
rendering) returns the scene names, sequences, file names and exact poses it uses. Worlds
live in :mod:`.scenes`, camera paths in :mod:`.trajectories`, ray casting in :mod:`.render`.
"""

from msapr.synth.plan import (
    DatasetPlan,
    PlannedFrame,
    ScenePlan,
    SequencePlan,
    SynthError,
    plan_dataset,
    scene_names,
)
from msapr.synth.render import Camera, Renderer
from msapr.synth.scenes import Scene, build_scene
from msapr.synth.write import CAMBRIDGE_HEADER, write_dataset

__all__ = [
    "CAMBRIDGE_HEADER",
    "Camera",
    "DatasetPlan",
    "PlannedFrame",
    "Renderer",
    "Scene",
    "ScenePlan",
    "SequencePlan",
    "SynthError",
    "build_scene",
    "plan_dataset",
    "scene_names",
    "write_dataset",
]
