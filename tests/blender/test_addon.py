"""The Blender add-on in a real, headless Blender (scripts/test-python runs it):

    blender -b --factory-startup --python tests/blender/test_addon.py -- SITE ZIP CLI_OUT IMAGE

SITE: the site-packages holding the installed diffcalib package; ZIP: the add-on
zip the build makes; CLI_OUT: `diffcalib calibrate IMAGE`'s output folder (with
the package's model). Exits non-zero on the first failed check.
"""

import json
import struct
import sys
import traceback

import addon_utils
import bpy

args = sys.argv[sys.argv.index("--") + 1:]
SITE, ZIP, CLI_OUT, IMAGE = args
sys.path.insert(0, SITE)

import numpy as np  # noqa: E402

import diffcalib  # noqa: E402

failures = []


def check(ok, what):
    print(("ok: " if ok else "FAIL: ") + what)
    if not ok:
        failures.append(what)


def close(a, b, rel=1e-6):
    return abs(a - b) <= rel * max(abs(a), abs(b), 1.0)


def projection(camera, scene):
    """fx, fy, cx, cy (pixels, OpenCV's convention) of the camera's projection matrix at
    the scene's render resolution and pixel aspect."""
    r = scene.render
    W, H = r.resolution_x, r.resolution_y
    P = camera.calc_matrix_camera(bpy.context.evaluated_depsgraph_get(), x=W, y=H, scale_x=r.pixel_aspect_x,
                                  scale_y=r.pixel_aspect_y)
    return P[0][0] * W / 2, P[1][1] * H / 2, (1 - P[0][2]) * W / 2, (1 + P[1][2]) * H / 2, W, H


def check_camera(camera, scene, k, what, rel=1e-6):
    fx, fy, cx, cy, W, H = projection(camera, scene)
    ok = (W, H) == (k["width"], k["height"]) and all(
        close(a, k[n], rel) for a, n in zip((fx, fy, cx, cy), ("fx", "fy", "cx", "cy")))
    check(ok, f"{what}: projection fx {fx:.6f} fy {fy:.6f} cx {cx:.6f} cy {cy:.6f} ({W}x{H}) against "
              f"{k['fx']:.6f} {k['fy']:.6f} {k['cx']:.6f} {k['cy']:.6f} ({k['width']}x{k['height']})")


def refused(what, words, **props):
    """The operator ends with an error report (RuntimeError in a script) saying `words`."""
    try:
        bpy.ops.diffcalib.camera_from_photo(**props)
        check(False, what)
    except RuntimeError as e:
        check(words in str(e), f"{what}: {str(e).strip()}")


def incident_map(fx, fy, cx, cy, w, h):
    i, j = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    x, y = (i - cx) / fx, (j - cy) / fy
    n = np.sqrt(x * x + y * y + 1)
    return np.stack([x / n, y / n, 1 / n], axis=-1).astype(np.float32)


def read_ply(path):
    data = open(path, "rb").read()
    head, body = data.split(b"end_header\n", 1)
    n = int(head.split(b"element vertex ")[1].split(b"\n")[0])
    return [struct.unpack_from("<3f", body, 15 * i) for i in range(n)]


