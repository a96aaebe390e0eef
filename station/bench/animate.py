"""``station bench animate``: the five-layer character through each of the three shared clips, and
Blender's cloth on one garment with the same motion as the peer.

Listed in ``station.bench.BENCHMARKS`` (this module's :func:`animate` returns the figures;
``station.bench.run`` prints them as the last line).

Clips: the first ``seconds`` (10) of each of ``cmu_01_01.bvh`` (10 s of its 23), ``games105_walk60.bvh``
(all of its 3 s) and ``games105_mixamo_motion.bvh`` (all of its 4.2 s) in ``../shared/data/mocap/``;
``LAYERSCAN_BENCH_ANIMATE_CLIPS=cmu,walk`` (names ``cmu``, ``walk``, ``mixamo``) runs only those.

Figures, per clip under ``clips`` and over all the clips run at the top level (the slowest clip's
median, the worst clip's quality), wall-clock medians per frame over the clip, warm-up excluded
(``cpu_*`` the process CPU time, which other work on a shared machine disturbs less):

- ``ms_per_frame``: blend mode, all layers (skinning, simulation, Eq. 8, clean-up);
  ``lbs_ms_per_frame``, ``physics_ms_per_frame``: the other two modes;
- ``penetrating_fraction_max``, ``edge_strain_mean``: the blend's quality (``pipeline.animation.bake``);
- ``coat_shoulder_drop_*_m``: how far the coat's shoulders hang below where skinning carries them
  (physics alone and the blend); ``skirt_edge_strain_max_*`` / ``_mean_*``: the skirt's largest
  and mean edge strain, ``skirt_between_legs_strain_max_*`` the largest between the legs
  (``pipeline.animation.bake.between_legs_edges``) in any frame, ``..._median_*`` that largest
  strain in the median frame, skinning alone and the blend; at the top level
  the smallest physics or skinning figure and the largest blend figure over the clips;
- ``host_reference_ms``: :func:`host_reference_ms`, the median of its readings before the first
  clip and after each (per clip: after it), for comparing runs on a shared machine;
- ``blender_ms_per_frame``: Debian's Blender cloth (``blender -b``) simulating one garment (the
  coat) over the animated body (glTF import, Collision modifier) for the first ``peer_frames``
  frames of the first clip's motion, quality = our substeps; ``same_garment_ms_per_frame``: this
  project's physics for that garment alone with the same body motion, in the same run.
"""

from __future__ import annotations

import json
import os
import shutil
import statistics
import subprocess
import tempfile
import time
from pathlib import Path

import numpy as np

MOCAP = Path(__file__).resolve().parents[2] / "shared" / "data" / "mocap"
LAYERS = ["tshirt", "longsleeve", "trousers", "skirt", "coat"]
CLIPS = {"cmu": "cmu_01_01.bvh", "walk": "games105_walk60.bvh", "mixamo": "games105_mixamo_motion.bvh"}

_BLENDER_CLOTH = r"""
import bpy, sys, json, time
import numpy as np
if "bool" not in np.__dict__:
    np.bool = bool  # Debian's Blender 3.4 glTF importer still says np.bool
args = sys.argv[sys.argv.index("--") + 1:]
glb, garment, frames, quality, fps = args[0], args[1], int(args[2]), int(args[3]), int(args[4])
bpy.ops.wm.read_factory_settings(use_empty=True)
scene = bpy.context.scene
scene.render.fps = fps
bpy.ops.import_scene.gltf(filepath=glb)
body = next(o for o in scene.objects if o.type == "MESH")
body.modifiers.new("Collision", "COLLISION")
z = np.load(garment)
v = z["vertices"]
mesh = bpy.data.meshes.new("garment")
mesh.from_pydata([(x, -zz, y) for x, y, zz in v.tolist()], [], z["faces"].tolist())  # +Y up -> Blender's +Z up
obj = bpy.data.objects.new("garment", mesh)
scene.collection.objects.link(obj)
cloth = obj.modifiers.new("Cloth", "CLOTH")
cloth.settings.quality = quality
cloth.settings.mass = float(z["vertex_mass"])
cloth.collision_settings.use_self_collision = False
cloth.point_cache.frame_start = 1
cloth.point_cache.frame_end = frames
scene.frame_start, scene.frame_end = 1, frames
scene.frame_set(1)
times = []
for f in range(2, frames + 1):
    t = time.perf_counter()
    scene.frame_set(f)
    bpy.context.evaluated_depsgraph_get()
    times.append(time.perf_counter() - t)
ev = obj.evaluated_get(bpy.context.evaluated_depsgraph_get())
low = min(p.co.z for p in ev.to_mesh().vertices)
print("\nBLENDER " + json.dumps({"ms": [1000 * t for t in times], "version": bpy.app.version_string, "lowest_z": low}))
"""


