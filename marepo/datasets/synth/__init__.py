"""The synthetic world: procedural courtyards or furnished rooms, ray-cast to RGB + exact depth, two scans each.

``generate_dataset(cfg, layout, out_root)`` writes ``cfg.scenes`` scenes in the official Map-free or
DSAC* layout (read back with :func:`marepo.datasets.read_scene`). Modules: ``config`` (SynthConfig),
``textures`` (procedural materials), ``world`` (primitives, courtyard builder), ``indoor`` (room
builder, ``synth.world: indoor``; docs/synthetic_world.md), ``raycast`` (renderer), ``trajectory``
(hand-held scans), ``writer`` (layouts, completion markers), ``official`` (the official datasets' exact
trees: the Map-free extraction with train/val/test, 7-Scenes file names).
"""

from marepo.datasets.synth.config import SynthConfig
from marepo.datasets.synth.writer import generate_dataset, generate_scene, scene_id, scenes_to_render

__all__ = ["SynthConfig", "generate_dataset", "generate_scene", "scene_id", "scenes_to_render"]
