"""Import a `flowjax render` folder into Blender: the USD file (particles with their
velocities and ids, meshes, the camera), the frame rate and range from `render.json`,
and a compositor graph on the EXR sequences.

`flowjax render` writes this file into every render folder as `blender_import.py`. It
needs Blender 4.2 LTS or later and nothing but `bpy` and the standard library. Three
ways to use it:

- From a shell: `blender --python OUT/blender_import.py` imports OUT, the folder the
  script is in. After `--`: another folder, `--save FILE.blend` to save the result (with
  `blender -b` for no window), `--no-compositor` to leave the compositor alone.
- In Blender: open the file in the Text Editor and press Run Script.
- As an add-on: Edit > Preferences > Add-ons > Install from Disk, this file; then
  File > Import > flowjax render (render.json).

From Blender's Python, with this file imported as a module: `import_render(folder)`.

Everything goes into a new scene named after the flowjax scene, so nothing already
open is changed:

- The USD file through Blender's USD importer: particles as a point cloud with the
  attributes `velocity` and `id`, meshes, and the camera, which becomes the scene's
  camera (36 mm horizontal sensor). At the size the file's `metersPerUnit` says, in
  Blender's metres, in every version: Blender 4.5's importer scales the root objects by
  it itself (*Apply Unit Conversion Scale*), Blender 4.2's ignores it, so there the
  import is scaled by `render.json`'s `usd.meters_per_unit` and the camera's clipping
  distances with it, as 4.5 does. A geometry-nodes modifier gives the points a
  material, `flowjax particles`, and a `speed` attribute for shaders (the USD cache
  modifier drops material slots, and shaders cannot read `velocity` in Cycles).
- `scene.render.fps` and `fps_base` from `render.json`'s `fps` (or `1 / dt`), because
  Blender keeps its own frame rate whatever the USD file says.
- The frame range: `render.json`'s `start_frame` (else the USD file's first time code)
  and `frames`, the frames after the first.
- The compositor, when the folder has them: `renders/` (with `Depth`) and `motion/`
  (with Blender's `Vector` pass) as image sequences, frame `k` of the animation at
  scene frame `start + k` whatever the files' first number, into a Vector Blur node,
  then Composite and Viewer. There is no Render Layers node, so F12 composites
  flowjax's frames without rendering the scene; to render the imported scene instead,
  turn off Output Properties > Post Processing > Compositing.
"""

import json
import re
import sys
from pathlib import Path

import bpy

bl_info = {
    "name": "flowjax render import",
    "author": "flowjax",
    "version": (0, 1, 0),
    "blender": (4, 2, 0),
    "location": "File > Import > flowjax render (render.json)",
    "description": "Import a flowjax render folder: USD, frame rate and range, EXR compositing",
    "category": "Import-Export",
}

_NUMBERED = re.compile(r"(\d+)\.exr$")
_USD_SUFFIXES = (".usd", ".usda", ".usdc")


def read_render_json(folder) -> dict:
    """`render.json` of a render folder, as a dict."""
    path = Path(folder) / "render.json"
    if not path.is_file():
        raise FileNotFoundError(f"flowjax: no render.json in {folder}: not a flowjax render folder")
    return json.loads(path.read_text())


def exr_sequence(folder) -> tuple[list[Path], int] | None:
    """The numbered `.exr` files of `folder` in frame order, and the first number; `None`
    when there are none."""
    numbered = []
    for path in Path(folder).glob("*.exr"):
        match = _NUMBERED.search(path.name)
        if match:
            numbered.append((int(match.group(1)), path))
    if not numbered:
        return None
    numbered.sort()
    return [p for _, p in numbered], numbered[0][0]


def blender_fps(fps: float) -> tuple[int, float]:
    """Blender's `(fps, fps_base)` for a frame rate: `fps / fps_base` is the rate, exactly
    where a small whole `fps_base` gives it (`(25, 2.0)` for 12.5; Blender stores
    `fps_base` in single precision), else as Blender's presets do (`(30, 1.001)` for
    29.97)."""
    for base in range(1, 11):
        n = round(fps * base)
        if n >= 1 and abs(n - fps * base) < 1e-9 * n:
            return n, float(base)
    n = max(1, round(fps))
    return n, n / fps