def _blender_peer(anim, layer: int, sim_settings, frames: int) -> dict:
    """Blender cloth on ``anim``'s layer ``layer`` (its frame-0 shape) over the animated body."""
    import copy

    from pipeline.animation.export_gltf import write_gltf

    blender = shutil.which("blender")
    if blender is None:
        return {"blender_skipped": "blender is not installed (apt-get install -y blender python3-numpy)"}
    body_only = copy.copy(anim)
    body_only.layers = []
    body_only.joint_transforms = anim.joint_transforms[:frames]
    L = anim.layers[layer]
    v = L.positions[0].astype(np.float64)
    f = L.faces
    area = 0.5 * np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1).sum()
    from pipeline.animation.cloth import cloth_params

    mass = cloth_params(L.type).density * area / len(v)
    with tempfile.TemporaryDirectory(prefix="layerscan-bench-blender-") as tmp:
        tmp = Path(tmp)
        write_gltf(body_only, tmp / "body.glb", normals=False)
        np.savez(tmp / "garment.npz", vertices=v, faces=f, vertex_mass=mass)
        (tmp / "cloth.py").write_text(_BLENDER_CLOTH)
        env = {k: val for k, val in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME", "VIRTUAL_ENV")}
        cmd = [blender, "-b", "--factory-startup", "--python-exit-code", "1", "--python", str(tmp / "cloth.py"), "--",
               str(tmp / "body.glb"), str(tmp / "garment.npz"), str(frames), str(sim_settings.substeps), str(round(sim_settings.fps))]  # fmt: skip
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=3600, env=env, check=False)
    line = next((ln for ln in reversed(proc.stdout.splitlines()) if ln.startswith("BLENDER ")), None)
    if line is None:
        tail = "\n".join((proc.stdout + proc.stderr).strip().splitlines()[-10:])
        return {"blender_error": f"blender exited {proc.returncode}: {tail}"}
    res = json.loads(line[len("BLENDER ") :])
    return {
        "blender_ms_per_frame": statistics.median(res["ms"]),
        "blender_version": res["version"],
        "blender_quality": sim_settings.substeps,
    }


def _same_garment_ms(anim, character, rig, layer: int, settings, frames: int, model) -> float:
    """This project's physics for one layer alone over the same body motion: median ms per frame
    (body skinning for the collider included, as Blender deforms its body too)."""
    from pipeline.animation.bake import Skinner
    from pipeline.animation.cloth import ClothSim

    b = character.body
    J = np.linalg.inv(anim.bind_transforms)
    skin = Skinner(anim.body_vertices, anim.body_skin_indices, anim.body_skin_weights)
    sim = ClothSim([rig.specs[layer]], b.faces, anim.body_positions(0), settings)
    sim.set_state(anim.layers[layer].positions[0])
    sim.set_body(anim.body_positions(0))
    times = []
    for f in range(1, frames):
        t = time.perf_counter()
        body = skin((anim.joint_transforms[f] @ J)[:, :3, :])
        sim.step(body)
        sim.positions()
        times.append(time.perf_counter() - t)
    sim.close()
    return statistics.median(times) * 1000.0


