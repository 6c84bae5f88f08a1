"""The Blender side of `curate render`: run as ``BLENDER_PYTHON blender_script.py JOB.json`` in the bpy venv.

Imports only the standard library at module level (the driver reads ``SCENES`` from here without Blender), and
``bpy`` / ``mathutils`` inside the functions that run in Blender. It must never import the rest of ``curate``:
that pulls OpenCV and numpy 2, while the ``bpy`` wheel needs numpy < 2.

Blender's world is Z-up, in metres (times the scene's ``unit_settings.scale_length`` for a user ``.blend``).
A Blender camera looks down its local −Z axis with +Y up; the driver turns ``matrix_world`` into OpenCV axes.
Per view the script writes ``VIEW.exr`` (OPEN_EXR_MULTILAYER: ``ViewLayer.Combined.{R,G,B,A}`` linear RGB and
``ViewLayer.Depth.Z``, planar depth, about 1e10 where no surface was hit; a .blend's active view layer under
its own name) and a record in ``results.json``:
``status`` ok | skipped (with ``reason``), ``matrix_world``, ``lens_mm``, ``sensor_width``, ``sky_fraction``,
``seconds``.

Procedural scenes are boxes (centre, size, colour) with a checker material, lit by the world colour and one
light. Their camera trajectories are polylines of (location, look-at) keyframes; a view at parameter t ∈ [0, 1]
interpolates both. Every pose is checked before it is rendered: no surface closer than ``CLEARANCE`` in the six
axis directions, no back face hit (camera inside a solid), and at most the scene's ``max_sky`` share of a grid
of view rays leaving the scene.
"""

from __future__ import annotations

import json
import math
import os
import sys
import time

CLEARANCE = 0.15  # metres: nearest surface allowed around the camera
SKY_Z = 1e9  # Z pass values at or above this are "no hit" (Cycles writes 1e10 for the background)
GRID = (24, 18)  # view rays cast per pose to measure the empty-space (sky) share
CLIP = (0.02, 2000.0)
FILTER_WIDTH = 1.0  # pixels (Cycles' default 1.5 softens edges that depth-edge filters then read as defocus)

WALL_DISTANCE = 5.0  # the calibration wall's front face is the plane y = WALL_DISTANCE


def _room_boxes() -> list:
    """An 8 × 6 × 3 m room (x ∈ [−4, 4], y ∈ [−3, 3], z ∈ [0, 3]) with furniture-like boxes, all under 1.2 m
    except a shelf against the west wall; camera paths stay at 1.4–1.7 m, ≥ 0.5 m from every box."""
    wall = (0.82, 0.80, 0.74)
    return [
        ((0, 0, -0.1), (8.4, 6.4, 0.2), (0.45, 0.33, 0.22)),  # floor
        ((0, 0, 3.1), (8.4, 6.4, 0.2), (0.9, 0.9, 0.9)),  # ceiling
        ((-4.1, 0, 1.5), (0.2, 6.4, 3.2), wall), ((4.1, 0, 1.5), (0.2, 6.4, 3.2), wall),
        ((0, -3.1, 1.5), (8.4, 0.2, 3.2), (0.70, 0.76, 0.82)), ((0, 3.1, 1.5), (8.4, 0.2, 3.2), (0.78, 0.72, 0.66)),
        ((2.6, 2.0, 0.25), (2.0, 1.6, 0.5), (0.25, 0.35, 0.6)),  # bed
        ((2.6, 2.75, 0.6), (2.0, 0.3, 1.2), (0.35, 0.25, 0.2)),  # headboard
        ((-1.0, 1.2, 0.75), (1.4, 0.8, 0.05), (0.55, 0.4, 0.25)),  # table top
        ((-1.0, 1.2, 0.36), (1.2, 0.6, 0.72), (0.4, 0.3, 0.2)),  # table body
        ((-3.75, -1.0, 1.0), (0.5, 1.8, 2.0), (0.3, 0.3, 0.3)),  # shelf
        ((0.8, -2.5, 0.45), (1.8, 0.8, 0.9), (0.6, 0.2, 0.2)),  # sofa
        ((-2.2, -2.2, 0.3), (0.6, 0.6, 0.6), (0.2, 0.5, 0.3)),  # cube
    ]


