"""Garment layers (Hu et al. 2017, Sec. 6-7.1): align the body inside each new scan, cut out the new
garment, stack the layers.

One module per stage, in the order of the flow (``extract.py`` runs the first four):

- ``align.py``: articulated ICP with the body kept inside the new scan (Eq. 5-6);
- ``templates.py``: per garment type, a rough labelling of the body model's vertices (Fig. 6);
- ``segment.py``: the automatic refinement (offset, colour change, graph cut) and the hem curves;
- ``extract.py``: skin weights, the garment re-posed to the character's rest, its free part;
- ``remesh.py``: the quad paint mesh for corrections and painted labels back on the scan;
- ``layer.py``: Eq. 7 layering of the extracted garments, the free-part split;
- ``skinned.py``: SkinnedSurface, GarmentLayer (save/load); the dressed character they make is
  ``pipeline.formats.character.Character``.
"""
