"""Artifact formats, one module each: its kind constant, dataclass, writer and reader, and a note on
units, axes and the direction of each transform.  Producers and consumers (the command line, the
service's stages, benches, tests) read and write an artifact only through its module.

- ``character.py``: the dressed character (rigged body + garment layers), CHARACTER_DIR.
"""