def _street_boxes() -> list:
    """A 16 m wide street along +y (x ∈ [−8, 8]) between two rows of buildings, closed at y = 90 by a block."""
    boxes = [((0, 0, -0.1), (400, 400, 0.2), (0.35, 0.35, 0.37)), ((0, 20, 0.005), (7, 220, 0.01), (0.2, 0.2, 0.22))]
    heights = (12, 22, 9, 30, 15, 18, 26, 11, 20, 14, 24, 10)
    for side in (-1, 1):
        for i, height in enumerate(heights):
            shade = 0.45 + 0.04 * ((i * 7 + side) % 6)
            y = -30 + i * 11
            boxes.append(((side * 14, y, height / 2), (12, 10, height), (shade, shade * 0.9, shade * 0.8)))
    boxes.append(((0, 96, 20), (60, 12, 40), (0.6, 0.55, 0.5)))
    return boxes


def _table_boxes() -> list:
    """A 1.6 × 1.0 m table (top at z = 0.75) with objects on it, inside a 10 × 10 × 4 m room."""
    boxes = [((0, 0, -0.1), (10.4, 10.4, 0.2), (0.5, 0.45, 0.4)), ((0, 0, 4.1), (10.4, 10.4, 0.2), (0.9, 0.9, 0.9))]
    for x, y, sx, sy in ((-5.1, 0, 0.2, 10.4), (5.1, 0, 0.2, 10.4), (0, -5.1, 10.4, 0.2), (0, 5.1, 10.4, 0.2)):
        boxes.append(((x, y, 2.0), (sx, sy, 4.2), (0.75, 0.78, 0.8)))
    boxes.append(((0, 0, 0.725), (1.6, 1.0, 0.05), (0.5, 0.35, 0.2)))
    for x in (-0.7, 0.7):
        for y in (-0.4, 0.4):
            boxes.append(((x, y, 0.35), (0.08, 0.08, 0.7), (0.3, 0.2, 0.1)))
    objects = [((-0.4, -0.1, 0.85), (0.2, 0.2, 0.2), (0.8, 0.1, 0.1)),
               ((0.1, 0.2, 0.9), (0.15, 0.3, 0.3), (0.1, 0.6, 0.2)),
               ((0.45, -0.2, 0.8), (0.3, 0.2, 0.1), (0.1, 0.2, 0.8)),
               ((0.0, -0.3, 1.0), (0.06, 0.06, 0.5), (0.9, 0.8, 0.1)),
               ((-0.2, 0.3, 0.78), (0.4, 0.15, 0.06), (0.7, 0.7, 0.7))]
    return boxes + objects


def _orbit(centre, radius, height, look_z, steps=12, turn=1.0) -> list:
    return [((centre[0] + radius * math.cos(2 * math.pi * turn * k / steps),
              centre[1] + radius * math.sin(2 * math.pi * turn * k / steps), height), (centre[0], centre[1], look_z))
            for k in range(steps + 1)]


