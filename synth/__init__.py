"""Rendered multi-scene datasets with exact poses, in 7Scenes' and Cambridge's own layouts.

``write_dataset`` renders and writes a dataset; ``plan_dataset`` (same arguments, no
rendering) returns the scene names, sequences, file names and exact poses it uses;
``plan_trajectory`` plans one along given camera poses and ``write_plan`` renders any plan.
Worlds live in :mod:`.scenes`, generated camera paths in :mod:`.camera_paths`, given ones in
:mod:`.along_poses`, ray casting in :mod:`.render`.
"""

from msapr.synth.along_poses import plan_trajectory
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
from msapr.synth.scenes import Fit, Scene, build_scene
from msapr.synth.write import CAMBRIDGE_HEADER, write_dataset, write_plan

__all__ = [
    "CAMBRIDGE_HEADER",
    "Camera",
    "DatasetPlan",
    "Fit",
    "PlannedFrame",
    "Renderer",
    "Scene",
    "ScenePlan",
    "SequencePlan",
    "SynthError",
    "build_scene",
    "plan_dataset",
    "plan_trajectory",
    "scene_names",
    "write_dataset",
    "write_plan",
]