def main():
    scene = bpy.context.scene

    # 1. the package's module registers and unregisters
    import diffcalib.blender as addon
    addon.register()
    check(hasattr(bpy.ops.diffcalib, "camera_from_photo"), "import diffcalib.blender; register() adds the operator")
    addon.unregister()

    # 2. the add-on installs from the build's zip and enables
    bpy.ops.preferences.addon_install(filepath=ZIP, overwrite=True)
    addon_utils.enable("diffcalib_camera", default_set=True, handle_error=None)
    check("diffcalib_camera" in bpy.context.preferences.addons, "the zip installs and enables as diffcalib_camera")
    module = sys.modules["diffcalib_camera"]

    # 3. exact cameras from solve() on synthetic maps: square and non-square pixels, off-centre
    for fx, fy, cx, cy, W, H in [(300.0, 300.0, 160.0, 100.0, 320, 200), (280.0, 330.0, 150.0, 110.0, 320, 200),
                                  (410.0, 360.0, 201.5, 77.25, 384, 256), (500.0, 520.0, 40.0, 230.0, 320, 240)]:
        k = diffcalib.solve(incident_map(fx, fy, cx, cy, W, H))
        kd = {"fx": k.fx, "fy": k.fy, "cx": k.cx, "cy": k.cy, "width": k.width, "height": k.height}
        camera = module.apply_camera(scene, k.fx, k.fy, k.cx, k.cy, k.width, k.height)
        check_camera(camera, scene, kd, f"camera of solve({fx}, {fy}, {cx}, {cy}, {W}x{H})")
        check(close(k.fx, fx, 1e-3) and close(k.cy, cy, 1e-3), f"  solve recovered the map's camera ({k})")

    # 4. the operator on the photo gives the command line's camera
    cli = json.load(open(f"{CLI_OUT}/intrinsics.json"))
    bpy.ops.diffcalib.camera_from_photo(filepath=IMAGE, add_points=True)
    camera = scene.camera
    check(camera is not None and camera.get("diffcalib_made"), "the operator made the scene's camera")
    check_camera(camera, scene, cli, "camera_from_photo against diffcalib calibrate")
    bg = camera.data.background_images
    check(camera.data.show_background_images and len(bg) == 1 and bg[0].image is not None and
          tuple(bg[0].image.size) == (cli["width"], cli["height"]), "the photo is the camera's background")
    points = [o for o in bpy.data.objects if o.type == "MESH" and o.parent == camera]
    check(len(points) == 1 and len(points[0].data.vertices) == len(read_ply(f"{CLI_OUT}/points.ply")),
          "the point cloud is a mesh in the camera's frame, one vertex a point")
    # a second run updates that camera rather than adding one
    cameras = len([o for o in bpy.data.objects if o.type == "CAMERA"])
    bpy.ops.diffcalib.camera_from_photo(filepath=IMAGE, steps=2, ensemble=2)
    check(scene.camera == camera and len([o for o in bpy.data.objects if o.type == "CAMERA"]) == cameras,
          "a second run updates its camera")
    refused("a missing photo is refused", "no such file", filepath=IMAGE + ".missing")
    real_devices = diffcalib.devices
    diffcalib.devices = lambda: []  # as on a machine with no Vulkan driver
    try:
        refused("a missing Vulkan device is reported", "no Vulkan device", filepath=IMAGE)
    finally:
        diffcalib.devices = real_devices
    saved = sys.modules.pop("diffcalib"), sys.modules.pop("diffcalib.blender", None)
    sys.modules["diffcalib"] = None  # as where the package is not installed
    try:
        refused("a missing package is reported", "not importable from Blender's Python", filepath=IMAGE)
    finally:
        sys.modules["diffcalib"] = saved[0]

    # 5. scene.glb through Blender's own importer, with the add-on enabled
    for o in list(bpy.data.objects):
        bpy.data.objects.remove(o)
    bpy.ops.import_scene.gltf(filepath=f"{CLI_OUT}/scene.glb")
    cams = [o for o in bpy.data.objects if o.type == "CAMERA"]
    check(len(cams) == 1, "scene.glb holds one camera")
    camera = cams[0]
    check_camera(camera, scene, cli, "scene.glb's camera through the glTF importer")
    # its points: at the depth points.ply says, on the pixels they came from
    mesh = [o for o in bpy.data.objects if o.type == "MESH"][0]
    ply = read_ply(f"{CLI_OUT}/points.ply")
    bpy.context.view_layer.update()
    to_camera = camera.matrix_world.inverted() @ mesh.matrix_world
    local = [to_camera @ v.co for v in mesh.data.vertices]
    check(len(local) == len(ply), f"scene.glb's {len(local)} points are points.ply's {len(ply)}")
    worst_depth = max(abs(-v.z - p[2]) / p[2] for v, p in zip(local, ply))
    check(worst_depth < 1e-5, f"each point's depth along the camera's axis is points.ply's (worst {worst_depth:.2e})")
    fx, fy, cx, cy, W, H = projection(camera, scene)
    proc = cli["processing"]
    sx, sy = proc["width"] / W, proc["height"] / H
    worst_pixel = 0.0
    for v in local:
        u, w = fx * v.x / -v.z + cx, fy * -v.y / -v.z + cy  # the photo's pixels
        pu, pv = u * sx - 0.5, w * sy - 0.5  # the processing grid's, where the points were made
        worst_pixel = max(worst_pixel, abs(pu - round(pu)), abs(pv - round(pv)))
    check(worst_pixel < 1e-3, f"each point projects onto the centre of its pixel (worst {worst_pixel:.2e} px)")
    # without the add-on, the documented hook restores the camera
    addon_utils.disable("diffcalib_camera", default_set=True)
    for o in list(bpy.data.objects):
        bpy.data.objects.remove(o)
    scene.render.pixel_aspect_x = scene.render.pixel_aspect_y = 1  # as a fresh scene has them
    bpy.ops.import_scene.gltf(filepath=f"{CLI_OUT}/scene.glb")
    camera = [o for o in bpy.data.objects if o.type == "CAMERA"][0]
    fx, fy = projection(camera, scene)[:2]
    check(close(fy, cli["fy"]) and not close(fx, cli["fx"], 1e-3),
          f"a plain glTF import keeps fy and loses fx != fy (fx {fx:.3f} fy {fy:.3f} for {cli['fx']:.3f} {cli['fy']:.3f})")
    check(module.apply_gltf_camera(camera, scene), "apply_gltf_camera finds the extras")
    check_camera(camera, scene, cli, "scene.glb's camera after apply_gltf_camera")


try:
    main()
except Exception:
    traceback.print_exc()
    failures.append("exception")
print(f"{'FAILED' if failures else 'PASSED'}: {len(failures)} failures")
sys.stdout.flush()
# Blender's own exit code does not carry a script's failure
import os  # noqa: E402
os._exit(1 if failures else 0)