SCENES = {
    "room": {
        "domain": "indoor", "max_sky": 0.0, "boxes": _room_boxes, "light": ("POINT", (0, 0, 2.7), 150.0),
        "world": (0.35, 0.35, 0.35), "trajectories": {
            "walk": [((-3.0, -1.5, 1.6), (1.0, 3.0, 1.0)), ((0.0, -1.8, 1.5), (2.0, 3.0, 0.8)),
                     ((3.0, -1.0, 1.6), (3.0, 3.0, 0.6))],
            "turn": [((0.0, 0.0, 1.5), (4.0, 0.0, 1.2)), ((0.0, 0.2, 1.5), (0.0, 3.0, 1.0)),
                     ((0.2, 0.0, 1.5), (-4.0, 0.0, 1.0)), ((0.0, -0.2, 1.5), (0.0, -3.0, 0.9)),
                     ((-0.2, 0.0, 1.5), (4.0, 0.1, 1.2))],
        }},
    "street": {
        "domain": "outdoor", "max_sky": 0.6, "boxes": _street_boxes, "light": ("SUN", (10, -20, 50), 4.0),
        "world": (0.55, 0.7, 0.95), "trajectories": {
            "drive": [((-2.0, -35.0, 1.6), (-1.0, 40.0, 3.0)), ((2.0, 10.0, 1.6), (3.0, 80.0, 4.0)),
                      ((0.0, 45.0, 1.6), (0.0, 96.0, 5.0))],
            "look": [((5.0, -20.0, 1.7), (14.0, -10.0, 6.0)), ((-5.0, 0.0, 1.7), (-14.0, 15.0, 6.0)),
                     ((5.0, 25.0, 1.7), (14.0, 40.0, 7.0))],
        }},
    "table": {
        "domain": "object", "max_sky": 0.0, "boxes": _table_boxes, "light": ("POINT", (1.0, -1.0, 3.2), 150.0),
        "world": (0.35, 0.35, 0.35), "trajectories": {
            "orbit": _orbit((0, 0), 1.8, 1.45, 0.8), "high": _orbit((0, 0), 1.3, 1.9, 0.8, steps=8, turn=0.75),
        }},
    "wall": {
        "domain": "indoor", "max_sky": 0.0, "light": ("SUN", (0, -10, 10), 3.0), "world": (0.6, 0.6, 0.6),
        "boxes": lambda: [((0, WALL_DISTANCE + 0.5, 0), (400, 1.0, 400), (0.7, 0.6, 0.5))],
        "trajectories": {  # fronto-parallel (looking +y) at the origin, then turned 20° and pitched 15°
            "front": [((0, 0, 0), (0, 10, 0)), ((1, 0, 0.5), (1, 10, 0.5))],
            "tilt": [((0, 0, 0), (math.tan(math.radians(20)) * 10, 10, -math.tan(math.radians(15)) * 10)),
                     ((0, 1, 0), (math.tan(math.radians(20)) * 10, 11, -math.tan(math.radians(15)) * 10))],
        }},
}


def pose_on(keyframes: list, t: float) -> tuple:
    """(location, look_at) at parameter t ∈ [0, 1] along the polyline of keyframes (piecewise linear)."""
    if len(keyframes) == 1:
        return keyframes[0]
    s = min(max(t, 0.0), 1.0) * (len(keyframes) - 1)
    i = min(int(s), len(keyframes) - 2)
    f = s - i
    (a, look_a), (b, look_b) = keyframes[i], keyframes[i + 1]

    def lerp(p, q):
        return tuple(x + f * (y - x) for x, y in zip(p, q, strict=True))

    return lerp(a, b), lerp(look_a, look_b)


def view_params(count: int, trajectories: list[str]) -> list[tuple[str, float]]:
    """(trajectory, t) of each of a scene's ``count`` slots: trajectories round-robin, evenly spaced t on each
    (mid-points of ``per`` equal steps)."""
    per = [sum(1 for k in range(count) if k % len(trajectories) == j) for j in range(len(trajectories))]
    seen = [0] * len(trajectories)
    out = []
    for k in range(count):
        j = k % len(trajectories)
        out.append((trajectories[j], (seen[j] + 0.5) / per[j]))
        seen[j] += 1
    return out


# ----------------------------------------------------------------------------------------- Blender side


