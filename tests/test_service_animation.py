"""Animation through a real `station serve` (uvicorn on a loopback port, a real SQLite file, the
Huey SQLite queue and its embedded worker process), driven only through HTTP: the clips on offer
(the real clips in ``../shared/data/mocap/``), BVH uploads and their refusals, the ``animate`` job
in the three modes on a dressed character (progress, artifact, glTF download), idempotency, and the
errors (no character yet, unknown clip, roles).

The character is a virtual subject's exact t-shirt (:func:`station.bench.harness.virtual_character`,
what ``station character`` writes) recorded as the session's dressed character: the scan-to-character
path is tested in test_service_review.py, and the web end-to-end test animates the character it
scanned.  The clip is cut to 1 s so a bake of the three modes takes seconds.
"""

from __future__ import annotations

import json
import struct
from pathlib import Path

import pytest

from station.bench.harness import FAST, serve_for_tests, virtual_character, wait_for

MOCAP = Path(__file__).resolve().parents[2] / "shared" / "data" / "mocap"
WALK = MOCAP / "games105_walk60.bvh"
CLIP_LIMIT = 1 << 20
STATE: dict = {}

pytestmark = pytest.mark.skipif(not WALK.exists(), reason=f"the shared motion clips are not at {MOCAP}")


@pytest.fixture(scope="module")
def station(tmp_path_factory):
    d = tmp_path_factory.mktemp("animation-station")
    # No devices: nothing here captures, and the virtual camera's subject need not be built.
    settings = {
        **FAST,
        "data_dir": d / "data",
        "devices": False,
        "job_lease_seconds": 30.0,
        "max_clip_bytes": CLIP_LIMIT,
        "mocap_dir": MOCAP,
    }
    STATE.update(virtual_character(settings, name="dressed subject", layers=("tshirt",)), data_dir=d / "data")
    yield from serve_for_tests(settings, d)


def _wait_job(api, job_id: int, seen: list | None = None, timeout: float = 300.0) -> dict:
    def done():
        j = api.get(f"/jobs/{job_id}").json()
        if seen is not None:
            seen.append((j["state"], j["progress"], j["message"]))
        return j if j["state"] in ("succeeded", "failed", "cancelled") else None

    return wait_for(done, timeout, f"job {job_id}", interval=0.1)


def _glb_json(data: bytes) -> dict:
    """The JSON chunk of a GLB (glTF 2.0 binary container: 12-byte header, then chunks)."""
    magic, version, length = struct.unpack_from("<4sII", data, 0)
    assert magic == b"glTF" and version == 2 and length == len(data)
    n, kind = struct.unpack_from("<I4s", data, 12)
    assert kind == b"JSON"
    return json.loads(data[20 : 20 + n])


def test_clips_on_offer(api):
    """The library is the shared folder's three real clips, with what they hold."""
    sid = STATE["session_id"]
    clips = {c["id"]: c for c in api.get(f"/sessions/{sid}/clips").json()["items"]}
    assert {"cmu_01_01.bvh", "games105_walk60.bvh", "games105_mixamo_motion.bvh"} <= set(clips)
    walk = clips["games105_walk60.bvh"]
    assert (
        walk["source"] == "library"
        and walk["frames"] == 182
        and abs(walk["fps"] - 60) < 0.01
        and walk["joints"] == 20
        and walk["error"] is None
    )
    assert abs(walk["duration_s"] - 181 / 60) < 0.01
    assert api.get("/sessions/999999/clips").status_code == 404


