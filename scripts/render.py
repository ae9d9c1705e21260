"""Run: .venv/bin/python scripts/render.py -- --job job.json  (or: -- --worker, jobs on stdin)

The thin Blender stage of `facegen render`: builds one Cycles scene from a fully resolved
render job (data_schema/render_job.schema.json, written by the Rust side) and writes its
outputs. It decides nothing the job does not say: every path, colour, camera number and
render setting comes from the job.

Axes and units, stated once: the face model is Y-up, looking along +z, in centimetres;
Blender is Z-up in metres. A model point p maps to Blender as
    to_blender(p) = (p.x, -p.z, p.y) / 100
(a rotation of +90 degrees about x, then cm -> m), so the face looks along Blender's -y,
towards the default front view. Every vector this script reports back (probe hits) is
mapped back to model centimetres.

Modes:
- `--job JOB`: render one job, print one JSON result line.
- `--worker`: read job paths from stdin, one per line; render each and print one JSON line
  per job, `{"job": path, "ok": true, "timings": {...}, "probes": [...]}` or
  `{"job": path, "ok": false, "error": "..."}`. Blender starts once for many images. A
  worker exits within a second of the process that started it, even mid-render.
- `--preview`: override the job with 16 samples, no denoising, at most 64 x 64 pixels.
- `--devices TYPE`: list the Cycles devices of backend TYPE (CUDA, OPTIX) this machine
  has, as one result line `{"type": TYPE, "devices": [names], "error": null or why}`;
  `facegen render` asks once before any scene that needs a GPU starts.

Outputs per job (paths in `job["outputs"]`, written under the given temporary names; the
Rust side renames them into place): the RGB image (PNG, 8 bit, the scene's view transform)
and one multilayer EXR (32-bit float, ZIP) with the passes Combined, Depth (Z, metres along
the camera axis), Normal (world, Blender axes), Position (world, Blender axes, metres) and
IndexMA (material pass index = segmentation class id).

Hair: each `job["hair"]` entry is one groom already placed on the posed mesh by the Rust
side (strands file: little-endian float32, N*P*3 point coordinates in model cm, strand by
strand, then N grey flags). It becomes a Curves object (Catmull-Rom strands, radius linear
from root to tip) with a Principled Hair BSDF (Chiang model, melanin parametrisation:
melanin * (1 - grey), melanin redness = the pheomelanin ratio); its material pass index is
the groom's segmentation class, so hair pixels get their class in IndexMA.
"""

import argparse
import json
import math
import os
import sys
import time
import traceback

# The process that started this one, taken before Blender loads (seconds), for watch_parent.
PARENT_PID = os.getppid()

import bpy
import numpy as np
from mathutils import Matrix

CM_TO_M = 0.01


def to_blender(points_cm):
    """Model (Y-up, cm) -> Blender (Z-up, m); points [N, 3]."""
    p = np.asarray(points_cm, dtype=np.float64)
    return np.stack([p[:, 0], -p[:, 2], p[:, 1]], axis=1) * CM_TO_M


def to_model(points_m):
    """Blender (Z-up, m) -> model (Y-up, cm); points [N, 3]."""
    p = np.asarray(points_m, dtype=np.float64)
    return np.stack([p[:, 0], p[:, 2], -p[:, 1]], axis=1) / CM_TO_M


def parse_args():
    argv = sys.argv[sys.argv.index("--") + 1 :] if "--" in sys.argv else []
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    mode = parser.add_mutually_exclusive_group(required=True)
    mode.add_argument("--job", help="render job JSON to render")
    mode.add_argument("--worker", action="store_true", help="read job paths from stdin")
    mode.add_argument("--devices", metavar="TYPE", help="list Cycles devices of a backend")
    parser.add_argument("--preview", action="store_true", help="16 samples, <= 64 px, no denoise")
    return parser.parse_args(argv)


# ----------------------------------------------------------------------------- mesh input


