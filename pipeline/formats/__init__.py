"""Artifact formats, one module each: its kind constant, dataclass, writer and reader, and a note on
units, axes and the direction of each transform.  Producers and consumers (the command line, the
service's stages, benches, tests) read and write an artifact only through its module.

- ``rotation.py``: a Rotation (one turn of frames, its camera model and pose), and plain folders.
- ``calibration.py``: the turntable axis calibration document.
- ``body.py``: the fitted, rigged body, BODY_DIR (and a refused fit's attempt).
- ``garment_layer.py``: one garment layer, LAYER_DIR.
- ``character.py``: the dressed character (rigged body + garment layers), CHARACTER_DIR.
- ``animation.py``: a baked animation (skeleton per frame, body skin, garment point caches), ANIM_DIR.
"""
