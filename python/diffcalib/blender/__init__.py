"""Camera from photo: diffcalib in Blender.

As a module of the diffcalib package (importable from Blender's Python)::

    import diffcalib.blender
    diffcalib.blender.register()
    bpy.ops.diffcalib.camera_from_photo(filepath="photo.jpg")

or as an add-on, installed from the zip the build makes (Edit > Preferences >
Add-ons > Install). It adds "Camera from Photo (diffcalib)" to the 3D viewport's
Add menu and to File > Import. The camera it makes reproduces the photo's fx, fy,
cx and cy: the render resolution is the photo's, the sensor fit horizontal, the
pixel aspect fy / fx, and the principal point a lens shift.

glTF: scene.glb's camera carries the full intrinsics in its extras. With the
add-on enabled, Blender's glTF importer restores them (fx != fy, the principal
point); otherwise call apply_gltf_camera(obj) on the imported camera.
"""

bl_info = {
    "name": "diffcalib: camera from photo",
    "author": "diffcalib",
    "version": (0, 1, 0),
    "blender": (3, 4, 0),
    "location": "3D Viewport > Add > Camera from Photo (diffcalib); File > Import",
    "description": "A camera matching a photo (fx, fy, cx, cy), its depth as points, from DiffCalib",
    "category": "Camera",
}

import os
import threading

import bpy
from bpy.props import BoolProperty, EnumProperty, IntProperty, StringProperty

MISSING_PACKAGE = ("the diffcalib package is not importable from Blender's Python ({}); install it there "
                   "(docs/python.md, \"Blender\")")
NO_DEVICE = ("no Vulkan device: install your GPU's Vulkan driver, or Mesa's CPU driver lavapipe "
             "(apt-get install mesa-vulkan-drivers)")


def camera_settings(fx, fy, cx, cy, width, height, sensor_width=36.0):
    """The Blender camera and render settings whose projection is the pinhole camera
    fx, fy, cx, cy (pixels, OpenCV's convention) on a width x height image.

    Blender maps a camera-space direction (X, Y, -Z) to the pixel
    u = f * X / Z + W / 2 - shift_x * W with f = lens * W / sensor_width (sensor fit
    horizontal), and to rows from the top v = (f / a) * (-Y) / Z + H / 2 + shift_y * W / a
    with a = pixel_aspect_y / pixel_aspect_x; so a = fx / fy, lens = fx * sensor_width / W,
    shift_x = (W / 2 - cx) / W and shift_y = (cy - H / 2) * a / W.
    """
    if not (fx > 0 and fy > 0 and width > 0 and height > 0):
        raise ValueError(f"no camera: fx {fx}, fy {fy} on {width}x{height}")
    a = fx / fy
    return {
        "lens": fx * sensor_width / width,
        "sensor_width": sensor_width,
        "sensor_height": sensor_width * height / width,
        "sensor_fit": "HORIZONTAL",
        "shift_x": (width / 2 - cx) / width,
        "shift_y": (cy - height / 2) * a / width,
        # Blender's pixel aspect is at least 1 on both axes
        "pixel_aspect_x": max(1.0, 1.0 / a),
        "pixel_aspect_y": max(1.0, a),
        "resolution_x": int(width),
        "resolution_y": int(height),
    }


def apply_camera(scene, fx, fy, cx, cy, width, height, camera=None, name="diffcalib camera"):
    """Creates (or, given `camera`, updates) a camera object reproducing fx, fy, cx, cy,
    and sets the scene's render resolution and pixel aspect to the image's. Returns
    the camera object, which records the intrinsics in its data's "diffcalib" property."""
    s = camera_settings(fx, fy, cx, cy, width, height)
    if camera is None:
        data = bpy.data.cameras.new(name)
        camera = bpy.data.objects.new(name, data)
        scene.collection.objects.link(camera)
    cam = camera.data
    cam.type = "PERSP"
    cam.lens_unit = "MILLIMETERS"
    cam.sensor_fit = s["sensor_fit"]
    cam.sensor_width, cam.sensor_height = s["sensor_width"], s["sensor_height"]
    cam.lens = s["lens"]
    cam.shift_x, cam.shift_y = s["shift_x"], s["shift_y"]
    r = scene.render
    r.resolution_x, r.resolution_y = s["resolution_x"], s["resolution_y"]
    r.resolution_percentage = 100
    r.pixel_aspect_x, r.pixel_aspect_y = s["pixel_aspect_x"], s["pixel_aspect_y"]
    cam["diffcalib"] = {"fx": float(fx), "fy": float(fy), "cx": float(cx), "cy": float(cy),
                        "width": int(width), "height": int(height)}
    scene.camera = camera
    return camera