def read_positions(path):
    """Vertex positions [V, 3] of an OBJ (`v` lines) or PLY (ASCII or binary) mesh, in file
    order, as float64."""
    if path.lower().endswith(".obj"):
        rows = []
        with open(path, encoding="utf-8") as f:
            for line in f:
                if line.startswith("v "):
                    rows.append([float(x) for x in line.split()[1:4]])
        return np.asarray(rows, dtype=np.float64)
    return read_ply_positions(path)


PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
    "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}


def read_ply_positions(path):
    with open(path, "rb") as f:
        data = f.read()
    end = data.index(b"end_header")
    end = data.index(b"\n", end) + 1
    header = data[:end].decode("ascii").splitlines()
    fmt, n_vertices, props, in_vertex = None, 0, [], False
    for line in header:
        parts = line.split()
        if not parts:
            continue
        if parts[0] == "format":
            fmt = parts[1]
        elif parts[0] == "element":
            in_vertex = parts[1] == "vertex"
            if in_vertex:
                n_vertices = int(parts[2])
            elif n_vertices == 0:
                raise ValueError(f"{path}: the vertex element must come first")
        elif parts[0] == "property" and in_vertex:
            if parts[1] == "list":
                raise ValueError(f"{path}: list properties on vertices are not supported")
            props.append((parts[2], PLY_TYPES[parts[1]]))
    names = [p[0] for p in props]
    if fmt == "ascii":
        lines = data[end:].decode("ascii").splitlines()[:n_vertices]
        table = np.array([[float(x) for x in ln.split()[: len(props)]] for ln in lines])
        cols = [names.index(c) for c in "xyz"]
        return table[:, cols].astype(np.float64)
    order = "<" if fmt == "binary_little_endian" else ">"
    dtype = np.dtype([(n, order + t) for n, t in props])
    table = np.frombuffer(data, dtype=dtype, count=n_vertices, offset=end)
    return np.stack([table[c].astype(np.float64) for c in "xyz"], axis=1)


_TOPOLOGY_CACHE = {}


def read_topology(path):
    """The per-model topology file (faces, per-face material slot); cached per worker."""
    key = (path, os.path.getmtime(path))
    if key not in _TOPOLOGY_CACHE:
        with open(path, encoding="utf-8") as f:
            topo = json.load(f)
        offsets = np.asarray(topo["face_offsets"], dtype=np.int64)
        corners = np.asarray(topo["face_vertices"], dtype=np.int64)
        _TOPOLOGY_CACHE.clear()
        _TOPOLOGY_CACHE[key] = {
            "n_vertices": int(topo["n_vertices"]),
            "offsets": offsets,
            "corners": corners,
            "face_material": np.asarray(topo["face_material"], dtype=np.int64),
            # Texture coordinates: [T, 2] and one index per face corner (may be empty).
            "uvs": np.asarray(topo.get("uvs") or [], dtype=np.float64).reshape(-1, 2),
            "face_uvs": np.asarray(topo.get("face_uvs") or [], dtype=np.int64),
        }
    return _TOPOLOGY_CACHE[key]


# ----------------------------------------------------------------------------- scene


def set_empty_scene():
    """Removes every object, mesh, material, image and world, keeping the scene."""
    for collection in (bpy.data.objects, bpy.data.meshes, bpy.data.materials,
                       bpy.data.images, bpy.data.worlds, bpy.data.cameras,
                       bpy.data.hair_curves, bpy.data.node_groups):
        for block in list(collection):
            collection.remove(block)
    return bpy.context.scene