def _usd_file(folder: Path, info: dict) -> Path | None:
    # render.json lists the paths as written; the folder may have moved since.
    for name in info.get("files", []):
        path = folder / Path(name).name
        if path.suffix in _USD_SUFFIXES and path.is_file():
            return path
    found = sorted(p for p in folder.iterdir() if p.suffix in _USD_SUFFIXES)
    return found[0] if found else None


def usd_import_scale(info: dict) -> tuple[dict, float]:
    """The keywords for `bpy.ops.wm.usd_import` that put the file's geometry at its
    size in metres, and the factor left for the camera's clipping distances.

    An importer with `apply_unit_conversion_scale` (Blender 4.5) reads the stage's
    `metersPerUnit` and scales the root objects and the clipping distances by it. Blender
    4.2's has only `scale`, which scales the root objects but not the clipping
    distances, and ignores `metersPerUnit`: there the factor is `render.json`'s
    `usd.meters_per_unit` (1 when a folder does not record it)."""
    options = bpy.ops.wm.usd_import.get_rna_type().properties.keys()
    if "apply_unit_conversion_scale" in options:
        return {"apply_unit_conversion_scale": True, "scale": 1.0}, 1.0
    meters = float((info.get("usd") or {}).get("meters_per_unit", 1.0))
    return {"scale": meters}, meters


def particle_material(ob):
    """Give a point cloud imported from USD a material, `flowjax particles`, and a
    `speed` attribute (`|velocity|`) that shaders can read, with a geometry-nodes
    modifier after the USD cache modifier. That modifier replaces the points every frame
    and drops their material slots, and Cycles keeps `velocity` for motion blur, out of
    the shaders' reach (an Attribute node reads zero). **Returns:** the material."""
    material = bpy.data.materials.new("flowjax particles")
    material.use_nodes = True
    group = bpy.data.node_groups.new("flowjax particles", "GeometryNodeTree")
    group.interface.new_socket("Geometry", in_out="INPUT", socket_type="NodeSocketGeometry")
    group.interface.new_socket("Geometry", in_out="OUTPUT", socket_type="NodeSocketGeometry")
    nodes, links = group.nodes, group.links
    source = nodes.new("NodeGroupInput")
    velocity = nodes.new("GeometryNodeInputNamedAttribute")
    velocity.data_type = "FLOAT_VECTOR"
    velocity.inputs["Name"].default_value = "velocity"
    length = nodes.new("ShaderNodeVectorMath")
    length.operation = "LENGTH"
    store = nodes.new("GeometryNodeStoreNamedAttribute")
    store.data_type, store.domain = "FLOAT", "POINT"
    store.inputs["Name"].default_value = "speed"
    setter = nodes.new("GeometryNodeSetMaterial")
    setter.inputs["Material"].default_value = material
    sink = nodes.new("NodeGroupOutput")
    links.new(velocity.outputs["Attribute"], length.inputs[0])
    links.new(source.outputs[0], store.inputs["Geometry"])
    links.new(length.outputs["Value"], store.inputs["Value"])
    links.new(store.outputs["Geometry"], setter.inputs["Geometry"])
    links.new(setter.outputs["Geometry"], sink.inputs[0])
    for x, node in enumerate((source, velocity, length, store, setter, sink)):
        node.location = (200 * x - 600, 0)
    modifier = ob.modifiers.new("flowjax particles", "NODES")
    modifier.node_group = group
    return material


def _socket(sockets, *names):
    # Socket names differ between Blender versions and between single- and multilayer
    # images (Image or Combined; Z or Depth).
    for name in names:
        s = sockets.get(name)
        if s is not None and s.enabled:
            return s
    return None