def test_uploads_are_checked_by_the_parser(station, api):
    """A malformed, binary, non-humanoid or too large BVH is refused with the reason; a real one
    is stored and offered."""
    sid = STATE["session_id"]

    def up(data: bytes, name: str = "walk.bvh"):
        return api.post(
            f"/sessions/{sid}/clips",
            params={"name": name},
            content=data,
            headers={"Content-Type": "application/octet-stream"},
        )

    r = up(b"HIERARCHY\nROOT Hips\n{\n  OFFSET 0 0 0\n  CHANNELS 3 Xposition Yposition Wrotation\n}\n")
    assert (
        r.status_code == 422 and "line 5" in r.json()["detail"] and "unknown channel 'Wrotation'" in r.json()["detail"]
    ), r.text
    r = up(b"\x00\x01\x02binary" * 10)
    assert r.status_code == 422 and "not a text file" in r.json()["detail"]
    two = b"HIERARCHY\nROOT Hips\n{\n OFFSET 0 0 0\n CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation\n JOINT Spine\n {\n  OFFSET 0 10 0\n  CHANNELS 3 Zrotation Xrotation Yrotation\n  End Site\n  {\n   OFFSET 0 10 0\n  }\n }\n}\nMOTION\nFrames: 2\nFrame Time: 0.033333\n0 90 0 0 0 0 0 0 0\n0 90 0 0 5 0 0 0 0\n"
    r = up(two, "two.bvh")
    assert (
        r.status_code == 422
        and "not a usable motion clip" in r.json()["detail"]
        and "cannot drive a humanoid" in r.json()["detail"]
    ), r.text
    r = up(b"MOTION\n" + b"0 " * (CLIP_LIMIT // 2 + 10))
    assert r.status_code == 413 and "max_clip_bytes" in r.json()["detail"]
    assert up(b"").status_code == 422
    st, _ = station
    import httpx

    with st.client(None) as anon:
        assert anon.post(f"/sessions/{sid}/clips", content=WALK.read_bytes()).status_code == 401
    reviewer = api.post("/tokens", json={"name": "a reviewer", "role": "reviewer"}).json()["token"]
    STATE["reviewer"] = reviewer
    assert (
        httpx.post(
            f"{st.base}/sessions/{sid}/clips", content=b"x", headers={"Authorization": f"Bearer {reviewer}"}
        ).status_code
        == 403
    )

    r = up(WALK.read_bytes(), "games105_walk60.bvh")
    assert r.status_code == 201, r.text
    clip = r.json()
    assert clip["id"] == f"upload:{clip['artifact_id']}" and clip["source"] == "upload" and clip["frames"] == 182
    again = up(WALK.read_bytes(), "games105_walk60.bvh").json()
    assert again["artifact_id"] == clip["artifact_id"]  # the same bytes stored once
    offered = [c["id"] for c in api.get(f"/sessions/{sid}/clips").json()["items"]]
    assert offered.count(clip["id"]) == 1 and "games105_walk60.bvh" in offered
    STATE["upload"] = clip


def test_refusals_before_anything_is_queued(station, api):
    sid = STATE["session_id"]
    bare = api.post("/sessions", json={"name": "not dressed", "garments": ["tshirt"]}).json()["id"]
    r = api.post(f"/sessions/{bare}/animations", json={"clip": "games105_walk60.bvh"})
    assert (
        r.status_code == 409
        and "no dressed character" in r.json()["detail"]
        and "approve layer(s) 1 first" in r.json()["detail"]
    ), r.text
    r = api.post(f"/sessions/{sid}/animations", json={"clip": "dance.bvh"})
    assert r.status_code == 404 and "games105_walk60.bvh" in r.json()["detail"], r.text  # names what there is
    r = api.post(f"/sessions/{sid}/animations", json={"clip": "upload:999999"})
    assert r.status_code == 404
    r = api.post(f"/sessions/{bare}/animations", json={"clip": STATE["upload"]["id"]})
    assert r.status_code in (404, 409)  # another session's upload is not this session's clip (and it has no character)
    for bad in ({"clip": "../etc/passwd"}, {"clip": "games105_walk60.bvh", "modes": ["lbs", "lbs"]}, {"clip": "games105_walk60.bvh", "modes": ["cloth"]},
                {"clip": "games105_walk60.bvh", "weights": "eq9"}, {"clip": "games105_walk60.bvh", "modes": []}):  # fmt: skip
        assert api.post(f"/sessions/{sid}/animations", json=bad).status_code == 422, bad
    r = api.post(f"/sessions/{sid}/animations", json={"clip": "games105_walk60.bvh", "seconds": 500})
    assert r.status_code == 422 and "animation_max_seconds" in r.json()["detail"]
    st, _ = station
    import httpx

    r = httpx.post(
        f"{st.base}/sessions/{sid}/animations",
        json={"clip": "games105_walk60.bvh"},
        headers={"Authorization": f"Bearer {STATE['reviewer']}"},
    )
    assert r.status_code == 403
    assert api.get("/jobs", params={"kind": "animate"}).json()["items"] == []


def test_animate_in_three_modes(api):
    """1 s of the walk in lbs, physics and blend: one job with progress, one artifact with a
    playable glTF per mode (skinned body with its skeletal animation, the t-shirt as morph targets)."""
    sid = STATE["session_id"]
    r = api.post(f"/sessions/{sid}/animations", json={"clip": "games105_walk60.bvh", "seconds": 1.0})
    assert r.status_code == 202, r.text
    started = r.json()
    job = started["job"]
    assert job["kind"] == "animate" and job["state"] == "queued" and started["character"]["id"] == STATE["artifact_id"]
    assert started["params"] == {
        "modes": ["lbs", "physics", "blend"],
        "seconds": 1.0,
        "weights": "smooth",
        "fps": 30.0,
        "clip_name": "games105_walk60.bvh",
    }
    twin = api.post(
        f"/sessions/{sid}/animations",
        json={"clip": "games105_walk60.bvh", "seconds": 1.0, "modes": ["blend", "physics", "lbs"]},
    ).json()
    assert twin["job"]["id"] == job["id"]  # the same request while it runs: the same job
    seen: list = []
    done = _wait_job(api, job["id"], seen)
    assert done["state"] == "succeeded", done
    progress = [p for s, p, _ in seen if s == "running"]
    messages = {m.split(":")[0] for s, _, m in seen if s == "running"}
    assert progress and max(progress) < 1.0 and progress == sorted(progress), progress
    assert messages & {"lbs", "physics", "blend"}, messages

    a = api.get(f"/artifacts/{done['artifact_id']}").json()
    assert a["kind"] == "animation" and a["layer"] == 1
    meta = a["meta"]
    assert (
        meta["modes"] == ["lbs", "physics", "blend"]
        and meta["frames"] == 31
        and meta["fps"] == 30.0
        and meta["layers"][0]["type"] == "tshirt"
    )
    assert meta["files"] == {m: f"{m}/animation.glb" for m in ("lbs", "physics", "blend")}
    assert {f"{m}/{n}" for m in meta["modes"] for n in ("animation.glb", "animation.json", "animation.npz")} <= {
        f["path"] for f in a["files"]
    }
    for mode in meta["modes"]:
        assert (
            0 <= meta["per_mode"][mode]["penetrating_fraction_max"] <= 1 and meta["per_mode"][mode]["ms_per_frame"] > 0
        )
        r = api.get(f"/artifacts/{a['id']}/files/{mode}/animation.glb")
        assert r.status_code == 200 and r.headers["content-type"] == "model/gltf-binary"
        g = _glb_json(r.content)
        assert g["animations"][0]["name"] == mode
        names = [n["name"] for n in g["nodes"]]
        assert "body" in names and "layer_1_tshirt" in names
        garment = next(m for m in g["meshes"] if m["name"] == "layer_1_tshirt_mesh")
        assert len(garment["primitives"][0]["targets"]) == 30  # one morph target per frame after the first
        doc = api.get(f"/artifacts/{a['id']}/files/{mode}/animation.json").json()
        assert doc["mode"] == mode and doc["frames"] == 31
    listed = api.get(f"/sessions/{sid}/animations").json()["items"]
    assert [x["id"] for x in listed] == [a["id"]] and listed[0]["files"]
    ready = [e for e in api.get("/events/log", params={"session_id": sid, "type": "animation.ready"}).json()["items"]]
    assert [e["data"]["id"] for e in ready] == [a["id"]]
    STATE["animation"] = a


def test_same_inputs_same_artifact(api):
    """Asking again (the same clip, or identical bytes uploaded under the same name) runs a job
    that finds the animation and reuses it; other parameters make a new one."""
    sid = STATE["session_id"]
    a = STATE["animation"]
    for clip in ("games105_walk60.bvh", STATE["upload"]["id"]):
        r = api.post(f"/sessions/{sid}/animations", json={"clip": clip, "seconds": 1.0})
        assert r.status_code == 202, r.text
        j = _wait_job(api, r.json()["job"]["id"])
        assert j["state"] == "succeeded" and j["reused"] and j["artifact_id"] == a["id"], (clip, j)
    r = api.post(f"/sessions/{sid}/animations", json={"clip": "games105_walk60.bvh", "seconds": 0.5, "modes": ["lbs"]})
    j = _wait_job(api, r.json()["job"]["id"])
    assert j["state"] == "succeeded" and not j["reused"] and j["artifact_id"] != a["id"]
    b = api.get(f"/artifacts/{j['artifact_id']}").json()
    assert b["version"] == a["version"] + 1 and b["meta"]["modes"] == ["lbs"] and b["meta"]["frames"] == 16
    assert [x["id"] for x in api.get(f"/sessions/{sid}/animations").json()["items"]] == [b["id"], a["id"]]


def test_the_stage_reads_the_stored_character_folder(station, tmp_path):
    """The artifact folder as the store holds it (flat, content-addressed) is the CHARACTER_DIR the
    animate job reads (``pipeline.formats.character``); a folder that is not one is refused by name."""
    from pipeline.formats.character import load_character

    folder = next((STATE["data_dir"] / "artifacts" / "character").glob("*/*"))
    ch = load_character(folder)
    assert [L.type for L in ch.layers] == ["tshirt"] and len(ch.body.vertices) == len(ch.body.model_vertices)
    with pytest.raises(FileNotFoundError, match="not a character folder"):
        load_character(tmp_path)