def create_face_object(scene, positions_cm, topo, levels, hidden=()):
    """Adds the face mesh, vertex order = the control mesh's; faces with material slot < 0
    (helper layers the job leaves out) or in `hidden` (slots of materials the job marks
    hidden: the eyelash cards when eyelash strands replace them) are skipped. Returns the
    object."""
    offsets, corners, face_mat = topo["offsets"], topo["corners"], topo["face_material"]
    keep = (face_mat >= 0) & ~np.isin(face_mat, list(hidden))
    sizes = np.diff(offsets)
    mesh = bpy.data.meshes.new("face")
    verts = to_blender(positions_cm).astype(np.float32)
    mesh.vertices.add(len(verts))
    mesh.vertices.foreach_set("co", verts.ravel())
    corner_keep = np.repeat(keep, sizes)
    kept_corners = corners[corner_keep]
    kept_sizes = sizes[keep]
    kept_starts = np.concatenate([[0], np.cumsum(kept_sizes)[:-1]])
    mesh.loops.add(len(kept_corners))
    mesh.loops.foreach_set("vertex_index", kept_corners.astype(np.int32))
    mesh.polygons.add(len(kept_sizes))
    mesh.polygons.foreach_set("loop_start", kept_starts.astype(np.int32))
    mesh.polygons.foreach_set("loop_total", kept_sizes.astype(np.int32))
    mesh.polygons.foreach_set("material_index", face_mat[keep].astype(np.int32))
    mesh.polygons.foreach_set("use_smooth", np.ones(len(kept_sizes), dtype=bool))
    if len(topo["face_uvs"]) == len(corners) and len(topo["uvs"]):
        uv = mesh.uv_layers.new(name="UVMap")
        per_loop = topo["uvs"][topo["face_uvs"][corner_keep]].astype(np.float32)
        uv.data.foreach_set("uv", per_loop.ravel())
    mesh.update(calc_edges=True)
    obj = bpy.data.objects.new("face", mesh)
    scene.collection.objects.link(obj)
    mod = obj.modifiers.new("Subdivision", "SUBSURF")
    mod.subdivision_type = "CATMULL_CLARK"
    # Viewport levels = render levels, so the evaluated mesh the probes ray-cast against is
    # the rendered surface.
    mod.levels = levels
    mod.render_levels = levels
    mod.boundary_smooth = "ALL"
    mod.use_limit_surface = False
    mod.uv_smooth = "NONE"
    mod.use_creases = False
    return obj


def create_principled(name, params, pass_index):
    """A Principled BSDF material from a job material entry; returns it."""
    mat = bpy.data.materials.new(name)
    mat.use_nodes = True
    mat.pass_index = pass_index
    nodes = mat.node_tree.nodes
    bsdf = nodes.get("Principled BSDF")
    inputs = bsdf.inputs
    inputs["Base Color"].default_value = (*params["base_color"], 1.0)
    inputs["Roughness"].default_value = params.get("roughness", 0.5)
    if params.get("subsurface_weight", 0.0) > 0.0:
        bsdf.subsurface_method = "RANDOM_WALK_SKIN"
        inputs["Subsurface Weight"].default_value = params["subsurface_weight"]
        inputs["Subsurface Radius"].default_value = params["subsurface_radius_m"]
        inputs["Subsurface Scale"].default_value = params.get("subsurface_scale", 1.0)
    if params.get("transmission_weight", 0.0) > 0.0:
        inputs["Transmission Weight"].default_value = params["transmission_weight"]
    if "ior" in params:
        inputs["IOR"].default_value = params["ior"]
    if params.get("alpha", 1.0) < 1.0:
        inputs["Alpha"].default_value = params["alpha"]
    if params.get("coat_weight", 0.0) > 0.0:
        inputs["Coat Weight"].default_value = params["coat_weight"]
    if params.get("shadow_transparent"):
        # Shadow rays pass straight through (a thin refractive shell would otherwise block
        # all direct light to what lies behind it: caustics are not path traced well).
        out = next(n for n in nodes if n.bl_idname == "ShaderNodeOutputMaterial")
        path = nodes.new("ShaderNodeLightPath")
        clear = nodes.new("ShaderNodeBsdfTransparent")
        mix = nodes.new("ShaderNodeMixShader")
        links = mat.node_tree.links
        links.new(path.outputs["Is Shadow Ray"], mix.inputs["Fac"])
        links.new(bsdf.outputs["BSDF"], mix.inputs[1])
        links.new(clear.outputs["BSDF"], mix.inputs[2])
        links.new(mix.outputs["Shader"], out.inputs["Surface"])
    links = mat.node_tree.links
    if params.get("diffuse_texture"):
        tex = nodes.new("ShaderNodeTexImage")
        tex.image = bpy.data.images.load(params["diffuse_texture"], check_existing=True)
        links.new(tex.outputs["Color"], inputs["Base Color"])
    if params.get("roughness_texture"):
        tex = nodes.new("ShaderNodeTexImage")
        tex.image = bpy.data.images.load(params["roughness_texture"], check_existing=True)
        tex.image.colorspace_settings.name = "Non-Color"
        links.new(tex.outputs["Color"], inputs["Roughness"])
    # Meso- and pore-scale displacement: each map's 0..1 range spans its height (m) about
    # mid-grey, summed; Cycles displaces the subdivided surface and bump-maps the rest.
    heights = [(params.get(k), params.get(k + "_m", 0.0))
               for k in ("displacement_coarse", "displacement_fine")]
    heights = [(p, h) for p, h in heights if p]
    if heights:
        out = next(n for n in nodes if n.bl_idname == "ShaderNodeOutputMaterial")
        total = None
        for path, height in heights:
            tex = nodes.new("ShaderNodeTexImage")
            tex.image = bpy.data.images.load(path, check_existing=True)
            tex.image.colorspace_settings.name = "Non-Color"
            disp = nodes.new("ShaderNodeDisplacement")
            disp.inputs["Midlevel"].default_value = 0.5
            disp.inputs["Scale"].default_value = height
            links.new(tex.outputs["Color"], disp.inputs["Height"])
            if total is None:
                total = disp.outputs["Displacement"]
            else:
                add = nodes.new("ShaderNodeVectorMath")
                add.operation = "ADD"
                links.new(total, add.inputs[0])
                links.new(disp.outputs["Displacement"], add.inputs[1])
                total = add.outputs["Vector"]
        links.new(total, out.inputs["Displacement"])
        mat.displacement_method = "BOTH"
    return mat


