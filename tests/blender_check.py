"""What Blender and OpenImageIO read from a `flowjax render` folder, as JSON.

Run in a Python with `bpy` (Blender as a Python module, 4.2 or 4.5 LTS), OpenImageIO and
NumPy, not in flowjax's environment (Blender's Python has no JAX): tests/test_blender.py runs

    $FLOWJAX_BLENDER_PYTHON tests/blender_check.py OUT REPORT.json --obj-up Y --picture P.png \
        --units CM_OUT

It imports OUT with the helper `flowjax render` wrote there (`OUT/blender_import.py`), as a
user would, and writes down what Blender made of it: the scene's frame rate, range and
camera; at the first, middle and last frame the points' positions, velocities, ids and
radii and the meshes' world coordinates; the same meshes read from the OBJ and PLY
sequences by Blender's own importers; Depth, colour and Vector of the EXR sequences read
through the compositor (rendered to 32-bit EXR files); every EXR file as OpenImageIO
reads it; and one small Cycles render of the imported scene (`--picture`). `--units`
imports a second folder, whose USD file has other units (`metersPerUnit`), twice: with the
helper and with the USD importer's defaults, and reports where the points, meshes and
camera land in world space. It asserts nothing: the test compares the report with what
flowjax wrote.
"""

import argparse
import base64
import importlib.util
import json
import sys
import tempfile
import time
from pathlib import Path

import bpy
import numpy as np
import OpenImageIO as oiio


def encode(a) -> dict:
    """An array as JSON, exactly: its dtype, shape and bytes (`None`, a missing attribute,
    as `null`)."""
    if a is None:
        return None
    a = np.ascontiguousarray(a)
    return {"dtype": a.dtype.str, "shape": list(a.shape), "b64": base64.b64encode(a).decode()}