def apply_gltf_camera(camera, scene=None):
    """Restores the full intrinsics of a camera imported from diffcalib's scene.glb (its
    extras, kept by Blender's importer as the "diffcalib" property). Returns whether
    the camera had them."""
    k = camera.data.get("diffcalib") if camera is not None and camera.type == "CAMERA" else None
    if k is None:
        return False
    k = k.to_dict() if hasattr(k, "to_dict") else dict(k)
    apply_camera(scene or bpy.context.scene, k["fx"], k["fy"], k["cx"], k["cy"], k["width"], k["height"],
                 camera=camera)
    return True


def set_background(camera, image_path):
    """Shows the photo behind the camera's view, filling its frame."""
    image = bpy.data.images.load(os.path.abspath(image_path), check_existing=True)
    cam = camera.data
    cam.show_background_images = True
    bg = cam.background_images[0] if len(cam.background_images) else cam.background_images.new()
    bg.image = image
    bg.frame_method = "STRETCH"
    bg.alpha = 1.0
    return image


def add_points(camera, xyz, rgb, name="diffcalib points"):
    """The point cloud as a mesh of loose vertices, parented to the camera and placed in
    its frame (the OpenCV axes of `xyz` turned into Blender's camera axes), with the
    colours as a point colour attribute."""
    mesh = bpy.data.meshes.new(name)
    n = len(xyz)
    mesh.vertices.add(n)
    local = [(float(x), -float(y), -float(z)) for x, y, z in xyz]
    mesh.vertices.foreach_set("co", [c for v in local for c in v])
    colours = mesh.attributes.new("colour", "FLOAT_COLOR", "POINT")
    colours.data.foreach_set("color", [c for p in rgb for c in (p[0] / 255.0, p[1] / 255.0, p[2] / 255.0, 1.0)])
    mesh.update()
    obj = bpy.data.objects.new(name, mesh)
    for collection in camera.users_collection:
        collection.objects.link(obj)
    obj.parent = camera
    return obj


def _calibrate(props, progress=None):
    """Runs diffcalib on the operator's settings; returns (result, error line)."""
    try:
        import diffcalib
    except ImportError as e:
        return None, MISSING_PACKAGE.format(e)
    if not diffcalib.devices():
        return None, NO_DEVICE
    try:
        cal = diffcalib.Calibrator(model=props["model"] or None, precision=props["precision"])
        return cal.calibrate(props["filepath"], steps=props["steps"], ensemble=props["ensemble"],
                             seed=props["seed"], solver=props["solver"], progress=progress), None
    except diffcalib.Cancelled:
        return None, "cancelled"
    except (ValueError, OSError, RuntimeError) as e:
        return None, str(e)