def create_materials(obj, materials):
    """One material slot per job material, in slot order."""
    for i, m in enumerate(materials):
        obj.data.materials.append(create_principled(f"{i:02d}.{m['name']}", m, m["class_id"]))


def create_hair_material(name, params, class_id):
    """Principled Hair BSDF (CHIANG, MELANIN). Unpigmented fibres: the per-strand `grey`
    attribute (0 or 1) scales the melanin to zero."""
    mat = bpy.data.materials.new(name)
    mat.use_nodes = True
    mat.pass_index = class_id
    nodes, links = mat.node_tree.nodes, mat.node_tree.links
    for node in list(nodes):
        nodes.remove(node)
    out = nodes.new("ShaderNodeOutputMaterial")
    bsdf = nodes.new("ShaderNodeBsdfHairPrincipled")
    bsdf.model = "CHIANG"
    bsdf.parametrization = "MELANIN"
    inputs = bsdf.inputs
    inputs["Melanin Redness"].default_value = params["melanin_redness"]
    inputs["Roughness"].default_value = params["roughness"]
    inputs["Radial Roughness"].default_value = params["radial_roughness"]
    inputs["Coat"].default_value = params["coat"]
    inputs["IOR"].default_value = params["ior"]
    inputs["Random Color"].default_value = params["random_color"]
    inputs["Random Roughness"].default_value = params["random_roughness"]
    grey = nodes.new("ShaderNodeAttribute")
    grey.attribute_type = "GEOMETRY"
    grey.attribute_name = "grey"
    pigmented = nodes.new("ShaderNodeMath")
    pigmented.operation = "SUBTRACT"
    pigmented.inputs[0].default_value = 1.0
    links.new(grey.outputs["Fac"], pigmented.inputs[1])
    melanin = nodes.new("ShaderNodeMath")
    melanin.operation = "MULTIPLY"
    melanin.inputs[0].default_value = params["melanin"]
    links.new(pigmented.outputs["Value"], melanin.inputs[1])
    links.new(melanin.outputs["Value"], inputs["Melanin"])
    links.new(bsdf.outputs["BSDF"], out.inputs["Surface"])
    return mat