def _image_node(tree, sequence, name: str, first_frame: int, x: float, y: float):
    files, number = sequence
    image = bpy.data.images.load(str(files[0]))
    image.source = "SEQUENCE"
    image.name = name
    node = tree.nodes.new("CompositorNodeImage")
    node.name = node.label = name
    node.image = image
    # Frame k of the animation (scene frame first_frame + k) shows file number
    # `number + k`: Blender shows file `(frame - frame_start + 1) + frame_offset`.
    node.frame_duration = len(files)
    node.frame_start = first_frame
    node.frame_offset = number - 1
    node.location = (x, y)
    return node


def build_compositor(scene, renders, motion, first_frame: int):
    """Compositor nodes on a scene: the `renders` and `motion` sequences (as
    `exr_sequence` returns them, or `None`) into a Vector Blur node, then Composite and
    Viewer. **Returns:** the node tree."""
    scene.use_nodes = True
    scene.render.use_compositing = True
    tree = scene.node_tree
    tree.nodes.clear()
    links = tree.links
    color = blur = None
    if renders is not None:
        node = _image_node(tree, renders, "flowjax renders", first_frame, -500, 200)
        color = _socket(node.outputs, "Combined", "Image")
        depth = _socket(node.outputs, "Depth", "Z")
    if motion is not None:
        node = _image_node(tree, motion, "flowjax motion", first_frame, -500, -200)
        node.image.colorspace_settings.is_data = True
        vector = _socket(node.outputs, "Vector")
        if color is None:
            color, depth = _socket(node.outputs, "Combined", "Image"), None
        if vector is not None and depth is not None:
            blur = tree.nodes.new("CompositorNodeVecBlur")
            blur.location = (-100, 100)
            links.new(color, blur.inputs[0])
            links.new(depth, _socket(blur.inputs, "Z", "Depth"))
            links.new(vector, _socket(blur.inputs, "Speed"))
            color = blur.outputs[0]
    composite = tree.nodes.new("CompositorNodeComposite")
    composite.location = (200, 100)
    viewer = tree.nodes.new("CompositorNodeViewer")
    viewer.location = (200, -100)
    if color is not None:
        links.new(color, composite.inputs[0])
        links.new(color, viewer.inputs[0])
    return tree


def import_render(folder, *, scene_name: str | None = None, compositor: bool = True):
    """Import a `flowjax render` output folder (or its `render.json`) into a new scene.

    **Arguments:**

    - `folder`: the render folder, or a file in it.
    - `scene_name`: the new scene's name (default: the flowjax scene file's name).
    - `compositor`: build the compositor graph on the EXR sequences.

    **Returns:** the new `bpy.types.Scene`, which is also the window's scene.
    """
    folder = Path(bpy.path.abspath(str(folder)))
    if folder.is_file():
        folder = folder.parent
    info = read_render_json(folder)
    name = scene_name or Path(info.get("scene") or folder.name).stem
    scene = bpy.data.scenes.new(name)
    # Show it (`blender --python` may run before a window is the context's).
    windows = bpy.context.window_manager.windows
    window = bpy.context.window or (windows[0] if len(windows) else None)
    if window is not None:
        window.scene = scene
    usd = _usd_file(folder, info)
    clip_scale = 1.0
    if usd is not None:
        units, clip_scale = usd_import_scale(info)
        with bpy.context.temp_override(scene=scene, view_layer=scene.view_layers[0]):
            bpy.ops.wm.usd_import(
                filepath=str(usd),
                set_frame_range=True,
                import_cameras=True,
                import_meshes=True,
                import_points=True,
                create_collection=False,
                **units,
            )
    renders = exr_sequence(folder / "renders")
    motion = exr_sequence(folder / "motion")

    fps = info.get("fps") or (1.0 / info["dt"] if info.get("dt") else None)
    if fps:
        scene.render.fps, scene.render.fps_base = blender_fps(float(fps))
    first = info.get("start_frame")
    if first is None:
        sequence = renders or motion
        # The USD importer has set the range to the file's time codes.
        first = scene.frame_start if usd is not None or sequence is None else sequence[1]
    first = int(first)
    frames = info.get("frames")
    if frames is None:
        sequence = renders or motion
        frames = len(sequence[0]) - 1 if sequence else scene.frame_end - scene.frame_start
    scene.frame_start = first
    scene.frame_end = first + int(frames)
    scene.frame_current = first

    for ob in scene.objects:
        if ob.type == "POINTCLOUD":
            particle_material(ob)
    cameras = [o for o in scene.objects if o.type == "CAMERA"]
    if cameras:
        scene.camera = cameras[0]
        # flowjax's aperture is 36 mm wide whatever the image's shape.
        cameras[0].data.sensor_fit = "HORIZONTAL"
        if clip_scale != 1.0:
            for cam in cameras:
                cam.data.clip_start *= clip_scale
                cam.data.clip_end *= clip_scale
    if info.get("resolution"):
        scene.render.resolution_x, scene.render.resolution_y = map(int, info["resolution"])
        scene.render.resolution_percentage = 100
    if compositor and (renders or motion):
        build_compositor(scene, renders, motion, first)
    scene.frame_set(first)
    return scene