def host_reference_ms(repeats: int = 5) -> float:
    """How fast this host runs one thread now: the median ms of a fixed loop of a million integer
    additions.  A shared machine's speed varies from hour to hour; figures from runs whose
    references differ are compared after scaling by them."""
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        s = 0
        for i in range(1_000_000):
            s += i
        times.append(time.perf_counter() - t)
    return statistics.median(times) * 1000.0


def clips_to_run(names: str | None = None) -> list[str]:
    """The clip names the bench runs: ``names`` (or ``LAYERSCAN_BENCH_ANIMATE_CLIPS``), comma-separated, else all.

    Raises:
        KeyError: a name that is not one of :data:`CLIPS`.
    """
    names = os.environ.get("LAYERSCAN_BENCH_ANIMATE_CLIPS", "") if names is None else names
    picked = [n.strip() for n in names.split(",") if n.strip()]
    unknown = [n for n in picked if n not in CLIPS]
    if unknown:
        raise KeyError(
            f"LAYERSCAN_BENCH_ANIMATE_CLIPS: unknown clip(s) {', '.join(unknown)}; the bench's clips are {', '.join(CLIPS)}"
        )
    return picked or list(CLIPS)


# ---- the scanned characters ------------------------------------------------------------------
# Virtual subjects scanned through the booth for the bench (seed, garments innermost first): the
# three-layer one of the issue and the garment bench's five-layer subject (its layers extract).
SCANNED = {
    "three": (1, ("tshirt", "trousers", "coat")),
    "five": (4, ("tshirt", "trousers", "skirt", "longsleeve", "coat")),
}
# The code a scanned character depends on: a change to any of these files makes a new cache entry.
SCAN_PATH_SOURCES = ("pipeline/synth", "pipeline/fusion.py", "pipeline/formats", "pipeline/calibration.py", "pipeline/body",
                     "pipeline/garments", "pipeline/layering.py", "pipeline/geometry.py", "drivers", "station/virtual_scan.py",
                     "station/capture.py", "station/rig.py", "station/body.py", "station/garments.py")  # fmt: skip


def scan_path_version() -> str:
    """A hash of the scanning path's code and data (:data:`SCAN_PATH_SOURCES`, every file under
    them): the cache key of a scanned character, so a changed fusion or extraction scans anew."""
    import hashlib

    root = Path(__file__).resolve().parents[2]  # the checkout (this file is station/bench/animate.py)
    h = hashlib.sha256()
    for src in SCAN_PATH_SOURCES:
        p = root / src
        if not p.exists():
            raise FileNotFoundError(
                f"scan_path_version: {src} is not in the checkout (SCAN_PATH_SOURCES is out of date)"
            )
        files = sorted(q for q in p.rglob("*") if q.is_file() and "__pycache__" not in q.parts) if p.is_dir() else [p]
        for q in files:
            h.update(str(q.relative_to(root)).encode() + b"\0" + q.read_bytes())
    return h.hexdigest()[:16]


def scan_cache_root() -> Path:
    """Where scanned characters are kept between runs: ``LAYERSCAN_BENCH_ANIMATE_CACHE``, else
    ``layerscan-bench-animate`` in the system's temporary folder."""
    env = os.environ.get("LAYERSCAN_BENCH_ANIMATE_CACHE", "").strip()
    return Path(env) if env else Path(tempfile.gettempdir()) / "layerscan-bench-animate"