def create_hair_object(scene, hair):
    """A Curves object from one placed groom of the job; returns it."""
    n, p = hair["n_strands"], hair["points_per_strand"]
    data = np.fromfile(hair["strands"], dtype="<f4")
    if data.size != n * p * 3 + n:
        raise ValueError(
            f"{hair['strands']}: {data.size} floats, expected N*P*3 + N = {n * p * 3 + n}"
        )
    points = to_blender(data[: n * p * 3].reshape(-1, 3)).astype(np.float32)
    curves = bpy.data.hair_curves.new(f"hair.{hair['region']}")
    curves.add_curves([p] * n)
    curves.attributes["position"].data.foreach_set("vector", points.ravel())
    radius = np.tile(np.linspace(hair["root_radius_m"], hair["tip_radius_m"], p), n)
    if "radius" not in curves.attributes:
        curves.attributes.new("radius", "FLOAT", "POINT")
    curves.attributes["radius"].data.foreach_set("value", radius.astype(np.float32))
    grey = curves.attributes.new("grey", "FLOAT", "CURVE")
    grey.data.foreach_set("value", data[n * p * 3 :].astype(np.float32))
    curves.materials.append(
        create_hair_material(f"hair.{hair['region']}", hair["material"], hair["class_id"])
    )
    obj = bpy.data.objects.new(f"hair.{hair['region']}", curves)
    scene.collection.objects.link(obj)
    return obj


def create_world(scene, world_job):
    """Image-based lighting: the HDR panorama rotated about the vertical (Blender z) axis."""
    world = bpy.data.worlds.new("world")
    world.use_nodes = True
    nodes, links = world.node_tree.nodes, world.node_tree.links
    background = nodes.get("Background")
    coords = nodes.new("ShaderNodeTexCoord")
    mapping = nodes.new("ShaderNodeMapping")
    env = nodes.new("ShaderNodeTexEnvironment")
    env.image = bpy.data.images.load(world_job["hdri"], check_existing=True)
    mapping.inputs["Rotation"].default_value = (0.0, 0.0, world_job["rotation_rad"])
    links.new(coords.outputs["Generated"], mapping.inputs["Vector"])
    links.new(mapping.outputs["Vector"], env.inputs["Vector"])
    links.new(env.outputs["Color"], background.inputs["Color"])
    background.inputs["Strength"].default_value = world_job["intensity"]
    scene.world = world
    return world


def create_camera(scene, cam_job):
    """Pinhole camera from OpenCV extrinsics (x_cam = R x_world + t, rows of R = right,
    down, forward, centimetres) and intrinsics (focal length, sensor width, horizontal fit,
    principal point at the image centre)."""
    cam = bpy.data.cameras.new("camera")
    cam.lens = cam_job["focal_length_mm"]
    cam.sensor_width = cam_job["sensor_width_mm"]
    cam.sensor_fit = "HORIZONTAL"
    cam.clip_start = 0.01
    cam.clip_end = 100.0
    obj = bpy.data.objects.new("camera", cam)
    scene.collection.objects.link(obj)
    r = np.asarray(cam_job["world_to_camera_rotation"], dtype=np.float64)
    t = np.asarray(cam_job["world_to_camera_translation_cm"], dtype=np.float64)
    centre = -r.T @ t
    right, down, forward = to_blender(r) / CM_TO_M  # rotate only, no scaling
    world = np.eye(4)
    world[:3, 0], world[:3, 1], world[:3, 2] = right, -down, -forward
    world[:3, 3] = to_blender(centre[None])[0]
    obj.matrix_world = Matrix(world.tolist())  # rows; a plain list would be read as columns
    scene.camera = obj
    return obj


def list_devices(kind):
    """The names of the Cycles devices of backend `kind` (e.g. CUDA) on this machine."""
    prefs = bpy.context.preferences.addons["cycles"].preferences
    try:
        prefs.compute_device_type = kind
    except TypeError as e:  # a backend this Blender was built without
        return {"type": kind, "devices": [], "error": str(e)}
    prefs.get_devices()
    names = [d.name for d in prefs.devices if d.type == kind]
    return {"type": kind, "devices": names, "error": None}