def _material(bpy, name, colour):
    mat = bpy.data.materials.new(name)
    mat.use_nodes = True
    nodes, links = mat.node_tree.nodes, mat.node_tree.links
    bsdf = nodes.get("Principled BSDF")
    checker = nodes.new("ShaderNodeTexChecker")
    coords = nodes.new("ShaderNodeTexCoord")
    checker.inputs["Scale"].default_value = 2.0
    checker.inputs["Color1"].default_value = (*colour, 1.0)
    checker.inputs["Color2"].default_value = (*(0.6 * c for c in colour), 1.0)
    links.new(coords.outputs["Object"], checker.inputs["Vector"])
    links.new(checker.outputs["Color"], bsdf.inputs["Base Color"])
    bsdf.inputs["Roughness"].default_value = 0.7
    return mat


def _box(bpy, index, centre, size, colour):
    mesh = bpy.data.meshes.new(f"box{index}")
    hx, hy, hz = (s / 2 for s in size)
    verts = [(sx * hx, sy * hy, sz * hz) for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]
    faces = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    mesh.from_pydata(verts, [], faces)
    mesh.update()
    mesh.materials.append(_material(bpy, f"mat{index}", colour))
    obj = bpy.data.objects.new(f"box{index}", mesh)
    obj.location = centre
    bpy.context.scene.collection.objects.link(obj)


def build_procedural(bpy, name: str) -> None:
    """An empty factory scene filled with the named procedural scene's boxes, world colour and light."""
    spec = SCENES[name]
    bpy.ops.wm.read_factory_settings(use_empty=True)
    sc = bpy.context.scene
    for i, (centre, size, colour) in enumerate(spec["boxes"]()):
        _box(bpy, i, centre, size, colour)
    world = bpy.data.worlds.new("world")
    world.use_nodes = True
    background = world.node_tree.nodes.get("Background")
    background.inputs["Color"].default_value = (*spec["world"], 1.0)
    background.inputs["Strength"].default_value = 1.0
    sc.world = world
    kind, location, energy = spec["light"]
    light = bpy.data.lights.new("light", kind)
    light.energy = energy
    obj = bpy.data.objects.new("light", light)
    obj.location = location
    if kind == "SUN":
        from mathutils import Vector

        obj.rotation_euler = (-Vector(location)).to_track_quat("-Z", "Y").to_euler()
    sc.collection.objects.link(obj)


def blend_trajectories(bpy) -> dict:
    """A user .blend: its scene camera's animation (frame_start … frame_end) if it has one, else an orbit of the
    meshes' bounding box (centre at 60 % of its height, radius 1.5 × its largest half-extent)."""
    from mathutils import Vector

    sc = bpy.context.scene
    if sc.camera is not None:
        return {"camera": ("frames", sc.frame_start, sc.frame_end, sc.camera.name)}
    corners = [obj.matrix_world @ Vector(c) for obj in sc.objects if obj.type == "MESH" for c in obj.bound_box]
    if not corners:
        raise ValueError("the .blend has no camera and no mesh")
    lo = [min(c[i] for c in corners) for i in range(3)]
    hi = [max(c[i] for c in corners) for i in range(3)]
    centre = [(a + b) / 2 for a, b in zip(lo, hi, strict=True)]
    radius = 1.5 * max(hi[0] - lo[0], hi[1] - lo[1]) / 2
    return {"orbit": _orbit(centre, radius, lo[2] + 0.6 * (hi[2] - lo[2]), centre[2])}


def _look_matrix(location, look_at):
    from mathutils import Matrix, Vector

    forward = Vector(look_at) - Vector(location)
    rotation = forward.to_track_quat("-Z", "Y").to_matrix().to_4x4()
    return Matrix.Translation(Vector(location)) @ rotation


def set_pose(bpy, cam, trajectory, t: float) -> None:
    if trajectory[0] == "frames":  # a user .blend's (animated) camera
        _, start, end, name = trajectory
        from mathutils import Matrix

        bpy.context.scene.frame_set(int(round(start + t * (end - start))))
        location, rotation, _ = bpy.data.objects[name].matrix_world.decompose()  # the object's scale dropped
        cam.matrix_world = Matrix.Translation(location) @ rotation.to_matrix().to_4x4()
        return
    cam.matrix_world = _look_matrix(*pose_on(trajectory, t))