def scanned_character(seed: int, garments: tuple[str, ...], model, cache: Path | None = None):
    """A virtual subject scanned through the booth as the service does it: each layer captured
    (simulated turntable, virtual camera) and fused, the naked scan fitted and rigged
    (``station.body.fit_scan_file``), each garment extracted from its scan over the ones below
    (``station.garments.extract_garment_files``), the layers stacked (``dress_files``), read back
    as the animate job reads it (``pipeline.formats.character.load_character``).

    Kept in ``cache / <scan_path_version>-s<seed>-<garments>/``; a folder whose ``character`` is
    complete is read back, not scanned again.  Returns (Character, {"cached": bool, "seconds": s}).
    """
    import shutil

    from pipeline.fusion import write_scan
    from pipeline.synth.subject import make_subject, write_subject
    from station.body import fit_scan_file
    from station.garments import dress_files, extract_garment_files
    from pipeline.formats.character import load_character
    from station.virtual_scan import capture_and_fuse

    root = (cache or scan_cache_root()) / f"{scan_path_version()}-s{seed}-{'-'.join(garments)}"
    t = time.perf_counter()
    cached = (root / "character" / "character.json").exists()
    if not cached:
        shutil.rmtree(root, ignore_errors=True)  # a build cut short
        root.mkdir(parents=True)
        write_subject(make_subject(seed, list(garments), model=model), root / "subject", preview=False)
        for k in range(len(garments) + 1):
            scan = capture_and_fuse(root / "subject", k, root / f"rotation_{k}")
            write_scan(scan, root / f"scan_{k}.ply")
            shutil.rmtree(root / f"rotation_{k}")
            print(
                f"  scanned subject {seed}, layer {k}: {len(scan.vertices)} vertices ({time.perf_counter() - t:.0f} s)",
                flush=True,
            )
        fit_scan_file(root / "scan_0.ply", root / "body", model=model)
        under = []
        for k, name in enumerate(garments, start=1):
            extract_garment_files(root / "body", root / f"scan_{k}.ply", name, under, root / f"layer_{k}", model=model)
            under.append(root / f"layer_{k}")
        dress_files(root / "body", under, root / "character")
    character = load_character(root / "character")
    character.name = f"scanned_subject_{seed}"
    return character, {"cached": cached, "seconds": round(time.perf_counter() - t, 1), "folder": str(root)}


def _clip_figures(runs: dict) -> dict:
    blend, lbs, phys = runs["blend"], runs["lbs"], runs["physics"]

    def layer(a, kind):
        return next(L for L in a.info["metrics"]["layers"] if L["type"] == kind)

    return {
        "frames": blend.n_frames,
        "ms_per_frame": blend.info["timings"]["ms_per_frame_median"],
        "cpu_ms_per_frame": blend.info["timings"]["cpu_ms_per_frame_median"],
        "lbs_ms_per_frame": lbs.info["timings"]["ms_per_frame_median"],
        "physics_ms_per_frame": phys.info["timings"]["ms_per_frame_median"],
        "physics_cpu_ms_per_frame": phys.info["timings"]["cpu_ms_per_frame_median"],
        "penetrating_fraction_max": blend.info["metrics"]["penetrating_fraction_max"],
        "penetrating_fraction_mean": blend.info["metrics"]["penetrating_fraction_mean"],
        "inside_body_raw_fraction_max": blend.info["metrics"]["inside_body_raw_fraction_max"],
        "edge_strain_mean": blend.info["metrics"]["edge_strain_mean"],
        "lbs_penetrating_fraction_max": lbs.info["metrics"]["penetrating_fraction_max"],
        "lbs_edge_strain_mean": lbs.info["metrics"]["edge_strain_mean"],
        "physics_penetrating_fraction_max": phys.info["metrics"]["penetrating_fraction_max"],
        "physics_edge_strain_mean": phys.info["metrics"]["edge_strain_mean"],
        "coat_shoulder_drop_physics_m": layer(phys, "coat")["shoulder_drop_max_m"],
        "coat_shoulder_drop_blend_m": layer(blend, "coat")["shoulder_drop_max_m"],
        "skirt_edge_strain_max_lbs": layer(lbs, "skirt")["edge_strain_max"],
        "skirt_edge_strain_max_blend": layer(blend, "skirt")["edge_strain_max"],
        "skirt_edge_strain_mean_lbs": layer(lbs, "skirt")["edge_strain_mean"],
        "skirt_edge_strain_mean_blend": layer(blend, "skirt")["edge_strain_mean"],
        "skirt_between_legs_strain_max_lbs": layer(lbs, "skirt")["between_legs_strain_max"],
        "skirt_between_legs_strain_max_blend": layer(blend, "skirt")["between_legs_strain_max"],
        "skirt_between_legs_strain_median_lbs": layer(lbs, "skirt")["between_legs_strain_median"],
        "skirt_between_legs_strain_median_blend": layer(blend, "skirt")["between_legs_strain_median"],
        "arm_raise_max_deg": blend.info["timings"]["arm_raise_max_deg"],
    }