class DIFFCALIB_OT_camera_from_photo(bpy.types.Operator):
    """Estimate a photo's camera with diffcalib and make a camera that matches it"""

    bl_idname = "diffcalib.camera_from_photo"
    bl_label = "Camera from Photo (diffcalib)"
    bl_options = {"REGISTER", "UNDO"}

    filepath: StringProperty(name="Photo", subtype="FILE_PATH")
    filter_image: BoolProperty(default=True, options={"HIDDEN", "SKIP_SAVE"})
    filter_folder: BoolProperty(default=True, options={"HIDDEN", "SKIP_SAVE"})
    model: StringProperty(name="Model", description="DiffCalib model folder; empty: the shipped model",
                          subtype="DIR_PATH", default="")
    steps: IntProperty(name="Steps", default=10, min=1, max=1000)
    ensemble: IntProperty(name="Ensemble", default=10, min=1, max=1000)
    seed: IntProperty(name="Seed", default=42, min=0)
    solver: EnumProperty(name="Solver", items=[("4dof", "fx, fy, cx, cy", "4-DoF"), ("1dof", "one focal", "1-DoF")],
                         default="4dof")
    precision: EnumProperty(name="Precision", items=[("fp32", "fp32", ""), ("fp16", "fp16", "")], default="fp32")
    add_points: BoolProperty(name="Add point cloud", default=False)
    background: BoolProperty(name="Photo as background", default=True)
    # set by invoke: run on a thread with a progress bar (scripts run it in place)
    in_background: BoolProperty(default=False, options={"HIDDEN", "SKIP_SAVE"})

    def invoke(self, context, event):
        self.in_background = True
        context.window_manager.fileselect_add(self)
        return {"RUNNING_MODAL"}

    def _props(self):
        return {k: getattr(self, k) for k in ("filepath", "model", "steps", "ensemble", "seed", "solver", "precision")}

    def _finish(self, context, result):
        camera = context.scene.camera if context.scene.camera and context.scene.camera.get("diffcalib_made") else None
        camera = apply_camera(context.scene, result.fx, result.fy, result.cx, result.cy, result.width, result.height,
                              camera=camera)
        camera["diffcalib_made"] = True
        camera.data["diffcalib_image"] = os.path.abspath(self.filepath)
        if self.background:
            set_background(camera, self.filepath)
        if self.add_points:
            add_points(camera, *result.points())
        self.report({"INFO"}, f"diffcalib: fx {result.fx:.2f} fy {result.fy:.2f} cx {result.cx:.2f} cy {result.cy:.2f}")
        return {"FINISHED"}

    def execute(self, context):
        if not self.filepath or not os.path.isfile(bpy.path.abspath(self.filepath)):
            self.report({"ERROR"}, f"diffcalib: {self.filepath or 'no photo'}: no such file")
            return {"CANCELLED"}
        self.filepath = bpy.path.abspath(self.filepath)
        if not self.in_background or bpy.app.background:
            result, error = _calibrate(self._props())
            if error:
                self.report({"ERROR"}, f"diffcalib: {error}")
                return {"CANCELLED"}
            return self._finish(context, result)
        # interactively: the engine on a thread, Blender's progress bar, Esc cancels
        self._state = {"done": 0, "total": 1, "cancel": False, "result": None, "error": None, "finished": False}
        state, props = self._state, self._props()

        def progress(stage, done, total):
            state["done"], state["total"] = done, total
            return not state["cancel"]

        def work():
            state["result"], state["error"] = _calibrate(props, progress)
            state["finished"] = True

        self._thread = threading.Thread(target=work, daemon=True)
        self._thread.start()
        wm = context.window_manager
        wm.progress_begin(0, 1)
        self._timer = wm.event_timer_add(0.1, window=context.window)
        wm.modal_handler_add(self)
        return {"RUNNING_MODAL"}

    def modal(self, context, event):
        state = self._state
        if event.type == "ESC":
            state["cancel"] = True
        if event.type != "TIMER":
            return {"RUNNING_MODAL"}
        wm = context.window_manager
        wm.progress_update(state["done"] / max(1, state["total"]))
        if not state["finished"]:
            return {"RUNNING_MODAL"}
        wm.event_timer_remove(self._timer)
        wm.progress_end()
        if state["error"]:
            self.report({"WARNING" if state["error"] == "cancelled" else "ERROR"}, f"diffcalib: {state['error']}")
            return {"CANCELLED"}
        return self._finish(context, state["result"])


class glTF2ImportUserExtension:
    """Blender's glTF importer calls this for each camera while the add-on is enabled:
    a camera from diffcalib's scene.glb gets its full intrinsics back."""

    def gather_import_camera_after_hook(self, vnode, obj, cam, gltf):
        apply_gltf_camera(obj, bpy.context.scene)


def _menu(self, context):
    self.layout.operator(DIFFCALIB_OT_camera_from_photo.bl_idname, icon="CAMERA_DATA")


_CLASSES = (DIFFCALIB_OT_camera_from_photo,)


def register():
    for cls in _CLASSES:
        bpy.utils.register_class(cls)
    bpy.types.VIEW3D_MT_add.append(_menu)
    bpy.types.TOPBAR_MT_file_import.append(_menu)


def unregister():
    bpy.types.TOPBAR_MT_file_import.remove(_menu)
    bpy.types.VIEW3D_MT_add.remove(_menu)
    for cls in reversed(_CLASSES):
        bpy.utils.unregister_class(cls)