def set_render(scene, render_job, resolution, preview):
    """Cycles settings: samples, device, denoising, a fixed seed, passes."""
    scene.render.engine = "CYCLES"
    cycles = scene.cycles
    samples, denoise = render_job["samples"], render_job["denoise"]
    width, height = resolution
    if preview:
        samples, denoise = min(samples, 16), False
        scale = min(1.0, 64.0 / max(width, height))
        width, height = max(1, round(width * scale)), max(1, round(height * scale))
    cycles.samples = samples
    cycles.use_denoising = denoise
    cycles.seed = render_job.get("seed", 0)
    cycles.use_animated_seed = False
    cycles.use_adaptive_sampling = False
    device = render_job["device"]
    if device == "cpu":
        cycles.device = "CPU"
    else:
        prefs = bpy.context.preferences.addons["cycles"].preferences
        prefs.compute_device_type = device.upper()
        prefs.get_devices()
        for d in prefs.devices:
            d.use = d.type == device.upper()
        if not any(d.use for d in prefs.devices):
            raise RuntimeError(f"no {device.upper()} device found for Cycles")
        cycles.device = "GPU"
    scene.render.resolution_x, scene.render.resolution_y = width, height
    scene.render.resolution_percentage = 100
    scene.render.pixel_aspect_x = scene.render.pixel_aspect_y = 1.0
    scene.render.film_transparent = False
    scene.render.use_persistent_data = False
    scene.render.hair_type = "STRAND"
    scene.render.hair_subdiv = 3
    layer = scene.view_layers[0]
    layer.use_pass_z = True
    layer.use_pass_normal = True
    layer.use_pass_position = True
    layer.use_pass_material_index = True
    return width, height


def probe(scene, camera, points_cm, skip_materials):
    """First opaque hit of the ray from the camera centre through each point, in model cm
    (None when the ray hits nothing), and the hit face's unit normal (model axes); hits on materials in `skip_materials` (transparent
    layers such as the cornea) are passed through."""
    depsgraph = bpy.context.evaluated_depsgraph_get()
    origin = np.asarray(camera.matrix_world.translation, dtype=np.float64)
    hits, normals = [], []
    for p in to_blender(points_cm):
        d = p - origin
        d /= np.linalg.norm(d)
        start, result, normal = origin.copy(), None, None
        for _ in range(8):
            ok, loc, hit_normal, index, obj, _m = scene.ray_cast(depsgraph, start.tolist(), d.tolist())
            if not ok:
                break
            if obj.type != "MESH":  # strands do not hide labels (see docs/rendering.md)
                start = np.asarray(loc) + d * 1e-5
                continue
            evaluated = obj.evaluated_get(depsgraph).data
            slot = evaluated.polygons[index].material_index
            if slot in skip_materials:
                start = np.asarray(loc) + d * 1e-5
                continue
            result = to_model(np.asarray(loc)[None])[0].tolist()
            normal = (to_model(np.asarray(hit_normal)[None])[0] * CM_TO_M).tolist()
            break
        hits.append(result)
        normals.append(normal)
    return hits, normals


def write_outputs(scene, outputs):
    """Saves the render result: the PNG image and the multilayer EXR of passes."""
    result = bpy.data.images["Render Result"]
    settings = scene.render.image_settings
    settings.media_type = "MULTI_LAYER_IMAGE"
    settings.file_format = "OPEN_EXR_MULTILAYER"
    settings.color_depth = "32"
    settings.exr_codec = "ZIP"
    result.save_render(outputs["passes"], scene=scene)
    settings.media_type = "IMAGE"
    settings.file_format = "PNG"
    settings.color_mode = "RGB"
    settings.color_depth = "8"
    settings.compression = 15
    result.save_render(outputs["image"], scene=scene)


_FIRST_SAMPLE = {}


def _on_render_stats(stats):
    """Notes when Cycles reports its first sample (scene sync is over)."""
    if "t" not in _FIRST_SAMPLE and "Sample" in str(stats):
        _FIRST_SAMPLE["t"] = time.perf_counter()