def load_helper(out: Path):
    spec = importlib.util.spec_from_file_location("flowjax_blender", out / "blender_import.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def attribute(attrs, name: str, width: int, dtype):
    a = attrs.get(name)
    if a is None:
        return None
    n = len(a.data)
    buf = np.zeros(n * width, dtype)
    key = {3: "vector", 1: "value"}[width]
    a.data.foreach_get(key, buf)
    return buf.reshape(n, width) if width > 1 else buf


def world_vertices(ob, depsgraph) -> np.ndarray:
    ev = ob.evaluated_get(depsgraph)
    mesh = ev.to_mesh()
    co = np.zeros(len(mesh.vertices) * 3, np.float32)
    mesh.vertices.foreach_get("co", co)
    ev.to_mesh_clear()
    m = np.array(ob.matrix_world, np.float64)
    co = co.reshape(-1, 3).astype(np.float64)
    return co @ m[:3, :3].T + m[:3, 3]


def world_scale(ob) -> float:
    """The object's uniform scale in world space (the importers scale uniformly)."""
    m = np.array(ob.matrix_world, np.float64)
    return float(np.cbrt(abs(np.linalg.det(m[:3, :3]))))


def scene_frame(scene, frame: int) -> dict:
    """At scene frame `frame`: the point clouds' attributes (`position` in world space, the
    rest as stored, with the object's `scale`) and the meshes' world vertices."""
    scene.frame_set(frame)
    depsgraph = scene.view_layers[0].depsgraph
    depsgraph.update()
    out = {"points": {}, "meshes": {}}
    for ob in scene.objects:
        if ob.type == "POINTCLOUD":
            attrs = ob.evaluated_get(depsgraph).data.attributes
            m = np.array(ob.matrix_world, np.float64)
            local = attribute(attrs, "position", 3, np.float32).astype(np.float64)
            out["points"][ob.name] = {
                "types": {a.name: [a.data_type, a.domain] for a in attrs},
                "scale": world_scale(ob),
                "position": encode(local @ m[:3, :3].T + m[:3, 3]),
                "velocity": encode(attribute(attrs, "velocity", 3, np.float32)),
                "id": encode(attribute(attrs, "id", 1, np.int32)),
                "radius": encode(attribute(attrs, "radius", 1, np.float32)),
                "speed": encode(attribute(attrs, "speed", 1, np.float32)),
            }
        elif ob.type == "MESH":
            out["meshes"][ob.name] = encode(world_vertices(ob, depsgraph))
    return out


def read_exr_oiio(path: Path) -> list[dict]:
    """Every subimage (part) of an EXR file as OpenImageIO reads it."""
    inp = oiio.ImageInput.open(str(path))
    if inp is None:
        raise OSError(f"OpenImageIO cannot open {path}: {oiio.geterror()}")
    parts = []
    i = 0
    while inp.seek_subimage(i, 0):
        spec = inp.spec()
        pixels = inp.read_image(i, 0, 0, spec.nchannels, "float")
        parts.append(
            {
                "name": spec.getattribute("oiio:subimagename") or "",
                "channels": list(spec.channelnames),
                "formats": [str(spec.channelformat(c)) for c in range(spec.nchannels)],
                "alpha_channel": spec.alpha_channel,
                "z_channel": spec.z_channel,
                "pixels": {n: encode(pixels[..., c]) for c, n in enumerate(spec.channelnames)},
            }
        )
        i += 1
    inp.close()
    return parts


def make_current(scene) -> None:
    # Rendering evaluates the window's scene: another one there renders stale geometry.
    if bpy.context.window is not None:
        bpy.context.window.scene = scene


def composite_read(scene, socket, frame: int, folder: Path, tag: str):
    """`socket` at scene frame `frame`, through the Composite node to a 32-bit EXR file,
    read back with OpenImageIO: `(height, width, 4)`."""
    make_current(scene)
    tree = scene.node_tree
    composite = next(n for n in tree.nodes if n.bl_idname == "CompositorNodeComposite")
    before = [link.from_socket for link in composite.inputs[0].links]
    tree.links.new(socket, composite.inputs[0])
    scene.frame_set(frame)
    path = folder / f"{tag}_{frame}.exr"
    scene.render.filepath = str(path)
    bpy.ops.render.render(write_still=True, scene=scene.name)
    for s in before:
        tree.links.new(s, composite.inputs[0])
    inp = oiio.ImageInput.open(str(path))
    pixels = inp.read_image(0, 0, 0, 4, "float")
    inp.close()
    return pixels


def numbered(folder: Path, suffix: str) -> dict[int, Path]:
    """The files `<name>_<number><suffix>` of a sequence folder, by number."""
    found = {}
    for path in folder.glob(f"*{suffix}"):
        digits = path.stem.rsplit("_", 1)[-1]
        if digits.isdigit():
            found[int(digits)] = path
    return found


def import_meshes(out: Path, frames, start: int, obj_up: str) -> dict:
    """The meshes of `out/meshes/<name>/` read by Blender's OBJ and PLY importers, in a
    scratch scene: world vertices by format, mesh and scene frame."""
    scratch = bpy.data.scenes.new("importers")
    obj_axes = {
        "Y": {"forward_axis": "NEGATIVE_Z", "up_axis": "Y"},  # Blender's defaults
        "Z": {"forward_axis": "Y", "up_axis": "Z"},
    }[obj_up]
    result = {"obj": {}, "ply": {}}
    with bpy.context.temp_override(scene=scratch, view_layer=scratch.view_layers[0]):
        for folder in sorted((out / "meshes").iterdir()) if (out / "meshes").is_dir() else []:
            for fmt in ("obj", "ply"):
                files = numbered(folder, f".{fmt}")
                per_frame = {}
                for frame in frames if files else ():
                    # Frame k of the animation is the k-th file, whatever the first number.
                    path = files.get(min(files) + frame - start)
                    if path is None:
                        continue
                    before = set(scratch.objects)
                    if fmt == "obj":
                        bpy.ops.wm.obj_import(filepath=str(path), **obj_axes)
                    else:
                        bpy.ops.wm.ply_import(filepath=str(path))
                    (ob,) = set(scratch.objects) - before
                    depsgraph = scratch.view_layers[0].depsgraph
                    depsgraph.update()
                    per_frame[str(frame)] = encode(world_vertices(ob, depsgraph))
                if per_frame:
                    result[fmt][folder.name] = per_frame
    bpy.data.scenes.remove(scratch)
    return result


def camera_report(cam) -> dict | None:
    if cam is None:
        return None
    return {
        "name": cam.name,
        "lens": cam.data.lens,
        "sensor_width": cam.data.sensor_width,
        "sensor_fit": cam.data.sensor_fit,
        "clip": [cam.data.clip_start, cam.data.clip_end],
        "matrix_world": [list(row) for row in cam.matrix_world],
    }


def units(folder: Path, helper) -> dict:
    """`folder` imported with the helper, and with the USD importer's defaults (in a
    scene of its own): at the first frame, the points, meshes and camera in world
    space."""
    scene = helper.import_render(folder, compositor=False)
    (usd,) = [p for p in folder.iterdir() if p.suffix in (".usd", ".usda", ".usdc")]
    raw = bpy.data.scenes.new("usd importer defaults")
    with bpy.context.temp_override(scene=raw, view_layer=raw.view_layers[0]):
        bpy.ops.wm.usd_import(filepath=str(usd))
    cameras = [o for o in raw.objects if o.type == "CAMERA"]
    raw.camera = cameras[0] if cameras else None
    out = {}
    for how, sc in (("helper", scene), ("importer", raw)):
        make_current(sc)
        out[how] = {
            "frame": sc.frame_start,
            **scene_frame(sc, sc.frame_start),
            "camera": camera_report(sc.camera),
        }
    return out


def picture(scene, path: Path, scale: int) -> dict:
    """One small Cycles frame (CPU) of the imported scene, the last frame: points
    coloured by speed, a sun and a grey sky. Blender renders the scene itself with the
    compositor off."""
    t = time.perf_counter()
    make_current(scene)
    scene.render.use_compositing = False
    scene.render.engine = "CYCLES"
    scene.cycles.device = "CPU"
    scene.cycles.samples = 16
    scene.cycles.use_adaptive_sampling = False
    scene.cycles.use_denoising = False
    scene.cycles.seed = 0
    scene.render.resolution_percentage = 100 * scale
    scene.render.image_settings.file_format = "PNG"
    scene.render.image_settings.color_mode = "RGB"
    scene.render.image_settings.color_depth = "8"
    scene.render.image_settings.compression = 100
    world = bpy.data.worlds.new("flowjax sky")
    world.use_nodes = True
    world.node_tree.nodes["Background"].inputs["Color"].default_value = (0.35, 0.4, 0.5, 1)
    world.node_tree.nodes["Background"].inputs["Strength"].default_value = 0.6
    scene.world = world
    sun = bpy.data.objects.new("sun", bpy.data.lights.new("sun", "SUN"))
    sun.data.energy = 3.0
    sun.rotation_euler = (0.6, 0.2, 0.8)
    scene.collection.objects.link(sun)
    # The helper's material for the points, coloured by speed.
    (points,) = [ob for ob in scene.objects if ob.type == "POINTCLOUD"]
    setter = points.modifiers["flowjax particles"].node_group.nodes["Set Material"]
    mat = setter.inputs["Material"].default_value
    nodes, links = mat.node_tree.nodes, mat.node_tree.links
    bsdf = nodes["Principled BSDF"]
    attr = nodes.new("ShaderNodeAttribute")
    attr.attribute_name = "speed"  # the helper's, from velocity
    speed = nodes.new("ShaderNodeMapRange")  # 0.4 to 1.9 scene units per second
    speed.inputs["From Min"].default_value = 0.4
    speed.inputs["From Max"].default_value = 1.9
    ramp = nodes.new("ShaderNodeValToRGB")
    stops = ramp.color_ramp.elements
    stops[0].color = (0.05, 0.25, 0.9, 1)
    stops[1].color = (1.0, 0.45, 0.05, 1)
    stops.new(0.5).color = (0.1, 0.8, 0.5, 1)
    links.new(attr.outputs["Fac"], speed.inputs["Value"])
    links.new(speed.outputs["Result"], ramp.inputs["Fac"])
    links.new(ramp.outputs["Color"], bsdf.inputs["Base Color"])
    scene.frame_set(scene.frame_end)
    scene.render.filepath = str(path)
    bpy.ops.render.render(write_still=True, scene=scene.name)
    size = [scene.render.resolution_x * scale, scene.render.resolution_y * scale]
    return {"path": str(path), "size": size, "seconds": time.perf_counter() - t}


def main(argv) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("out", type=Path, help="a flowjax render folder")
    p.add_argument("report", type=Path, help="the JSON report to write")
    p.add_argument("--obj-up", choices=("Y", "Z"), default="Y", help="the OBJ files' up axis")
    p.add_argument("--picture", type=Path, help="a PNG to render with Cycles")
    p.add_argument("--picture-scale", type=int, default=10, help="times the camera's size")
    p.add_argument("--units", type=Path, help="a render folder whose USD has other units")
    args = p.parse_args(argv)
    out = args.out.resolve()
    times = {}
    t0 = time.perf_counter()
    helper = load_helper(out)
    scene = helper.import_render(out)
    times["import"] = time.perf_counter() - t0
    cam = scene.camera
    start, end = scene.frame_start, scene.frame_end
    checked = sorted({start, (start + end) // 2, end})
    report = {
        "blender": bpy.app.version_string,
        "version": list(bpy.app.version),
        "usd_import_options": sorted(bpy.ops.wm.usd_import.get_rna_type().properties.keys()),
        # OpenImageIO 3.0 (the one for bpy 4.5's NumPy 1.26) has no `__version__`.
        "oiio": getattr(oiio, "__version__", None) or oiio.VERSION_STRING,
        "scene": {
            "name": scene.name,
            "fps": scene.render.fps,
            "fps_base": scene.render.fps_base,
            "frame_start": start,
            "frame_end": end,
            "resolution": [scene.render.resolution_x, scene.render.resolution_y],
            "objects": {ob.name: ob.type for ob in scene.objects},
        },
        "camera": camera_report(cam),
        "frames": {},
    }
    t = time.perf_counter()
    for frame in checked:
        report["frames"][str(frame)] = scene_frame(scene, frame)
    times["frames"] = time.perf_counter() - t

    tree = scene.node_tree if scene.use_nodes else None
    if tree is not None:
        report["compositor"] = {
            "nodes": {
                n.name: {
                    "type": n.bl_idname,
                    **(
                        {
                            "outputs": [s.name for s in n.outputs if s.enabled],
                            "frame_start": n.frame_start,
                            "frame_offset": n.frame_offset,
                            "frame_duration": n.frame_duration,
                            "image": n.image.filepath,
                            "image_type": n.image.type,
                        }
                        if n.bl_idname == "CompositorNodeImage"
                        else {}
                    ),
                }
                for n in tree.nodes
            },
            "links": [
                [lk.from_node.name, lk.from_socket.name, lk.to_node.name, lk.to_socket.name]
                for lk in tree.links
            ],
        }
        t = time.perf_counter()
        settings = scene.render.image_settings
        settings.file_format, settings.color_depth = "OPEN_EXR", "32"
        settings.color_mode = "RGBA"
        read = {}
        with tempfile.TemporaryDirectory() as tmp:
            for frame in checked:
                got = {}
                for node_name, outputs in (
                    ("flowjax renders", ("Combined", "Depth")),
                    ("flowjax motion", ("Vector",)),
                    ("Vector Blur", ("Image",)),
                ):
                    node = tree.nodes.get(node_name)
                    for name in outputs if node is not None else ():
                        socket = node.outputs.get(name)
                        if socket is None or not socket.enabled:
                            continue  # the test says which is missing
                        px = composite_read(scene, socket, frame, Path(tmp), f"{node_name}_{name}")
                        got[f"{node_name}/{name}"] = encode(px)
                read[str(frame)] = got
        report["compositor"]["read"] = read
        times["compositor"] = time.perf_counter() - t

    t = time.perf_counter()
    report["importers"] = import_meshes(out, checked, start, args.obj_up)
    times["importers"] = time.perf_counter() - t

    t = time.perf_counter()
    report["oiio_files"] = {
        str(path.relative_to(out)): read_exr_oiio(path)
        for kind in ("renders", "motion", "velocity")
        for path in sorted((out / kind).glob("*.exr"))
    }
    times["oiio"] = time.perf_counter() - t

    # The script's own entry points: `blender --python blender_import.py -- OUT --save
    # F.blend`, and the add-on's File > Import operator.
    t = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        blend = Path(tmp) / "imported.blend"
        n = len(bpy.data.scenes)
        helper.main(["blender", "--", str(out), "--save", str(blend), "--no-compositor"])
        report["main"] = {"new_scenes": len(bpy.data.scenes) - n, "saved": blend.is_file()}
    helper.register()
    n = len(bpy.data.scenes)
    result = bpy.ops.import_scene.flowjax_render(filepath=str(out / "render.json"))
    report["addon"] = {"result": sorted(result), "new_scenes": len(bpy.data.scenes) - n}
    helper.unregister()
    times["entry_points"] = time.perf_counter() - t

    if args.units is not None:
        t = time.perf_counter()
        report["units"] = units(args.units.resolve(), helper)
        times["units"] = time.perf_counter() - t

    if args.picture is not None:
        report["picture"] = picture(scene, args.picture.resolve(), args.picture_scale)
    report["seconds"] = times
    args.report.write_text(json.dumps(report))


if __name__ == "__main__":
    main(sys.argv[1:])