def _scanned_figures(clips: list[str], seconds: float, settings, model, arm_raise_exact: float) -> dict:
    """The scanned characters (:data:`SCANNED`, :func:`scanned_character`) through the same clips,
    blend mode: per character and clip, and over them all the slowest median frame, the worst
    penetration (of the render meshes, carried on the sim meshes: what a viewer sees; the sim
    meshes' beside it), the largest mean and 99th-percentile edge strain (on the sim meshes against
    their rest lengths; the render meshes' beside it), and the size of the preview glTF the
    service writes (``write_preview``) per second of animation, on the shortest clip."""
    from pipeline.animation.bake import animate as run
    from pipeline.animation.bake import prepare, resample_motion
    from pipeline.animation.export_gltf import write_preview
    from pipeline.mocap import read_bvh, retarget

    per: dict = {}
    for key, (seed, garments) in SCANNED.items():
        print(f"scanned character {key}: subject {seed}, {', '.join(garments)} ...", flush=True)
        character, built = scanned_character(seed, garments, model)
        t = time.perf_counter()
        rig = prepare(character, model, "smooth")
        row = {"garments": list(garments), "scan": built, "prepare_s": round(time.perf_counter() - t, 1),
               "render_vertices": int(sum(len(L.vertices) for L in character.layers)),
               "cloth_vertices": int(sum(len(L.vertices) for L in rig.sim_layers)),
               "sim_mesh": [{k: m[k] for k in ("type", "render_vertices", "sim_vertices", "remeshed")} | {"sim_quality": m.get("sim_quality")} for m in rig.sim_mesh],
               "clips": {}}  # fmt: skip
        print(
            f"  {row['render_vertices']} render vertices, {row['cloth_vertices']} simulated ({row['prepare_s']} s to prepare)",
            flush=True,
        )
        shortest = None
        for name in clips:
            motion = retarget(read_bvh(MOCAP / CLIPS[name]), model, betas=character.body.betas)
            poses, root = resample_motion(motion.poses, motion.root_translation, motion.fps, settings.fps, seconds)
            a = run(character, poses, root, mode="blend", settings=settings, model=model, rig=rig)
            m, tm = a.info["metrics"], a.info["timings"]
            row["clips"][CLIPS[name]] = c = {
                "frames": a.n_frames, "ms_per_frame": tm["ms_per_frame_median"], "cpu_ms_per_frame": tm["cpu_ms_per_frame_median"],
                "penetrating_fraction_max": m.get("render_penetrating_fraction_max", m["penetrating_fraction_max"]),
                "sim_penetrating_fraction_max": m["penetrating_fraction_max"],
                "edge_strain_mean": m["edge_strain_mean"], "edge_strain_p99": m["edge_strain_p99_max"], "edge_strain_max": m["edge_strain_max"],
                "render_edge_strain_mean": m.get("render_edge_strain_mean", m["edge_strain_mean"]),
                "render_edge_strain_p99": m.get("render_edge_strain_p99_max", m["edge_strain_p99_max"]),
                "arm_raise_max_deg": tm["arm_raise_max_deg"],
            }  # fmt: skip
            print(f"  {CLIPS[name]}: {c['ms_per_frame']:.1f} ms/frame (cpu {c['cpu_ms_per_frame']:.1f}), penetrating <= {100 * c['penetrating_fraction_max']:.2f}% "
                  f"(sim {100 * c['sim_penetrating_fraction_max']:.2f}%), strain mean {100 * c['edge_strain_mean']:.2f}% p99 {100 * c['edge_strain_p99']:.1f}% "
                  f"(render {100 * c['render_edge_strain_mean']:.2f}%, {100 * c['render_edge_strain_p99']:.1f}%)", flush=True)  # fmt: skip
            if shortest is None or a.n_frames < shortest.n_frames:
                shortest = a
        with tempfile.TemporaryDirectory(prefix="layerscan-bench-glb-") as tmp:
            write_preview(shortest, Path(tmp) / "animation.glb", name=character.name)
            size = (Path(tmp) / "animation.glb").stat().st_size
        row["glb_mb_per_second"] = size / 1e6 / ((shortest.n_frames - 1) / shortest.fps)
        print(
            f"  preview glTF {size / 1e6:.1f} MB for {(shortest.n_frames - 1) / shortest.fps:g} s: {row['glb_mb_per_second']:.1f} MB/s",
            flush=True,
        )
        per[key] = row
    rows = [c for r in per.values() for c in r["clips"].values()]
    return {
        "scanned": per,
        "scanned_cloth_vertices": max(r["cloth_vertices"] for r in per.values()),
        "scanned_render_vertices": max(r["render_vertices"] for r in per.values()),
        "scanned_ms_per_frame": max(c["ms_per_frame"] for c in rows),
        "scanned_cpu_ms_per_frame": max(c["cpu_ms_per_frame"] for c in rows),
        "scanned_penetrating_fraction_max": max(c["penetrating_fraction_max"] for c in rows),
        "scanned_sim_penetrating_fraction_max": max(c["sim_penetrating_fraction_max"] for c in rows),
        "scanned_edge_strain_mean": max(c["edge_strain_mean"] for c in rows),
        "scanned_edge_strain_p99": max(c["edge_strain_p99"] for c in rows),
        "scanned_render_edge_strain_mean": max(c["render_edge_strain_mean"] for c in rows),
        "scanned_render_edge_strain_p99": max(c["render_edge_strain_p99"] for c in rows),
        "scanned_glb_mb_per_second": max(r["glb_mb_per_second"] for r in per.values()),
        "arm_raise_max_deg": max([arm_raise_exact] + [c["arm_raise_max_deg"] for c in rows]),
    }


