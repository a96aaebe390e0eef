"""Animation: motion capture drives the dressed character (paper Sec. 7).

Public surface::

    from pipeline.animation import animate_clip, save_animation
    from pipeline.formats.character import load_character      # CHARACTER_DIR of `station dress`
    from pipeline.synth.character import character_from_subject

    character = character_from_subject(make_subject(1, ["tshirt", "trousers", "skirt", "coat"]))
    anim = animate_clip(character, "walk.bvh", mode="blend")      # Animation: point caches + skeleton
    save_animation(anim, "out/anim")                              # ANIM_DIR with animation.glb

The input is the dressed character (``pipeline.formats.character``: the type and CHARACTER_DIR).
Modules, in the order of the flow: ``skinning`` (the character's skinning matrices), ``garment_weights``
(skin weights for the layers), ``cloth`` (Warp cloth simulation), ``blend`` (Eq. 8, Eq. 9),
``bake`` (the per-frame driver and the Animation artifact), ``export_gltf``, ``export_usd``.
"""

from pipeline.animation.bake import (
    MODES,
    WEIGHTINGS,
    AnimatedLayer,
    Animation,
    animate,
    animate_clip,
    load_animation,
    resample_motion,
    save_animation,
)
from pipeline.animation.cloth import PRESETS, ClothParams, SimSettings, cloth_params

__all__ = [
    "MODES",
    "PRESETS",
    "WEIGHTINGS",
    "AnimatedLayer",
    "Animation",
    "ClothParams",
    "SimSettings",
    "animate",
    "animate_clip",
    "cloth_params",
    "load_animation",
    "resample_motion",
    "save_animation",
]