def check_pose(bpy, cam, max_sky: float, scale: float = 1.0) -> tuple[str | None, float | None]:
    """(reason or None, sky fraction or None). Reasons: camera_inside_geometry, too_close_to_surface, too_much_sky."""
    from mathutils import Vector

    sc = bpy.context.scene
    depsgraph = bpy.context.evaluated_depsgraph_get()
    origin = cam.matrix_world.translation
    for axis in ((1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, -1, 0), (0, 0, 1), (0, 0, -1)):
        direction = Vector(axis)
        hit, location, normal, *_ = sc.ray_cast(depsgraph, origin, direction)
        if hit and normal.dot(direction) > 0:
            return "camera_inside_geometry", None
        if hit and (location - origin).length * scale < CLEARANCE:  # metres (scale: metres per unit)
            return "too_close_to_surface", None
    rotation = cam.matrix_world.to_3x3()
    frame = cam.data.view_frame(scene=sc)  # the 4 corners of the image plane at z = −1 (camera axes)
    xs, ys = [c.x for c in frame], [c.y for c in frame]
    misses = 0
    for i in range(GRID[1]):
        for j in range(GRID[0]):
            x = min(xs) + (j + 0.5) / GRID[0] * (max(xs) - min(xs))
            y = max(ys) - (i + 0.5) / GRID[1] * (max(ys) - min(ys))
            hit, *_ = sc.ray_cast(depsgraph, origin, rotation @ Vector((x, y, frame[0].z)), distance=CLIP[1])
            misses += not hit
    sky = misses / (GRID[0] * GRID[1])
    return ("too_much_sky" if sky > max_sky else None), sky


def configure(bpy, job: dict) -> None:
    """Cycles, fixed seed and threads, the job's size, a 1 px pixel filter, Z pass, multilayer 32-bit EXR,
    Standard view transform (the driver applies the plain sRGB curve to the linear EXR)."""
    sc = bpy.context.scene
    sc.render.engine = "CYCLES"
    sc.cycles.device = _device(bpy, job["device"])
    sc.cycles.samples = int(job["samples"])
    sc.cycles.seed = int(job["seed"])
    sc.cycles.use_animated_seed = False
    sc.cycles.filter_width = FILTER_WIDTH
    sc.cycles.use_denoising = bool(job["denoise"])
    if job["denoise"]:
        sc.cycles.denoiser = "OPENIMAGEDENOISE"
    sc.render.threads_mode = "FIXED"
    sc.render.threads = int(job["threads"])
    sc.render.resolution_x, sc.render.resolution_y = job["width"], job["height"]
    sc.render.resolution_percentage = 100
    sc.render.film_transparent = False
    sc.view_settings.view_transform = "Standard"
    sc.view_settings.look = "None"
    sc.view_settings.exposure = 0.0
    sc.view_settings.gamma = 1.0
    sc.render.use_compositing = sc.render.use_sequencer = sc.render.use_motion_blur = False  # a .blend's own
    active = bpy.context.view_layer
    for layer in sc.view_layers:  # one layer: its passes are the EXR's only ``LAYER.Combined.*`` and ``LAYER.Depth.Z``
        layer.use = layer == active
    active.use_pass_z = True
    image = sc.render.image_settings
    if hasattr(image, "media_type"):  # Blender ≥ 5.0
        image.media_type = "MULTI_LAYER_IMAGE"
    image.file_format = "OPEN_EXR_MULTILAYER"
    image.color_depth = "32"
    image.exr_codec = "ZIP"


