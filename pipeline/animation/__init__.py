"""Animation: motion capture drives the dressed character (paper Sec. 7).

Public surface::

    from pipeline.animation import animate_clip
    from pipeline.formats.animation import save_animation   # ANIM_DIR: the Animation's format
    from pipeline.formats.character import load_character      # CHARACTER_DIR of `station dress`
    from pipeline.synth.character import character_from_subject

    character = character_from_subject(make_subject(1, ["tshirt", "trousers", "skirt", "coat"]))
    anim = animate_clip(character, "walk.bvh", mode="blend")      # Animation: point caches + skeleton
    save_animation(anim, "out/anim")                              # ANIM_DIR with animation.glb

The input is the dressed character (``pipeline.formats.character``: the type and CHARACTER_DIR).
Modules, in the order of the flow: ``skinning`` (the character's skinning matrices), ``garment_weights``
(skin weights for the layers), ``cloth`` (Warp cloth simulation), ``blend`` (Eq. 8, Eq. 9),
``bake`` (the per-frame driver), ``export_gltf``, ``export_usd``.  The Animation artifact (type,
ANIM_DIR writer and reader) is ``pipeline.formats.animation``.
"""

from pipeline.animation.bake import (
    MODES,
    WEIGHTINGS,
    animate,
    animate_clip,
    resample_motion,
)
from pipeline.animation.cloth import PRESETS, ClothParams, SimSettings, cloth_params

__all__ = [
    "MODES",
    "PRESETS",
    "WEIGHTINGS",
    "ClothParams",
    "SimSettings",
    "animate",
    "animate_clip",
    "cloth_params",
    "resample_motion",
]