def animate(clips: list[str] | None = None, seconds: float = 10.0, peer_frames: int = 16, seed: int = 1) -> dict:
    """Run the benchmark (see the module docstring) and return its figures."""
    from pipeline.animation import SimSettings
    from pipeline.animation.bake import animate as run
    from pipeline.animation.bake import prepare, resample_motion
    from pipeline.body.model import BodyModel
    from pipeline.mocap import read_bvh, retarget
    from pipeline.synth.character import character_from_subject
    from pipeline.synth.subject import make_subject

    clips = clips_to_run() if clips is None else clips
    model = BodyModel.load()
    t0 = time.perf_counter()
    character = character_from_subject(make_subject(seed, LAYERS, model=model), model)
    print(
        f"character: {', '.join(f'{L.type} ({len(L.vertices)})' for L in character.layers)} in {time.perf_counter() - t0:.1f} s",
        flush=True,
    )
    settings = SimSettings()
    rig = prepare(character, model, "smooth")
    out: dict = {"bench": "animate", "clips": [CLIPS[c] for c in clips], "seconds": seconds, "layers": LAYERS,
                 "cloth_vertices": int(sum(len(L.vertices) for L in character.layers)), "load_average_1min": os.getloadavg()[0]}  # fmt: skip
    per_clip, first_runs = {}, None
    references = [host_reference_ms()]
    for name in clips:
        motion = retarget(read_bvh(MOCAP / CLIPS[name]), model, betas=character.body.betas)
        poses, root = resample_motion(motion.poses, motion.root_translation, motion.fps, settings.fps, seconds)
        print(
            f"clip {CLIPS[name]}: {len(poses)} frames at {settings.fps:g} fps ({(len(poses) - 1) / settings.fps:g} s)",
            flush=True,
        )
        runs = {}
        for mode in ("blend", "lbs", "physics"):
            t = time.perf_counter()
            runs[mode] = a = run(character, poses, root, mode=mode, settings=settings, model=model, rig=rig)
            tm, m = a.info["timings"], a.info["metrics"]
            print(f"  {mode}: {tm['ms_per_frame_median']:.1f} ms/frame (cpu {tm['cpu_ms_per_frame_median']:.1f}), penetrating <= {100 * m['penetrating_fraction_max']:.2f}%, "
                  f"strain mean {100 * m['edge_strain_mean']:.2f}% ({time.perf_counter() - t:.0f} s)", flush=True)  # fmt: skip
        per_clip[CLIPS[name]] = _clip_figures(runs)
        references.append(host_reference_ms())
        per_clip[CLIPS[name]]["host_reference_ms"] = references[-1]
        first_runs = first_runs or runs
    out["per_clip"] = per_clip
    out["host_reference_ms"] = statistics.median(references)
    rows = list(per_clip.values())
    worst = {"ms_per_frame": max, "cpu_ms_per_frame": max, "lbs_ms_per_frame": max, "physics_ms_per_frame": max, "physics_cpu_ms_per_frame": max,
             "penetrating_fraction_max": max, "inside_body_raw_fraction_max": max, "edge_strain_mean": max, "lbs_penetrating_fraction_max": max,
             "physics_penetrating_fraction_max": max, "physics_edge_strain_mean": max, "coat_shoulder_drop_physics_m": min,
             "coat_shoulder_drop_blend_m": max, "skirt_edge_strain_max_lbs": min, "skirt_edge_strain_max_blend": max,
             "skirt_edge_strain_mean_lbs": min, "skirt_edge_strain_mean_blend": max, "skirt_between_legs_strain_max_lbs": min,
             "skirt_between_legs_strain_max_blend": max, "skirt_between_legs_strain_median_lbs": min,
             "skirt_between_legs_strain_median_blend": max, "arm_raise_max_deg": max}  # fmt: skip
    out.update({k: pick(r[k] for r in rows) for k, pick in worst.items()})

    lbs = first_runs["lbs"]
    coat = [L.type for L in character.layers].index("coat")
    frames = min(peer_frames, lbs.n_frames)
    print(
        f"peer: Blender cloth on the coat ({len(character.layers[coat].vertices)} vertices), {frames} frames of {CLIPS[clips[0]]} ...",
        flush=True,
    )
    peer = _blender_peer(lbs, coat, settings, frames)
    out.update(peer)
    out["same_garment_ms_per_frame"] = _same_garment_ms(lbs, character, rig, coat, settings, frames, model)
    if "blender_ms_per_frame" in out:
        out["blender_ratio"] = out["blender_ms_per_frame"] / out["same_garment_ms_per_frame"]
        print(
            f"Blender {out['blender_ms_per_frame']:.0f} ms/frame, ours {out['same_garment_ms_per_frame']:.1f} ms/frame on the same garment: {out['blender_ratio']:.1f}x",
            flush=True,
        )
    out.update(_scanned_figures(clips, seconds, settings, model, out["arm_raise_max_deg"]))
    out["targets"] = {
        "scanned_ms_per_frame<=100": out["scanned_ms_per_frame"] <= 100.0,
        "scanned_penetrating_fraction_max<=0.005": out["scanned_penetrating_fraction_max"] <= 0.005,
        "scanned_edge_strain_mean<=0.05": out["scanned_edge_strain_mean"] <= 0.05,
        "scanned_edge_strain_p99<=0.5": out["scanned_edge_strain_p99"] <= 0.5,
        "arm_raise_max_deg<=5": out["arm_raise_max_deg"] <= 5.0,
        "scanned_glb_mb_per_second<=5": out["scanned_glb_mb_per_second"] <= 5.0,
        "ms_per_frame<=100": out["ms_per_frame"] <= 100.0,
        "blender_ratio>=20": out.get("blender_ratio", 0.0) >= 20.0,
        "penetrating_fraction_max<=0.005": out["penetrating_fraction_max"] <= 0.005,
        "edge_strain_mean<0.05": out["edge_strain_mean"] < 0.05,
    }
    return out
