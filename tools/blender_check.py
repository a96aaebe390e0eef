"""Import a glTF/GLB file in Blender and report what came in, as one JSON line (runs INSIDE Blender).

    blender -b --factory-startup --python tools/blender_check.py -- FILE.glb [--time T --dump OUT.npy]

Prints, as the last line starting with ``{``, a JSON object:

    armatures, bones, meshes, vertices    counts over the imported scene
    bone_names                            the armature's bone names, in Blender's order
    armature_modifier                     every mesh has an Armature modifier whose object is the armature
    vertex_groups_are_joints              the mesh's vertex groups are exactly the skin's joint names
                                          (read from the file's own JSON here, not from Blender)
    missing_vertex_groups                 skin joints without a vertex group
    actions                               names of the imported actions (animations)
    blender_version, importer_version

With ``--time T`` (seconds) the scene is set to that time of the imported animation, and with
``--dump OUT.npy`` the evaluated (deformed) vertices of the first mesh are written as (V, 3) float64,
converted back from Blender's +Z up to glTF's +Y up (x, y, z)_gltf = (x, z, -y)_blender, metres.
Exits 1 (after the JSON line, with "error") when the import fails.

Blender's own Python runs this file, so it uses only the standard library, numpy and bpy.
"""

import json
import struct
import sys


def _glb_json(path):
    """The glTF JSON of a .glb (or .gltf) file, read without Blender."""
    with open(path, "rb") as f:
        data = f.read()
    if data[:4] == b"glTF":
        length, kind = struct.unpack_from("<II", data, 12)
        if kind != 0x4E4F534A:
            raise ValueError("first GLB chunk is not JSON")
        return json.loads(data[20 : 20 + length].decode("utf-8"))
    return json.loads(data.decode("utf-8"))


def _args(argv):
    argv = argv[argv.index("--") + 1 :] if "--" in argv else []
    out = {"file": None, "time": None, "dump": None}
    i = 0
    while i < len(argv):
        if argv[i] == "--time":
            out["time"] = float(argv[i + 1])
            i += 2
        elif argv[i] == "--dump":
            out["dump"] = argv[i + 1]
            i += 2
        else:
            out["file"] = argv[i]
            i += 1
    if out["file"] is None:
        raise SystemExit(
            "usage: blender -b --factory-startup --python blender_check.py -- FILE [--time T --dump OUT.npy]"
        )
    return out


def _numpy_compat():
    """Debian 12's Blender 3.4 glTF importer still uses ``np.bool``, which its numpy 1.24 removed.

    Give the alias back (to the builtin ``bool``, which is what it meant) before importing.
    """
    try:
        import numpy as np
    except ImportError:
        raise RuntimeError(
            "Blender's Python has no numpy, which its glTF importer needs: apt-get install python3-numpy"
        ) from None
    if "bool" not in np.__dict__:
        np.bool = bool


def _emit(report):
    # Blender's own messages may leave a line unfinished on stdout: start ours on a fresh line.
    print("\n" + json.dumps(report), flush=True)


def main():
    import bpy

    args = _args(sys.argv)
    report = {"file": args["file"], "blender_version": bpy.app.version_string}
    try:
        import addon_utils

        for mod in addon_utils.modules():
            if mod.__name__ == "io_scene_gltf2":
                report["importer_version"] = ".".join(str(x) for x in mod.bl_info.get("version", ()))
        _numpy_compat()
        # --factory-startup leaves an empty cube, camera and light: start from an empty scene.
        bpy.ops.wm.read_factory_settings(use_empty=True)
        result = bpy.ops.import_scene.gltf(filepath=args["file"])
        if "FINISHED" not in result:
            raise RuntimeError(f"import_scene.gltf returned {sorted(result)}")
    except Exception as exc:  # report, then fail
        report["error"] = f"{type(exc).__name__}: {exc}"
        _emit(report)
        sys.exit(1)

    objs = list(bpy.context.scene.objects)
    arms = [o for o in objs if o.type == "ARMATURE"]
    meshes = [o for o in objs if o.type == "MESH"]
    gltf = _glb_json(args["file"])
    joint_names = set()
    for skin in gltf.get("skins", []):
        joint_names |= {gltf["nodes"][j].get("name", f"node_{j}") for j in skin["joints"]}

    mods_ok, groups_ok, missing = bool(meshes), bool(meshes), set()
    for me in meshes:
        mods = [m for m in me.modifiers if m.type == "ARMATURE"]
        mods_ok &= any(m.object is not None and m.object in arms for m in mods)
        groups = {g.name for g in me.vertex_groups}
        groups_ok &= groups == joint_names
        missing |= joint_names - groups

    report.update(
        {
            "armatures": len(arms),
            "bones": sum(len(a.data.bones) for a in arms),
            "bone_names": [b.name for a in arms for b in a.data.bones],
            "meshes": len(meshes),
            "vertices": sum(len(m.data.vertices) for m in meshes),
            "armature_modifier": mods_ok,
            "vertex_groups_are_joints": groups_ok,
            "missing_vertex_groups": sorted(missing),
            "actions": [a.name for a in bpy.data.actions],
        }
    )

    if args["dump"]:
        import numpy as np

        scene = bpy.context.scene
        if args["time"] is not None:
            fps = scene.render.fps / scene.render.fps_base
            frame = args["time"] * fps
            scene.frame_set(int(frame // 1), subframe=float(frame % 1))
            report["frame"] = frame
        deps = bpy.context.evaluated_depsgraph_get()
        ev = meshes[0].evaluated_get(deps)
        mesh = ev.to_mesh()
        co = np.empty(len(mesh.vertices) * 3)
        mesh.vertices.foreach_get("co", co)
        co = co.reshape(-1, 3)
        M = np.array(ev.matrix_world)
        world = co @ M[:3, :3].T + M[:3, 3]
        ev.to_mesh_clear()
        np.save(args["dump"], np.stack([world[:, 0], world[:, 2], -world[:, 1]], axis=1))
        report["dumped"] = args["dump"]

    _emit(report)


if __name__ == "__main__":
    main()