bpy.app.handlers.render_stats.append(_on_render_stats)


def render_job(job_path, preview):
    t0 = time.perf_counter()
    with open(job_path, encoding="utf-8") as f:
        job = json.load(f)
    for key in ("mesh", "topology"):
        if not os.path.isfile(job[key]):
            raise FileNotFoundError(f"{key} file not found: {job[key]}")
    if not os.path.isfile(job["world"]["hdri"]):
        raise FileNotFoundError(f"HDRI not found: {job['world']['hdri']}")
    topo = read_topology(job["topology"])
    positions = read_positions(job["mesh"])
    if positions.shape != (topo["n_vertices"], 3):
        raise ValueError(
            f"{job['mesh']}: {positions.shape[0]} vertices, the model has {topo['n_vertices']}"
        )
    scene = set_empty_scene()
    hidden = [i for i, m in enumerate(job["materials"]) if m.get("hidden")]
    obj = create_face_object(scene, positions, topo, job["subdivision_levels"], hidden)
    create_materials(obj, job["materials"])
    for hair in job.get("hair", []):
        create_hair_object(scene, hair)
    create_world(scene, job["world"])
    camera = create_camera(scene, job["camera"])
    width, height = set_render(scene, job["render"], job["camera"]["resolution"], preview)
    t1 = time.perf_counter()
    skip = {i for i, m in enumerate(job["materials"]) if m.get("probe_passes_through")}
    hits, normals = probe(scene, camera, job.get("probes", []), skip)
    t2 = time.perf_counter()
    _FIRST_SAMPLE.clear()
    bpy.ops.render.render(write_still=False)
    t3 = time.perf_counter()
    # Cycles' own scene sync (mesh subdivision, BVH, shaders) ends at its first sample.
    t_sample = _FIRST_SAMPLE.get("t", t2)
    write_outputs(scene, job["outputs"])
    t4 = time.perf_counter()
    return {
        "ok": True,
        "resolution": [width, height],
        "samples": scene.cycles.samples,
        "probes": hits,
        "probe_normals": normals,
        "timings": {
            "build_s": t1 - t0,
            "probe_s": t2 - t1,
            "render_s": t3 - t2,
            "sync_s": t_sample - t2,
            "path_trace_s": t3 - t_sample,
            "write_s": t4 - t3,
            "total_s": t4 - t0,
        },
    }


def run_one(job_path, preview):
    try:
        result = render_job(job_path, preview)
    except Exception as e:  # one failing job must not stop the worker
        result = {"ok": False, "error": f"{type(e).__name__}: {e}",
                  "traceback": traceback.format_exc(limit=4)}
    result["job"] = job_path
    return result


def emit(result):
    # Results go to a dedicated stream so Blender's own stdout chatter cannot corrupt them.
    RESULTS.write(json.dumps(result) + "\n")
    RESULTS.flush()


def main():
    args = parse_args()
    if args.devices:
        emit(list_devices(args.devices.upper()))
        return
    if args.job:
        result = run_one(args.job, args.preview)
        emit(result)
        sys.exit(0 if result["ok"] else 1)
    watch_parent()
    for line in sys.stdin:
        path = line.strip()
        if path:
            emit(run_one(path, args.preview))


def watch_parent(period_s=1.0):
    """A worker lives only as long as the facegen that started it: when facegen is gone
    (Ctrl-C, SIGTERM, a crash), the worker is re-parented, and it exits at once rather than
    render on for nobody."""
    import threading


    def watch():
        while True:
            if os.getppid() != PARENT_PID:
                os._exit(3)
            time.sleep(period_s)

    threading.Thread(target=watch, daemon=True).start()


# Blender prints progress on stdout; results use a duplicate of the original stdout
# descriptor prefixed by a marker line protocol: each result line starts with "@result ".
class _Results:
    def __init__(self):
        self.stream = sys.stdout

    def write(self, text):
        for line in text.splitlines():
            self.stream.write("@result " + line + "\n")

    def flush(self):
        self.stream.flush()


RESULTS = _Results()

if __name__ == "__main__":
    main()
