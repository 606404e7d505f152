"""What Blender reads from `.vdb` files, as JSON.

Run in a Python with `bpy` (Blender as a Python module, 4.2 or 4.5 LTS) and NumPy, not in
flowjax's environment: tests/test_vdb_readers.py runs

    $FLOWJAX_BLENDER_PYTHON tests/blender_vdb_check.py REPORT.json FILE.vdb ... \
        --mesh FILE.vdb GRID THRESHOLD --sequence FIRST.vdb FRAME

Each file is imported as a Volume object (as File > Import > OpenVDB does: a volume
datablock with the file path), and the report holds its grids (name, data type,
channels, index-to-object matrix, what `load()` returns and `is_loaded` after it) and
its bounding box in world units. `--mesh` runs
Blender's Volume to Mesh (the modifier, on a mesh object that points at the volume) on
one grid at a threshold and reports the mesh's vertices in world units. `--sequence`
imports a numbered sequence from its first file and reports the file Blender loads at
scene frame FRAME. It asserts nothing: the test compares the report with what it knows.
"""

import argparse
import base64
import json

import bpy
import numpy as np


def encode(a) -> dict:
    a = np.ascontiguousarray(a)
    return {"dtype": a.dtype.str, "shape": list(a.shape), "b64": base64.b64encode(a).decode()}


def volume_object(path: str, name: str):
    vol = bpy.data.volumes.new(name)
    vol.filepath = path
    ob = bpy.data.objects.new(name, vol)
    bpy.context.scene.collection.objects.link(ob)
    return ob


def grids(ob) -> dict:
    vol = ob.data
    ok = vol.grids.load()
    out = {"loaded": bool(ok), "error": vol.grids.error_message, "grids": {}}
    for g in vol.grids:
        loaded = g.load()
        out["grids"][g.name] = {
            "load": bool(loaded),
            "data_type": g.data_type,
            "channels": g.channels,
            "is_loaded": g.is_loaded,
            "matrix_object": [list(r) for r in g.matrix_object],
        }
    bpy.context.evaluated_depsgraph_get().update()
    m = np.array(ob.matrix_world)
    corners = np.array([tuple(c) for c in ob.bound_box])
    world = corners @ m[:3, :3].T + m[:3, 3]
    out["bounds"] = [world.min(0).tolist(), world.max(0).tolist()]
    return out


def volume_to_mesh(ob, grid: str, threshold: float) -> dict:
    me = bpy.data.meshes.new("volume_to_mesh")
    mo = bpy.data.objects.new("volume_to_mesh", me)
    bpy.context.scene.collection.objects.link(mo)
    mod = mo.modifiers.new("volume_to_mesh", "VOLUME_TO_MESH")
    mod.object = ob
    mod.grid_name = grid
    mod.threshold = threshold
    mod.resolution_mode = "GRID"
    mod.adaptivity = 0.0
    dg = bpy.context.evaluated_depsgraph_get()
    dg.update()
    ev = mo.evaluated_get(dg)
    mesh = ev.to_mesh()
    co = np.zeros(len(mesh.vertices) * 3, np.float32)
    mesh.vertices.foreach_get("co", co)
    ev.to_mesh_clear()
    m = np.array(mo.matrix_world)
    co = co.reshape(-1, 3).astype(np.float64) @ m[:3, :3].T + m[:3, 3]
    return {"grid": grid, "threshold": threshold, "vertices": encode(co)}


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("report")
    p.add_argument("files", nargs="*")
    p.add_argument("--mesh", nargs=3, action="append", default=[])
    p.add_argument("--sequence", nargs=2)
    args = p.parse_args()
    bpy.ops.wm.read_factory_settings(use_empty=True)
    report = {
        "blender": bpy.app.version_string,
        "version": list(bpy.app.version),
        "files": {},
        "meshes": [],
        "sequence": None,
    }
    objects = {}
    for i, f in enumerate(args.files):
        objects[f] = volume_object(f, f"vdb{i}")
        report["files"][f] = grids(objects[f])
    for f, grid, threshold in args.mesh:
        ob = objects.get(f) or volume_object(f, "mesh_source")
        report["meshes"].append({"file": f, **volume_to_mesh(ob, grid, float(threshold))})
    if args.sequence:
        first, frame = args.sequence[0], int(args.sequence[1])
        ob = volume_object(first, "sequence")
        vol = ob.data
        vol.is_sequence = True
        # Blender numbers the files from 1 at `frame_start`: scene frame f loads file f.
        vol.frame_start = 1
        vol.frame_duration = frame + 10
        vol.frame_offset = 0
        bpy.context.scene.frame_set(frame)
        dg = bpy.context.evaluated_depsgraph_get()
        dg.update()
        ev = ob.evaluated_get(dg).data
        ev.grids.load()
        report["sequence"] = {
            "frame": frame,
            "file": ev.grids.frame_filepath,
            "grids": sorted(g.name for g in ev.grids),
        }
    with open(args.report, "w") as out:
        json.dump(report, out)


if __name__ == "__main__":
    main()