class ImportFlowjaxRender(bpy.types.Operator):
    """Import a flowjax render folder (pick its render.json)"""

    bl_idname = "import_scene.flowjax_render"
    bl_label = "Import flowjax render"
    bl_options = {"REGISTER", "UNDO"}

    filepath: bpy.props.StringProperty(subtype="FILE_PATH")
    filter_glob: bpy.props.StringProperty(default="*.json", options={"HIDDEN"})
    compositor: bpy.props.BoolProperty(
        name="Compositor",
        description="Composite the EXR renders with Vector Blur from the motion vectors",
        default=True,
    )

    def invoke(self, context, event):
        context.window_manager.fileselect_add(self)
        return {"RUNNING_MODAL"}

    def execute(self, context):
        try:
            scene = import_render(self.filepath, compositor=self.compositor)
        except (OSError, ValueError, KeyError, RuntimeError) as e:
            self.report({"ERROR"}, str(e))
            return {"CANCELLED"}
        self.report({"INFO"}, f"flowjax: imported {self.filepath} as scene {scene.name!r}")
        return {"FINISHED"}


def _menu(self, context):
    self.layout.operator(ImportFlowjaxRender.bl_idname, text="flowjax render (render.json)")


def register():
    bpy.utils.register_class(ImportFlowjaxRender)
    bpy.types.TOPBAR_MT_file_import.append(_menu)


def unregister():
    bpy.types.TOPBAR_MT_file_import.remove(_menu)
    bpy.utils.unregister_class(ImportFlowjaxRender)


def _script_folder() -> Path | None:
    # `blender --python FILE` sets __file__; the Text Editor runs a text block whose
    # file is known to Blender instead.
    candidates = [Path(globals().get("__file__") or "")]
    space = getattr(bpy.context, "space_data", None)
    text = getattr(space, "text", None)
    texts = [t for t in [text, *bpy.data.texts] if t is not None and t.filepath]
    candidates += [Path(bpy.path.abspath(t.filepath)) for t in texts]
    for path in candidates:
        if path.name and (path.parent / "render.json").is_file():
            return path.parent
    return None


def main(argv: list[str]) -> None:
    """`blender --python blender_import.py [-- [FOLDER] [--save FILE.blend]
    [--no-compositor]]`."""
    args = argv[argv.index("--") + 1 :] if "--" in argv else []
    save = None
    if "--save" in args:
        i = args.index("--save")
        if i + 1 == len(args):
            raise SystemExit("flowjax: --save needs a file name, FILE.blend")
        save = args[i + 1]
        del args[i : i + 2]
    compositor = "--no-compositor" not in args
    args = [a for a in args if a != "--no-compositor"]
    folder = Path(args[0]) if args else _script_folder()
    if folder is None:
        register()
        print("flowjax: no render.json beside this script; use File > Import > flowjax render")
        return
    scene = import_render(folder, compositor=compositor)
    print(f"flowjax: imported {folder} as scene {scene.name!r}")
    if save:
        bpy.ops.wm.save_as_mainfile(filepath=str(Path(save).resolve()))
        print(f"flowjax: saved {save}")


if __name__ == "__main__":
    main(sys.argv)
