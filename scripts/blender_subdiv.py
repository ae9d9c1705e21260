"""Run: .venv/bin/python scripts/blender_subdiv.py -- --levels N in.obj out.npy

Test oracle for facefit's Catmull-Clark stencils: Blender's Subdivision Surface modifier
(OpenSubdiv) on an OBJ, with boundary_smooth='ALL', no creases, use_limit_surface=False and
uv_smooth='NONE' (linear UVs, as facefit refines them).

The mesh is built with bpy.data (from_pydata) from the OBJ's `v`, `vt` and `f` lines, so the
control vertex order is exactly the file's. Writes, all numpy arrays:
- out.npy: refined vertex positions, float64 [V_L, 3] (Blender stores float32);
- out.face_sizes.npy: int64 [F_L], corners per refined face;
- out.corners.npy: int64 [C_L], vertex index of each refined corner;
- out.uvs.npy: float64 [C_L, 2], UV of each refined corner (only when the OBJ has UVs).
Prints one line `blender_subdiv: levels=N vertices=... faces=... eval_s=...`, eval_s being
the depsgraph evaluation of the modifier plus to_mesh (not the import).
"""

import argparse
import sys
import time

import bpy
import numpy as np


def parse_args():
    argv = sys.argv[sys.argv.index("--") + 1 :] if "--" in sys.argv else sys.argv[1:]
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--levels", type=int, required=True, help="subdivision levels")
    parser.add_argument("obj", help="input OBJ (v, vt, f lines are read)")
    parser.add_argument("out", help="output .npy of refined positions")
    return parser.parse_args(argv)


def read_obj(path):
    """Returns (positions [V][3], uvs [T][2], faces [F][n], face_uvs [F][n] or None)."""
    positions, uvs, faces, face_uvs = [], [], [], []
    with open(path, encoding="utf-8") as f:
        for line in f:
            parts = line.split()
            if not parts:
                continue
            if parts[0] == "v":
                positions.append(tuple(float(x) for x in parts[1:4]))
            elif parts[0] == "vt":
                uvs.append(tuple(float(x) for x in parts[1:3]))
            elif parts[0] == "f":
                corners = [p.split("/") for p in parts[1:]]
                faces.append([int(c[0]) - 1 for c in corners])
                if all(len(c) > 1 and c[1] for c in corners):
                    face_uvs.append([int(c[1]) - 1 for c in corners])
    has_uvs = uvs and len(face_uvs) == len(faces)
    return positions, uvs, faces, face_uvs if has_uvs else None


def create_mesh_object(name, positions, uvs, faces, face_uvs):
    """Adds an object whose mesh keeps the given vertex and face order; returns it."""
    mesh = bpy.data.meshes.new(name)
    mesh.from_pydata(positions, [], faces)
    if face_uvs is not None:
        layer = mesh.uv_layers.new(name="UVMap")
        uv = np.asarray(uvs, dtype=np.float64)
        loop_uvs = uv[np.concatenate([np.asarray(f) for f in face_uvs])]
        layer.data.foreach_set("uv", loop_uvs.astype(np.float32).ravel())
    mesh.validate(clean_customdata=False)
    obj = bpy.data.objects.new(name, mesh)
    bpy.context.scene.collection.objects.link(obj)
    return obj


def create_subsurf(obj, levels):
    """Adds the Subdivision Surface modifier with the settings facefit matches."""
    mod = obj.modifiers.new("Subdivision", "SUBSURF")
    mod.subdivision_type = "CATMULL_CLARK"
    mod.levels = levels
    mod.render_levels = levels
    mod.boundary_smooth = "ALL"
    mod.use_limit_surface = False
    mod.uv_smooth = "NONE"
    mod.use_creases = False
    mod.use_custom_normals = False
    return mod


def main():
    args = parse_args()
    positions, uvs, faces, face_uvs = read_obj(args.obj)
    for obj in list(bpy.data.objects):
        bpy.data.objects.remove(obj)
    obj = create_mesh_object("control", positions, uvs, faces, face_uvs)
    n_control = len(obj.data.vertices)
    if n_control != len(positions):
        sys.exit(f"blender_subdiv: Blender kept {n_control} of {len(positions)} vertices")
    create_subsurf(obj, args.levels)

    start = time.perf_counter()
    depsgraph = bpy.context.evaluated_depsgraph_get()
    depsgraph.update()
    evaluated = obj.evaluated_get(depsgraph)
    mesh = evaluated.to_mesh()
    eval_s = time.perf_counter() - start

    n_v = len(mesh.vertices)
    co = np.empty(n_v * 3, dtype=np.float32)
    mesh.vertices.foreach_get("co", co)
    n_f = len(mesh.polygons)
    sizes = np.empty(n_f, dtype=np.int32)
    mesh.polygons.foreach_get("loop_total", sizes)
    n_c = len(mesh.loops)
    corners = np.empty(n_c, dtype=np.int32)
    mesh.loops.foreach_get("vertex_index", corners)

    stem = args.out[:-4] if args.out.endswith(".npy") else args.out
    np.save(stem + ".npy", co.astype(np.float64).reshape(n_v, 3))
    np.save(stem + ".face_sizes.npy", sizes.astype(np.int64))
    np.save(stem + ".corners.npy", corners.astype(np.int64))
    if face_uvs is not None and mesh.uv_layers.active is not None:
        uv = np.empty(n_c * 2, dtype=np.float32)
        mesh.uv_layers.active.data.foreach_get("uv", uv)
        np.save(stem + ".uvs.npy", uv.astype(np.float64).reshape(n_c, 2))
    evaluated.to_mesh_clear()
    print(f"blender_subdiv: levels={args.levels} vertices={n_v} faces={n_f} eval_s={eval_s:.4f}")


if __name__ == "__main__":
    main()
