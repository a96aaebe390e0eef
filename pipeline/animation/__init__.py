"""Animation: motion capture drives the dressed character (paper Sec. 7).

Public surface::

    from pipeline.animation import Character, load_character, character_from_subject, animate_clip

    character = character_from_subject(make_subject(1, ["tshirt", "trousers", "skirt", "coat"]))
    anim = animate_clip(character, "walk.bvh", mode="blend")      # Animation: point caches + skeleton
    save_animation(anim, "out/anim")                              # ANIM_DIR with animation.glb

Modules, in the order of the flow: ``character`` (input and CHARACTER_DIR), ``garment_weights``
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
from pipeline.animation.character import (
    Character,
    Layer,
    character_from_subject,
    load_character,
    save_character,
)
from pipeline.animation.cloth import PRESETS, ClothParams, SimSettings, cloth_params

__all__ = [
    "MODES",
    "PRESETS",
    "WEIGHTINGS",
    "AnimatedLayer",
    "Animation",
    "Character",
    "ClothParams",
    "Layer",
    "SimSettings",
    "animate",
    "animate_clip",
    "character_from_subject",
    "cloth_params",
    "load_animation",
    "load_character",
    "resample_motion",
    "save_animation",
    "save_character",
]
