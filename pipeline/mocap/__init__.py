"""Motion capture: BVH import (``bvh``), joint mapping by the skeleton's structure (``structure``) and
retargeting onto the body model's skeleton (``retarget``).

Public surface::

    from pipeline.mocap import read_bvh, retarget, BVHError, RetargetError

    clip = read_bvh("walk.bvh")          # Clip: joints, channels, frames in file units and axes
    motion = retarget(clip, BodyModel.load())   # Motion: (F, J, 3) body-model poses + root path
"""

from pipeline.mocap.bvh import (
    BVHError,
    Clip,
    ClipFrame,
    ClipKinematics,
    detect_frame,
    forward_kinematics,
    format_bvh,
    parse_bvh,
    read_bvh,
)
from pipeline.mocap.retarget import JointMapping, Motion, RetargetError, load_mapping_file, map_joints, retarget
from pipeline.mocap.structure import NotHumanoid, StructureMatch, match_structure

__all__ = [
    "BVHError",
    "Clip",
    "ClipFrame",
    "ClipKinematics",
    "JointMapping",
    "Motion",
    "NotHumanoid",
    "RetargetError",
    "StructureMatch",
    "detect_frame",
    "format_bvh",
    "forward_kinematics",
    "load_mapping_file",
    "map_joints",
    "match_structure",
    "parse_bvh",
    "read_bvh",
    "retarget",
]
