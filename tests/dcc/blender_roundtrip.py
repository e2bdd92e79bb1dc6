"""Import a usdfrac view layer into Blender (bpy), describe what came in, and render it with Cycles.

Run with the Python that has bpy (Python 3.13, `make .venv-dcc`), not the project's:

    .venv-dcc/bin/python tests/dcc/blender_roundtrip.py VIEW.usda OUT_DIR

Writes OUT_DIR/blender.json (objects, material slots per face, UV layers, the importer's reports) and
OUT_DIR/render.png (a small Cycles render); tests/test_dcc_blender.py checks them against the USD side.
"""
import json
import sys
from pathlib import Path

import bpy


def import_usd(path: str) -> list[str]:
    """Import with hidden prims included (the strictest case for 'the intact mesh must not show')
    and return the importer's warning and error reports."""
    reports = []
    result = bpy.ops.wm.usd_import(filepath=path, import_visible_only=False)
    if result != {"FINISHED"}:
        reports.append(f"ERROR: usd_import returned {sorted(result)}")
    return reports


def describe() -> dict:
    objects = {}
    for obj in bpy.data.objects:
        entry = {"type": obj.type, "parent": obj.parent.name if obj.parent else None}
        if obj.type == "MESH":
            mesh = obj.data
            slots = [slot.material.name if slot.material else None for slot in obj.material_slots]
            entry.update(slots=slots, faces=len(mesh.polygons),
                         face_material=[slots[p.material_index] if slots else None for p in mesh.polygons],
                         uv_layers=[layer.name for layer in mesh.uv_layers],
                         custom_normals=bool(mesh.has_custom_normals))
        objects[obj.name] = entry
    materials = {}
    for material in bpy.data.materials:
        bsdf = next((n for n in material.node_tree.nodes if n.type == "BSDF_PRINCIPLED"), None) \
            if material.node_tree else None
        materials[material.name] = None if bsdf is None else {
            "base_color": list(bsdf.inputs["Base Color"].default_value)[:3],
            "roughness": bsdf.inputs["Roughness"].default_value}
    return {"objects": objects, "materials": materials}


def render(out: Path) -> None:
    """A 96x96 Cycles CPU render from a camera framing every mesh, lit by a sun."""
    scene = bpy.context.scene
    meshes = [o for o in scene.objects if o.type == "MESH"]
    corners = [o.matrix_world @ v.co for o in meshes for v in o.data.vertices]
    low = [min(c[i] for c in corners) for i in range(3)]
    high = [max(c[i] for c in corners) for i in range(3)]
    center = [(a + b) / 2 for a, b in zip(low, high)]
    size = max(b - a for a, b in zip(low, high))
    camera = bpy.data.objects.new("Camera", bpy.data.cameras.new("Camera"))
    scene.collection.objects.link(camera)
    camera.data.type = "ORTHO"
    camera.data.ortho_scale = size * 1.1
    camera.location = (center[0], center[1] - 2 * size, center[2] + 0.5 * size)  # Blender is Z up
    camera.rotation_euler = (1.33, 0.0, 0.0)
    scene.camera = camera
    sun = bpy.data.objects.new("Sun", bpy.data.lights.new("Sun", type="SUN"))
    sun.data.energy = 3.0
    sun.rotation_euler = (0.8, 0.2, 0.6)
    scene.collection.objects.link(sun)
    scene.render.engine = "CYCLES"
    scene.cycles.device = "CPU"
    scene.cycles.samples = 8
    scene.cycles.use_denoising = False
    scene.render.resolution_x = scene.render.resolution_y = 96
    scene.render.resolution_percentage = 100
    scene.render.image_settings.file_format = "PNG"
    scene.render.filepath = str(out)
    bpy.ops.render.render(write_still=True)


def main() -> None:
    view, out = sys.argv[1], Path(sys.argv[2])
    out.mkdir(parents=True, exist_ok=True)
    bpy.ops.wm.read_factory_settings(use_empty=True)
    reports = import_usd(view)
    result = describe()
    result["reports"] = reports
    render(out / "render.png")
    (out / "blender.json").write_text(json.dumps(result, indent=1, sort_keys=True))
    print(f"wrote {out / 'blender.json'} and {out / 'render.png'}")


if __name__ == "__main__":
    main()