def _device(bpy, wanted: str) -> str:
    """'GPU' when asked (or 'auto') and Cycles finds a CUDA/OptiX/HIP/oneAPI device; else 'CPU'."""
    if wanted == "cpu":
        return "CPU"
    prefs = bpy.context.preferences.addons["cycles"].preferences
    for kind in ("OPTIX", "CUDA", "HIP", "ONEAPI"):
        try:
            prefs.compute_device_type = kind
            prefs.get_devices()
        except (TypeError, ValueError):
            continue
        gpus = [d for d in prefs.devices if d.type == kind]
        if gpus:
            for d in prefs.devices:
                d.use = d.type == kind
            return "GPU"
    if wanted == "gpu":
        raise RuntimeError("--device gpu: Cycles found no CUDA, OptiX, HIP or oneAPI device")
    return "CPU"


def new_camera(bpy):
    data = bpy.data.cameras.new("curate_cam")
    data.sensor_fit = "HORIZONTAL"
    data.clip_start, data.clip_end = CLIP
    cam = bpy.data.objects.new("curate_cam", data)
    bpy.context.scene.collection.objects.link(cam)
    return cam


def render_scene(bpy, job: dict, scene: dict, results: list, out_dir: str) -> None:
    """Build (or open) one scene, then check and render each of its views; a failed view is recorded, skipped."""
    if scene["blend"]:
        bpy.ops.wm.open_mainfile(filepath=scene["blend"])
        trajectories = blend_trajectories(bpy)
    else:
        build_procedural(bpy, scene["name"])
        trajectories = SCENES[scene["name"]]["trajectories"]
    configure(bpy, job)
    sc = bpy.context.scene
    cam = new_camera(bpy)
    sc.camera = cam
    scale = sc.unit_settings.scale_length if scene["blend"] else 1.0
    params = view_params(scene["slots"], sorted(trajectories))
    for view in scene["views"]:
        name, t = params[view["slot"]]
        record = {"id": view["id"], "scene": scene["name"], "trajectory": name, "t": t, "lens_mm": view["lens_mm"],
                  "sensor_width": view["sensor_width"], "scale_length": scale}
        started = time.perf_counter()
        try:
            set_pose(bpy, cam, trajectories[name], t)
            cam.data.lens, cam.data.sensor_width = view["lens_mm"], view["sensor_width"]
            bpy.context.view_layer.update()
            reason, sky = check_pose(bpy, cam, scene["max_sky"], scale)
            record.update(sky_fraction=sky, matrix_world=[list(row) for row in cam.matrix_world])
            if reason:
                record.update(status="skipped", reason=reason)
            else:
                sc.render.filepath = os.path.join(out_dir, f"{view['id']}.exr")
                bpy.ops.render.render(write_still=True)
                record.update(status="ok", exr=f"{view['id']}.exr")
        except Exception as exc:  # one bad view never stops the job
            record.update(status="skipped", reason=f"render_error: {type(exc).__name__}: {exc}")
        record["seconds"] = time.perf_counter() - started
        results.append(record)
        _write(os.path.join(out_dir, "results.json"), {"blender": bpy.app.version_string, "views": results})


def _write(path: str, obj) -> None:
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        json.dump(obj, f, indent=1, sort_keys=True)
    os.replace(tmp, path)


def main(job_path: str) -> None:
    import bpy

    with open(job_path) as f:
        job = json.load(f)
    out_dir = os.path.dirname(os.path.abspath(job_path))
    results: list = []
    for scene in job["scenes"]:
        if not scene["views"]:
            continue
        try:
            render_scene(bpy, job, scene, results, out_dir)
        except Exception as exc:  # a scene that cannot be built: all its views are skipped with the reason
            done = {r["id"] for r in results}
            results += [{"id": v["id"], "scene": scene["name"], "status": "skipped",
                         "reason": f"scene_error: {type(exc).__name__}: {exc}"} for v in scene["views"]
                        if v["id"] not in done]
    _write(os.path.join(out_dir, "results.json"), {"blender": bpy.app.version_string, "views": results})


if __name__ == "__main__":
    main(sys.argv[-1])
