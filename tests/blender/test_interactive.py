"""The add-on's interactive path in a real Blender window (under Xvfb; scripts/test-python
runs it): the operator started as the file browser would start it runs diffcalib on a
thread behind Blender's progress indicator, a second run is cancelled as Esc would
cancel it, and the window stays responsive throughout.

    xvfb-run blender --factory-startup --python tests/blender/test_interactive.py -- SITE IMAGE
"""

import os
import sys
import time

import bpy

args = sys.argv[sys.argv.index("--") + 1:]
SITE, IMAGE = args
sys.path.insert(0, SITE)

import diffcalib.blender as addon  # noqa: E402

addon.register()
state = {"phase": "start", "ticks": 0, "t0": time.monotonic(), "failures": []}


def check(ok, what):
    print(("ok: " if ok else "FAIL: ") + what, flush=True)
    if not ok:
        state["failures"].append(what)


def finish():
    print(f"{'FAILED' if state['failures'] else 'PASSED'}: {len(state['failures'])} failures", flush=True)
    os._exit(1 if state["failures"] else 0)


def start(**props):
    window = bpy.context.window_manager.windows[0]
    area = next(a for a in window.screen.areas if a.type == "VIEW_3D")
    with bpy.context.temp_override(window=window, area=area):
        # what the file browser's confirm does after invoke: execute with in_background set
        return bpy.ops.diffcalib.camera_from_photo("EXEC_DEFAULT", filepath=IMAGE, in_background=True, **props)


def tick():
    state["ticks"] += 1
    scene = bpy.context.scene
    if time.monotonic() - state["t0"] > 240:
        check(False, f"timed out in phase {state['phase']}")
        finish()
    if state["phase"] == "start":
        check(start(steps=4, ensemble=4) == {"RUNNING_MODAL"}, "the operator runs modal, on a thread")
        state["phase"], state["ticks_at_start"] = "running", state["ticks"]
    elif state["phase"] == "running":
        camera = scene.camera
        if camera is not None and camera.get("diffcalib_made"):
            # the event loop went on while the engine ran: timers kept firing
            check(state["ticks"] - state["ticks_at_start"] > 5, f"Blender stayed responsive ({state['ticks']} ticks)")
            k = camera.data["diffcalib"]
            check(k["width"] == 320 and k["height"] == 180 and k["fx"] > 0, f"the camera came back: fx {k['fx']:.3f}")
            state["camera"] = camera.name
            state["phase"] = "cancel"
    elif state["phase"] == "cancel":
        # a second run, with its cancel flag raised at once (what Esc does)
        before = dict(bpy.data.objects[state["camera"]].data["diffcalib"])
        original = addon.DIFFCALIB_OT_camera_from_photo.modal

        def modal_with_esc(self, context, event):
            self._state["cancel"] = True
            state["run"] = self._state
            return original(self, context, event)

        addon.DIFFCALIB_OT_camera_from_photo.modal = modal_with_esc
        start(steps=50, ensemble=10, seed=7)
        state["phase"], state["before"], state["cancel_t"] = "cancelling", before, time.monotonic()
    elif state["phase"] == "cancelling":
        run = state.get("run")
        if run is not None and run["finished"]:
            took = time.monotonic() - state["cancel_t"]
            check(run["error"] == "cancelled" and took < 30, f"Esc cancelled the run ({run['error']}, {took:.1f} s)")
            after = dict(bpy.data.objects[state["camera"]].data["diffcalib"])
            check(after == state["before"], "a cancelled run leaves the camera as it was")
            finish()
    return 0.1


bpy.app.timers.register(tick, first_interval=1.0)
